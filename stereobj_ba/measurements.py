"""Scene observations -> measurement tables in ideal pixels (numpy only).

This is the one place raw pixels meet the lens: every corner and click is
mapped through :meth:`CameraModel.to_ideal` once, and gets a (2, 2)
square-root information carrying the raw-pixel sigma through the lens
Jacobian. Builders (graph/) and the sequential pipeline (initialize.py) read
these tables and never touch distortion again.

Static cameras: a still camera sees the same pixels in every frame, so its
corner errors are mostly a per-corner bias that does not average away. We
average each (camera, target, tag, corner) over its frames and give that one
measurement sigma = sqrt(bias^2 + jitter^2 / n_frames) (docs/CONVENTIONS.md,
"static cameras"). Treating n frames as n independent measurements would
shrink the camera covariance by sqrt(n) and lie.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .camera import CameraModel, ideal_sqrt_information
from .errors import StereoObjBAError
from .recipe import GraphRecipe, Kernel, ValidFrames
from .scene import BOARD, LEFT, RIGHT, VIEW_NAMES, Scene


@dataclass(frozen=True)
class StaticCorners:
    """Averaged static-camera corners, one row per (camera, target, tag, corner).

    cam: (n,) index into scene.spec.static_cameras; target: BOARD/MARKERS; tag, corner: (n,);
    uv_raw: (n, 2) mean raw px; uv: (n, 2) ideal px; n_frames: (n,); sigma_px: (n,);
    sqrt_info: (n, 2, 2) in ideal px.
    """

    cam: np.ndarray
    target: np.ndarray
    tag: np.ndarray
    corner: np.ndarray
    uv_raw: np.ndarray
    uv: np.ndarray
    n_frames: np.ndarray
    sigma_px: np.ndarray
    sqrt_info: np.ndarray


@dataclass(frozen=True)
class RigCorners:
    """Rig tag corners in valid frames: frame, view (LEFT/RIGHT), tag, corner: (n,);
    uv_raw, uv: (n, 2); sigma_px: (n,); sqrt_info: (n, 2, 2); line: (n,) rig.jsonl line."""

    frame: np.ndarray
    view: np.ndarray
    tag: np.ndarray
    corner: np.ndarray
    uv_raw: np.ndarray
    uv: np.ndarray
    sigma_px: np.ndarray
    sqrt_info: np.ndarray
    line: np.ndarray


@dataclass(frozen=True)
class Clicks:
    """Keypoint clicks: obj (index into scene.spec.objects), keypoint, frame, view: (n,);
    uv_raw, uv: (n, 2); sigma_px: (n,); sqrt_info: (n, 2, 2); line: (n,) annotations.jsonl line;
    row: (n,) index into scene.annotations."""

    obj: np.ndarray
    keypoint: np.ndarray
    frame: np.ndarray
    view: np.ndarray
    uv_raw: np.ndarray
    uv: np.ndarray
    sigma_px: np.ndarray
    sqrt_info: np.ndarray
    line: np.ndarray
    row: np.ndarray

    def __len__(self):
        return len(self.obj)

    def select(self, mask) -> "Clicks":
        return Clicks(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))


@dataclass(frozen=True)
class Measurements:
    static: StaticCorners
    rig: RigCorners
    clicks: Clicks
    valid_frames: np.ndarray                     # (m,) sorted rig frames passing the rule
    left_out: list[dict] = field(default_factory=list)   # [{"frame", "reason"}] frames failing it
    ignored: dict[str, int] = field(default_factory=dict)  # unknown tag ids etc., counted
    rule: ValidFrames | None = None              # the valid-frame rule applied (init_rig applies it again to
                                                 # the corners of placed markers)
    rig_kernel: Kernel | None = None             # the recipe's rig-corner kernel (init_rig's refinement and
                                                 # frame-consistency test follow it)



def _ideal(camera: CameraModel, uv_raw: np.ndarray, sigma: np.ndarray):
    uv = camera.to_ideal(uv_raw)
    return uv, ideal_sqrt_information(camera, uv, sigma)


STATIC_OFF_MEDIAN_PX = 2.0    # a static camera's detection this far (any corner) from its tag's median, and
STATIC_OFF_MEDIAN_RATIO = 6.0  # this many times the group's median such distance, is left out of the average


def _far_from_median(group: np.ndarray, n_groups: int, corners: np.ndarray) -> np.ndarray:
    """(n,) bool: detections (corners (n, 4, 2) of a static camera, grouped by (target, tag)) whose
    farthest corner lies over max(STATIC_OFF_MEDIAN_PX, STATIC_OFF_MEDIAN_RATIO x the group's median of
    that distance) from the group's per-coordinate median. The camera does not move, so its detections
    of one tag agree to the jitter; a plain mean let one misread id (a neighbour's tag decoded as this
    one) move a marker 1.3 mm and the static camera 2.1 mm, and read the static sigma 3.4x. A group of
    1 or 2 detections keeps them all (no majority to tell)."""
    far = np.zeros(len(group), bool)
    order = np.argsort(group, kind="stable")
    starts = np.searchsorted(group[order], np.arange(n_groups + 1))
    for g in range(n_groups):
        rows = order[starts[g]:starts[g + 1]]
        if len(rows) < 3:
            continue
        c = corners[rows]
        d = np.linalg.norm(c - np.median(c, axis=0), axis=2).max(1)
        far[rows] = d > max(STATIC_OFF_MEDIAN_PX, STATIC_OFF_MEDIAN_RATIO * float(np.median(d)))
    return far


def static_corners(scene: Scene, recipe: GraphRecipe, ignored: dict) -> StaticCorners:
    cols = {k: [] for k in ("cam", "target", "tag", "corner", "uv_raw", "uv", "n", "sigma", "S")}
    nz = recipe.noise
    for ci, cname in enumerate(scene.spec.static_cameras):
        det = scene.static[cname]
        if len(det.tag) == 0:
            continue
        known = np.where(det.target == BOARD, np.isin(det.tag, list(scene.spec.board)),
                         np.isin(det.tag, list(scene.spec.markers)))
        n_unknown = int((~known).sum())
        if n_unknown:
            ignored[f"{cname}: unknown tag ids"] = n_unknown
        t, tag, corners = det.target[known], det.tag[known], det.corners[known]
        # one group per (target, tag); average the corners over frames, but for detections far from the
        # group's median (a misread id, a tag moved or knocked between frames)
        gkey = t.astype(np.int64) * 10**9 + tag
        uniq, inv = np.unique(gkey, return_inverse=True)
        far = _far_from_median(inv, len(uniq), corners)
        if far.any():
            ignored[f"{cname}: detections off their tag's median over frames (a misread id, a tag that moved)"] = \
                int(far.sum())
            inv, corners = inv[~far], corners[~far]
        counts = np.bincount(inv, minlength=len(uniq))
        sums = np.zeros((len(uniq), 4, 2))
        np.add.at(sums, inv, corners)
        mean = sums / counts[:, None, None]
        g_target = (uniq // 10**9).astype(np.int8)
        g_tag = uniq % 10**9
        n = np.repeat(counts, 4)
        sigma = np.sqrt(nz.static_bias_px**2 + nz.static_jitter_px**2 / n)
        uv_raw = mean.reshape(-1, 2)
        uv, S = _ideal(scene.camera(cname), uv_raw, sigma)
        folded = ~np.all(np.isfinite(uv).reshape(-1, 8), 1)          # a tag with a corner beyond the fold
        if folded.any():
            ignored[f"{cname}: tags with a corner beyond the fold of its lens model (no ray projects there)"] = \
                int(folded.sum())
            keep4 = np.repeat(~folded, 4)
            uniq, g_target, g_tag = uniq[~folded], g_target[~folded], g_tag[~folded]
            n, sigma, uv_raw, uv, S = n[keep4], sigma[keep4], uv_raw[keep4], uv[keep4], S[keep4]
        cols["cam"].append(np.full(len(n), ci))
        cols["target"].append(np.repeat(g_target, 4))
        cols["tag"].append(np.repeat(g_tag, 4))
        cols["corner"].append(np.tile(np.arange(4), len(uniq)))
        cols["uv_raw"].append(uv_raw)
        cols["uv"].append(uv)
        cols["n"].append(n)
        cols["sigma"].append(sigma)
        cols["S"].append(S)
    if not cols["cam"]:
        z = np.zeros(0, np.int64)
        return StaticCorners(z, z.astype(np.int8), z, z, np.zeros((0, 2)), np.zeros((0, 2)), z, np.zeros(0),
                             np.zeros((0, 2, 2)))
    c = {k: np.concatenate(v) for k, v in cols.items()}
    return StaticCorners(c["cam"], c["target"], c["tag"], c["corner"], c["uv_raw"], c["uv"], c["n"], c["sigma"], c["S"])


def frame_counts(frame_index: np.ndarray, tags: np.ndarray, n_frames: int, corners_per_row: int):
    """What the valid-frame rule counts, per frame over both views: (distinct markers, corners) of rows
    (a tag, ``corners_per_row`` 4; or a corner, 1) at ``frame_index`` into the n_frames frames."""
    pair = np.unique(np.asarray(frame_index, np.int64) * 10**9 + tags)
    n_markers = np.bincount(pair // 10**9, minlength=n_frames)
    return n_markers, corners_per_row * np.bincount(frame_index, minlength=n_frames)


def valid_rig_frames(scene: Scene, recipe: GraphRecipe, known: np.ndarray):
    """Apply the valid-frame rule. Returns (valid frames (m,), left-out list)."""
    det = scene.rig
    vf = recipe.valid_frames
    frames = np.unique(np.concatenate([det.frame_numbers, det.frame]))
    n_markers, n_corners = frame_counts(np.searchsorted(frames, det.frame[known]), det.tag[known], len(frames), 4)
    ok = vf.passes(n_markers, n_corners)
    left_out = [{"frame": int(f), "reason": f"{int(m)} marker{'s' if m != 1 else ''}, {int(c)} corners "
                 f"(needs {vf.min_markers} markers or {vf.min_corners} corners)"}
                for f, m, c in zip(frames[~ok], n_markers[~ok], n_corners[~ok])]
    return frames[ok], left_out


def rig_corners(scene: Scene, recipe: GraphRecipe, ignored: dict, previous: "RigCorners | None" = None):
    """``previous``: an earlier build's table for the same scene spec; its ideal coordinates are taken
    if it holds exactly these corners (the undistortion is most of this function's time)."""
    det = scene.rig
    known = np.isin(det.tag, list(scene.spec.markers))
    if (~known).any():
        ignored["rig: unknown tag ids"] = int((~known).sum())
    # a tag with a corner beyond a view's lens fold is left out before the valid-frame rule counts tags
    for v, cname in ((LEFT, scene.spec.rig.left), (RIGHT, scene.spec.rig.right)):
        cam = scene.camera(cname)
        m = np.flatnonzero(known & (det.view == v))
        if len(m) and cam.folds_in_image:
            folded = ~np.all(np.isfinite(cam.normalize(det.corners[m].reshape(-1, 2))).reshape(-1, 8), 1)
            if folded.any():
                ignored[f"rig {VIEW_NAMES[v]}: tags with a corner beyond the fold of its lens model (no ray "
                        f"projects there)"] = int(folded.sum())
                known[m[folded]] = False
    valid, left_out = valid_rig_frames(scene, recipe, known)
    keep = known & np.isin(det.frame, valid)
    frame = np.repeat(det.frame[keep], 4)
    view = np.repeat(det.view[keep], 4)
    tag = np.repeat(det.tag[keep], 4)
    corner = np.tile(np.arange(4), int(keep.sum()))
    line = np.repeat(det.line[keep], 4)
    uv_raw = det.corners[keep].reshape(-1, 2)
    sigma = np.full(len(frame), recipe.noise.rig_corner_px)
    p = previous
    if p is not None and all(np.array_equal(a, b) for a, b in ((p.frame, frame), (p.view, view), (p.tag, tag),
                                                                (p.corner, corner), (p.uv_raw, uv_raw), (p.sigma_px, sigma))):
        return RigCorners(frame, view, tag, corner, uv_raw, p.uv, sigma, p.sqrt_info, line), valid, left_out
    uv = np.zeros_like(uv_raw)
    S = np.zeros((len(frame), 2, 2))
    for v, cname in ((LEFT, scene.spec.rig.left), (RIGHT, scene.spec.rig.right)):
        m = view == v
        uv[m], S[m] = _ideal(scene.camera(cname), uv_raw[m], sigma[m])
    return RigCorners(frame, view, tag, corner, uv_raw, uv, sigma, S, line), valid, left_out


def _check_held(scene: Scene) -> None:
    """What the readers check of a file, checked of detections and clicks a caller built in memory (a
    Scene, or Annotations, made in code or edited with dataclasses.replace): each a one-line
    StereoObjBAError naming the file and line the row stands for, not an IndexError deep inside."""
    for cam in scene.spec.static_cameras:
        d = scene.static.get(cam)
        if d is None:
            raise StereoObjBAError(f"static camera {cam!r} of scene.json has no detections in the Scene (its "
                                   f"static dict): give it StaticDetections, empty if it saw nothing")
        if len(d.tag):
            bad = np.flatnonzero(~np.all(np.isfinite(d.corners.reshape(len(d.tag), -1)), 1))
            if len(bad):
                raise StereoObjBAError(f"detections/{cam}.jsonl:{d.line[bad[0]]}: key 'tags.{d.tag[bad[0]]}': a "
                                       f"corner is not finite")
    r = scene.rig
    if len(r.tag):
        bad = np.flatnonzero((r.view != LEFT) & (r.view != RIGHT))
        if len(bad):
            raise StereoObjBAError(f"detections/rig.jsonl:{r.line[bad[0]]}: view {r.view[bad[0]]} is neither "
                                   f"left ({LEFT}) nor right ({RIGHT})")
        bad = np.flatnonzero(~np.all(np.isfinite(r.corners.reshape(len(r.tag), -1)), 1))
        if len(bad):
            i = bad[0]
            raise StereoObjBAError(f"detections/rig.jsonl:{r.line[i]}: key '{VIEW_NAMES[r.view[i]]}.{r.tag[i]}': a "
                                   f"corner is not finite")
    a = scene.annotations
    if not len(a):
        return
    objects = scene.spec.objects
    names = np.array([str(o) for o in a.object], object)
    n_kp = np.array([len(objects[o].keypoints) if o in objects else 0 for o in names])
    sg = np.asarray(a.sigma_px, float)
    checks = (
        (n_kp == 0, "object", lambda i: f"{names[i]!r} is not an object of scene.json ({', '.join(map(repr, objects))})"),
        ((a.view != LEFT) & (a.view != RIGHT), "view", lambda i: f"{a.view[i]} is neither left ({LEFT}) nor right "
                                                                f"({RIGHT})"),
        ((a.keypoint < 0) | (a.keypoint >= n_kp), "keypoint", lambda i: f"{a.keypoint[i]} is not a keypoint of "
                                                                       f"{names[i]!r} (0..{n_kp[i] - 1})"),
        (~np.all(np.isfinite(a.uv), 1), "uv", lambda i: f"not finite ({a.uv[i].tolist()})"),
        (~np.isnan(sg) & ~(np.isfinite(sg) & (sg > 0)), "sigma_px",          # NaN: the recipe's sigma
         lambda i: f"must be a positive number, got {sg[i]}"))
    for bad, key, say in checks:
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise StereoObjBAError(f"annotations.jsonl:{a.line[i]}: key '{key}': {say(i)}")


def clicks(scene: Scene, recipe: GraphRecipe) -> Clicks:
    ann = scene.annotations
    names = list(scene.spec.objects)
    obj = np.array([names.index(o) for o in ann.object], np.int64) if len(ann) else np.zeros(0, np.int64)
    if len(ann):       # one click per keypoint, frame and view (the reader says so for a file; this for Annotations)
        key = np.stack([obj, ann.frame, ann.view.astype(np.int64), ann.keypoint], 1)
        _, first, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
        if np.any(counts > 1):
            dup = np.flatnonzero(~np.isin(np.arange(len(ann)), first))[0]
            same = np.flatnonzero(np.all(key == key[dup], 1))[0]
            where = f"line {ann.line[same]}" if ann.line[same] != ann.line[dup] else f"row {same} (this is row {dup})"
            raise StereoObjBAError(f"annotations.jsonl:{ann.line[dup]}: key 'keypoint': object {str(ann.object[dup])!r} "
                                   f"keypoint {ann.keypoint[dup]} in frame {ann.frame[dup]} "
                                   f"({('left', 'right')[ann.view[dup]]}) is already clicked on {where}")
    sigma = np.where(np.isnan(ann.sigma_px), recipe.noise.click_px, ann.sigma_px)
    uv = np.zeros_like(ann.uv)
    S = np.zeros((len(ann), 2, 2))
    for v, cname in ((LEFT, scene.spec.rig.left), (RIGHT, scene.spec.rig.right)):
        m = ann.view == v
        if m.any():
            uv[m], S[m] = _ideal(scene.camera(cname), ann.uv[m], sigma[m])
    bad = np.flatnonzero(~np.all(np.isfinite(uv), 1))
    if len(bad):
        i = bad[0]
        cname = (scene.spec.rig.left, scene.spec.rig.right)[ann.view[i]]
        raise StereoObjBAError(f"annotations.jsonl:{ann.line[i]}: key 'uv': {scene.camera(cname).beyond_fold(ann.uv[i])}"
                               + (f"; {len(bad) - 1} more such clicks" if len(bad) > 1 else ""))
    return Clicks(obj, ann.keypoint.copy(), ann.frame.copy(), ann.view.copy(), ann.uv.copy(), uv, sigma, S,
                  ann.line.copy(), np.arange(len(ann)))


def build_measurements(scene: Scene, recipe: GraphRecipe, previous: "Measurements | None" = None) -> Measurements:
    """All measurement tables of a scene under a recipe's noise and valid-frame rule. ``previous``: an
    earlier build's tables for the same scene spec (see :func:`rig_corners`)."""
    _check_held(scene)
    ignored: dict[str, int] = {}
    st = static_corners(scene, recipe, ignored)
    rc, valid, left_out = rig_corners(scene, recipe, ignored, previous.rig if previous is not None else None)
    ck = clicks(scene, recipe)
    orphan = np.flatnonzero(~np.isin(ck.frame, scene.rig.frame_numbers))
    if len(orphan):   # a click on a frame that rig.jsonl does not list can never be used: say where (a typo?)
        where = ", ".join(f"line {int(ck.line[i])}: frame {int(ck.frame[i])}" for i in orphan[:3])
        ignored[f"clicks in frames rig.jsonl does not list (annotations.jsonl {where}"
                f"{', ...' if len(orphan) > 3 else ''})"] = len(orphan)
    return Measurements(st, rc, ck, valid, left_out, ignored, recipe.valid_frames, recipe.robust["rig_corners"])
