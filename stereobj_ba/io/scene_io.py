"""Symmetric load_x / save_x for every file of the scene contract.

Every reader validates what it reads and raises :class:`SceneFormatError`
naming the file, the 1-based line (for .jsonl) and the key. Writers are
atomic (temporary file, then rename).

Beyond the shapes of the contract the readers check:
- every integer fits int64 (and is non-negative where it counts something: frames,
  tag ids, keypoints; 1-based lines are >= 1); frame numbers are at most MAX_FRAME;
- .jsonl files are split at "\n" only (a trailing "\r" is dropped), so U+2028 and the
  like inside a JSON string are text; a byte that is not UTF-8 is reported with its line;
- plausibility: fx, fy in [1, 1e7] px and the principal point within
  [-W, 2W] x [-H, 2H]; with the scene spec at hand (``load_scene`` passes it), every
  click and detected corner within that window of its camera's W x H image; a click's
  ``sigma_px`` in [1e-4, 1e4] px;
- scene.json lists at least one static camera (the world is the board they see);
- a rig.jsonl line that lacks "left" or "right" but has an unknown key holding a
  tags object ({id: 4 corners}) that does not begin with a view's name is taken for a
  misspelt view and rejected (other unknown keys, "left_refined" say, stay allowed, as
  the contract says);
- likewise an annotations.jsonl line without "sigma_px" but with a number under a key that
  looks like it ("sig_px", "sigma_pix", "Sigma_px": difflib's ratio >= 0.8, or "sigma..."):
  the click would silently get the recipe's sigma;
- solution.json's ``summary`` (docs/format-extensions.md) is an object, and the keys
  covariance/suggest read from it (recipe, recipe_source, sigma_scales,
  flagged_clicks, relabels, input_hash, continuous_phases) have their types;
- a discrete symmetry lists a permutation other than the identity (a listed identity
  is dropped), and each is the permutation of a rigid symmetry: some proper rotation R and translation t
  map keypoint i onto keypoint p[i] for every i, to within
  ``SYMMETRY_REL_TOL`` x the keypoints' RMS radius about their centroid +
  ``SYMMETRY_ABS_TOL_M`` (RMS over the keypoints of the best, Kabsch, fit).

Example:
    >>> scene = load_scene("data_samples/small")          # doctest: +SKIP
    >>> scene.rig.corners.shape                             # doctest: +SKIP
    (2145, 4, 2)
"""
from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..camera import VALID_DIST_LENGTHS, CameraModel
from ..errors import SceneFormatError
from ..frames import is_rigid, kabsch, transform_points
from ..scene import (
    TARGET_NAMES,
    VIEW_NAMES,
    Annotations,
    BoardTag,
    Flags,
    ObjectModel,
    PoseLabels,
    Rig,
    RigDetections,
    Scene,
    SceneEstimate,
    SceneSpec,
    StaticDetections,
    Symmetry,
)
from .atomic import write_json_atomic, write_jsonl_atomic

SCENE_FORMAT = "stereobj-ba.scene/1"
SOLUTION_FORMAT = "stereobj-ba.solution/1"
GROUND_TRUTH_FORMAT = "stereobj-ba.ground_truth/1"
FLAGS_FORMAT = "stereobj-ba.flags/1"

INT64_MIN, INT64_MAX = -(2 ** 63), 2 ** 63 - 1
MAX_FRAME = 9_999_999       # frame numbers index graph keys (keys.FRAME_STRIDE): 7.7 days at 15 fps
FOCAL_RANGE_PX = (1.0, 1e7)          # fx, fy
MAX_IMAGE_SIDE_PX = 100_000           # an image side beyond this is a typo (its extra zeros cost gigabytes)
SIGMA_RANGE_PX = (1e-4, 1e4)         # a click's sigma_px
TAG_SIZE_RANGE_M = (1e-3, 5.0)       # a tag's black square side (metres: 70.3 is millimetres by mistake)
SCENE_EXTENT_M = 1e3                 # a pose's translation (world, camera, rig): more is a typo or not metres
MARKER_SIZE_MAX_M = 1.0              # a marker's side: the small tags among the objects (3.5 is centimetres)
BOARD_SPACING_MAX = 100.0            # board tag centres / their size to the nearest one: more is mm or cm positions
OBJECT_EXTENT_M = 5.0                # an object's keypoints, and the stereo baseline: more is millimetres by mistake
# A discrete symmetry's permutation p must be realised by a proper rigid motion:
# RMS_i ||R kp[i] + t - kp[p[i]]|| (best fit) <= SYMMETRY_REL_TOL * RMS radius + SYMMETRY_ABS_TOL_M.
KEYPOINT_SPREAD_M = 1e-4     # an object's keypoints must spread this far (RMS) off a line (see load_scene_spec; a body of revolution's: off a point)
# 1e-2 of the RMS radius plus 1 mm: CAD keypoints rounded to 1 mm in a frame not aligned
# with the symmetry miss by up to ~1 mm RMS whatever the object's size, and picking a point
# off-axis by a fraction of a millimetre adds 5e-3 of a 77 mm radius; a wrong permutation
# moves at least two keypoints by their separation: swapping any one pair of the
# simulator's objects (small, paperlike, seeds 0-5) leaves >= 6e-2 x the radius (>= 4 mm);
# their true symmetries (and data_samples') fit to ~2e-16 x the radius. Below ~2 cm of
# radius the 1 mm allowance dominates and a wrong permutation of close keypoints may pass.
# A listed identity is dropped (the contract leaves it out; converters often write it).
SYMMETRY_REL_TOL = 1e-2
SYMMETRY_ABS_TOL_M = 1e-3
QUAD_REVERSED = 0.25     # a tag quad's signed area under -this x its mean squared side: corners in reversed order


