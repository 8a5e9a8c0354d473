"""Reading an object's CAD mesh (``objects.<name>.model`` in scene.json) with trimesh.

A missing file is allowed (ADD and occlusion are then skipped); a file that is there but is no
usable mesh is the user's mistake and a one-line :class:`SceneFormatError`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SceneFormatError


def load_mesh(root: str | Path, model: str, process: bool = False):
    """The mesh at ``root / model`` as a trimesh.Trimesh, or None if there is no such file."""
    import trimesh

    path = Path(root) / model
    if not path.exists():
        return None
    if not path.is_file():
        raise SceneFormatError(str(path), "the object's model is not a file")
    try:
        mesh = trimesh.load(path, force="mesh", process=process)
    except Exception as e:            # trimesh's loaders raise many types for a broken file
        msg = " ".join(str(e).split()) or type(e).__name__
        raise SceneFormatError(str(path), f"cannot read the mesh ({msg})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise SceneFormatError(str(path), "the mesh has no vertices or no faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise SceneFormatError(str(path), "the mesh has non-finite vertex coordinates")
    faces = np.asarray(mesh.faces)
    if faces.min() < 0 or faces.max() >= len(mesh.vertices):
        raise SceneFormatError(str(path), f"a face refers to vertex {int(faces.max() if faces.max() >= len(mesh.vertices) else faces.min())}, "
                                          f"and the mesh has vertices 0..{len(mesh.vertices) - 1}")
    return mesh
