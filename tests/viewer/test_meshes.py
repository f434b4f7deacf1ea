"""The optional `meshes` extra: the real Panda URDF loads with its geometry, or we fall back."""

from __future__ import annotations

import pytest

from server.viewer import load_panda_urdf


def test_panda_urdf_loads_with_meshes() -> None:
    pytest.importorskip("yourdfpy", reason="the 'meshes' extra (yourdfpy) is not installed")
    try:
        import example_robot_data  # noqa: F401
    except ImportError:
        pytest.importorskip(
            "pybullet_data", reason="neither example-robot-data nor pybullet_data is installed"
        )
    urdf, reason = load_panda_urdf()
    assert urdf is not None, reason
    # yourdfpy loads a model whose package:// paths it cannot resolve with no geometry at all.
    assert len(urdf.scene.geometry) > 0


def test_without_the_extra_the_reason_is_given() -> None:
    urdf, reason = load_panda_urdf()
    if urdf is None:
        assert reason  # logged as the reason the view draws shapes
