"""Reading an object's CAD mesh (``objects.<name>.model`` in scene.json) with trimesh.

A missing file is allowed (ADD and occlusion are then skipped); a file that is there but is no
usable mesh is the user's mistake and a one-line :class:`SceneFormatError`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SceneFormatError
from .scene_io import OBJECT_EXTENT_M


MESH_KEYPOINT_SCALE = 30.0   # a mesh this many times larger (or smaller) than its object's keypoints: other units


def load_mesh(root: str | Path, model: str, process: bool = False, keypoints=None):
    """The mesh at ``root / model`` as a trimesh.Trimesh, or None if there is no such file.

    Its vertices are in metres in the object's frame, like the keypoints: a coordinate beyond
    ``OBJECT_EXTENT_M`` or (given the object's ``keypoints``) a bounding box over ``MESH_KEYPOINT_SCALE``
    times larger or smaller than theirs is a mesh in other units (a CAD export in millimetres), refused."""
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
    big = float(np.abs(mesh.vertices).max())
    if big > OBJECT_EXTENT_M:
        raise SceneFormatError(str(path), f"a vertex coordinate of {big:.6g} is implausible for an object (within "
                                          f"{OBJECT_EXTENT_M:g} m): the mesh must be in metres, like the keypoints "
                                          f"(millimetres?)")
    if keypoints is not None and len(keypoints):
        diag = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices, float), axis=0)))
        kdiag = float(np.linalg.norm(np.ptp(np.asarray(keypoints, float), axis=0)))
        ratio = diag / kdiag if kdiag > 0 else np.inf
        if not 1 / MESH_KEYPOINT_SCALE <= ratio <= MESH_KEYPOINT_SCALE:
            raise SceneFormatError(str(path), f"the mesh's bounding box ({diag:.4g} m across) is {ratio:.3g} times "
                                              f"the object's keypoints' ({kdiag:.4g} m): the mesh and the keypoints "
                                              f"must be in the same units, metres")
    return mesh
