"""Labeling error from the joint graph's marginal covariances.

Pose covariances are GTSAM's: body frame, tangent [rx, ry, rz, tx, ty, tz] of a
right perturbation, world_T_true = world_T_est * Exp(xi). A keypoint's world
covariance follows through d(world_T_object * p) / d xi = R [-[p]x, I].

How the numbers are kept honest (docs/covariance.md):
- static cameras: one averaged factor per corner (measurements.py);
- noise levels: each family's sigma is re-estimated from its residuals with
  exact leverages (the trace of each factor's hat matrix) and the covariance
  uses those estimates unless ``fixed_sigmas``;
- unobservable directions (e.g. rotation about a continuous-symmetry axis) are
  found in the data's marginal information of each object and reported, with
  the covariance of the observable rest (zero along them).

Example:
    >>> import stereobj_ba as sb
    >>> scene = sb.load_scene("data_samples/small")                       # doctest: +SKIP
    >>> report = sb.covariance(scene, sb.load_solution("data_samples/small/solution/solution.json"))  # doctest: +SKIP
    >>> report.objects["hammer"].keypoint_rmse_m                          # doctest: +SKIP
    0.00024
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from . import keys
from .clickgeom import click_cameras, click_world_points
from .errors import StereoObjBAError, UnderconstrainedError
from .frames import inv_T, kabsch, skew, tag_corners_local, transform_points
from .graph import build_graph
from .graph.build import Fragment, GraphBundle
from .initialize import project_ideal
from .measurements import Measurements, build_measurements
from .recipe import GraphRecipe, Kernel, load_recipe, solved_recipe
from .residuals import FAMILIES, residual_rows, residuals, whitened_chi2
from .robust import solved_clicks
from .scene import Scene, SceneEstimate
from .variance import FamilyNoise, family_noise, recipe_sigmas, robust_family_chi2

WEAK_PRIOR_SIGMA = 1.0        # rad / m on every object pose: keeps elimination defined (a weaker one makes
                              # the factorisation ill-conditioned next to the 1e-6 m rigid ties); invisible
                              # to the data, whose information is ~1e6 times larger, and subtracted again
BEST_MOVE_REL = 1e-6          # best_move_projector: a move along which the keypoints move less than this is none
UNOBSERVABLE_REL = 1e-9       # information eigenvalue / largest one below this = unobservable
RESCALE_TOL = 0.03            # re-linearise with the estimated sigmas if they moved by more than this
INFLATION_TOL = 0.01          # widen the estimated sigmas for their own uncertainty where it is more than this


@dataclass(frozen=True)
class ObjectCovariance:
    """One object's labeling error.

    pose: (6, 6) covariance of world_T_object (observable part; zero along unobservable).
    keypoints: (n_kp, 3, 3) world-frame covariances (m^2).
    unobservable: (k, 6) unit tangent directions the data cannot determine.
    click_share: fraction of the keypoint variance that remains if the cameras and markers
        were perfectly known (the clicks' own share); 1 - click_share comes from the camera side.
    expected_add_m: expected ADD (mean over mesh vertices of the expected displacement).
    expected_adds_m: expected ADD-S (each moved vertex's distance to the nearest vertex: evaluate's
        ADD-S, the BOP toolkit's; over the keypoints without a mesh); ``add_metric`` names the one BOP
        reports.
    symmetric: the object has a symmetry (discrete or continuous).
    """

    name: str
    pose: np.ndarray
    keypoints: np.ndarray
    unobservable: np.ndarray
    click_share: float
    expected_add_m: float | None = None
    expected_adds_m: float | None = None
    symmetric: bool = False

    @property
    def add_metric(self) -> str:
        """"adds" for a symmetric object, "add" otherwise: the one the BOP convention (and evaluate) reports."""
        return "adds" if self.symmetric else "add"

    @property
    def expected_add_bop_m(self) -> float | None:
        """The expected ADD, or ADD-S for a symmetric object (evaluate's ``add_metric``)."""
        return self.expected_adds_m if self.symmetric else self.expected_add_m

    @property
    def keypoint_rmse_m(self) -> float:
        """sqrt(mean_k trace(Sigma_k)): the expected keypoint RMSE."""
        return float(np.sqrt(np.mean(np.trace(self.keypoints, axis1=1, axis2=2))))

    @property
    def sigma_rotation_deg(self) -> np.ndarray:
        return np.degrees(np.sqrt(np.clip(np.diag(self.pose)[:3], 0, None)))

    @property
    def sigma_translation_mm(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.pose)[3:], 0, None)) * 1e3

    def worst_direction(self) -> tuple[np.ndarray, float]:
        """World direction (3,) in which the keypoints are least certain, and its 1-sigma (m)."""
        w, V = np.linalg.eigh(np.mean(self.keypoints, axis=0))
        v = V[:, -1] * (1 if V[np.argmax(np.abs(V[:, -1])), -1] > 0 else -1)
        return v, float(np.sqrt(max(w[-1], 0.0)))


@dataclass(frozen=True)
class FrameCovariance:
    """Camera-relative label uncertainty in one rig frame: object -> (6, 6) covariance of
    left_T_object and its expected keypoint RMSE (m) in the left camera."""

    frame: int
    left_T_object: dict[str, np.ndarray]
    keypoint_rmse_m: dict[str, float]


@dataclass(frozen=True)
class CovarianceReport:
    """What :func:`covariance` returns: per object its pose covariance and keypoint error, the static
    cameras' covariances, each measurement family's noise estimate, and how they were made (plain data;
    ``report_to_json`` writes solution/covariance.json from it)."""

    objects: dict[str, ObjectCovariance]
    static_cameras: dict[str, np.ndarray]                # camera -> (6, 6)
    noise: dict[str, FamilyNoise]                        # exact-leverage estimates
    sigma_scales: dict[str, float]                       # used for the covariance (x recipe sigma)
    fixed_sigmas: bool
    frames: list[FrameCovariance] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    monte_carlo: dict | None = None
    rig_translation_sigma_m: dict[int, float] = field(default_factory=dict)   # for plots (on request)
    bayes_tree: object = field(default=None, repr=False, compare=False)       # gtsam.GaussianBayesTree (library use)
    recipe: GraphRecipe | None = field(default=None, repr=False, compare=False)  # the one its graph was built with

    def __getstate__(self):
        """Pickled without ``bayes_tree`` (GTSAM's Bayes trees do not pickle); what needs it (suggest's
        information model, joint_marginal) recomputes the covariance or says so."""
        return {**self.__dict__, "bayes_tree": None}


# --------------------------------------------------------------------------- helpers
def keypoint_jacobian(world_T_object: np.ndarray, object_p: np.ndarray) -> np.ndarray:
    """(n, 3, 6) d world point / d xi for object points (n, 3) under a right perturbation."""
    R = world_T_object[:3, :3]
    J = np.zeros((len(object_p), 3, 6))
    J[:, :, :3] = -R @ skew(object_p)
    J[:, :, 3:] = R
    return J


def keypoint_covariances(world_T_object: np.ndarray, object_p: np.ndarray, pose_cov: np.ndarray) -> np.ndarray:
    J = keypoint_jacobian(world_T_object, object_p)
    return J @ pose_cov @ np.swapaxes(J, 1, 2)


def best_move_projector(object_p: np.ndarray, unobservable: np.ndarray) -> np.ndarray:
    """(6, 6) Q: a pose error xi less its best move along the unobservable tangent directions (rows), best
    in keypoint distance: Q = I - U^T (U M U^T)^+ U M with M = mean_k J_k^T J_k over the object points
    (independent of the pose). A body of revolution's error modulo its phase, as evaluate scores it (the
    twin nearest in keypoints); an orthogonal projection (I - U^T U) is that only when M U^T lies along
    U^T (keypoints balanced about the axis), and mixes radians with metres otherwise."""
    if len(unobservable) == 0:
        return np.eye(6)
    J = keypoint_jacobian(np.eye(4), object_p)
    M = np.einsum("kia,kib->ab", J, J) / len(J)
    U = np.asarray(unobservable, float)
    # a direction that (nearly) moves no keypoint, such as the phase of keypoints on the axis, has no best
    # move: its eigenvalue of U M U^T is cut below BEST_MOVE_REL of trace(M) (a pseudo-inverse of roundoff
    # gave |Q| = 16 for keypoints exactly on a tilted axis)
    w, V = np.linalg.eigh(U @ M @ U.T)
    keep = w > BEST_MOVE_REL * np.trace(M)
    inv = (V[:, keep] / w[keep]) @ V[:, keep].T
    return np.eye(6) - U.T @ inv @ U @ M


def adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of a pose in GTSAM's [rotation, translation] tangent order."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew(t) @ R
    return A


def symmetry_direction(obj) -> np.ndarray | None:
    """Unit tangent of a rotation about a continuous-symmetry axis (object frame), or None."""
    if obj.symmetry.type != "continuous":
        return None
    a, p = obj.symmetry.axis, obj.symmetry.point
    d = np.r_[a, np.cross(p, a)]
    return d / np.linalg.norm(d)


def _label(key, scene):
    return keys.key_label(key, scene.spec.static_cameras, list(scene.spec.objects))


def _wrap(e: RuntimeError, scene: Scene, candidates) -> UnderconstrainedError:
    k = keys.key_in_message(str(e), candidates)
    label = _label(k, scene) if k is not None else "a variable"
    return UnderconstrainedError(label, "the data does not determine it (GTSAM: indeterminant linear system); "
                                        "it needs more observations")


def observable_covariance(cov_with_prior: np.ndarray, prior_sigma: float, radius: float,
                          gauge: np.ndarray | None = None):
    """Split a 6x6 pose marginal (weak prior included) into the observable covariance and the
    unobservable directions.

    The data's marginal information is the inverse marginal minus the weak prior. ``gauge``: a unit
    tangent direction a prior of its own holds fixed (a continuous object's rotation about its axis,
    at ``rigid_m``): it is unobservable by definition, listed first, and the information is taken across
    it only (the inverse of the marginal's block across it: conditioning on it), so the prior's 1e12
    does not set the scale below. Across the gauge, the information's eigenvectors are taken in metric
    units (rotation times the object's radius vs translation), so "small" means the same for both;
    directions with eigenvalue below UNOBSERVABLE_REL of the largest are unobservable too. Returns
    (covariance: the inverse of the information across every unobservable direction, zero along them;
    (k, 6) unit tangent directions).
    """
    cov_with_prior = (cov_with_prior + cov_with_prior.T) / 2
    G = np.zeros((0, 6)) if gauge is None else np.asarray(gauge, float)[None] / np.linalg.norm(gauge)
    B = _complement(G) if len(G) else np.eye(6)                   # (6, 6 - len(G)): across the gauge
    info = np.linalg.inv(B.T @ cov_with_prior @ B) - np.eye(B.shape[1]) / prior_sigma**2
    info = (info + info.T) / 2
    M2 = np.diag([radius**2] * 3 + [1.0] * 3)                     # |xi|^2 in metric units: xi^T M2 xi
    import scipy.linalg                # here: importing it cost every solve 0.24 s (solve imports this module)
    w, Y = scipy.linalg.eigh(info, B.T @ M2 @ B)                  # eigenvectors in metric units
    bad = w < UNOBSERVABLE_REL * max(w[-1], 1e-300)
    dirs = (B @ Y[:, bad]).T
    dirs = np.vstack([G, dirs / np.linalg.norm(dirs, axis=1, keepdims=True)]) if bad.any() else G
    if not len(dirs):                                             # (then B is the identity)
        return np.linalg.inv(info), dirs
    C = B.T @ _complement(dirs)                                   # across them, in B's coordinates
    cov = B @ C @ np.linalg.inv(C.T @ info @ C) @ C.T @ B.T if C.shape[1] else np.zeros((6, 6))
    return (cov + cov.T) / 2, dirs


def _complement(dirs: np.ndarray) -> np.ndarray:
    """(6, 6 - k) orthonormal basis of the tangent directions orthogonal to the k rows of ``dirs``."""
    U, _, _ = np.linalg.svd(np.asarray(dirs, float).T, full_matrices=True)
    return U[:, len(dirs):]


# --------------------------------------------------------------------------- the graph at a solution
def marker_squares(scene: Scene, sol: SceneEstimate) -> dict[int, np.ndarray]:
    """world_T_marker of each solved marker: its square fitted to the solution's corners, whose corners
    the covariance graph is linearised at (within ~1e-7 m of the solution's own)."""
    return {t: kabsch(tag_corners_local(scene.spec.markers[t]), c) for t, c in sol.marker_corners_world.items()}


def _graph_at(scene: Scene, meas: Measurements, recipe: GraphRecipe, sol: SceneEstimate, scales: dict,
              click_rows=None) -> GraphBundle:
    squares = marker_squares(scene, sol)
    bundle = build_graph(scene, meas, recipe, sol, squares, click_rows=click_rows, sigma_scales=scales)
    weak = gtsam.noiseModel.Isotropic.Sigma(6, WEAK_PRIOR_SIGMA)
    g = gtsam.NonlinearFactorGraph()
    for oi in range(len(scene.spec.objects)):
        if bundle.values.exists(keys.O(oi)):
            g.add(gtsam.PriorFactorPose3(keys.O(oi), bundle.values.atPose3(keys.O(oi)), weak))
    # a fragment of its own, so a bundle rebuilt from its fragments (solve.optimize's relaxed phase,
    # with_sigma_scales) keeps the priors
    return bundle.with_fragments(bundle.fragments + [Fragment("weak_priors", g, np.full(g.size(), -1))])


def _root_keys(scene: Scene, values: gtsam.Values) -> list[int]:
    root = [keys.C(i) for i in range(len(scene.spec.static_cameras)) if values.exists(keys.C(i))]
    root += [k for k in values.keys() if chr(gtsam.Symbol(k).chr()) == keys.MARKER_PT]
    root += [keys.O(i) for i in range(len(scene.spec.objects)) if values.exists(keys.O(i))]
    return root


def _eliminate(bundle: GraphBundle, scene: Scene, root: list[int]):
    from .graph.build import _ELIMINATION_RANK
    rs = set(root)
    rest = sorted((k for k in bundle.values.keys() if k not in rs),
                  key=lambda k: (_ELIMINATION_RANK.get(chr(gtsam.Symbol(k).chr()), 5), k))
    order = gtsam.Ordering()
    for k in rest + root:
        order.push_back(k)
    gfg = bundle.graph.linearize(bundle.values)
    try:
        return gfg, gfg.eliminateMultifrontal(order)
    except RuntimeError as e:
        first = e
    # Cholesky of the normal equations can lose a determined but badly scaled variable (keypoints tied to a
    # pose at 1e-6 m beside a handful of clicks: a pivot cancels to <= 0); QR on the whitened Jacobian does not
    # square the condition number. It does not detect rank either, so its factor is checked (_qr_determined).
    try:
        bt = gfg.eliminateMultifrontal(order, gtsam.EliminateQR)
    except RuntimeError:
        bt = None
    if bt is None or not _qr_determined(bt):
        raise _wrap(first, scene, list(bundle.values.keys())) from None
    return gfg, bt


QR_RANK_TOL = 1e-11  # a pivot of the square-root factor below this times the largest: not determined (a rank
#                      deficiency leaves ~1e-16 of it; the weak 1 m / 1 rad priors beside 1e-6 m rigid ties ~1e-6)


def _qr_determined(bt) -> bool:
    """Whether every pivot of a Bayes tree's R factors is finite and above QR_RANK_TOL of the largest."""
    diag, todo = [], list(bt.roots())
    while todo:
        c = todo.pop()
        diag.append(np.abs(np.diag(np.asarray(c.conditional().R()))))
        todo += [c[i] for i in range(c.nrChildren())]
    d = np.concatenate(diag) if diag else np.zeros(0)
    return bool(len(d) and np.all(np.isfinite(d)) and d.min() > QR_RANK_TOL * d.max())


def joint_marginal(report: CovarianceReport, ks: list[int]) -> np.ndarray:
    """Joint marginal covariance of graph keys (e.g. [keys.X(f), keys.O(i)]) from a report's Bayes tree."""
    if report.bayes_tree is None:
        raise StereoObjBAError("this covariance report has no Bayes tree (it was pickled): compute it again "
                               "with covariance(scene, estimate) where it is needed")
    return _joint(report.bayes_tree, ks, [_dims(k) for k in ks])


def _joint(bt, ks: list[int], dims: list[int]) -> np.ndarray:
    try:
        jm = bt.jointMarginalCovariance(gtsam.KeyVector(ks))
    except RuntimeError:
        # GTSAM's shortcut for a clique far from the root can call a well-determined variable
        # indeterminate (the 1e-6 m rigid ties); with a root variable beside it, it takes the other path
        extra = [k for k in _root_of(bt) if k not in ks][:1] if hasattr(bt, "roots") else []   # not iSAM2's
        if not extra:
            raise
        return _joint(bt, list(ks) + extra, list(dims) + [_dims(extra[0])])[:sum(dims), :sum(dims)]
    n = sum(dims)
    out = np.zeros((n, n))
    off = np.cumsum([0] + dims)
    for i, a in enumerate(ks):
        for j, b in enumerate(ks):
            if j >= i:
                blk = np.asarray(jm.at(a, b))
                out[off[i]:off[i + 1], off[j]:off[j + 1]] = blk
                out[off[j]:off[j + 1], off[i]:off[i + 1]] = blk.T
    return out


def _root_of(bt) -> list[int]:
    """The keys of a Bayes tree's root clique(s) (a root has no separator: all are frontal)."""
    return [int(k) for r in bt.roots() for k in r.conditional().keys()]


def _dims(k: int) -> int:
    return 6 if chr(gtsam.Symbol(k).chr()) in (keys.STATIC, keys.RIG, keys.MARKER, keys.OBJECT, keys.PHASED) else 3


# --------------------------------------------------------------------------- leverages -> variance components
def _leverages(scene: Scene, bundle: GraphBundle, gfg, bt, root: list[int], root_cov: np.ndarray) -> dict:
    """Sum of hat-matrix diagonals per family: static corners exact from the root's covariance (their
    variables are all in it); clicks exact from the joint covariance of each clicked frame's pose and the
    keypoint variables its clicks see (a click measures the keypoint relative to the frame: the keypoint's
    own marginal alone, which carries the frame's uncertainty too, over-counted it, by 9 % on a
    paperlike scene and up to 2.2 more than the 30 clicks of a sparse one); rig corners the rest of the
    unknowns."""
    pos, off = {}, 0
    for k in root:
        pos[k] = (off, off + _dims(k))
        off += _dims(k)
    lev = {f: 0.0 for f in FAMILIES}
    by_frame: dict[int, list] = {}
    for frag in bundle.fragments:
        if frag.family not in ("static_corners", "clicks"):
            continue
        start = bundle.offsets[frag.family]
        for i in range(frag.graph.size()):
            if frag.rows[i] < 0:
                continue
            f = gfg.at(start + i)
            if frag.family == "clicks":                    # (rig frame, keypoint point)
                by_frame.setdefault(int(f.keys()[0]), []).append(f)
                continue
            A, _ = f.jacobian()
            cols, blocks = [], []
            c0 = 0
            for k in f.keys():
                d = _dims(k)
                if k in pos:
                    cols.append((c0, c0 + d))
                    blocks.append(pos[k])
                c0 += d
            if not cols:
                continue
            Ac = np.concatenate([A[:, a:b] for a, b in cols], 1)
            idx = np.concatenate([np.arange(a, b) for a, b in blocks])
            lev["static_corners"] += float(np.trace(Ac @ root_cov[np.ix_(idx, idx)] @ Ac.T))
    for x, factors in by_frame.items():
        ks = [x] + sorted({int(f.keys()[1]) for f in factors})
        dims = [_dims(k) for k in ks]
        try:
            J = _joint(bt, ks, dims)
        except RuntimeError as e:       # with every root variable beside them too: say which, in one line
            raise _wrap(e, scene, ks) from None
        at = dict(zip(ks, np.cumsum([0] + dims)[:-1].tolist()))
        for f in factors:
            A, _ = f.jacobian()
            i = np.r_[at[x]:at[x] + 6, at[int(f.keys()[1])]:at[int(f.keys()[1])] + 3]
            lev["clicks"] += float(np.trace(A @ J[np.ix_(i, i)] @ A.T))
    return lev


# --------------------------------------------------------------------------- click share
def _clicks_only_covariance(scene: Scene, meas: Measurements, sol: SceneEstimate, oi: int, scale: float,
                            rows: np.ndarray, kernel: Kernel | None = None) -> np.ndarray:
    """Information of one object's pose from its clicks alone, with cameras taken as exact: each click
    weighted as the graph's linearisation weights it (its robust kernel at the solution's residual), and
    a continuous object's per-frame phase integrated out frame by frame (the graph leaves it free)."""
    from .graph.build import PHASE_PRIOR_SIGMA, row_sqrt_weights
    ck = meas.clicks
    name, obj = list(scene.spec.objects.items())[oi]
    r = rows[(ck.obj[rows] == oi) & np.isin(ck.frame[rows], sol.rig_frames)]
    if len(r) == 0:
        return np.zeros((6, 6))
    T = sol.world_T_object[name]
    cTw, K, _ = click_cameras(scene, sol, ck, r)
    pw = click_world_points(scene, sol, ck, r)            # carries a continuous object's per-frame phase
    q = transform_points(inv_T(T), pw[:, None, :])[:, 0]  # = T^-1 * world point, the click in T's frame
    pc = np.einsum("nij,nj->ni", cTw[:, :3, :3], pw) + cTw[:, :3, 3]
    uv, Juv = project_ideal(pc, K)
    S = ck.sqrt_info[r] / scale
    J = S @ Juv @ cTw[:, :3, :3] @ keypoint_jacobian(T, q)                              # (n, 2, 6)
    J = J * row_sqrt_weights(kernel, S, uv - ck.uv[r])[:, None, None]
    if obj.symmetry.type != "continuous":
        return np.einsum("nki,nkj->ij", J, J)
    tw = obj.symmetry_twist                 # a frame's phase moves its pose along it (they commute)
    H = np.zeros((6, 6))
    for f in np.unique(ck.frame[r]):
        Jf = J[ck.frame[r] == f]
        Hf = np.einsum("nki,nkj->ij", Jf, Jf)
        h = Hf @ tw
        H += Hf - np.outer(h, h) / (tw @ h + 1.0 / PHASE_PRIOR_SIGMA**2)
    return (H + H.T) / 2


# --------------------------------------------------------------------------- the report
def is_sequential(solution: SceneEstimate) -> bool:
    """Whether the solution was made by a sequential recipe (the paper's pipeline, no joint optimisation)."""
    return (solution.extra.get("summary") or {}).get("status") == "sequential"


def require_joint(solution: SceneEstimate, use: str = "its labeling error",
                  instead: str = "solve with the default recipe for an error you can trust",
                  sequential_recipe: bool = False) -> None:
    """Refuse to use the joint graph's covariance for a sequential solution: it would understate its error."""
    if is_sequential(solution) or sequential_recipe:
        name = (solution.extra.get("summary") or {}).get("recipe", "sequential")
        raise StereoObjBAError(f"the solution was made by the sequential recipe {name!r} (the paper's step-by-step "
                               f"pipeline, no joint optimisation): the joint graph's covariance is not {use} and "
                               f"would understate its error; {instead}")


def require_all_free(recipe: GraphRecipe) -> None:
    """Refuse a recipe that holds a family (free.* = false): the graph holds it exactly, so its covariance
    would give that family no error (0.000 mm) and understate everything that depends on it."""
    from .recipe import held_families
    held = held_families(recipe)
    if held:
        raise StereoObjBAError(f"the solution was solved with recipe {recipe.name!r}, which holds "
                               f"{', '.join(f'free.{k} = false' for k in held)} at the sequential pipeline's "
                               f"values: the graph gives what it holds no error and understates the rest; solve "
                               f"with a recipe that frees every family for an error you can trust")


def check_solution_fits(scene: Scene, solution: SceneEstimate) -> None:
    """A solution that does not belong to the scene (edited, or of another scene) is a one-line error."""
    def bad(what):
        raise StereoObjBAError(f"the solution does not fit scene {scene.root}: {what}; solve the scene again")
    for n in scene.spec.static_cameras:
        if n not in solution.world_T_static:
            bad(f"static_cameras: no pose for {n!r}")
    for n in solution.world_T_static:
        if n not in scene.spec.static_cameras:
            bad(f"static_cameras: {n!r} is not a static camera of scene.json")
    if not solution.marker_corners_world:
        bad("markers: none")
    for t in solution.marker_corners_world:
        if t not in scene.spec.markers:
            bad(f"markers: tag {t} is not a marker of scene.json")
    summary = solution.extra.get("summary") or {}
    if "unused_markers" in summary:       # a marker the solve used but the file lacks (an edit) would go unseen
        unused = {str(k) for k in summary["unused_markers"] or {}}
        seen = np.unique(scene.rig.tag[np.isin(scene.rig.frame, solution.rig_frames)])
        for t in seen:
            if int(t) in scene.spec.markers and int(t) not in solution.marker_corners_world and str(t) not in unused:
                bad(f"markers: no estimate for tag {int(t)}, which the solved rig frames see and the solve did not "
                    f"leave unused")
    if len(solution.rig_frames) == 0:
        bad("rig: no frame")
    extra = np.setdiff1d(solution.rig_frames, scene.rig.frame_numbers)
    if len(extra):
        bad(f"rig.world_T_left: frame {int(extra[0])} has no rig detections")
    for n in solution.world_T_object:
        if n not in scene.spec.objects:
            bad(f"objects: {n!r} is not an object of scene.json")
    ann = scene.annotations
    left_out = (solution.extra.get("summary") or {}).get("objects_not_solved") or {}
    for n in np.unique(ann.object[np.isin(ann.frame, solution.rig_frames)]):
        if n in scene.spec.objects and n not in solution.world_T_object and n not in left_out:
            bad(f"objects: no pose for {str(n)!r}, which has clicks in solved frames")


def covariance(scene: Scene, solution: SceneEstimate, recipe: GraphRecipe | str | None = None, *,
               fixed_sigmas: bool = False, frames=None, rig_sigmas: bool = False) -> CovarianceReport:
    """Marginal covariances of a solved scene (see module docstring).

    Args:
        recipe: the recipe the solution was made with (default: the one named in its summary).
        fixed_sigmas: keep the recipe's sigmas instead of the ones estimated from the residuals.
        frames: rig frames (iterable of ints, or "all") for camera-relative label covariances.
        rig_sigmas: also compute every rig frame's translation sigma (for plots).
    """
    from .scene import as_estimate, as_frames, as_scene
    scene, solution = as_scene(scene, "covariance"), as_estimate(solution, "covariance")
    frames = as_frames(frames, "covariance")
    tm = {}
    t0 = time.perf_counter()
    check_solution_fits(scene, solution)
    summary = solution.extra.get("summary", {})
    if recipe is None:
        recipe = solved_recipe(solution)
    elif not isinstance(recipe, GraphRecipe):
        recipe = load_recipe(recipe)
    require_joint(solution, sequential_recipe=recipe.mode == "sequential")
    require_all_free(recipe)
    # the clicks as the solve left them (relabels, dropped and downweighted clicks); the noise
    # estimate leaves every flagged click out, as the solve's does
    meas, click_rows, noise_rows = solved_clicks(scene, build_measurements(scene, recipe), solution,
                                                 recipe.outliers.downweight)
    solved_scales = {f: float(summary.get("sigma_scales", {}).get(f, 1.0)) for f in FAMILIES}
    res = residuals(scene, meas, solution, noise_rows)
    chi2 = whitened_chi2(scene, meas, solution, noise_rows, res=res)
    res_rows = residual_rows(meas, solution, noise_rows)
    scales = {f: 1.0 for f in FAMILIES} if fixed_sigmas else solved_scales
    tm["measurements"] = time.perf_counter() - t0

    def marginals(scales):
        t0 = time.perf_counter()
        bundle = _graph_at(scene, meas, recipe, solution, scales, click_rows)
        tm["build"] = tm.get("build", 0) + time.perf_counter() - t0
        t0 = time.perf_counter()
        root = _root_keys(scene, bundle.values)
        gfg, bt = _eliminate(bundle, scene, root)
        dims = [_dims(k) for k in root]
        try:
            root_cov = _joint(bt, root, dims)
        except RuntimeError as e:
            raise _wrap(e, scene, root) from None
        tm["marginals"] = tm.get("marginals", 0) + time.perf_counter() - t0
        objects, n_unobs = _objects(scene, meas, solution, bundle, root, dims, root_cov, scales, click_rows,
                                    recipe.robust["clicks"])
        return bundle, root, gfg, bt, dims, root_cov, objects, n_unobs

    for attempt in range(3):
        bundle, root, gfg, bt, dims, root_cov, objects, n_unobs = marginals(scales)
        lev = _leverages(scene, bundle, gfg, bt, root, root_cov)
        n_free = 6 * (len(solution.world_T_static) + len(solution.rig_frames) + len(solution.marker_corners_world)
                      + len(objects)) - n_unobs + sum(len(p) for p in solution.phases.values())
        red = {"static_corners": chi2["static_corners"][1] - lev["static_corners"],
               "clicks": chi2["clicks"][1] - lev["clicks"]}
        red["rig_corners"] = chi2["rig_corners"][1] - (n_free - lev["static_corners"] - lev["clicks"])
        # a family its kernel keeps clean reads its sigma robustly, as the solve does
        noise = family_noise(robust_family_chi2(meas, res, res_rows, red, recipe, chi2), red, recipe_sigmas(meas))
        if fixed_sigmas:
            break
        want = {f: noise[f].used_scale for f in FAMILIES}
        if all(abs(want[f] / scales[f] - 1) <= RESCALE_TOL for f in FAMILIES) or attempt == 2:
            break                          # (the report's scales are the ones its graph was built with)
        scales = want
    # an estimated sigma is itself uncertain: from r redundant measurements the pose error is Student-t with
    # r dof, whose covariance is r / (r - 2) times the Gaussian one with the estimate plugged in
    # (variance.estimate_inflation); it matters where a family has few (a scene clicked in one frame)
    t = {f: 1.0 if fixed_sigmas else noise[f].estimate_inflation for f in FAMILIES}
    if any(t[f] > 1 + INFLATION_TOL for f in FAMILIES):
        scales = {f: scales[f] * t[f] for f in FAMILIES}
        bundle, root, gfg, bt, dims, root_cov, objects, n_unobs = marginals(scales)

    statics = {}
    off = np.cumsum([0] + dims)
    for i, n in enumerate(scene.spec.static_cameras):
        k = keys.C(i)
        if k in root:
            j = root.index(k)
            statics[n] = root_cov[off[j]:off[j + 1], off[j]:off[j + 1]]
    frame_covs = []
    if frames is not None:
        t0 = time.perf_counter()
        frame_covs = _frame_covariances(scene, solution, bt, objects, frames)
        tm["frames"] = time.perf_counter() - t0
    rig_sig = {}
    if rig_sigmas:
        t0 = time.perf_counter()
        for f in solution.rig_frames:
            try:
                C = np.asarray(bt.marginalCovariance(keys.X(int(f))))
            except RuntimeError:            # see _joint: with a root variable beside it
                try:
                    C = _joint(bt, [keys.X(int(f))], [6])
                except RuntimeError:        # still not: no sigma to plot (null)
                    C = np.full((6, 6), np.nan)
            rig_sig[int(f)] = float(np.sqrt(np.trace(C[3:, 3:])))
        tm["rig_sigmas"] = time.perf_counter() - t0
    return CovarianceReport(objects, statics, noise, scales, fixed_sigmas, frame_covs, tm, None, rig_sig, bt, recipe)


def _objects(scene, meas, sol, bundle, root, dims, root_cov, scales, click_rows, click_kernel):
    off = np.cumsum([0] + dims)
    objects = {}
    n_unobs = 0
    for oi, (name, obj) in enumerate(scene.spec.objects.items()):
        k = keys.O(oi)
        if k not in root:
            continue
        j = root.index(k)
        P_prior = root_cov[off[j]:off[j + 1], off[j]:off[j + 1]]
        radius = max(float(np.max(np.linalg.norm(obj.keypoints - obj.keypoints.mean(0), axis=1))), 1e-3)
        sym = symmetry_direction(obj)           # the gauge about the axis: unobservable by definition
        P, unobs = observable_covariance(P_prior, WEAK_PRIOR_SIGMA, radius, gauge=sym)
        n_unobs += len(unobs)
        T = sol.world_T_object[name]
        Q = best_move_projector(obj.keypoints, unobs)          # the keypoint error after the best phase
        kp = keypoint_covariances(T, obj.keypoints, Q @ P @ Q.T)
        # the clicks' own share: the keypoint variance left if every camera were exact
        H = _clicks_only_covariance(scene, meas, sol, oi, scales["clicks"], click_rows, click_kernel)
        Pc, _ = observable_covariance(np.linalg.inv(H + np.eye(6) / WEAK_PRIOR_SIGMA**2), WEAK_PRIOR_SIGMA, radius,
                                      gauge=sym)
        kpc = keypoint_covariances(T, obj.keypoints, Q @ Pc @ Q.T)
        total = np.trace(kp, axis1=1, axis2=2).sum()
        share = float(np.clip(np.trace(kpc, axis1=1, axis2=2).sum() / total, 0, 1)) if total > 0 else 0.0
        objects[name] = ObjectCovariance(name, P, kp, unobs, share, *_expected_add(scene, obj, T, P),
                                         symmetric=obj.symmetry.type != "none")
    return objects, n_unobs


def _expected_add(scene, obj, T, P, n_samples: int = 256) -> tuple[float, float]:
    """(expected ADD, expected ADD-S), over samples of the pose error (first order), of the mesh's vertices
    (without a mesh: of the keypoints). ADD-S takes each moved vertex (500 of them) to the nearest of every
    vertex, as evaluate does. The pose error is ``P``'s own: the best phase of a body of revolution is a
    keypoint notion (best_move_projector), a large one where its keypoints are near the axis."""
    from scipy.spatial import cKDTree

    from .evaluate import _mesh_points, _subsample
    everyone = _mesh_points(scene, obj)
    if everyone is None:
        everyone = obj.keypoints
    pts = _subsample(everyone, 500)
    J = keypoint_jacobian(T, pts)                                           # (v, 3, 6)
    w, V = np.linalg.eigh((P + P.T) / 2)
    L = V * np.sqrt(np.clip(w, 0, None))
    xi = np.random.default_rng(0).standard_normal((n_samples, 6)) @ L.T     # samples of the pose error
    d = np.einsum("vij,sj->svi", J, xi)
    add = float(np.mean(np.linalg.norm(d, axis=2)))
    moved = transform_points(T, pts[None])[0][None] + d                     # (s, v, 3)
    near = cKDTree(transform_points(T, everyone[None])[0]).query(moved.reshape(-1, 3))[0]
    return add, float(np.mean(near))


def _frame_covariances(scene, sol, bt, objects, frames) -> list[FrameCovariance]:
    if isinstance(frames, str) and frames == "all":
        frames = sol.rig_frames
    names = [n for n in scene.spec.objects if n in objects]
    okeys = [keys.O(list(scene.spec.objects).index(n)) for n in names]
    # per object, once: the orthogonal projection off its unobservable directions (the covariance written)
    # and its best-move projector (the keypoint error, after the best phase)
    ortho, best = {}, {}
    for n in names:
        u = objects[n].unobservable
        ortho[n] = np.eye(6) - u.T @ np.linalg.pinv(u @ u.T) @ u if len(u) else None
        best[n] = best_move_projector(scene.spec.objects[n].keypoints, u)
    out = []
    for f in frames:
        f = int(f)
        Tl = sol.rig_pose(f)
        if Tl is None:                  # (it was skipped, unsaid: a frame asked for and not reported)
            raise StereoObjBAError(f"frame {f} is not a solved rig frame of the solution")
        ks = [keys.X(f)] + okeys
        try:
            J = _joint(bt, ks, [6] * len(ks))
        except RuntimeError as e:       # as in _leverages: say which, in one line
            raise _wrap(e, scene, ks) from None
        covs, rmse = {}, {}
        for i, n in enumerate(names):
            L = inv_T(Tl) @ sol.world_T_object[n]
            # left_T_object = X^-1 O:  xi_L = xi_O - Ad(L^-1) xi_X
            A = np.zeros((6, 6 * (1 + len(okeys))))
            A[:, :6] = -adjoint(inv_T(L))
            A[:, 6 * (1 + i):6 * (2 + i)] = np.eye(6)
            S = A @ J @ A.T
            if ortho[n] is not None:
                S = ortho[n] @ S @ ortho[n].T
            covs[n] = (S + S.T) / 2
            kp = keypoint_covariances(L, scene.spec.objects[n].keypoints, best[n] @ covs[n] @ best[n].T)
            rmse[n] = float(np.sqrt(np.mean(np.trace(kp, axis1=1, axis2=2))))
        out.append(FrameCovariance(f, covs, rmse))
    return out


# --------------------------------------------------------------------------- JSON (contract + documented extras)
def report_to_json(rep: CovarianceReport) -> dict:
    d = {"format": "stereobj-ba.covariance/1", "objects": {}}
    for n, o in rep.objects.items():
        d["objects"][n] = {
            "pose_covariance": o.pose.tolist(),
            "keypoint_rmse_m": o.keypoint_rmse_m,
            "keypoints": [{"covariance_world": c.tolist()} for c in o.keypoints],
            "unobservable_directions": o.unobservable.tolist(),
            # optional extras (docs/covariance.md)
            "expected_add_m": o.expected_add_m,
            "expected_adds_m": o.expected_adds_m,
            "add_metric": o.add_metric,
            "click_share": o.click_share,
        }
    d["static_cameras"] = {n: {"pose_covariance": c.tolist()} for n, c in rep.static_cameras.items()}
    d["noise"] = {f: {**n.as_dict(), "sigma_scale_used": rep.sigma_scales[f]} for f, n in rep.noise.items()}
    d["fixed_sigmas"] = rep.fixed_sigmas
    if rep.frames:
        d["frames"] = {str(fc.frame): {n: {"left_T_object_covariance": c.tolist(),
                                           "keypoint_rmse_m": fc.keypoint_rmse_m[n]}
                                       for n, c in fc.left_T_object.items()} for fc in rep.frames}
    if rep.monte_carlo:
        d["monte_carlo"] = rep.monte_carlo
    return d


# --------------------------------------------------------------------------- Cramer-Rao (bench)
def covariance_at(scene: Scene, recipe: GraphRecipe, estimate: SceneEstimate, *, robust: bool = False,
                  meas=None) -> dict[str, ObjectCovariance]:
    """Object covariances of the recipe's graph linearised at ``estimate`` with the recipe's sigmas.

    With ``estimate`` = the ground truth and the recipe's noise = the true noise, this is the
    Cramer-Rao bound of the joint model (bench/bench_solve.py).
    """
    if not robust:
        recipe = replace(recipe, robust={f: Kernel() for f in recipe.robust})
    meas = meas or build_measurements(scene, recipe)
    scales = {f: 1.0 for f in FAMILIES}
    bundle = _graph_at(scene, meas, recipe, estimate, scales)
    root = _root_keys(scene, bundle.values)
    _, bt = _eliminate(bundle, scene, root)
    dims = [_dims(k) for k in root]
    objects, _ = _objects(scene, meas, estimate, bundle, root, dims, _joint(bt, root, dims), scales,
                          np.flatnonzero(np.isin(meas.clicks.frame, estimate.rig_frames)), recipe.robust["clicks"])
    return objects
