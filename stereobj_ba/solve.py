"""Solve a scene: measurements -> sequential seeds -> one joint graph -> LM -> SolveResult.

Example:
    >>> from stereobj_ba import load_scene, solve
    >>> result = solve(load_scene("data_samples/small"))          # doctest: +SKIP
    >>> result.status, result.residuals["clicks"]["rms_px"]        # doctest: +SKIP
    ('converged', 0.98)
"""
from __future__ import annotations

import hashlib
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import gtsam
import numpy as np

from . import keys
from .errors import SolveError
from .frames import inv_T, transform_points
from .graph import build_graph
from .graph.build import GraphBundle, elimination_ordering
from .initialize import Initialization, sequential_pipeline
from .measurements import Measurements, build_measurements
from .recipe import GraphRecipe, load_recipe
from .scene import BOARD, LEFT, Flags, PoseLabels, Scene, SceneEstimate


@dataclass(frozen=True)
class SolveResult:
    """What a solve produced, as data.

    status: "converged", "max_iterations" or "sequential" (the recipe ran no joint optimisation).
    estimate: the solved poses (SceneEstimate; extra["summary"] holds the summary dict).
    labels: per-frame left_T_object of every object (PoseLabels).
    residuals: family -> {"count", "rms_px", "max_px"} in raw image pixels.
    """

    status: str
    reason: str
    recipe: GraphRecipe
    estimate: SceneEstimate
    labels: PoseLabels
    flags: Flags
    iterations: int
    initial_error: float
    final_error: float
    residuals: dict
    timings: dict
    measurements: Measurements = field(repr=False, default=None)
    initialization: Initialization = field(repr=False, default=None)
    bundle: GraphBundle | None = field(repr=False, default=None)
    values: object = field(repr=False, default=None)   # gtsam.Values of the optimum (joint only)

    @property
    def summary(self) -> dict:
        return self.estimate.extra["summary"]


def input_hash(scene: Scene, recipe: GraphRecipe) -> str:
    """sha256 over the scene's input files and the recipe (recognises a stale solution)."""
    h = hashlib.sha256()
    root = Path(scene.root)
    files = [root / "scene.json", root / "annotations.jsonl"] + sorted((root / "detections").glob("*.jsonl"))
    for p in files:
        if p.exists():
            h.update(p.name.encode())
            h.update(p.read_bytes())
    h.update(repr(replace(recipe, source="")).encode())
    return h.hexdigest()


# --------------------------------------------------------------------------- residuals in raw pixels
def _project_raw(camera, cam_T_world: np.ndarray, world_p: np.ndarray) -> np.ndarray:
    pc = np.einsum("nij,nj->ni", cam_T_world[:, :3, :3], world_p) + cam_T_world[:, :3, 3]
    out = np.full((len(pc), 2), np.nan)
    ok = pc[:, 2] > 1e-9
    out[ok] = camera.project(pc[ok])
    return out


def _stats(err: np.ndarray) -> dict:
    n = np.linalg.norm(err, axis=1) if len(err) else np.zeros(0)
    n = np.where(np.isfinite(n), n, np.inf)
    return {"count": int(len(n)), "rms_px": float(np.sqrt(np.mean(n**2))) if len(n) else 0.0,
            "max_px": float(n.max()) if len(n) else 0.0}


