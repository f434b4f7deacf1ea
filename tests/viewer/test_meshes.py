"""The optional `meshes` extra: the real Panda URDF loads with its geometry, or we fall back."""

from __future__ import annotations

import pytest

from server.viewer.meshes import find_panda_urdf, load_panda_urdf


def test_panda_urdf_loads_with_meshes() -> None:
    pytest.importorskip("yourdfpy", reason="the 'meshes' extra (yourdfpy) is not installed")
    path, why = find_panda_urdf()
    if path is None:
        pytest.skip(f"no Panda URDF with meshes is installed ({why})")
    urdf, reason = load_panda_urdf()
    assert urdf is not None, reason
    # yourdfpy loads a model whose package:// paths it cannot resolve with no geometry at all.
    assert len(urdf.scene.geometry) > 0


def test_without_the_extra_the_reason_is_given() -> None:
    urdf, reason = load_panda_urdf()
    if urdf is None:
        assert reason  # logged as the reason the view draws shapes
