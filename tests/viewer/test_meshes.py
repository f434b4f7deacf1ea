"""The optional `meshes` extra: the real Panda URDF loads with its geometry, or we fall back."""

from __future__ import annotations

import sys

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


def test_without_the_extra_the_reason_names_it(monkeypatch: pytest.MonkeyPatch) -> None:
    # A None entry in sys.modules makes `import yourdfpy` raise ImportError, as on a machine
    # without the extra (the dev environment has it, so the fallback must be forced).
    monkeypatch.setitem(sys.modules, "yourdfpy", None)
    urdf, reason = load_panda_urdf()
    assert urdf is None
    assert "riso[meshes]" in reason  # logged as the reason the view draws shapes


def test_without_a_panda_urdf_the_reason_names_every_source(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    pytest.importorskip("yourdfpy", reason="the 'meshes' extra (yourdfpy) is not installed")
    monkeypatch.setattr(sys, "path", [])
    monkeypatch.setitem(sys.modules, "example_robot_data", None)
    monkeypatch.setitem(sys.modules, "pybullet_data", None)
    path, why = find_panda_urdf()
    assert path is None
    urdf, reason = load_panda_urdf()
    assert urdf is None
    assert reason == why
    assert "example-robot-data" in reason and "pybullet_data" in reason