# --------------------------------------------------------------------------- validation
class _Ctx:
    """Where we are: file and line, for error messages."""

    __slots__ = ("file", "line")

    def __init__(self, file, line=None):
        self.file = str(file)
        self.line = line

    def error(self, key, message) -> SceneFormatError:
        return SceneFormatError(self.file, message, line=self.line, key=key)

    def get(self, obj: dict, key: str, kind=None, path: str | None = None):
        name = f"{path}.{key}" if path else key
        if not isinstance(obj, dict):
            raise self.error(path or key, f"expected an object, got {type(obj).__name__}")
        if key not in obj:
            raise self.error(name, "missing")
        value = obj[key]
        if kind is not None:
            self.check_type(value, kind, name)
        return value

    def check_type(self, value, kind, name):
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise self.error(name, f"expected a number, got {_jtype(value)}")
            if isinstance(value, int) and not -1e300 < value < 1e300:     # float() would overflow
                raise self.error(name, f"number {_short(value)} is out of range")
            if not math.isfinite(value):
                raise self.error(name, f"not finite ({value})")
        elif kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.error(name, f"expected an integer, got {_jtype(value)}")
            if not INT64_MIN <= value <= INT64_MAX:
                raise self.error(name, f"integer {_short(value)} is out of range (must fit in 64 bits)")
        elif not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
            want = {str: "a string", dict: "an object", list: "a list"}.get(kind, str(kind))
            raise self.error(name, f"expected {want}, got {_jtype(value)}")

    def integer(self, value, name: str, minimum: int | None = 0) -> int:
        """An int64 integer, at least ``minimum`` (None: any)."""
        self.check_type(value, int, name)
        if minimum is not None and value < minimum:
            raise self.error(name, f"must be non-negative, got {value}" if minimum == 0
                             else f"must be at least {minimum}, got {value}")
        return value

    def array(self, value, shape: tuple, name: str) -> np.ndarray:
        """A finite float array of the given shape (-1 = any length)."""
        try:
            a = np.array(value, dtype=float)
        except OverflowError:
            raise self.error(name, "contains an integer too large for a number") from None
        except (ValueError, TypeError):
            raise self.error(name, f"expected a numeric array of shape {_shape_str(shape)}") from None
        if a.ndim != len(shape) or any(s != -1 and s != d for s, d in zip(shape, a.shape)):
            raise self.error(name, f"expected shape {_shape_str(shape)}, got {list(a.shape)}")
        bad = _non_number_leaf(value)
        if bad is not None:
            raise self.error(name, f"expected numbers, found {bad}")
        if not np.all(np.isfinite(a)):
            raise self.error(name, "contains NaN or infinite numbers")
        return a

    def rigid(self, value, name: str) -> np.ndarray:
        T = self.array(value, (4, 4), name)
        if not is_rigid(T, tol=1e-5):
            R = T[:3, :3]
            off = max(float(np.abs(R.T @ R - np.eye(3)).max()), abs(float(np.linalg.det(R)) - 1.0),
                      float(np.abs(T[3] - [0, 0, 0, 1]).max()))
            raise self.error(name, f"not a rigid transform (rotation must be orthonormal with det +1, last row "
                                   f"0 0 0 1, each within 1e-5: off by {_g(off)}; write rotations with 7 or more "
                                   f"digits)")
        if np.abs(T[:3, 3]).max() > SCENE_EXTENT_M:
            raise self.error(name, f"a translation of {_g(float(np.abs(T[:3, 3]).max()))} m is implausible "
                                   f"(within {_g(SCENE_EXTENT_M)} m: positions are in metres)")
        return T

    def positive(self, value, name: str) -> float:
        self.check_type(value, float, name)
        if value <= 0:
            raise self.error(name, f"must be positive, got {value}")
        return float(value)

    def in_image(self, uv, cam: CameraModel, name: str, what: str) -> None:
        """Pixel (u, v) within [-W, 2W] x [-H, 2H] of the camera's W x H image."""
        u, v = float(uv[0]), float(uv[1])
        W, H = cam.width, cam.height
        if not (-W <= u <= 2 * W and -H <= v <= 2 * H):
            raise self.error(name, f"{what} ({_g(u)}, {_g(v)}) is far outside the {W}x{H} image of camera "
                                   f"{cam.name!r} (allowed: u in [{-W}, {2 * W}], v in [{-H}, {2 * H}])")

    def frame(self, value, name: str = "frame") -> int:
        """A frame number: an integer in [0, MAX_FRAME]."""
        f = self.integer(value, name)
        if f > MAX_FRAME:
            raise self.error(name, f"frame {f} is out of range: frame numbers are counts from 0 up to {MAX_FRAME:,} "
                                   f"(not time stamps: those go in 'stamp')")
        return f

    def unique_frame(self, obj: dict, seen: set) -> int:
        """The line's "frame": a frame number not seen before in this file."""
        f = self.frame(self.get(obj, "frame"))
        if f in seen:
            raise self.error("frame", f"frame {f} is listed twice")
        seen.add(f)
        return f

    def tag_id(self, key: str, name: str, what: str = "tag id") -> int:
        try:
            i = int(key)
        except (TypeError, ValueError):
            raise self.error(name, f"{what} {key!r} is not an integer string") from None
        if i < 0 or str(i) != key:
            raise self.error(name, f"{what} {key!r} must be a non-negative integer string like '12'")
        if i > INT64_MAX:
            raise self.error(name, f"{what} {_short(key)} is out of range (must fit in 64 bits)")
        if what == "frame":
            return self.frame(i, name)
        return i


def _jtype(v) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
            dict: "an object", type(None): "null"}.get(type(v), type(v).__name__)


def _g(x: float) -> str:
    """1e7, not 1e+07."""
    return f"{x:g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def _short(v) -> str:
    """A number for a message, long digit strings elided."""
    s = str(v)
    return s if len(s) <= 30 else f"{s[:12]}...{s[-6:]} ({len(s)} digits)"


def _shape_str(shape) -> str:
    return "[" + ", ".join("n" if s == -1 else str(s) for s in shape) + "]"


def _non_number_leaf(v) -> str | None:
    """Describe the first leaf of a nested list that is not an int or float (None if all are)."""
    if isinstance(v, list):
        for x in v:
            bad = _non_number_leaf(x)
            if bad is not None:
                return bad
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return _jtype(v)
    return None


class _DuplicateKey(ValueError):
    pass


def _no_duplicates(pairs):
    d = {}
    for k, v in pairs:
        if k in d:
            raise _DuplicateKey(k)
        d[k] = v
    return d