def residuals(scene: Scene, meas: Measurements, est: SceneEstimate, click_rows=None) -> dict:
    """Per family raw-pixel reprojection residuals: dict of arrays (n, 2) (nan where a point is behind)."""
    out = {}
    st = meas.static
    names = scene.spec.static_cameras
    board = scene.spec.board_corners_world()
    res = np.full((len(st.cam), 2), np.nan)
    for ci, n in enumerate(names):
        if n not in est.world_T_static:
            continue
        for target in (0, 1):
            m = (st.cam == ci) & (st.target == target)
            if target == BOARD:
                wp = np.array([board[t][c] for t, c in zip(st.tag[m], st.corner[m])]).reshape(-1, 3)
            else:
                m &= np.isin(st.tag, list(est.marker_corners_world))
                wp = np.array([est.marker_corners_world[t][c] for t, c in zip(st.tag[m], st.corner[m])]).reshape(-1, 3)
            cTw = np.broadcast_to(inv_T(est.world_T_static[n]), (int(m.sum()), 4, 4))
            res[m] = _project_raw(scene.camera(n), cTw, wp) - st.uv_raw[m]
    used = (st.target == BOARD) | np.isin(st.tag, list(est.marker_corners_world))
    out["static_corners"] = res[used]
    rig = scene.spec.rig
    cam_T_left = [np.eye(4), inv_T(rig.left_T_right)]
    rc = meas.rig
    m = np.isin(rc.frame, est.rig_frames) & np.isin(rc.tag, list(est.marker_corners_world))
    res = np.zeros((int(m.sum()), 2))
    fi = np.searchsorted(est.rig_frames, rc.frame[m])
    wp = np.array([est.marker_corners_world[t][c] for t, c in zip(rc.tag[m], rc.corner[m])]).reshape(-1, 3)
    for v, cname in enumerate((rig.left, rig.right)):
        sel = rc.view[m] == v
        cTw = cam_T_left[v] @ inv_T(est.world_T_left[fi[sel]])
        res[sel] = _project_raw(scene.camera(cname), cTw, wp[sel]) - rc.uv_raw[m][sel]
    out["rig_corners"] = res
    ck = meas.clicks
    rows = np.flatnonzero(np.isin(ck.frame, est.rig_frames)) if click_rows is None else np.asarray(click_rows, int)
    res = np.zeros((len(rows), 2))
    objs = list(scene.spec.objects.values())
    fi = np.searchsorted(est.rig_frames, ck.frame[rows])
    wp = np.zeros((len(rows), 3))
    for oi, o in enumerate(objs):
        sel = ck.obj[rows] == oi
        if sel.any() and o.name in est.world_T_object:
            wp[sel] = transform_points(est.world_T_object[o.name], o.keypoints[ck.keypoint[rows][sel]][None])[0]
    for v, cname in enumerate((rig.left, rig.right)):
        sel = ck.view[rows] == v
        cTw = cam_T_left[v] @ inv_T(est.world_T_left[fi[sel]])
        res[sel] = _project_raw(scene.camera(cname), cTw, wp[sel]) - ck.uv_raw[rows][sel]
    out["clicks"] = res
    return out


def residual_summary(res: dict) -> dict:
    return {k: _stats(v) for k, v in res.items()}


# --------------------------------------------------------------------------- joint optimisation
_SYMBOL_RE = re.compile(r"Symbol:\s*([a-zA-Z])(\d+)|variable\s+([a-zA-Z])(\d+)")


def _wrap_gtsam_error(e: RuntimeError, scene: Scene) -> SolveError:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    m = _SYMBOL_RE.search(str(e))
    if m:
        ch, idx = (m.group(1), m.group(2)) if m.group(1) else (m.group(3), m.group(4))
        label = keys.key_label(gtsam.symbol(ch, int(idx)), scene.spec.static_cameras, list(scene.spec.objects))
        return SolveError(f"GTSAM failed near {label}: {msg}")
    return SolveError(f"GTSAM failed: {msg}")


def check_cheirality(scene: Scene, meas: Measurements, est: SceneEstimate, click_rows=None) -> None:
    """Every observed point must be in front of its camera at the initial estimate.

    GTSAM's projection factors give a point behind the camera a zero Jacobian; LM would then
    "converge" with that variable untouched, so we refuse to start from such an estimate.
    """
    res = residuals(scene, meas, est, click_rows)
    ck = meas.clicks
    rows = np.flatnonzero(np.isin(ck.frame, est.rig_frames)) if click_rows is None else np.asarray(click_rows, int)
    bad = ~np.isfinite(res["clicks"][:, 0])
    if bad.any():
        r = rows[np.flatnonzero(bad)[0]]
        raise SolveError(f"annotations.jsonl:{ck.line[r]}: the click of object "
                         f"{list(scene.spec.objects)[ck.obj[r]]!r} keypoint {ck.keypoint[r]} in frame {ck.frame[r]} "
                         f"lies behind the {('left', 'right')[ck.view[r]]} camera at the initial estimate")
    if not np.all(np.isfinite(res["rig_corners"])):
        raise SolveError("a marker corner lies behind a rig camera at the initial estimate")


def optimize(bundle: GraphBundle, recipe: GraphRecipe, scene: Scene):
    p = gtsam.LevenbergMarquardtParams()
    o = recipe.optimizer
    p.setMaxIterations(o.max_iterations)
    p.setRelativeErrorTol(o.relative_error_tol)
    p.setAbsoluteErrorTol(o.absolute_error_tol)
    p.setlambdaUpperBound(o.lambda_upper_bound)
    p.setlambdaInitial(o.lambda_initial)
    p.setLinearSolverType("SEQUENTIAL_CHOLESKY")   # 1.6x faster per iteration than multifrontal here
    p.setOrdering(elimination_ordering(bundle.values))
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(bundle.graph, bundle.values, p)
        e0 = bundle.graph.error(bundle.values)
        values = opt.optimize()
        e1 = bundle.graph.error(values)
    except RuntimeError as e:
        raise _wrap_gtsam_error(e, scene) from None
    it = opt.iterations()
    n_meas = sum(f.graph.size() for f in bundle.fragments if f.family in ("static_corners", "rig_corners", "clicks"))
    if it == 0 and e0 > 1e-12 * max(n_meas, 1) and e1 >= e0:
        raise SolveError(f"Levenberg-Marquardt made no step from error {e0:.6g} (lambda reached its upper bound "
                         f"{o.lambda_upper_bound:g}: check the recipe's sigmas and optimizer.lambda_upper_bound)")
    status = "converged" if it < o.max_iterations else "max_iterations"
    return values, it, e0, e1, status


