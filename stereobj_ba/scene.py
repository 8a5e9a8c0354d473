"""Frozen dataclasses for a scene, its observations and solutions.

Everything is plain numpy inside; shapes and frames are in each docstring.
Detections and clicks are stored *columnar* (one row per tag or click) so
builders can work on whole arrays at once. Loading and saving live in
:mod:`stereobj_ba.io.scene_io`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .camera import CameraModel

BOARD, MARKERS = 0, 1          # static-camera frame targets
TARGET_NAMES = ("board", "markers")
LEFT, RIGHT = 0, 1             # rig views
VIEW_NAMES = ("left", "right")


def _arrays_equal(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and bool(np.all((a == b) | (_isnan(a) & _isnan(b))))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_arrays_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_arrays_equal(x, y) for x, y in zip(a, b))
    return a == b


def _isnan(a):
    return np.isnan(a) if np.issubdtype(a.dtype, np.floating) else np.zeros(a.shape, bool)


class _ArrayEq:
    """Value equality for dataclasses holding numpy arrays (used by round-trip tests)."""

    def __eq__(self, other):
        if type(self) is not type(other):
            return NotImplemented
        return all(_arrays_equal(getattr(self, f), getattr(other, f)) for f, d in self.__dataclass_fields__.items()
                   if d.compare)

    __hash__ = None


@dataclass(frozen=True, eq=False)
class Rig(_ArrayEq):
    """The hand-held stereo rig: camera names and the calibrated extrinsic.

    left_T_right: (4, 4), maps right-camera points into the left camera frame.
    """

    left: str
    right: str
    left_T_right: np.ndarray


@dataclass(frozen=True, eq=False)
class BoardTag(_ArrayEq):
    """A caliper-measured board tag: side (m) and world_T_tag (4, 4)."""

    size: float
    world_T_tag: np.ndarray


@dataclass(frozen=True, eq=False)
class Symmetry(_ArrayEq):
    """Object symmetry.

    type: "none", "discrete" or "continuous".
    keypoint_permutations: (s, n) int, for "discrete": row j is the permutation
        p of symmetry S_j with S_j * keypoint[i] = keypoint[p[i]].
    axis, point: (3,) object-frame axis direction and a point on it, for "continuous".
    """

    type: str = "none"
    keypoint_permutations: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), int))
    axis: np.ndarray | None = None
    point: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class ObjectModel(_ArrayEq):
    """An object: CAD mesh path (relative to the scene), keypoints (n, 3) in the object frame (m)."""

    name: str
    model: str
    keypoints: np.ndarray
    symmetry: Symmetry = field(default_factory=Symmetry)

    @property
    def symmetry_twist(self) -> np.ndarray | None:
        """(6,) [a, p x a] for a continuous symmetry: Exp(phi * twist) rotates by phi about the axis."""
        if self.symmetry.type != "continuous":
            return None
        a, p = self.symmetry.axis, self.symmetry.point
        return np.r_[a, np.cross(p, a)]

    def pose_in_frame(self, world_T_object: np.ndarray, phases: dict | None, frame: int) -> np.ndarray:
        """The pose the labels of ``frame`` fit (differs from world_T_object only for continuous symmetry)."""
        if self.symmetry.type != "continuous" or not phases or frame not in phases:
            return world_T_object
        from .frames import se3_exp
        return world_T_object @ se3_exp(phases[frame] * self.symmetry_twist)


@dataclass(frozen=True, eq=False)
class SceneSpec(_ArrayEq):
    """The content of scene.json.

    board: tag id -> BoardTag; markers: tag id -> side (m).
    """

    name: str
    tag_family: str
    cameras: dict[str, CameraModel]
    static_cameras: tuple[str, ...]
    rig: Rig
    board: dict[int, BoardTag]
    markers: dict[int, float]
    objects: dict[str, ObjectModel]
    extra: dict[str, Any] = field(default_factory=dict)   # unknown optional keys, kept for round trips

    def marker_corners_local(self, tag: int) -> np.ndarray:
        from .frames import tag_corners_local
        return tag_corners_local(self.markers[tag])

    def board_corners_world(self) -> dict[int, np.ndarray]:
        """tag id -> (4, 3) world corners of the board tags."""
        from .frames import tag_corners_local, transform_points
        return {i: transform_points(t.world_T_tag, tag_corners_local(t.size)) for i, t in self.board.items()}


@dataclass(frozen=True, eq=False)
class StaticDetections(_ArrayEq):
    """One static camera's detections (detections/<camera>.jsonl), one row per tag.

    frame_numbers, frame_targets: (m,) every listed frame and its target (BOARD/MARKERS), file order.
    frame, target, tag: (n,) int64 per detected tag; corners: (n, 4, 2) raw px, contract order.
    line: (n,) 1-based line in the file.
    """

    camera: str
    frame_numbers: np.ndarray
    frame_targets: np.ndarray
    frame: np.ndarray
    target: np.ndarray
    tag: np.ndarray
    corners: np.ndarray
    line: np.ndarray


@dataclass(frozen=True, eq=False)
class RigDetections(_ArrayEq):
    """detections/rig.jsonl, one row per tag per view.

    frame_numbers: (m,) listed frames in file order; stamps: (m,) seconds (nan if absent).
    frame, view (LEFT/RIGHT), tag: (n,) int64; corners: (n, 4, 2) raw px; line: (n,).
    views_absent: how many lines have no "left" / "right" key (detect leaves out a view whose image
    it has not read yet: a run that did not finish, or no images of that view).
    """

    frame_numbers: np.ndarray
    stamps: np.ndarray
    frame: np.ndarray
    view: np.ndarray
    tag: np.ndarray
    corners: np.ndarray
    line: np.ndarray
    views_absent: tuple = field(default=(0, 0), compare=False)     # of the file read, not of the detections


@dataclass(frozen=True, eq=False)
class Annotations(_ArrayEq):
    """annotations.jsonl, one row per click.

    object: (n,) str; frame, keypoint: (n,) int64; view: (n,) LEFT/RIGHT;
    uv: (n, 2) raw px; sigma_px: (n,) (nan = recipe's); line: (n,) 1-based;
    extra: (n,) object, each row's keys outside the contract's (a dict, e.g. an annotation tool's
    "annotator"), or None; save_annotations writes them back. Given as None: no row has any (and so an
    Annotations pickled before this field existed).
    """

    object: np.ndarray
    frame: np.ndarray
    view: np.ndarray
    keypoint: np.ndarray
    uv: np.ndarray
    sigma_px: np.ndarray
    line: np.ndarray
    extra: np.ndarray | None = None

    def __post_init__(self):
        if self.extra is None:
            object.__setattr__(self, "extra", np.full(len(self.frame), None, object))

    def __setstate__(self, state):      # unpickling runs no __post_init__
        self.__dict__.update(state)
        self.__post_init__()

    def __len__(self) -> int:
        return len(self.frame)

    def select(self, mask: np.ndarray) -> "Annotations":
        return Annotations(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))

    @staticmethod
    def empty() -> "Annotations":
        return Annotations(np.zeros(0, "U1"), np.zeros(0, np.int64), np.zeros(0, np.int8),
                           np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64))


@dataclass(frozen=True, eq=False)
class Scene(_ArrayEq):
    """A whole scene directory in memory."""

    root: Path
    spec: SceneSpec
    static: dict[str, StaticDetections]
    rig: RigDetections
    annotations: Annotations

    def camera(self, name: str) -> CameraModel:
        return self.spec.cameras[name]


@dataclass(frozen=True, eq=False)
class SceneEstimate(_ArrayEq):
    """Poses of everything in a scene: solution.json or ground_truth.json.

    world_T_static: camera -> (4, 4); marker_corners_world: tag -> (4, 3);
    world_T_object: object -> (4, 4); rig_frames: (m,) sorted; world_T_left: (m, 4, 4).
    extra: the free-form rest (solution "summary"; ground truth "noise", ...).
    phases: continuous-symmetry object -> {frame: phi}: the annotator's labels in that frame fit
        world_T_object * Exp(phi * symmetry_twist) (a rotation by phi about the axis). Stored in
        solution.json as summary["continuous_phases"].
    """

    world_T_static: dict[str, np.ndarray]
    marker_corners_world: dict[int, np.ndarray]
    world_T_object: dict[str, np.ndarray]
    rig_frames: np.ndarray
    world_T_left: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)
    phases: dict[str, dict[int, float]] = field(default_factory=dict)

    def rig_pose(self, frame: int) -> np.ndarray | None:
        i = np.searchsorted(self.rig_frames, frame)
        if i < len(self.rig_frames) and self.rig_frames[i] == frame:
            return self.world_T_left[i]
        return None


@dataclass(frozen=True, eq=False)
class PoseLabels(_ArrayEq):
    """solution/poses.jsonl: frames (m,), left_T_object: object -> (m, 4, 4)."""

    frames: np.ndarray
    left_T_object: dict[str, np.ndarray]


@dataclass(frozen=True, eq=False)
class Flags(_ArrayEq):
    """solution/flags.json: lists of plain dicts as the contract spells them (a click entry also has
    ``residual_sigmas``, docs/format-extensions.md)."""

    clicks: list[dict] = field(default_factory=list)
    relabels: list[dict] = field(default_factory=list)
    frames: list[dict] = field(default_factory=list)


# --------------------------------------------------------------------------- library argument checks
def as_scene(scene, where: str) -> Scene:
    """``scene`` if it is a Scene, else a one-line StereoObjBAError (a path: load_scene it first)."""
    from .errors import StereoObjBAError
    if isinstance(scene, Scene):
        return scene
    hint = " (load_scene(path) reads a scene directory)" if isinstance(scene, (str, Path)) else ""
    raise StereoObjBAError(f"{where}: expected a Scene, got {type(scene).__name__}{hint}")


def as_estimate(value, where: str, what: str = "solution") -> SceneEstimate:
    """A SceneEstimate from ``value``: itself, or a SolveResult's (anything with a SceneEstimate
    ``estimate``); else a one-line StereoObjBAError."""
    from .errors import StereoObjBAError
    if isinstance(value, SceneEstimate):
        return value
    inner = getattr(value, "estimate", None)
    if isinstance(inner, SceneEstimate):
        return inner
    raise StereoObjBAError(f"{where}: expected the {what} as a SceneEstimate (or the SolveResult of solve()), "
                           f"got {type(value).__name__}")


def as_frames(frames, where: str) -> "tuple[int, ...] | str | None":
    """None, "all", or a tuple of ints from an iterable of integers; else a one-line StereoObjBAError (a
    string other than "all" had been read character by character: "40" as frames 4 and 0)."""
    from .errors import StereoObjBAError
    if frames is None or (isinstance(frames, str) and frames == "all"):
        return frames
    bad = StereoObjBAError(f"{where}: frames must be \"all\" or an iterable of frame numbers (ints), got "
                           f"{frames!r:.60}")
    if isinstance(frames, (str, bytes)) or not hasattr(frames, "__iter__") or \
            (isinstance(frames, np.ndarray) and frames.ndim != 1):
        raise bad
    out = []
    for f in frames:
        if isinstance(f, (bool, np.bool_)) or not isinstance(f, (int, np.integer)):
            raise bad
        out.append(int(f))
    return tuple(out)