def _loads(text: str, path: Path, line: int | None = None):
    try:
        return json.loads(text, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as e:
        raise SceneFormatError(str(path), "key given twice in one object", line=line, key=str(e)) from None
    except json.JSONDecodeError as e:
        raise SceneFormatError(str(path), f"invalid JSON: {e.msg} (column {e.colno})",
                               line=line if line is not None else e.lineno) from None
    except ValueError:        # an integer literal longer than Python's int_max_str_digits
        raise SceneFormatError(str(path), f"invalid JSON: an integer has more than {sys.get_int_max_str_digits()} "
                               "digits", line=line) from None
    except RecursionError:
        raise SceneFormatError(str(path), "invalid JSON: nested too deeply", line=line) from None


def _read_object(path: Path, fmt: str):
    """A JSON file that must be an object of the given format: (context, dict)."""
    ctx = _Ctx(path)
    d = _read_json(path)
    if not isinstance(d, dict):
        raise ctx.error(None, f"expected a JSON object, got {_jtype(d)}")
    _check_format(ctx, d, fmt)
    return ctx, d


def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise _Ctx(path).error(None, "file not found") from None
    except OSError as e:
        raise _Ctx(path).error(None, f"cannot read: {e}") from None
    if data.startswith(b"\xef\xbb\xbf"):   # a UTF-8 byte order mark (editors on Windows write one): JSON may
        data = data[3:]                    # ignore it (RFC 8259, 8.1), and we do
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:    # name the 1-based line (and column) of the bad byte
        line = data.count(b"\n", 0, e.start) + 1
        col = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        raise _Ctx(path, line).error(None, f"not UTF-8: byte 0x{data[e.start]:02x} at column {col} "
                                           f"({e.reason})") from None


def _read_json(path: Path) -> Any:
    return _loads(_read_text(path), path)


def _iter_jsonl(path: Path):
    """Yield (line number, object) for each non-blank line.

    Lines end at "\n" only (a trailing "\r" is dropped): str.splitlines would also cut at
    U+2028, U+2029, \x0b, \x0c, ... which are legal inside a JSON string."""
    text = _read_text(path)
    for i, raw in enumerate(text.split("\n"), 1):
        if raw.endswith("\r"):
            raw = raw[:-1]
        if not raw.strip(" \t"):
            continue
        obj = _loads(raw, path, i)
        if not isinstance(obj, dict):
            raise SceneFormatError(str(path), f"expected a JSON object, got {_jtype(obj)}", line=i)
        yield i, obj


def _check_format(ctx: _Ctx, obj: dict, expected: str):
    fmt = ctx.get(obj, "format", str)
    if fmt != expected:
        family = expected.rsplit("/", 1)[0]
        if fmt.startswith(family + "/"):
            raise ctx.error("format", f"unsupported version {fmt!r} (this reader knows {expected!r})")
        raise ctx.error("format", f"expected {expected!r}, got {fmt!r}")


def _mat(a: np.ndarray) -> list:
    return np.asarray(a, float).tolist()


# --------------------------------------------------------------------------- scene.json
def load_scene_spec(path: str | Path) -> SceneSpec:
    """Read and validate scene.json."""
    path = Path(path)
    ctx, d = _read_object(path, SCENE_FORMAT)
    name = ctx.get(d, "name", str)
    family = ctx.get(d, "tag_family", str)

    cameras = {}
    for cname, c in ctx.get(d, "cameras", dict).items():
        if not cname or not cname.isprintable():
            raise ctx.error("cameras", f"camera name {cname!r} is empty or holds a control character")
        p = f"cameras.{cname}"
        ctx.check_type(c, dict, p)
        w = ctx.get(c, "width", int, p)
        h = ctx.get(c, "height", int, p)
        if w <= 0 or h <= 0:
            raise ctx.error(f"{p}.width" if w <= 0 else f"{p}.height", f"image size must be positive, got {w}x{h}")
        if max(w, h) > MAX_IMAGE_SIDE_PX:
            raise ctx.error(f"{p}.width" if w > MAX_IMAGE_SIDE_PX else f"{p}.height",
                            f"image size {w}x{h} is implausible (a side of at most {MAX_IMAGE_SIDE_PX:,} px)")
        K = ctx.array(ctx.get(c, "K", path=p), (3, 3), f"{p}.K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or np.any(K[[0, 1, 2, 2], [1, 0, 0, 1]] != 0) or K[2, 2] != 1:
            raise ctx.error(f"{p}.K", "must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (OpenCV has no skew)")
        lo, hi = FOCAL_RANGE_PX
        for what, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
            if not lo <= f <= hi:
                raise ctx.error(f"{p}.K", f"{what} = {_g(f)} px is implausible (must be within [{_g(lo)}, {_g(hi)}] px)")
        for what, pp, size in (("cx", K[0, 2], w), ("cy", K[1, 2], h)):
            if not -size <= pp <= 2 * size:
                raise ctx.error(f"{p}.K", f"principal point {what} = {_g(pp)} is far outside the {w}x{h} image "
                                          f"(allowed: [{-size}, {2 * size}])")
        dist = ctx.array(ctx.get(c, "dist", path=p), (-1,), f"{p}.dist")
        if len(dist) not in VALID_DIST_LENGTHS:
            raise ctx.error(f"{p}.dist", f"{len(dist)} coefficients; OpenCV takes 0, 4, 5, 8, 12 or 14")
        cameras[cname] = CameraModel(cname, w, h, K, dist)

    statics = ctx.get(d, "static_cameras", list)
    for i, s in enumerate(statics):
        ctx.check_type(s, str, f"static_cameras[{i}]")
        if s not in cameras:
            raise ctx.error(f"static_cameras[{i}]", f"camera {s!r} is not in 'cameras'")
        if not _plain_name(s):           # it names detections/<camera>.jsonl and images/<camera>/
            raise ctx.error(f"static_cameras[{i}]", f"a static camera's name {s!r} must be a plain file name "
                                                    f"(no '/', '\\' or NUL; not '.' or '..')")
        if s == "rig":
            raise ctx.error(f"static_cameras[{i}]", "a static camera cannot be called 'rig' (its detections "
                                                    "would be detections/rig.jsonl, the rig's file)")
    if len(set(statics)) != len(statics):
        raise ctx.error("static_cameras", "lists a camera twice")
    if not statics:
        raise ctx.error("static_cameras", "needs at least one static camera (the world is the board's frame, "
                                          "seen by the static cameras)")

    r = ctx.get(d, "rig", dict)
    rig = Rig(ctx.get(r, "left", str, "rig"), ctx.get(r, "right", str, "rig"),
              ctx.rigid(ctx.get(r, "left_T_right", path="rig"), "rig.left_T_right"))
    baseline = float(np.linalg.norm(rig.left_T_right[:3, 3]))
    if baseline > OBJECT_EXTENT_M:
        raise ctx.error("rig.left_T_right", f"a stereo baseline of {_g(baseline)} m is implausible (within "
                                            f"{_g(OBJECT_EXTENT_M)} m: positions are in metres)")
    if rig.left == rig.right:
        raise ctx.error("rig.right", "the rig's left and right cameras must differ")
    for side in ("left", "right"):
        if getattr(rig, side) not in cameras:
            raise ctx.error(f"rig.{side}", f"camera {getattr(rig, side)!r} is not in 'cameras'")
        if getattr(rig, side) in statics:
            raise ctx.error(f"rig.{side}", "a rig camera cannot also be a static camera")

    board = {}
    b = ctx.get(d, "board", dict)
    for key, t in ctx.get(b, "tags", dict, "board").items():
        p = f"board.tags.{key}"
        tid = ctx.tag_id(key, p)
        ctx.check_type(t, dict, p)
        board[tid] = BoardTag(_tag_size(ctx, ctx.get(t, "size", path=p), f"{p}.size"),
                              ctx.rigid(ctx.get(t, "world_T_tag", path=p), f"{p}.world_T_tag"))
    if not board:
        raise ctx.error("board.tags", "the board has no tags")
    _check_board_spacing(ctx, board)

    markers = {}
    for key, m in ctx.get(d, "markers", dict).items():
        p = f"markers.{key}"
        tid = ctx.tag_id(key, p)
        ctx.check_type(m, dict, p)
        markers[tid] = _tag_size(ctx, ctx.get(m, "size", path=p), f"{p}.size")
        if markers[tid] > MARKER_SIZE_MAX_M:
            raise ctx.error(f"{p}.size", f"{_g(markers[tid])} m is implausible for a marker (the small tags placed "
                                         f"among the objects: at most {_g(MARKER_SIZE_MAX_M)} m; sizes are in metres)")

    objects = {}
    for oname, o in ctx.get(d, "objects", dict).items():
        if not oname or not oname.isprintable():      # names go into messages, reports and file rows
            raise ctx.error("objects", f"object name {oname!r} is empty or not printable text (a control character, "
                                       f"a lone surrogate)")
        p = f"objects.{oname}"
        ctx.check_type(o, dict, p)
        model = ctx.get(o, "model", str, p)
        kps = ctx.array(ctx.get(o, "keypoints", path=p), (-1, 3), f"{p}.keypoints")
        if len(kps) < 3:
            raise ctx.error(f"{p}.keypoints", f"needs at least 3 keypoints, got {len(kps)}")
        if np.abs(kps).max() > OBJECT_EXTENT_M:
            raise ctx.error(f"{p}.keypoints", f"a coordinate of {_g(float(np.abs(kps).max()))} m is implausible "
                                              f"for an object (within {_g(OBJECT_EXTENT_M)} m: keypoints are in metres)")
        # the keypoints must fix a pose: spread off a line (a body of revolution's: off a point, its
        # rotation about the axis being free anyway)
        spread = np.linalg.svd(kps - kps.mean(0), compute_uv=False) / np.sqrt(len(kps))
        if spread[0] < KEYPOINT_SPREAD_M:
            raise ctx.error(f"{p}.keypoints", f"all coincide (within {_g(KEYPOINT_SPREAD_M)} m): they cannot fix a pose")
        if "symmetry" not in o:
            _misspelt(ctx, o, ("symmetry",), p, "an object's symmetry is 'symmetry'")
        sym = _load_symmetry(ctx, o.get("symmetry", {"type": "none"}), kps, f"{p}.symmetry")
        if sym.type != "continuous" and spread[1] < KEYPOINT_SPREAD_M:
            raise ctx.error(f"{p}.keypoints", f"lie on one line (within {_g(KEYPOINT_SPREAD_M)} m RMS off it): they "
                                              f"cannot fix the object's rotation about it")
        objects[oname] = ObjectModel(oname, model, kps, sym)

    known = {"format", "name", "tag_family", "cameras", "static_cameras", "rig", "board", "markers", "objects"}
    extra = {k: v for k, v in d.items() if k not in known}
    return SceneSpec(name, family, cameras, tuple(statics), rig, board, markers, objects, extra)


def _load_symmetry(ctx: _Ctx, s, kps: np.ndarray, p: str) -> Symmetry:
    n_kp = len(kps)
    ctx.check_type(s, dict, p)
    kind = ctx.get(s, "type", str, p)
    if kind == "none":
        return Symmetry()
    keys = {"discrete": ("type", "keypoint_permutations"), "continuous": ("type", "axis", "point")}.get(kind, ())
    _misspelt(ctx, s, keys, p, f"a {kind} symmetry's keys are {', '.join(keys)}")
    if kind == "discrete":
        perms = ctx.get(s, "keypoint_permutations", list, p)
        rows, at = [], []                    # the permutations and their indices in the file
        for j, perm in enumerate(perms):
            key = f"{p}.keypoint_permutations[{j}]"
            ctx.check_type(perm, list, key)
            for v in perm:
                ctx.check_type(v, int, key)
            if sorted(perm) != list(range(n_kp)):
                raise ctx.error(key, f"must be a permutation of 0..{n_kp - 1}")
            if perm == list(range(n_kp)):
                continue                     # the identity is every object's: not a symmetry to list
            _check_rigid_permutation(ctx, kps, perm, key)
            rows.append(perm)
            at.append(j)
        if not rows:
            raise ctx.error(f"{p}.keypoint_permutations", "a discrete symmetry needs at least one permutation "
                                                           "other than the identity")
        P = np.array(rows, np.int64)
        have = {r.tobytes() for r in P} | {np.arange(n_kp, dtype=np.int64).tobytes()}
        for i in range(len(P)):
            ab = P[:, P[i]]                   # S_i then S_j: keypoint k -> P[i][k] -> P[j][P[i][k]], every j
            for j in range(len(P)):
                if ab[j].tobytes() not in have:
                    raise ctx.error(f"{p}.keypoint_permutations",
                                    f"not every symmetry is listed: applying [{at[i]}] then [{at[j]}] gives "
                                    f"{ab[j].tolist()}, a symmetry too (the contract lists one permutation for each)")
        return Symmetry("discrete", P)
    if kind == "continuous":
        axis = ctx.array(ctx.get(s, "axis", path=p), (3,), f"{p}.axis")
        norm = np.linalg.norm(axis)
        if norm < 1e-9:
            raise ctx.error(f"{p}.axis", "must be a non-zero vector")
        if abs(norm - 1.0) > 1e-12:   # keep a unit axis exactly as written (round trips)
            axis = axis / norm
        point = ctx.array(s.get("point", [0, 0, 0]), (3,), f"{p}.point")
        return Symmetry("continuous", np.zeros((0, n_kp), np.int64), axis, point)
    raise ctx.error(f"{p}.type", f"unknown symmetry type {kind!r} (none, discrete, continuous)")


def _looks_like(key, name: str, ratio: float, prefix: int) -> bool:
    """Whether ``key`` looks like a misspelt ``name``: its first ``prefix`` letters, or difflib's ratio."""
    import difflib
    low = str(key).lower()
    return low.startswith(name[:prefix]) or difflib.SequenceMatcher(None, low, name).ratio() >= ratio


def _misspelt(ctx: _Ctx, o: dict, known, p: str, hint: str) -> None:
    """Refuse a key of ``o`` that is none of ``known`` but looks like one of them that is missing (difflib's
    ratio >= 0.75, or its first four letters): a typo would silently drop what it meant to say."""
    missing = [k for k in known if k not in o]
    for k in o:
        if k not in known and any(_looks_like(k, m, 0.75, 4) for m in missing):
            raise ctx.error(f"{p}.{k}", f"unknown key; {hint}")


def _check_rigid_permutation(ctx: _Ctx, kps: np.ndarray, perm: list, key: str) -> None:
    """Reject ``perm`` unless a proper rigid motion S has S kp[i] = kp[perm[i]] for all i.

    The best S (least squares, det R = +1) is the Kabsch fit kp -> kp[perm], as
    evaluate.symmetry_transforms builds it. Degenerate sets need no special case: for
    coplanar or collinear keypoints a mirror image is also a proper rotation of them, and
    Kabsch's fit finds it (for collinear ones S is not unique, any turn about the line
    may follow, but neither is the object's pose from its keypoints); coincident
    keypoints have radius 0 and pass under the absolute tolerance.
    """
    scale = float(np.max(np.abs(kps)))
    if scale == 0.0:                      # all keypoints at the origin: every permutation is rigid
        return
    x = kps / scale                       # in [-1, 1]: no overflow for any finite keypoints
    target = x[np.asarray(perm)]
    miss = np.linalg.norm(transform_points(kabsch(x, target), x) - target, axis=1)
    rms = float(np.sqrt(np.mean(miss ** 2))) * scale
    radius = float(np.sqrt(np.mean(np.sum((x - x.mean(0)) ** 2, axis=1)))) * scale
    miss = miss * scale
    tol = SYMMETRY_REL_TOL * radius + SYMMETRY_ABS_TOL_M
    if not rms <= tol:
        i = int(np.argmax(miss))
        raise ctx.error(key, f"matches no rigid symmetry of the keypoints: the best rotation mapping keypoint i "
                             f"onto keypoint p[i] misses by {_g(rms)} m RMS (keypoint {i} -> {perm[i]} by "
                             f"{_g(miss[i])} m), more than the tolerance {_g(tol)} m ({_g(SYMMETRY_REL_TOL)} x the "
                             f"keypoints' RMS radius {_g(radius)} m + {_g(SYMMETRY_ABS_TOL_M)} m)")


def _dump_symmetry(s: Symmetry) -> dict:
    if s.type == "discrete":
        return {"type": "discrete", "keypoint_permutations": s.keypoint_permutations.tolist()}
    if s.type == "continuous":
        return {"type": "continuous", "axis": s.axis.tolist(), "point": s.point.tolist()}
    return {"type": "none"}


def scene_spec_to_json(spec: SceneSpec) -> dict:
    return {
        "format": SCENE_FORMAT,
        "name": spec.name,
        "tag_family": spec.tag_family,
        "cameras": {n: {"width": c.width, "height": c.height, "K": _mat(c.K), "dist": c.dist.tolist()}
                    for n, c in spec.cameras.items()},
        "static_cameras": list(spec.static_cameras),
        "rig": {"left": spec.rig.left, "right": spec.rig.right, "left_T_right": _mat(spec.rig.left_T_right)},
        "board": {"tags": {str(i): {"size": t.size, "world_T_tag": _mat(t.world_T_tag)} for i, t in spec.board.items()}},
        "markers": {str(i): {"size": s} for i, s in spec.markers.items()},
        "objects": {n: {"model": o.model, "keypoints": _mat(o.keypoints), "symmetry": _dump_symmetry(o.symmetry)}
                    for n, o in spec.objects.items()},
        **spec.extra,
    }


def save_scene_spec(spec: SceneSpec, path: str | Path) -> None:
    """Write scene.json (cameras, rig, board, markers, objects and any extra keys) atomically."""
    write_json_atomic(path, scene_spec_to_json(spec))


# --------------------------------------------------------------------------- detections
def _is_corners(c) -> bool:
    return isinstance(c, list) and len(c) == 4 and all(isinstance(q, list) and len(q) == 2 for q in c)


def _looks_like_tags(v) -> bool:
    """A non-empty {id: [[u, v] x4]} object: what a view of a rig line holds."""
    return isinstance(v, dict) and bool(v) and all(_is_corners(c) for c in v.values())


def quads_reversed(corners: np.ndarray) -> np.ndarray:
    """(...,) bool of tag quads (..., 4, 2) whose corners cannot be a tag seen in the contract's order.

    A tag seen from its printed face projects to a quad whose corners TL, TR, BR, BL run clockwise on
    the screen (y down): a positive shoelace area. Reversed or mirrored corners (another tool's order)
    give minus the quad's area, and four coincident corners none. Noise may fold a tiny or edge-on tag's
    quad, so only an area below -QUAD_REVERSED of the mean squared side counts (a reversed square's is -1),
    or all four corners at one point. (The simulator leaves out what this refuses, as a detector would.)"""
    c = np.asarray(corners, float)
    nxt = np.roll(c, -1, axis=-2)
    side2 = np.mean(np.sum((nxt - c) ** 2, -1), -1)
    area = np.sum(c[..., 0] * nxt[..., 1] - nxt[..., 0] * c[..., 1], -1) / 2
    return (side2 == 0) | (area < -QUAD_REVERSED * side2)


def _quad_fault(c) -> str:
    """Why four image corners cannot be a tag seen in the contract's order ("" if they can: see
    :func:`quads_reversed`)."""
    c = np.asarray(c, float)
    if not quads_reversed(c):
        return ""
    if np.all(c == c[0]):
        return "coincide (no area)"
    return "run counter-clockwise in the image (mirrored or reversed order)"


def _check_quads(ctx: _Ctx, corners: np.ndarray, lines: np.ndarray, keys) -> None:
    """The first tag of a file's (corners (n, 4, 2), their lines, keys(i) -> its key) whose corners
    cannot be in the contract's order: a one-line error (checked over the whole file at once: per tag
    it had cost 1.2 s of a 2,100-frame scan's 1.6 s load)."""
    bad = np.flatnonzero(quads_reversed(corners))
    if len(bad):
        i = int(bad[0])
        ctx.line = int(lines[i])
        raise ctx.error(keys(i), f"the corners {_quad_fault(corners[i])}: a tag's corners are top-left, top-right, "
                                 f"bottom-right, bottom-left of its printed face, clockwise in the image")


def _tags_block(ctx: _Ctx, tags, name: str, frame: int, ids: list, corners: list, extra: list, lines: list,
                extra_value, cam: CameraModel | None = None) -> None:
    ctx.check_type(tags, dict, name)
    for key, c in tags.items():
        tid = ctx.tag_id(key, f"{name}.{key}")
        if not _is_corners(c):
            got = ""
            if isinstance(c, list) and len(c) != 4:
                got = f", got {len(c)} corners"
            elif isinstance(c, list):
                bad = next((i for i, q in enumerate(c) if not (isinstance(q, list) and len(q) == 2)), None)
                if bad is not None:
                    got = f"; corner {bad} is {json.dumps(c[bad])[:40]}, not [u, v]"
            raise ctx.error(f"{name}.{key}", "a tag needs 4 corners [[u, v] x4]" + got)
        for q in c:
            for v in q:
                ctx.check_type(v, float, f"{name}.{key}")
            if cam is not None:
                ctx.in_image(q, cam, f"{name}.{key}", "corner")
        ids.append(tid)
        corners.append(c)
        extra.append(extra_value)
        lines.append(ctx.line)


def load_static_detections(path: str | Path, camera: str | None = None,
                           spec: SceneSpec | None = None) -> StaticDetections:
    """Read detections/<static camera>.jsonl; with ``spec``, corners are checked against the camera's image."""
    path = Path(path)
    camera = camera or path.stem
    cam = spec.cameras.get(camera) if spec is not None else None
    ctx = _Ctx(path)
    fnums, ftargets, frame, target, ids, corners, lines = [], [], [], [], [], [], []
    seen = set()
    for ln, obj in _iter_jsonl(path):
        ctx.line = ln
        f = ctx.unique_frame(obj, seen)
        tname = ctx.get(obj, "target", str)
        if tname not in TARGET_NAMES:
            raise ctx.error("target", f"must be 'board' or 'markers', got {tname!r}")
        t = TARGET_NAMES.index(tname)
        fnums.append(f)
        ftargets.append(t)
        n0 = len(ids)
        _tags_block(ctx, ctx.get(obj, "tags"), "tags", f, ids, corners, target, lines, t, cam)
        frame.extend([f] * (len(ids) - n0))
    corners = np.array(corners, float).reshape(-1, 4, 2)
    _check_quads(ctx, corners, lines, lambda i: f"tags.{ids[i]}")
    return StaticDetections(camera, np.array(fnums, np.int64), np.array(ftargets, np.int8),
                            np.array(frame, np.int64), np.array(target, np.int8), np.array(ids, np.int64),
                            corners, np.array(lines, np.int64))


def save_static_detections(det: StaticDetections, path: str | Path) -> None:
    """Write detections/<static camera>.jsonl (one line per frame: its target and tags) atomically."""
    rows = []
    order = np.argsort(det.frame, kind="stable")
    starts = {}
    fr = det.frame[order]
    for f, lo, hi in _runs(fr):
        starts[int(f)] = order[lo:hi]
    for f, t in zip(det.frame_numbers, det.frame_targets):
        idx = starts.get(int(f), [])
        rows.append({"frame": int(f), "target": TARGET_NAMES[int(t)],
                     "tags": {str(int(det.tag[i])): det.corners[i].tolist() for i in idx}})
    write_jsonl_atomic(path, rows)


def _runs(sorted_values: np.ndarray):
    """(value, start, stop) for each run of equal values in a sorted array."""
    if len(sorted_values) == 0:
        return
    cut = np.flatnonzero(np.diff(sorted_values)) + 1
    starts = np.r_[0, cut]
    stops = np.r_[cut, len(sorted_values)]
    for a, b in zip(starts, stops):
        yield sorted_values[a], a, b


def load_rig_detections(path: str | Path, spec: SceneSpec | None = None) -> RigDetections:
    """Read detections/rig.jsonl; with ``spec``, corners are checked against the rig cameras' images.

    Unknown keys are allowed (the contract lets the project add keys), except one holding a
    tags object ({id: [[u, v] x4], ...}) in a line without "left" or "right", under a name that does
    not begin with "left" or "right": that is a misspelt view whose tags would otherwise vanish."""
    path = Path(path)
    ctx = _Ctx(path)
    cams = [spec.cameras[getattr(spec.rig, v)] for v in VIEW_NAMES] if spec is not None else [None, None]
    fnums, stamps, frame, view, ids, corners, lines = [], [], [], [], [], [], []
    seen, absent = set(), [0, 0]
    for ln, obj in _iter_jsonl(path):
        ctx.line = ln
        f = ctx.unique_frame(obj, seen)
        stamp = obj.get("stamp")
        if "stamp" in obj:                       # optional, but a number when given
            ctx.check_type(stamp, float, "stamp")
        fnums.append(f)
        stamps.append(np.nan if stamp is None else float(stamp))
        for v, vname in enumerate(VIEW_NAMES):
            if vname in obj:
                n0 = len(ids)
                _tags_block(ctx, obj[vname], vname, f, ids, corners, view, lines, v, cams[v])
                frame.extend([f] * (len(ids) - n0))
            else:
                absent[v] += 1
        unknown = set(obj) - {"frame", "stamp", "left", "right"}
        if unknown and any(k in ("tags", "target") for k in unknown):
            raise ctx.error(sorted(unknown)[0], "rig frames have 'left' and 'right', not static-camera keys")
        missing = [v for v in VIEW_NAMES if v not in obj]
        if missing:
            for k in sorted(unknown):
                # "left_refined"-like extension keys name their view: only a key that names none is taken
                # for a misspelt view
                if not k.startswith(VIEW_NAMES) and _looks_like_tags(obj[k]):
                    raise ctx.error(k, f"unknown key holding tags; the views of a rig frame are 'left' and "
                                       f"'right' (this line has no {' or '.join(repr(v) for v in missing)})")
    corners = np.array(corners, float).reshape(-1, 4, 2)
    _check_quads(ctx, corners, lines, lambda i: f"{VIEW_NAMES[view[i]]}.{ids[i]}")
    return RigDetections(np.array(fnums, np.int64), np.array(stamps, float), np.array(frame, np.int64),
                         np.array(view, np.int8), np.array(ids, np.int64), corners, np.array(lines, np.int64),
                         tuple(absent))


def save_rig_detections(det: RigDetections, path: str | Path) -> None:
    """Write detections/rig.jsonl (one line per rig frame, its left and right tags) atomically."""
    order = np.lexsort((det.view, det.frame))
    by_frame = {int(f): order[lo:hi] for f, lo, hi in _runs(det.frame[order])}
    rows = []
    for f, s in zip(det.frame_numbers, det.stamps):
        row = {"frame": int(f)}
        if not np.isnan(s):
            row["stamp"] = float(s)
        idx = by_frame.get(int(f), [])
        for v, vname in enumerate(VIEW_NAMES):
            sel = [i for i in idx if det.view[i] == v]
            row[vname] = {str(int(det.tag[i])): det.corners[i].tolist() for i in sel}
        rows.append(row)
    write_jsonl_atomic(path, rows)


def _check_board_spacing(ctx, board: dict) -> None:
    """Board tags lie about their own size apart (1.2-2x on a printed grid): centres over BOARD_SPACING_MAX x
    the tag sizes apart are translations in millimetres or centimetres beside sizes in metres."""
    if len(board) < 2:
        return
    ids = list(board)
    c = np.array([board[i].world_T_tag[:3, 3] for i in ids])
    size = np.array([board[i].size for i in ids])
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    np.fill_diagonal(d, np.inf)
    ratio = d.min(1) / size
    if np.median(ratio) > BOARD_SPACING_MAX:
        k = int(np.argmax(ratio))
        raise ctx.error(f"board.tags.{ids[k]}.world_T_tag",
                        f"the board's tags lie a median {_g(float(np.median(ratio)))} times their size from their "
                        f"nearest neighbour (a printed board: 1-{_g(BOARD_SPACING_MAX)}): world_T_tag translations "
                        f"must be in metres, like the sizes")


def _tag_size(ctx, value, key: str) -> float:
    v = ctx.positive(value, key)
    lo, hi = TAG_SIZE_RANGE_M
    if not lo <= v <= hi:
        raise ctx.error(key, f"{_g(v)} m is implausible for a tag's side (must be within [{_g(lo)}, {_g(hi)}] m: "
                             f"sizes are in metres)")
    return v


def _plain_name(name: str) -> bool:
    return bool(name) and name not in (".", "..") and not any(ch in name for ch in "/\\\0")


# --------------------------------------------------------------------------- annotations
def load_annotations(path: str | Path, spec: SceneSpec | None = None) -> Annotations:
    """Read annotations.jsonl; with ``spec``, objects and keypoint indices are checked."""
    path = Path(path)
    ctx = _Ctx(path)
    obj_, frame, view, kp, uv, sig, lines, extra = [], [], [], [], [], [], [], []
    seen: dict[tuple, int] = {}
    for ln, o in _iter_jsonl(path):
        ctx.line = ln
        name = ctx.get(o, "object", str)
        f = ctx.frame(ctx.get(o, "frame"))
        vname = ctx.get(o, "view", str)
        if vname not in VIEW_NAMES:
            raise ctx.error("view", f"must be 'left' or 'right', got {vname!r}")
        k = ctx.get(o, "keypoint", int)
        if spec is not None:
            if name not in spec.objects:
                raise ctx.error("object", f"unknown object {name!r} (scene.json lists {sorted(spec.objects)})")
            n_kp = len(spec.objects[name].keypoints)
            if not 0 <= k < n_kp:
                raise ctx.error("keypoint", f"object {name!r} has keypoints 0..{n_kp - 1}, got {k}")
        elif k < 0:
            raise ctx.error("keypoint", f"must be non-negative, got {k}")
        p = ctx.array(ctx.get(o, "uv"), (2,), "uv")
        if spec is not None:
            ctx.in_image(p, spec.cameras[getattr(spec.rig, vname)], "uv", "click")
        s = o.get("sigma_px")
        if "sigma_px" not in o:
            _misspelt_sigma(ctx, o)
        if "sigma_px" in o:                      # optional, but a plausible positive number when given
            s = ctx.positive(s, "sigma_px")
            lo, hi = SIGMA_RANGE_PX
            if not lo <= s <= hi:
                raise ctx.error("sigma_px", f"{_g(s)} px is implausible (must be within [{_g(lo)}, {_g(hi)}] px)")
        first = seen.setdefault((name, f, vname, k), ln)
        if first != ln:     # one click per keypoint, frame and view: a copy would count twice
            raise ctx.error("keypoint", f"object {name!r} keypoint {k} in frame {f} ({vname}) is already clicked on "
                                        f"line {first} (one click per keypoint, frame and view: merge re-clicks or a "
                                        f"second annotator's clicks into one)")
        obj_.append(name)
        frame.append(f)
        view.append(VIEW_NAMES.index(vname))
        kp.append(k)
        uv.append(p)
        sig.append(np.nan if s is None else s)
        lines.append(ln)
        extra.append({k: v for k, v in o.items() if k not in _ANNOTATION_KEYS} or None)
    extras = np.empty(len(extra), object)
    extras[:] = extra
    return Annotations(np.array(obj_, dtype=str) if obj_ else np.zeros(0, "U1"), np.array(frame, np.int64),
                       np.array(view, np.int8), np.array(kp, np.int64), np.array(uv, float).reshape(-1, 2),
                       np.array(sig, float), np.array(lines, np.int64), extras)


_ANNOTATION_KEYS = ("object", "frame", "view", "keypoint", "uv", "sigma_px")


def _misspelt_sigma(ctx, o: dict) -> None:
    """Refuse a number under a key that looks like a misspelt "sigma_px" (module docstring)."""
    for k, v in o.items():
        if k in _ANNOTATION_KEYS or isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        if _looks_like(k, "sigma_px", 0.8, 5):
            raise ctx.error(k, "unknown key; a click's own standard deviation is 'sigma_px' (pixels)")


def annotation_rows(ann: Annotations) -> list[dict]:
    rows = []
    for i in range(len(ann)):
        r = {"object": str(ann.object[i]), "frame": int(ann.frame[i]), "view": VIEW_NAMES[int(ann.view[i])],
             "keypoint": int(ann.keypoint[i]), "uv": ann.uv[i].tolist()}
        if not np.isnan(ann.sigma_px[i]):
            r["sigma_px"] = float(ann.sigma_px[i])
        if ann.extra[i]:                 # an outside tool's keys on the line, as read
            r.update({k: v for k, v in ann.extra[i].items() if k not in _ANNOTATION_KEYS})
        rows.append(r)
    return rows


def save_annotations(ann: Annotations, path: str | Path) -> None:
    """Write annotations.jsonl in row order (line numbers become 1..n)."""
    write_jsonl_atomic(path, annotation_rows(ann))


# --------------------------------------------------------------------------- whole scene
def load_scene(root: str | Path) -> Scene:
    """Load a scene directory (scene.json, detections/, annotations.jsonl)."""
    root = Path(root)
    if not root.is_dir():
        raise SceneFormatError(str(root), "not a scene directory")
    spec = load_scene_spec(root / "scene.json")
    det_dir = root / "detections"
    static = {}
    for cam in spec.static_cameras:
        p = det_dir / f"{cam}.jsonl"
        static[cam] = load_static_detections(p, cam, spec) if p.exists() else _empty_static(cam)
    rp = det_dir / "rig.jsonl"
    if not rp.exists():
        raise SceneFormatError(str(rp), "file not found (every scene needs the rig's detections)")
    rig = load_rig_detections(rp, spec)
    ap = root / "annotations.jsonl"
    if os.path.lexists(ap) and not ap.exists():      # a dangling link is no "no clicks yet"
        raise SceneFormatError(str(ap), f"a symbolic link to {os.readlink(ap) if ap.is_symlink() else '?'}, which "
                                        f"does not exist (or a loop of links)")
    ann = load_annotations(ap, spec) if ap.exists() else Annotations.empty()
    return Scene(root, spec, static, rig, ann)


def _empty_static(cam: str) -> StaticDetections:
    z = np.zeros(0, np.int64)
    return StaticDetections(cam, z, z.astype(np.int8), z, z.astype(np.int8), z, np.zeros((0, 4, 2)), z)


def save_scene(scene: Scene, root: str | Path) -> None:
    """Write scene.json, detections/ and annotations.jsonl under ``root``."""
    root = Path(root)
    save_scene_spec(scene.spec, root / "scene.json")
    for cam, det in scene.static.items():
        save_static_detections(det, root / "detections" / f"{cam}.jsonl")
    save_rig_detections(scene.rig, root / "detections" / "rig.jsonl")
    save_annotations(scene.annotations, root / "annotations.jsonl")


# --------------------------------------------------------------------------- solution / ground truth
def estimate_to_json(est: SceneEstimate, fmt: str = SOLUTION_FORMAT) -> dict:
    d = {
        "format": fmt,
        "static_cameras": {n: {"world_T_camera": _mat(T)} for n, T in est.world_T_static.items()},
        "markers": {str(i): {"corners_world": _mat(c)} for i, c in est.marker_corners_world.items()},
        "objects": {n: {"world_T_object": _mat(T)} for n, T in est.world_T_object.items()},
        "rig": {"world_T_left": {str(int(f)): _mat(T) for f, T in zip(est.rig_frames, est.world_T_left)}},
    }
    if fmt == SOLUTION_FORMAT:
        d["summary"] = dict(est.extra.get("summary", {}))
        if est.phases:
            d["summary"]["continuous_phases"] = {n: {str(int(f)): float(v) for f, v in ph.items()}
                                                 for n, ph in est.phases.items()}
        d.update({k: v for k, v in est.extra.items() if k != "summary"})
    else:
        d.update(est.extra)
    return d


def _check_relabels(ctx: _Ctx, relabels, p: str, spec: SceneSpec | None) -> list:
    """flags.json / summary ``relabels``: [{"object": str, "frame": int, "permutation": [...]}]."""
    ctx.check_type(relabels, list, p)
    for i, r in enumerate(relabels):
        q = f"{p}[{i}]"
        ctx.check_type(r, dict, q)
        name = ctx.get(r, "object", str, q)
        ctx.frame(ctx.get(r, "frame", path=q), f"{q}.frame")
        perm = ctx.get(r, "permutation", list, q)
        for v in perm:
            ctx.check_type(v, int, f"{q}.permutation")
        if len(perm) < 3 or sorted(perm) != list(range(len(perm))):
            raise ctx.error(f"{q}.permutation", "must be a permutation of 0..n-1 (distinct integers, n >= 3 keypoints)")
        if spec is not None and name in spec.objects:
            n_kp = len(spec.objects[name].keypoints)
            if len(perm) != n_kp:
                raise ctx.error(f"{q}.permutation", f"has {len(perm)} entries; object {name!r} has {n_kp} keypoints")
    return relabels


def _check_click_line_action(ctx: _Ctx, c: dict, p: str) -> None:
    line = ctx.integer(ctx.get(c, "line", path=p), f"{p}.line", minimum=None)
    if line < 1:
        raise ctx.error(f"{p}.line", f"lines are 1-based, got {line}")
    action = ctx.get(c, "action", str, p)
    if action not in ("dropped", "downweighted"):
        raise ctx.error(f"{p}.action", f"must be 'dropped' or 'downweighted', got {action!r}")


def _check_summary(ctx: _Ctx, summary, spec: SceneSpec | None) -> None:
    """The keys of solution.json ``summary`` that covariance/suggest read (docs/format-extensions.md)."""
    ctx.check_type(summary, dict, "summary")
    for key in ("recipe", "input_hash"):
        if key in summary:
            ctx.check_type(summary[key], str, f"summary.{key}")
    if summary.get("recipe_source") is not None:
        ctx.check_type(summary["recipe_source"], str, "summary.recipe_source")
    if "sigma_scales" in summary:
        scales = summary["sigma_scales"]
        ctx.check_type(scales, dict, "summary.sigma_scales")
        for fam, v in scales.items():
            ctx.positive(v, f"summary.sigma_scales.{fam}")
    if "flagged_clicks" in summary:
        clicks = summary["flagged_clicks"]
        ctx.check_type(clicks, list, "summary.flagged_clicks")
        for i, c in enumerate(clicks):
            ctx.check_type(c, dict, f"summary.flagged_clicks[{i}]")
            _check_click_line_action(ctx, c, f"summary.flagged_clicks[{i}]")
    if "relabels" in summary:
        _check_relabels(ctx, summary["relabels"], "summary.relabels", spec)
    if summary.get("unused_markers") is not None:
        ctx.check_type(summary["unused_markers"], dict, "summary.unused_markers")
        for k, why in summary["unused_markers"].items():
            ctx.tag_id(k, f"summary.unused_markers.{k}")
            ctx.check_type(why, str, f"summary.unused_markers.{k}")


def _load_estimate(path: str | Path, fmt: str, spec: SceneSpec | None = None) -> SceneEstimate:
    path = Path(path)
    ctx, d = _read_object(path, fmt)
    if fmt == SOLUTION_FORMAT and "summary" in d:
        _check_summary(ctx, d["summary"], spec)
    statics = {}
    for n, c in ctx.get(d, "static_cameras", dict).items():
        statics[n] = ctx.rigid(ctx.get(c, "world_T_camera", path=f"static_cameras.{n}"),
                               f"static_cameras.{n}.world_T_camera")
    markers = {}
    for key, m in ctx.get(d, "markers", dict).items():
        tid = ctx.tag_id(key, f"markers.{key}")
        markers[tid] = ctx.array(ctx.get(m, "corners_world", path=f"markers.{key}"), (4, 3),
                                 f"markers.{key}.corners_world")
    objects = {n: ctx.rigid(ctx.get(o, "world_T_object", path=f"objects.{n}"), f"objects.{n}.world_T_object")
               for n, o in ctx.get(d, "objects", dict).items()}
    rig = ctx.get(ctx.get(d, "rig", dict), "world_T_left", dict, "rig")
    frames, poses = [], []
    for key, T in rig.items():
        f = ctx.tag_id(key, f"rig.world_T_left.{key}", "frame")
        frames.append(f)
        poses.append(ctx.rigid(T, f"rig.world_T_left.{key}"))
    frames = np.array(frames, np.int64)
    order = np.argsort(frames, kind="stable")
    if len(np.unique(frames)) != len(frames):
        raise ctx.error("rig.world_T_left", "a frame is listed twice")
    poses = np.array(poses, float).reshape(-1, 4, 4)[order]
    known = {"format", "static_cameras", "markers", "objects", "rig"}
    extra = {k: v for k, v in d.items() if k not in known}
    phases = {}
    summary = d.get("summary")
    if isinstance(summary, dict) and "continuous_phases" in summary:
        cp = summary["continuous_phases"]
        ctx.check_type(cp, dict, "summary.continuous_phases")
        for n, ph in cp.items():
            ctx.check_type(ph, dict, f"summary.continuous_phases.{n}")
            phases[n] = {}
            for f, v in ph.items():
                key = f"summary.continuous_phases.{n}.{f}"
                ctx.check_type(v, float, key)
                phases[n][ctx.tag_id(f, key, "frame")] = float(v)
        extra["summary"] = {k: v for k, v in summary.items() if k != "continuous_phases"}
    return SceneEstimate(statics, markers, objects, frames[order], poses, extra, phases)


def load_solution(path: str | Path, spec: SceneSpec | None = None) -> SceneEstimate:
    """Read solution/solution.json (summary goes to ``extra['summary']``).

    With ``spec``, a summary relabel of an object the scene lists must have as many entries as
    that object has keypoints; without it, it must be a permutation."""
    return _load_estimate(path, SOLUTION_FORMAT, spec)


def save_solution(est: SceneEstimate, path: str | Path) -> None:
    """Write one solution.json atomically; :func:`stereobj_ba.write_solution` writes a whole solution/ folder."""
    write_json_atomic(path, estimate_to_json(est, SOLUTION_FORMAT), indent=None)


def load_ground_truth(path: str | Path) -> SceneEstimate:
    """Read ground_truth.json (extra keys such as "noise" go to ``extra``)."""
    return _load_estimate(path, GROUND_TRUTH_FORMAT)


def save_ground_truth(est: SceneEstimate, path: str | Path) -> None:
    """Write ground_truth.json (a simulated scene's true poses and its ``extra``) atomically."""
    write_json_atomic(path, estimate_to_json(est, GROUND_TRUTH_FORMAT), indent=None)


# --------------------------------------------------------------------------- poses.jsonl, flags.json
def poses_rows(labels: PoseLabels) -> list[dict]:
    names = list(labels.left_T_object)
    return [{"frame": int(f), "left_T_object": {n: _mat(labels.left_T_object[n][i]) for n in names}}
            for i, f in enumerate(labels.frames)]


def save_poses(labels: PoseLabels, path: str | Path) -> None:
    """Write solution/poses.jsonl, one line per solved frame, atomically."""
    write_jsonl_atomic(path, poses_rows(labels))


def load_poses(path: str | Path) -> PoseLabels:
    """Read solution/poses.jsonl (every object's left_T_object in every solved frame) as :class:`PoseLabels`."""
    path = Path(path)
    ctx = _Ctx(path)
    frames, per = [], {}
    names = None
    seen = set()
    for ln, o in _iter_jsonl(path):
        ctx.line = ln
        f = ctx.unique_frame(o, seen)
        frames.append(f)
        lto = ctx.get(o, "left_T_object", dict)
        if names is None:
            names = list(lto)
            per = {n: [] for n in names}
        if set(lto) != set(names):
            raise ctx.error("left_T_object", "every line must list the same objects")
        for n in names:
            per[n].append(ctx.rigid(lto[n], f"left_T_object.{n}"))
    return PoseLabels(np.array(frames, np.int64),
                      {n: np.array(v, float).reshape(-1, 4, 4) for n, v in (per or {}).items()})


def flags_to_json(flags: Flags) -> dict:
    return {"format": FLAGS_FORMAT, "clicks": flags.clicks, "relabels": flags.relabels, "frames": flags.frames}


def save_flags(flags: Flags, path: str | Path) -> None:
    """Write solution/flags.json atomically (a temporary file, then a rename)."""
    write_json_atomic(path, flags_to_json(flags))


def load_flags(path: str | Path) -> Flags:
    """Read solution/flags.json (flagged clicks, relabels, frames left out) as :class:`Flags`."""
    path = Path(path)
    ctx, d = _read_object(path, FLAGS_FORMAT)
    clicks = ctx.get(d, "clicks", list)
    for i, c in enumerate(clicks):
        p = f"clicks[{i}]"
        ctx.check_type(c, dict, p)
        for k, kind in (("line", int), ("object", str), ("frame", int), ("view", str), ("keypoint", int),
                        ("residual_px", float), ("action", str)):
            ctx.get(c, k, kind, p)
        _check_click_line_action(ctx, c, p)
        for k in ("frame", "keypoint"):
            ctx.integer(c[k], f"{p}.{k}")
        if c["view"] not in VIEW_NAMES:
            raise ctx.error(f"{p}.view", f"must be 'left' or 'right', got {c['view']!r}")
    relabels = _check_relabels(ctx, ctx.get(d, "relabels", list), "relabels", None)
    frames = ctx.get(d, "frames", list)
    for i, f in enumerate(frames):
        p = f"frames[{i}]"
        ctx.check_type(f, dict, p)
        ctx.integer(ctx.get(f, "frame", path=p), f"{p}.frame")
        ctx.get(f, "reason", str, p)
    return Flags(list(clicks), list(relabels), list(frames))