def extract_estimate(scene: Scene, values: gtsam.Values, init: SceneEstimate, marker_tags) -> SceneEstimate:
    statics = {n: values.atPose3(keys.C(i)).matrix() for i, n in enumerate(scene.spec.static_cameras)
               if values.exists(keys.C(i))}
    markers = {int(t): np.array([values.atPoint3(keys.N(t, c)) for c in range(4)]) for t in marker_tags}
    objects = {}
    for oi, n in enumerate(scene.spec.objects):
        if values.exists(keys.O(oi)):
            objects[n] = values.atPose3(keys.O(oi)).matrix()
    frames = init.rig_frames
    poses = gtsam.utilities.extractPose3(values)   # (n, 12) in key order, all Pose3 values
    pose_keys = [k for k in values.keys() if _is_pose_key(k)]
    order = {k: i for i, k in enumerate(pose_keys)}
    rows = np.array([order[keys.X(int(f))] for f in frames], int)
    P = poses[rows] if len(rows) else np.zeros((0, 12))
    T = np.zeros((len(rows), 4, 4))
    T[:, :3, :3] = P[:, :9].reshape(-1, 3, 3)
    T[:, :3, 3] = P[:, 9:]
    T[:, 3, 3] = 1.0
    return SceneEstimate(statics, markers, objects, frames.copy(), T, {})


def _is_pose_key(k: int) -> bool:
    return chr(gtsam.Symbol(k).chr()) in (keys.STATIC, keys.RIG, keys.MARKER, keys.OBJECT)


def pose_labels(est: SceneEstimate, object_names) -> PoseLabels:
    left_T_world = inv_T(est.world_T_left)
    return PoseLabels(est.rig_frames.copy(),
                      {n: left_T_world @ est.world_T_object[n] for n in object_names if n in est.world_T_object})


# --------------------------------------------------------------------------- the whole solve
def solve(scene: Scene, recipe: GraphRecipe | str = "default") -> SolveResult:
    """Solve a scene with a recipe (name, path or GraphRecipe). See module docstring."""
    if not isinstance(recipe, GraphRecipe):
        recipe = load_recipe(recipe)
    tm = {}
    t0 = time.perf_counter()
    meas = build_measurements(scene, recipe)
    tm["measurements"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    init = sequential_pipeline(scene, meas)
    tm["initialize"] = time.perf_counter() - t0
    tm.update({f"initialize.{k}": v for k, v in init.timings.items()})
    left_out = sorted(meas.left_out + init.left_out, key=lambda d: d["frame"])

    if recipe.mode == "sequential":
        est = init.estimate
        status, reason, it, e0, e1, bundle, values = "sequential", "the paper's pipeline, no joint optimisation", 0, \
            float("nan"), float("nan"), None, None
    else:
        t0 = time.perf_counter()
        check_cheirality(scene, meas, init.estimate)
        bundle = build_graph(scene, meas, recipe, init.estimate, init.world_T_marker)
        tm["build"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        values, it, e0, e1, status = optimize(bundle, recipe, scene)
        tm["optimize"] = time.perf_counter() - t0
        est = extract_estimate(scene, values, init.estimate, sorted(init.world_T_marker))
        reason = f"Levenberg-Marquardt, {it} iterations, error {e0:.6g} -> {e1:.6g}"
    t0 = time.perf_counter()
    res = residual_summary(residuals(scene, meas, est))
    labels = pose_labels(est, scene.spec.objects)
    tm["residuals"] = time.perf_counter() - t0
    flags = Flags(clicks=[], relabels=[], frames=[{"frame": d["frame"], "reason": d["reason"]} for d in left_out])
    summary = {
        "recipe": recipe.name,
        "status": status,
        "reason": reason,
        "iterations": it,
        "initial_error": e0 if np.isfinite(e0) else None,
        "final_error": e1 if np.isfinite(e1) else None,
        "residuals": res,
        "frames_solved": int(len(est.rig_frames)),
        "frames_left_out": [{"frame": d["frame"], "reason": d["reason"]} for d in left_out],
        "unused_markers": {str(k): v for k, v in init.unused_markers.items()},
        "ignored": meas.ignored,
        "timings_s": {k: round(v, 4) for k, v in tm.items()},
        "input_hash": input_hash(scene, recipe),
    }
    est = replace(est, extra={"summary": summary})
    return SolveResult(status, reason, recipe, est, labels, flags, it, e0, e1, res, tm, meas, init, bundle, values)
