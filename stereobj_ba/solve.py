"""Solve a scene: measurements -> sequential seeds -> one joint graph -> LM -> SolveResult.

Example:
    >>> from stereobj_ba import load_scene, solve
    >>> result = solve(load_scene("data_samples/small"))          # doctest: +SKIP
    >>> result.status, result.residuals["clicks"]["rms_px"]        # doctest: +SKIP  (2-D residual length)
    ('converged', 1.35)
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import gtsam
import numpy as np

from . import keys
from .errors import SolveError, StereoObjBAError
from .frames import inv_T
from .graph import build_graph
from .graph.build import GraphBundle, elimination_ordering
from .initialize import Initialization, can_place, placement_rule, sequential_pipeline
from .measurements import Measurements, build_measurements
from .recipe import GraphRecipe, checked_recipe, load_recipe, recipe_source, recipe_to_dict
from .residuals import FAMILIES, residual_summary, residuals, whitened_chi2
from .variance import counted_redundancy, family_noise, recipe_sigmas

MAX_ROUNDS = 6            # LM solves at most, re-reading clicks and re-weighting between them
NOISE_SETTLED = 0.02      # stop re-weighting when no family's sigma moves by more than 2 %
from .scene import VIEW_NAMES, Flags, PoseLabels, Scene, SceneEstimate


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

    def __getstate__(self):
        """Pickled (e.g. back from a Dask or multiprocessing worker) without ``bundle``: GTSAM's factor
        graphs do not pickle. Everything else travels; a warm start from it rebuilds what it would have
        reused, and a live session warm-solves it once to have a graph."""
        return {**self.__dict__, "bundle": None}


def legacy_input_hash(scene: Scene, recipe: GraphRecipe) -> str:
    """The input hash of solutions made before the clicks were hashed as held (annotations.jsonl's bytes):
    only to tell such a solution apart from one of other inputs."""
    h = hashlib.sha256()
    _hash_inputs(h, scene, with_annotations_file=True)
    h.update(repr(recipe.settings_only()).encode())
    return h.hexdigest()


def _hash_inputs(h, scene: Scene, with_annotations_file: bool) -> None:
    """Feed scene.json and the detections files load_scene reads (and annotations.jsonl) to ``h``."""
    root = Path(scene.root)
    det = root / "detections"
    files = [root / "scene.json"] + ([root / "annotations.jsonl"] if with_annotations_file else [])
    files += [det / "rig.jsonl"] + [det / f"{cam}.jsonl" for cam in scene.spec.static_cameras]
    for p in files:
        if p.exists():
            h.update(p.name.encode())
            h.update(p.read_bytes())


def _hash_clicks(h, scene: Scene) -> None:
    a = scene.annotations
    h.update(b"annotations")
    h.update("\0".join(str(o) for o in a.object).encode())
    for arr, dt in ((a.frame, np.int64), (a.view, np.int64), (a.keypoint, np.int64), (a.uv, np.float64),
                    (a.sigma_px, np.float64), (a.line, np.int64)):
        h.update(np.ascontiguousarray(arr, dt).tobytes())


def files_input_hash(scene: Scene, recipe: GraphRecipe) -> str:
    """The input hash of solutions made before the scene was hashed as held: scene.json's and the
    detections files' bytes as the disk had them at solve time, and the clicks as held; only to tell such
    a solution apart from one of other inputs."""
    h = hashlib.sha256()
    _hash_inputs(h, scene, with_annotations_file=False)
    _hash_clicks(h, scene)
    h.update(repr(recipe.settings_only()).encode())
    return h.hexdigest()


def _hash_arrays(h, label: str, obj, names) -> None:
    h.update(label.encode() + b"\0")
    for name in names:
        a = np.asarray(getattr(obj, name))
        h.update(f"{name}{a.shape}".encode())
        if a.dtype.kind in "OUS":
            h.update("\0".join(map(str, a.ravel())).encode("utf-8", "surrogatepass"))
        else:
            h.update(np.ascontiguousarray(a, np.float64 if a.dtype.kind == "f" else np.int64).tobytes())


def input_hash(scene: Scene, recipe: GraphRecipe) -> str:
    """sha256 over the scene as it is held (its spec, detections and clicks) and the recipe (recognises a
    stale solution).

    Everything is hashed as the Scene holds it, not as the files on disk have it: a solve of clicks an
    annotation tool holds in memory (a live Session) is not taken for a solve of the file until the file
    holds them too, and a scene changed on disk after it was loaded (or changed in memory) is not taken for
    the one solved. (It had hashed scene.json's and detections/' bytes when the solve ran: detections moved
    5 px on disk under a loaded scene gave a solution of the old ones the new files' hash.)"""
    from .io.scene_io import scene_spec_to_json
    h = hashlib.sha256()
    h.update(json.dumps(scene_spec_to_json(scene.spec), sort_keys=True).encode("utf-8", "surrogatepass"))
    for cam in scene.spec.static_cameras:
        det = scene.static.get(cam)
        if det is not None:
            _hash_arrays(h, f"static {cam}", det, ("frame_numbers", "frame_targets", "frame", "target", "tag",
                                                   "corners", "line"))
    _hash_arrays(h, "rig", scene.rig, ("frame_numbers", "stamps", "frame", "view", "tag", "corners", "line"))
    _hash_clicks(h, scene)
    h.update(repr(recipe.settings_only()).encode())
    return h.hexdigest()


# --------------------------------------------------------------------------- joint optimisation
def _wrap_gtsam_error(e: RuntimeError, scene: Scene, candidates) -> SolveError:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    k = keys.key_in_message(str(e), candidates)
    if k is not None:
        label = keys.key_label(k, scene.spec.static_cameras, list(scene.spec.objects))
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


STIFF_TRY = 15           # LM iterations on the rigid graph before it is relaxed (paperlike solves take 3-6 in all)
RELAX = 100.0            # the rigid ties' sigma factor while relaxed (1e-6 m -> 1e-4 m)


def _lm(graph, values, recipe: GraphRecipe, max_iterations: int):
    p = gtsam.LevenbergMarquardtParams()
    o = recipe.optimizer
    p.setMaxIterations(max_iterations)
    p.setRelativeErrorTol(o.relative_error_tol)
    p.setAbsoluteErrorTol(o.absolute_error_tol)
    p.setlambdaUpperBound(o.lambda_upper_bound)
    p.setlambdaInitial(o.lambda_initial)
    p.setLinearSolverType("SEQUENTIAL_CHOLESKY")   # 1.6x faster per iteration than multifrontal here
    p.setOrdering(elimination_ordering(values))
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, p)
    out = opt.optimize()
    return out, opt.iterations()


ALIGN_ITERATIONS = 15


def align_objects(scene: Scene, meas, recipe: GraphRecipe, values: gtsam.Values, rows: np.ndarray,
                  row_sigma: np.ndarray | None, sigma_scale: float) -> gtsam.Values:
    """Each object's pose fitted to its clicks with everything else held (Gauss-Newton on 6 dof, the
    graph's click noise and robust kernel), its keypoint variables moved with it: the start of the joint
    LM. On the joint graph LM crawls to turn an object (each step leaves its 1e-6 m keypoint ties
    violated to second order), e.g. back from a gross click among its first few once the click is out,
    or from a re-seeded pose; fitted alone the object needs no such steps. A continuous-symmetry
    object's frames keep their phases relative to it. Returns new Values (the input is not changed)."""
    from .covariance import keypoint_jacobian
    from .frames import se3_exp, se3_log
    from .graph.build import _kernel
    from .initialize import _click_cameras, project_ideal
    ck = meas.clicks
    rows = np.asarray(rows, int)
    if len(rows) == 0 or not recipe.free.objects:      # held objects stay where the graph's priors hold them
        return values
    kernel = _kernel(recipe.robust["clicks"])
    sig = np.full(len(rows), sigma_scale) if row_sigma is None else sigma_scale * np.asarray(row_sigma, float)
    out = gtsam.Values(values)
    for oi, (name, obj) in enumerate(scene.spec.objects.items()):
        if not values.exists(keys.O(oi)):
            continue
        m = ck.obj[rows] == oi
        r = rows[m]
        if len(r) < 4:
            continue
        O = values.atPose3(keys.O(oi)).matrix()
        cont = obj.symmetry.type == "continuous"
        # each click's point in the object frame: a continuous object's frame pose is O E_f (E_f kept), for
        # every frame that has one (a frame whose clicks are all out moves with the object too)
        E = {}
        if cont:
            for f in np.unique(ck.frame[ck.obj == oi]):
                q = keys.Q(oi, int(f))
                if values.exists(q):
                    E[int(f)] = inv_T(O) @ values.atPose3(q).matrix()
        local = obj.keypoints[ck.keypoint[r]]
        if cont:
            Ef = np.array([E.get(int(f), np.eye(4)) for f in ck.frame[r]])
            local = np.einsum("nij,nj->ni", Ef[:, :3, :3], local) + Ef[:, :3, 3]
        frames = np.unique(ck.frame[r])
        cTw, Kr = _click_cameras(scene, ck, r, frames, np.array([values.atPose3(keys.X(int(f))).matrix()
                                                                 for f in frames]))
        S = ck.sqrt_info[r] / sig[m][:, None, None]

        def whitened(T):
            pc = np.einsum("nij,nj->ni", cTw[:, :3, :3], local @ T[:3, :3].T + T[:3, 3]) + cTw[:, :3, 3]
            if np.any(pc[:, 2] <= 1e-9):
                return None, None, None
            uv, Juv = project_ideal(pc, Kr)
            return np.einsum("nij,nj->ni", S, uv - ck.uv[r]), Juv, pc

        def cost(e):                   # the graph's: sum of 2 rho(|e|) (|e|^2 without a kernel)
            n = np.linalg.norm(e, axis=1)
            return float(2 * sum(kernel.loss(x) for x in n)) if kernel is not None else float(np.sum(n ** 2))

        T = O
        e, Juv, _ = whitened(T)
        if e is None:
            continue
        c0 = cost(e)
        for _ in range(ALIGN_ITERATIONS):
            n = np.linalg.norm(e, axis=1)
            w = np.array([kernel.weight(x) for x in n]) if kernel is not None else np.ones(len(n))
            J = S @ Juv @ cTw[:, :3, :3] @ keypoint_jacobian(T, local)               # (n, 2, 6)
            H = np.einsum("n,nki,nkj->ij", w, J, J)
            g = np.einsum("n,nki,nk->i", w, J, e)
            if np.linalg.cond(H) > 1e12:
                break
            step = -np.linalg.solve(H, g)
            for _half in range(8):
                Tn = T @ se3_exp(step)
                en, Jn, _ = whitened(Tn)
                if en is not None and cost(en) < c0:
                    break
                step = step / 2
            else:
                break
            T, e, Juv, c0 = Tn, en, Jn, cost(en)
            if np.linalg.norm(step) < 1e-10:
                break
        if T is O:
            continue
        if cont:
            # the rotation about the axis is the gauge (a prior holds O there): O keeps it, the frames take it
            xi = se3_log(inv_T(O) @ T)
            tw = obj.symmetry_twist
            G = se3_exp(float(xi @ tw / (tw @ tw)) * tw)
            T = T @ inv_T(G)
            E = {f: G @ Ef for f, Ef in E.items()}
        out.update(keys.O(oi), gtsam.Pose3(T))
        for k in range(len(obj.keypoints)):
            if not cont and out.exists(keys.K(oi, k)):
                out.update(keys.K(oi, k), T[:3, :3] @ obj.keypoints[k] + T[:3, 3])
        for f, Ef in E.items():
            q = keys.Q(oi, f)
            if not out.exists(q):
                continue
            Q = T @ Ef
            out.update(q, gtsam.Pose3(Q))
            for k in range(len(obj.keypoints)):
                if out.exists(keys.R(oi, f, k)):
                    out.update(keys.R(oi, f, k), Q[:3, :3] @ obj.keypoints[k] + Q[:3, 3])
    return out


def optimize(bundle: GraphBundle, recipe: GraphRecipe, scene: Scene, warm: bool = False):
    """Levenberg-Marquardt on a bundle. ``warm``: the start is already an optimum (of other weights),
    so ending without a step is not a failure.

    The rigid ties (marker corners, object keypoints: 1e-6 m) make a stiff graph: a rotation step of an
    object leaves its ties violated to second order, so LM crawls (hundreds of iterations) whenever an
    object must turn far, e.g. away from a gross click among its first few. If the rigid graph has not
    converged after STIFF_TRY iterations, LM goes on with the ties relaxed RELAX times, then finishes on
    the rigid graph from there (8 clicks with one 50 px off: 595 iterations, 25 s -> 73, 2.8 s;
    tests/test_solve.py). :func:`align_objects` before each run mostly spares LM the turn (that case:
    7 iterations, 0.4 s); this stays for what it does not reach. optimizer.max_iterations bounds each
    of these LM runs; the status is "max_iterations" if any run reached it."""
    o = recipe.optimizer
    first = min(STIFF_TRY, o.max_iterations)
    try:
        e0 = bundle.graph.error(bundle.values)
        values, it = _lm(bundle.graph, bundle.values, recipe, first)
        if it >= first and first < o.max_iterations:
            relaxed = bundle.with_sigma_scales({**bundle.sigma_scales, "markers": RELAX, "objects": RELAX})
            values, it2 = _lm(relaxed.graph, values, recipe, o.max_iterations)
            values, it3 = _lm(bundle.graph, values, recipe, o.max_iterations)
            it += it2 + it3
            stalled = it2 >= o.max_iterations or it3 >= o.max_iterations
        else:
            stalled = it >= o.max_iterations
        e1 = bundle.graph.error(values)
    except RuntimeError as e:
        raise _wrap_gtsam_error(e, scene, list(bundle.values.keys())) from None
    n_meas = sum(f.graph.size() for f in bundle.fragments if f.family in ("static_corners", "rig_corners", "clicks"))
    if not warm and it == 0 and e0 > 1e-12 * max(n_meas, 1) and e1 >= e0:
        raise SolveError(f"Levenberg-Marquardt made no step from error {e0:.6g} (lambda reached its upper bound "
                         f"{o.lambda_upper_bound:g}: check the recipe's sigmas and optimizer.lambda_upper_bound)")
    status = "max_iterations" if stalled else "converged"
    return values, it, e0, e1, status


def extract_estimate(scene: Scene, values: gtsam.Values, init: SceneEstimate, marker_tags) -> SceneEstimate:
    statics = {n: values.atPose3(keys.C(i)).matrix() for i, n in enumerate(scene.spec.static_cameras)
               if values.exists(keys.C(i))}
    markers = {int(t): np.array([values.atPoint3(keys.N(t, c)) for c in range(4)]) for t in marker_tags}
    objects = {}
    for oi, n in enumerate(scene.spec.objects):
        if values.exists(keys.O(oi)):
            objects[n] = values.atPose3(keys.O(oi)).matrix()
    phases = {}
    for oi, (n, obj) in enumerate(scene.spec.objects.items()):
        if obj.symmetry.type == "continuous" and values.exists(keys.O(oi)):
            tw = obj.symmetry_twist
            O = values.atPose3(keys.O(oi))
            ph = {}
            for f in init.rig_frames:
                if values.exists(keys.Q(oi, int(f))):
                    xi = gtsam.Pose3.Logmap(O.between(values.atPose3(keys.Q(oi, int(f)))))
                    ph[int(f)] = float(xi @ tw / (tw @ tw))
            phases[n] = ph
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
    return SceneEstimate(statics, markers, objects, frames.copy(), T, {}, phases)


def _is_pose_key(k: int) -> bool:
    return chr(gtsam.Symbol(k).chr()) in (keys.STATIC, keys.RIG, keys.MARKER, keys.OBJECT, keys.PHASED)


def pose_labels(est: SceneEstimate, object_names) -> PoseLabels:
    left_T_world = inv_T(est.world_T_left)
    return PoseLabels(est.rig_frames.copy(),
                      {n: left_T_world @ est.world_T_object[n] for n in object_names if n in est.world_T_object})


# --------------------------------------------------------------------------- the whole solve
def _noise_of(scene, meas, est, click_rows, recipe: GraphRecipe | None = None):
    """Each family's noise estimate (variance.family_noise). With ``recipe``, a family whose robust kernel
    and no outlier test keeps gross measurements out (a kernel on static or rig corners; on clicks with
    outliers.enabled false) reads its scale robustly (variance.robust_chi2)."""
    res = residuals(scene, meas, est, click_rows)
    chi2 = whitened_chi2(scene, meas, est, click_rows, res=res)
    cont = [n for n in est.world_T_object if scene.spec.objects[n].symmetry.type == "continuous"]
    red = counted_redundancy({f: chi2[f][1] for f in FAMILIES}, len(est.world_T_static), len(est.rig_frames),
                             len(est.marker_corners_world), len(est.world_T_object), len(cont),
                             sum(len(est.phases.get(n, {})) for n in cont))
    if recipe is not None and recipe.mode == "joint":
        from .residuals import residual_rows
        from .variance import robust_family_chi2
        chi2 = robust_family_chi2(meas, res, residual_rows(meas, est, click_rows), red, recipe, chi2)
    return family_noise(chi2, red, recipe_sigmas(meas))


@dataclass
class _ClickState:
    """What the solve currently believes about the clicks."""

    labels: dict                 # (object index, frame) -> permutation (relative to the file's labels)
    flagged: np.ndarray          # rows of meas.clicks flagged by the outlier test
    residual: dict               # row -> whitened residual (sigmas) when flagged

    def used_rows(self, meas, frames, action):
        rows = np.flatnonzero(np.isin(meas.clicks.frame, frames))
        if action == "dropped":
            rows = rows[~np.isin(rows, self.flagged)]
        return rows

    def row_sigma(self, rows, action, factor):
        if action != "downweighted" or len(self.flagged) == 0:
            return None
        return np.where(np.isin(rows, self.flagged), factor, 1.0)


def _reusable(old, scene, meas, recipe, init, scales) -> dict:
    """Fragments of an earlier solve's final graph that this build would make again unchanged: the
    tag-corner families and the markers' squares, when the recipe, the rig frames, the markers in use,
    those measurements and their sigma scales are all the same."""
    if not isinstance(old, SolveResult) or old.bundle is None or old.measurements is None or old.initialization is None:
        return {}
    from .graph.build import spec_digest
    if repr(old.recipe.settings_only()) != repr(recipe.settings_only()) or old.bundle.spec_digest != spec_digest(scene):
        return {}
    if sorted(old.initialization.world_T_marker) != sorted(init.world_T_marker):
        return {}
    ob = old.bundle
    frags = {f.family: f for f in ob.fragments}

    def same(a, b, fields):
        return all(np.array_equal(getattr(a, x), getattr(b, x)) for x in fields)

    out = {}
    if ob.sigma_scales.get("markers", 1.0) == 1.0 and "markers" in frags:
        out["markers"] = frags["markers"]
    for fam, a, b, extra in (("static_corners", old.measurements.static, meas.static, ("cam", "target")),
                             ("rig_corners", old.measurements.rig, meas.rig, ("frame", "view"))):
        if (fam in frags and ob.sigma_scales.get(fam, 1.0) == scales.get(fam, 1.0)
                and same(a, b, extra + ("tag", "corner", "uv", "sqrt_info"))
                and (fam != "rig_corners" or np.array_equal(old.estimate.rig_frames, init.estimate.rig_frames))):
            out[fam] = frags[fam]
    return out


def _joint(scene, meas0, recipe, init, tm, scales0=None, flagged0=None, reuse_from=None):
    """Joint LM, then until nothing changes: re-read symmetric click sets, test every click,
    re-estimate each family's noise; rebuild only what changed and re-solve from where it is.
    A warm start's sigma scales ``scales0`` (else 1) and the click rows ``flagged0`` (a warm start's
    flags and the clicks the objects' seeds set aside; else none) are where this fixed-point iteration
    starts."""
    from .graph.build import clicks_fragment
    from .robust import apply_permutations, best_permutations, click_outliers, compose

    n_kp = {i: len(o.keypoints) for i, o in enumerate(scene.spec.objects.values())}
    frames = init.estimate.rig_frames
    out = recipe.outliers
    flagged0 = np.zeros(0, int) if flagged0 is None or not out.enabled else np.asarray(flagged0, int)
    state = _ClickState(dict(init.relabels), flagged0[np.isin(meas0.clicks.frame[flagged0], frames)], {})
    n_flag0 = len(state.flagged)
    meas = replace(meas0, clicks=apply_permutations(meas0.clicks, state.labels))
    t0 = time.perf_counter()
    check_cheirality(scene, meas, init.estimate)
    scales = {f: float((scales0 or {}).get(f, 1.0)) for f in FAMILIES}
    reuse = _reusable(reuse_from, scene, meas, recipe, init, scales)
    bundle = build_graph(scene, meas, recipe, init.estimate, init.world_T_marker, sigma_scales=scales, reuse=reuse)
    used = state.used_rows(meas, frames, out.action if out.enabled else "none")
    rs = state.row_sigma(used, out.action, out.downweight)
    if len(state.flagged):
        bundle.builders["clicks"] = lambda sc: clicks_fragment(scene, meas, recipe, frames, used, sc, rs)
        bundle = bundle.with_sigma_scales(scales, force=("clicks",))
    tm["build"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    bundle.values = align_objects(scene, meas, recipe, bundle.values, used, rs, scales["clicks"])
    tm["align"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    values, it, e0, e1, status = optimize(bundle, recipe, scene, warm=scales0 is not None or len(state.flagged) > 0)
    tm["optimize"] = time.perf_counter() - t0
    markers = sorted(init.world_T_marker)
    est = extract_estimate(scene, values, init.estimate, markers)
    rounds, unsettled = 1, False
    seen, frozen = [tuple(state.flagged)], False          # the flagged sets the fits have had
    for _ in range(MAX_ROUNDS - 1):
        changed_clicks = False
        rows_all = np.flatnonzero(np.isin(meas.clicks.frame, frames))
        if recipe.symmetry.resolve:
            new = best_permutations(scene, est, meas.clicks, rows_all, scales["clicks"])
            if new:
                state.labels = compose(state.labels, new, n_kp)
                meas = replace(meas0, clicks=apply_permutations(meas0.clicks, state.labels))
                changed_clicks = True
        if out.enabled and len(rows_all) and not frozen:
            was = np.isin(rows_all, state.flagged)          # the fit that gave est left these out / downweighted
            w = np.where(was, 0.0 if out.action == "dropped" else out.downweight ** -2, 1.0)
            flag, e, _ = click_outliers(scene, est, meas.clicks, rows_all, out.confidence, weight=w,
                                        objects_free=recipe.free.objects)
            flagged = rows_all[flag]
            # an object its unflagged clicks do not pose has an undetermined pose without its flagged ones,
            # which is no evidence for them: they stay flagged, and it is not solved (_undetermined). Else
            # such a fit took back a barely posed object's gross click, the next fit leaned on it, and
            # where the test's cycle was cut depended on the start (warm and cold disagreed)
            unposed = _unposed(scene, meas.clicks, np.setdiff1d(rows_all, state.flagged), est.world_T_object)
            if unposed:
                flagged = np.union1d(flagged, state.flagged[np.isin(meas.clicks.obj[state.flagged], unposed)])
            if not np.array_equal(flagged, state.flagged):
                if tuple(flagged) in seen:
                    # a cycle (a click at the test's threshold flagged while in the fit, passed while out):
                    # only the clicks flagged in every state of it stay flagged (a gross error is flagged in
                    # and out alike), whichever state the iteration started from
                    cyc = seen[seen.index(tuple(flagged)):]
                    for c in cyc:
                        flagged = flagged[np.isin(flagged, np.asarray(c, int))]
                    frozen = True
                state.flagged = flagged
                changed_clicks = True
                seen.append(tuple(flagged))
            e_of = dict(zip(rows_all.tolist(), e.tolist()))
            state.residual = {int(r): float(np.sqrt(e_of[int(r)])) for r in state.flagged if int(r) in e_of}
        used = state.used_rows(meas, frames, out.action if out.enabled else "none")
        noise = _noise_of(scene, meas, est, np.setdiff1d(used, state.flagged), recipe)
        moved = {}
        if recipe.noise.estimate:
            moved = {f: noise[f].used_scale for f in FAMILIES
                     if abs(noise[f].used_scale / scales[f] - 1) >= NOISE_SETTLED}
        if not changed_clicks and not moved:
            break
        t0 = time.perf_counter()
        scales = {**scales, **moved}
        rs = state.row_sigma(used, out.action, out.downweight)
        bundle.builders["clicks"] = (lambda m, u, r: lambda sc: clicks_fragment(scene, m, recipe, frames, u, sc, r))(
            meas, used, rs)
        bundle = bundle.with_sigma_scales(scales, force=("clicks",) if changed_clicks else ())
        tm["build"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        bundle.values = align_objects(scene, meas, recipe, values, used, rs, scales["clicks"]) if changed_clicks \
            else values
        tm["align"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        values, it2, _, e1, status = optimize(bundle, recipe, scene, warm=True)
        tm["optimize"] += time.perf_counter() - t0
        it += it2
        rounds += 1
        est = extract_estimate(scene, values, init.estimate, markers)
    else:
        unsettled = rounds > 1      # the last fit's clicks and noise were not read again
    used = state.used_rows(meas, frames, out.action if out.enabled else "none")
    noise = _noise_of(scene, meas, est, np.setdiff1d(used, state.flagged), recipe)
    reason = (f"Levenberg-Marquardt, {it} iterations, error {e0:.6g} -> {e1:.6g}" if rounds == 1 else
              f"Levenberg-Marquardt, {it} iterations in {rounds} rounds, first error {e0:.6g}, final error "
              f"{e1:.6g} (not comparable: the final graph has the estimated sigmas and the flagged clicks "
              f"{'down-weighted' if out.enabled and out.action == 'downweighted' else 'out'})")
    if unsettled:
        reason += (f"; the click tests and noise estimates had not settled after {MAX_ROUNDS} rounds (the last "
                   f"fit's clicks were not tested again)")
    return est, values, bundle, status, reason, it, e0, e1, noise, scales, state, meas, used, sorted(reuse), n_flag0


def _unposed(scene, ck, kept, placed) -> list[int]:
    """The placed objects (names) whose click rows ``kept`` do not pose them by the placement rule
    (initialize.can_place): their indices."""
    out = []
    for oi, (name, obj) in enumerate(scene.spec.objects.items()):
        if name not in placed:
            continue
        r = kept[ck.obj[kept] == oi]
        if not can_place(obj, ck.frame[r], ck.view[r], ck.keypoint[r]):
            out.append(oi)
    return out


def _undetermined(scene, meas, est, flagged) -> dict[str, str]:
    """Objects whose clicks that passed the outlier test do not pose them (:func:`_unposed`): object ->
    why. E.g. every click at one pixel: the test flags them all, and the pose left is the seed's."""
    ck = meas.clicks
    used = np.flatnonzero(np.isin(ck.frame, est.rig_frames))
    kept = np.setdiff1d(used, flagged)
    out = {}
    names = list(scene.spec.objects)
    for oi in _unposed(scene, ck, kept, est.world_T_object):
        n_kept, n_all = int(np.sum(ck.obj[kept] == oi)), int(np.sum(ck.obj[used] == oi))
        lines = sorted(int(x) for x in ck.line[np.setdiff1d(used[ck.obj[used] == oi], kept)])
        at = "" if not lines else (f" (annotations.jsonl line{'s' if len(lines) > 1 else ''} "
                                   + ", ".join(map(str, lines[:5])) + (", ..." if len(lines) > 5 else "") + ")")
        out[names[oi]] = (f"{n_all - n_kept} of its {n_all} clicks in solved frames were flagged by the outlier "
                          f"test{at}, and the {n_kept} left do not pose it "
                          f"({placement_rule(scene.spec.objects[names[oi]])}): check its clicks")
    return out


def _ignored(scene, meas, left_out, unplaced, n_flagged_unplaced: int = 0) -> dict:
    """The measurements' counts of what could not be used, with the clicks in frames the solve left out and
    those of objects not solved but for the ``n_flagged_unplaced`` of theirs in the result's flags (every
    click is used, flagged, or counted here)."""
    out = dict(meas.ignored)
    a = scene.annotations
    waiting = np.isin(a.object, list(unplaced))
    n = int(np.sum(np.isin(meas.clicks.frame, [d["frame"] for d in left_out])))
    if n:
        out["clicks in frames the solve left out (flags.json frames)"] = n
    n = int(np.sum(waiting & np.isin(a.frame, scene.rig.frame_numbers))) - n_flagged_unplaced
    if n:
        out["clicks of objects not solved (objects_not_solved)"] = n
    return out


LEFT_TO_KERNEL_LISTED = 20      # the summary's left_to_kernel lists this many rig detections at most


def _left_to_kernel(meas, est, click_rows, raw: dict, recipe: GraphRecipe, scales: dict) -> dict:
    """Per family whose robust kernel keeps gross measurements out (variance.kernel_read), how many of its
    measurements the solution leaves over variance.GROSS_SIGMAS of the sigma solved with (their weight
    under Cauchy 4 is below 0.2; e.g. a misread tag id's corners): {family: {"count", "of"}}, families
    with none left out; the rig corners' also list the detections with most such corners, up to
    LEFT_TO_KERNEL_LISTED ("detections": [{"frame", "view", "tag", "corners"}])."""
    from .residuals import residual_rows, row_sigmas
    from .variance import GROSS_SIGMAS, kernel_read
    if recipe.mode != "joint":
        return {}
    rows, sig = residual_rows(meas, est, click_rows), row_sigmas(meas)
    out = {}
    for f in kernel_read(recipe):
        n = np.linalg.norm(raw[f], axis=1) / (sig[f][rows[f]] * scales.get(f, 1.0))
        far = np.isfinite(n) & (n > GROSS_SIGMAS)
        if not far.any():
            continue
        out[f] = {"count": int(far.sum()), "of": int(np.sum(np.isfinite(n)))}
        if f == "rig_corners":
            rc, r = meas.rig, rows[f][far]
            det, cnt = np.unique(np.stack([rc.frame[r], rc.view[r], rc.tag[r]], 1), axis=0, return_counts=True)
            top = np.lexsort((det[:, 0], -cnt))[:LEFT_TO_KERNEL_LISTED]
            out[f]["detections"] = [{"frame": int(det[i, 0]), "view": VIEW_NAMES[int(det[i, 1])], "tag": int(det[i, 2]),
                                     "corners": int(cnt[i])} for i in top]
    return out


def _flags(scene, meas, est, state: _ClickState, recipe, left_out) -> Flags:
    from .residuals import residuals as raw_residuals
    ck = meas.clicks
    names = list(scene.spec.objects)
    clicks = []
    if len(state.flagged):
        raw = raw_residuals(scene, meas, est, state.flagged)["clicks"]
        for r, d in zip(state.flagged, raw):
            clicks.append({"line": int(ck.line[r]), "object": names[ck.obj[r]], "frame": int(ck.frame[r]),
                           "view": ("left", "right")[ck.view[r]], "keypoint": int(scene.annotations.keypoint[ck.row[r]]),
                           "residual_px": round(float(np.linalg.norm(d)), 3), "action": recipe.outliers.action,
                           "residual_sigmas": round(state.residual.get(int(r), float("nan")), 2)})
    relabels = [{"object": names[o], "frame": int(f), "permutation": [int(x) for x in p]}
                for (o, f), p in sorted(state.labels.items())]
    return Flags(clicks=clicks, relabels=relabels,
                 frames=[{"frame": d["frame"], "reason": d["reason"]} for d in left_out])


def _start_state(start: SceneEstimate | None, recipe: GraphRecipe, scene: Scene, meas: Measurements,
                 init: Initialization):
    """A warm start's sigma scales (if the recipe estimates them; else None) and the rows of meas.clicks
    where the click outlier test starts flagged: those its summary flagged (matched by object, frame, view
    and keypoint as the file labels them; not those of an object it left unsolved, whose flags judged a pose
    its clicks did not determine) and those the objects' seeds set aside (init.set_aside)."""
    aside = np.flatnonzero(np.isin(meas.clicks.row, init.set_aside))
    if start is None:
        return None, aside
    summ = start.extra.get("summary", {})
    got = summ.get("sigma_scales") or {}
    scales = {f: float(got[f]) for f in FAMILIES
              if isinstance(got.get(f), (int, float)) and 0 < got[f] < np.inf} if recipe.noise.estimate else {}
    flagged = {(d.get("object"), d.get("frame"), d.get("view"), d.get("keypoint"))
               for d in summ.get("flagged_clicks") or [] if isinstance(d, dict) and not d.get("object_not_solved")
               and isinstance(d.get("object"), str) and isinstance(d.get("view"), str)
               and all(isinstance(d.get(k), int) and not isinstance(d.get(k), bool) for k in ("frame", "keypoint"))}
    ann, ck = scene.annotations, meas.clicks
    rows = [r for r in range(len(ck)) if (str(ann.object[ck.row[r]]), int(ck.frame[r]), ("left", "right")[ck.view[r]],
                                          int(ann.keypoint[ck.row[r]])) in flagged] if flagged else []
    return scales or {}, np.union1d(np.array(rows, int), aside)


def holds_a_family(recipe: GraphRecipe) -> bool:
    """Whether the recipe holds a variable family at its sequential-pipeline value (a ``free.*`` false)."""
    from .recipe import held_families
    return bool(held_families(recipe))


def solve(scene: Scene, recipe: GraphRecipe | str = "default",
          start: SolveResult | SceneEstimate | None = None) -> SolveResult:
    """Solve a scene with a recipe (name, path or GraphRecipe). See module docstring.

    ``start``: a warm start, e.g. the previous solve of this scene before the annotator's latest clicks
    (a SolveResult, or a SceneEstimate such as ``load_solution``'s). Its poses seed LM wherever it has
    them, so only new rig frames are posed by PnP and only new objects triangulated; what is solved, the
    outlier test and the noise estimation are the same as without it, and so is the optimum LM reaches
    from a good seed. Ignored by the sequential recipe (the paper's pipeline is the answer there) and by
    a recipe that holds a family (``free.* = false``): a held family keeps its sequential-pipeline value,
    which a warm start's values would replace.

    Which rig frames are solved is decided at the optimum: a frame PnP left out against the markers as
    the static cameras triangulated them, but that the optimised markers pose consistently, is posed
    and the scene solved again from the result (summary ``frames_reposed``; markers seeded 13-38 mm off
    left out 8 or 20 of 80 frames that a warm re-solve then took in)."""
    from .scene import as_estimate, as_scene
    scene = as_scene(scene, "solve")
    if start is not None and not isinstance(start, SolveResult):
        start = as_estimate(start, "solve: start")
    recipe = load_recipe(recipe) if not isinstance(recipe, GraphRecipe) else checked_recipe(recipe)
    if holds_a_family(recipe):
        start = None
    res = _solve_pass(scene, recipe, start)
    if recipe.mode == "sequential":
        return res
    first, reposed, tm, it, passes = res.summary, [], dict(res.timings), res.iterations, 1
    from .initialize import init_rig
    for _ in range(REPOSE_PASSES):
        est = res.estimate
        _, new, _ = init_rig(scene, res.measurements, est.marker_corners_world, skip=est.rig_frames)
        if not len(new):
            break
        try:
            nxt = _solve_pass(scene, recipe, res)
        except StereoObjBAError:
            break           # a re-pose pass that cannot be solved (say a new frame behind a camera): the last stands
        for k, v in nxt.timings.items():       # every pass's stage times and iterations
            tm[k] = tm.get(k, 0.0) + v
        it += nxt.iterations
        passes += 1
        # what the pass solved, not what init_rig predicted: its seeding judges the markers afresh
        gained = np.setdiff1d(nxt.estimate.rig_frames, est.rig_frames)
        if not len(gained):
            break
        res = nxt
        reposed += [int(f) for f in gained]
    if passes == 1:
        return res
    summary = {**res.summary, "iterations": it, "timings_s": {k: round(v, 4) for k, v in tm.items()},
               "warm_start": first["warm_start"],
               "reason": f"{res.summary['reason']}; the last of {passes} solves (the later ones with the frames "
                         f"the optimised markers pose), {it} iterations in all"}
    if reposed:
        summary["frames_reposed"] = sorted(reposed)
    return replace(res, estimate=replace(res.estimate, extra={**res.estimate.extra, "summary": summary}),
                   iterations=it, timings=tm, reason=summary["reason"])


REPOSE_PASSES = 2     # solves again after the first at most, each with the frames the last one's markers pose


def _solve_pass(scene: Scene, recipe: GraphRecipe, start) -> SolveResult:
    if recipe.mode == "sequential":
        start = None
    start_result = start if isinstance(start, SolveResult) else None
    if start_result is not None:
        start = start.estimate
    tm = {}
    t0 = time.perf_counter()
    from .graph.build import spec_digest
    same_spec = (start_result is not None and start_result.bundle is not None
                 and start_result.bundle.spec_digest == spec_digest(scene))
    meas = build_measurements(scene, recipe, start_result.measurements if same_spec else None)
    tm["measurements"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    init = sequential_pipeline(scene, meas, resolve_symmetry=recipe.symmetry.resolve, start=start)
    tm["initialize"] = time.perf_counter() - t0
    tm.update({f"initialize.{k}": v for k, v in init.timings.items()})
    left_out = sorted(meas.left_out + init.left_out, key=lambda d: d["frame"])
    if init.unplaced:            # objects not placeable yet: their clicks wait outside the graph
        names = list(scene.spec.objects)
        gone = [names.index(n) for n in init.unplaced]
        meas = replace(meas, clicks=meas.clicks.select(~np.isin(meas.clicks.obj, gone)))
        init = replace(init, relabels={k: v for k, v in init.relabels.items() if k[0] not in gone})

    scales0, flagged0 = _start_state(start, recipe, scene, meas, init)
    lost_flags = []              # flagged clicks of objects the outlier test left unposed (taken out)
    if recipe.mode == "sequential":
        est = init.estimate
        status, reason, it, e0, e1, bundle, values = "sequential", "the paper's pipeline, no joint optimisation", 0, \
            float("nan"), float("nan"), None, None
        noise, scales = _noise_of(scene, meas, est, None), {f: 1.0 for f in FAMILIES}
        from .robust import apply_permutations
        state = _ClickState(dict(init.relabels), np.zeros(0, int), {})
        meas = replace(meas, clicks=apply_permutations(meas.clicks, state.labels))
        used = np.flatnonzero(np.isin(meas.clicks.frame, est.rig_frames))
        reused, n_flag0 = [], 0
    else:
        pre = meas
        est, values, bundle, status, reason, it, e0, e1, noise, scales, state, meas, used, reused, n_flag0 = \
            _joint(scene, meas, recipe, init, tm, scales0, flagged0, reuse_from=start_result)
        lost = _undetermined(scene, meas, est, state.flagged)
        it_all, passes, taken = it, 1, []
        for _ in range(len(scene.spec.objects)):      # each pass takes at least one object out
            if not lost:
                break
            # the outlier test left too few of an object's clicks to pose it: solved again without it, its
            # clicks waiting as an unplaced object's; the clicks the test flagged stay in the result's flags
            # (as that pass read them), and its reason names their lines, so the annotator sees which to check
            names = list(scene.spec.objects)
            rows = state.flagged[np.isin(meas.clicks.obj[state.flagged], [names.index(n) for n in lost])]
            lost_flags += [{**d, "object_not_solved": True} for d in
                           _flags(scene, meas, est, replace(state, flagged=rows), recipe, []).clicks]
            taken += list(lost)
            gone = [names.index(n) for n in init.unplaced.keys() | lost.keys() if n in names]
            meas = replace(pre, clicks=pre.clicks.select(~np.isin(pre.clicks.obj, gone)))
            ie = init.estimate
            init = replace(init, estimate=replace(
                ie, world_T_object={n: T for n, T in ie.world_T_object.items() if n not in lost},
                phases={n: p for n, p in ie.phases.items() if n not in lost}),
                relabels={k: v for k, v in init.relabels.items() if k[0] not in gone},
                unplaced={**init.unplaced, **lost})
            scales0, flagged0 = _start_state(start, recipe, scene, meas, init)
            tm2 = {}
            est, values, bundle, status, reason, it, e0, e1, noise, scales, state, meas, used, reused, n_flag0 = \
                _joint(scene, meas, recipe, init, tm2, scales0, flagged0, reuse_from=start_result)
            for k, v in tm2.items():           # both passes' stage times
                tm[k] = tm.get(k, 0.0) + v
            it_all, passes = it_all + it, passes + 1
            lost = _undetermined(scene, meas, est, state.flagged)
        if passes > 1:
            reason = (f"{reason}; the last of {passes} solves ({', '.join(taken)} taken out), "
                      f"{it_all} iterations in all")
            it = it_all
    t0 = time.perf_counter()
    raw = residuals(scene, meas, est, np.setdiff1d(used, state.flagged))
    res = residual_summary(raw)
    gross = _left_to_kernel(meas, est, np.setdiff1d(used, state.flagged), raw, recipe, scales)
    labels = pose_labels(est, scene.spec.objects)
    tm["residuals"] = time.perf_counter() - t0
    flags = _flags(scene, meas, est, state, recipe, left_out)
    if lost_flags:
        flags = replace(flags, clicks=sorted(flags.clicks + lost_flags, key=lambda d: d["line"]))
    summary = {
        "recipe": recipe.name,
        "recipe_source": recipe_source(recipe),
        "recipe_settings": recipe_to_dict(recipe),
        "status": status,
        "reason": reason,
        "iterations": it,
        "initial_error": e0 if np.isfinite(e0) else None,
        "final_error": e1 if np.isfinite(e1) else None,
        "residuals": res,
        "noise": {f: n.as_dict() for f, n in noise.items()},
        "sigma_scales": scales,
        "flagged_clicks": flags.clicks,
        "relabels": flags.relabels,
        "frames_solved": int(len(est.rig_frames)),
        "objects_not_solved": {n: init.unplaced.get(n, "not placed") for n in scene.spec.objects
                               if n not in est.world_T_object},
        "frames_left_out": [{"frame": d["frame"], "reason": d["reason"]} for d in left_out],
        "unused_markers": {str(k): v for k, v in init.unused_markers.items()},
        "ignored": _ignored(scene, meas, left_out, init.unplaced, len(lost_flags)),
        **({"left_to_kernel": gross} if gross else {}),
        "timings_s": {k: round(v, 4) for k, v in tm.items()},
        "warm_start": None if init.warm is None else {
            "from": "solve" if start_result is not None else "estimate", **init.warm,
            "flagged_clicks": int(n_flag0),
            "fragments_reused": reused, "measurements_reused": bool(same_spec and meas.rig.uv is start_result.measurements.rig.uv)},
        "input_hash": input_hash(scene, recipe),
    }
    est = replace(est, extra={"summary": summary})
    return SolveResult(status, reason, recipe, est, labels, flags, it, e0, e1, res, tm, meas, init, bundle, values)
