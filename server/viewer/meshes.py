"""The Panda's real meshes for the 3D view, when an installed package ships them (optional).

Without them the viewer draws its shape model (:mod:`server.viewer.scene`); ``riso[meshes]``
installs yourdfpy and example-robot-data.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any


def find_panda_urdf() -> tuple[Path | None, str]:
    """The Panda URDF of an installed package that ships its meshes, or None and why not."""
    # The example-robot-data wheel installs its robots as data under cmeel.prefix (its Python
    # module needs pinocchio, which we do not), so look for the files themselves first.
    shipped = "cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf"
    for entry in sys.path:
        candidate = Path(entry) / shipped
        if candidate.exists():
            return candidate, "example-robot-data"
    try:
        import example_robot_data  # type: ignore[import-not-found,unused-ignore]

        root = Path(example_robot_data.getModelPath("panda_description/urdf/panda.urdf"))
        path = root / "panda_description" / "urdf" / "panda.urdf"
        if path.exists():
            return path, "example-robot-data"
    except Exception as exc:  # the package is optional; any failure means "fall back"
        reason = f"example-robot-data: {exc}"
    else:
        reason = "example-robot-data: no panda.urdf"
    try:
        import pybullet_data  # type: ignore[import-not-found,unused-ignore]

        path = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
        if path.exists():
            return path, "pybullet_data"
        reason += "; pybullet_data: no franka_panda/panda.urdf"
    except Exception as exc:
        reason += f"; pybullet_data: {exc}"
    return None, reason


def load_panda_urdf() -> tuple[Any | None, str]:
    """Load the Panda URDF with its meshes through yourdfpy, or say why it cannot be used.

    yourdfpy resolves ``package://`` mesh paths only through a ``filename_handler``; without one
    it loads the model with no geometry and only a warning, so the geometry is counted here.

    Returns:
        The ``yourdfpy.URDF`` (or None) and a reason / source description.
    """
    try:
        import yourdfpy  # type: ignore[import-not-found,unused-ignore]
    except ImportError:
        return None, "yourdfpy is not installed (pip install 'riso[meshes]')"
    path, source = find_panda_urdf()
    if path is None:
        return None, source
    # package://<pkg>/rest → search upward from the URDF for a directory named <pkg>.
    search_roots = [path.parent, *path.parents]

    def filename_handler(fname: str) -> str:
        if fname.startswith("package://"):
            pkg, _, rest = fname.removeprefix("package://").partition("/")
            for root in search_roots:
                for candidate in (root / pkg / rest, root / rest):
                    if candidate.exists():
                        return str(candidate)
        candidate = path.parent / fname
        return str(candidate) if candidate.exists() else fname

    try:
        urdf = yourdfpy.URDF.load(
            str(path), filename_handler=filename_handler, load_meshes=True, build_scene_graph=True
        )
    except Exception as exc:
        return None, f"loading {path} failed: {exc}"
    n_meshes = len(urdf.scene.geometry) if urdf.scene is not None else 0
    if n_meshes == 0:
        return None, f"{path} loaded without geometry (mesh paths unresolved)"
    return urdf, f"{source}: {n_meshes} meshes from {path}"
