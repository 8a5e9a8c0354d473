"""The StereOBJ-1M paper's sequential pipeline, vectorised.

1. PnP of each static camera from the board's known corners;
2. triangulation of the marker corners from the static cameras;
3. PnP of every valid rig frame from the marker corners (both views);
4. triangulation of the object keypoints from the clicks;
5. Procrustes (Kabsch) fit of the CAD keypoints to the triangulated ones.

Each stage is a weighted least-squares fit of its own (PnP seeds refined by
batched Gauss-Newton on all observations of that stage); no stage revisits an
earlier one. The result is both the recipe ``sequential`` and the initial
estimate of the joint graph. numpy + OpenCV only; no gtsam here.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import InitializationError
from .frames import corner_points, inv_T, kabsch, se3_exp, se3_log, skew, tag_corners_local, transform_points
from .measurements import Measurements, frame_counts
from .recipe import is_robust
from .scene import BOARD, LEFT, MARKERS, RIGHT, Scene, SceneEstimate

PNP_SOLVERS = (cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP, cv2.SOLVEPNP_EPNP, cv2.SOLVEPNP_ITERATIVE)
# per rig frame: planar IPPE and SQPnP (SQPnP alone fails on coplanar table markers); the previous frame competes
RIG_PNP_SOLVERS = (cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP)
RIG_BOTH_VIEWS_CORNERS = 8     # a rig frame whose fuller view has this many corners or fewer is posed from both views' PnP
ROBUST_MIN_CURVATURE = 0.1   # refine_poses: a row's curvature along its residual at least this share of its weight,
ROBUST_NEWTON_GAIN = 1e-2     # ... put back once a body's last step gained less than this (relative)
ROBUST_REFINE_TOL = 1e-6   # refine_poses under a kernel stops at this relative gain (not least squares' 1e-9: the
                           # seeds are refined by the joint LM anyway)
RIG_CANDIDATE_CAUCHY_SIGMAS = 5.0   # ... and its PnP candidates scored by a Cauchy loss of this many corner sigmas
STALE_FACTOR, STALE_PX = 2.0, 2.0   # a warm start's value is not used if its RMS > 2 x a fresh seed's + 2 px
MAX_FRAME_RMS_PX = 10.0   # a rig frame whose best pose reprojects worse than this (whitened RMS x sigma) is left out


@dataclass(frozen=True)
class Initialization:
    """Output of the sequential pipeline.

    estimate: the paper's answer (marker corners as triangulated, not squared).
    world_T_marker: tag -> (4, 4) Kabsch fit of the square tag to its triangulated corners.
    keypoints_world: object -> (n_kp, 3) triangulated keypoints (nan where not triangulable).
    left_out: rig frames that could not be posed, [{"frame", "reason"}].
    timings: stage -> seconds.
    """

    estimate: SceneEstimate
    world_T_marker: dict[int, np.ndarray]
    keypoints_world: dict[str, np.ndarray]
    left_out: list[dict] = field(default_factory=list)
    unused_markers: dict[int, str] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    relabels: dict = field(default_factory=dict)      # (object index, frame) -> keypoint permutation
    unplaced: dict[str, str] = field(default_factory=dict)   # object -> why it could not be placed
    warm: dict | None = None      # with a start: what of it seeded this ({"rig_frames", "objects"})
    # annotation rows of the clicks an object's seed (the consensus of one view's PnP) left out: the click
    # outlier test starts with them flagged, as a warm start's flags (it takes back those that fit)
    set_aside: np.ndarray = field(default_factory=lambda: np.zeros(0, int))


# --------------------------------------------------------------------------- projection helpers
def project_ideal(p_cam: np.ndarray, K: np.ndarray):
    """Ideal pixels (n, 2) and d uv / d p_cam (n, 2, 3) for points (n, 3); K is (3, 3) or (n, 3, 3)."""
    K = np.broadcast_to(K, (len(p_cam), 3, 3))
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    x, y, z = p_cam[:, 0], p_cam[:, 1], p_cam[:, 2]
    iz = 1.0 / z
    uv = np.stack([fx * x * iz + cx, fy * y * iz + cy], 1)
    J = np.zeros((len(p_cam), 2, 3))
    J[:, 0, 0] = fx * iz
    J[:, 0, 2] = -fx * x * iz * iz
    J[:, 1, 1] = fy * iz
    J[:, 1, 2] = -fy * y * iz * iz
    return uv, J


def _whitened(S, r):
    return np.einsum("nij,nj->ni", S, r)


class _GroupSum:
    """Sum rows into groups fast (np.add.reduceat on a precomputed sort), instead of np.add.at."""

    def __init__(self, group: np.ndarray, n_groups: int):
        self.order = None if np.all(np.diff(group) >= 0) else np.argsort(group, kind="stable")
        g = group if self.order is None else group[self.order]
        self.starts = np.flatnonzero(np.r_[True, np.diff(g) != 0]) if len(g) else np.zeros(0, int)
        self.ids = g[self.starts]
        self.n = n_groups

    def __call__(self, values: np.ndarray) -> np.ndarray:
        out = np.zeros((self.n,) + values.shape[1:])
        if len(self.starts):
            v = values if self.order is None else values[self.order]
            out[self.ids] = np.add.reduceat(v, self.starts, axis=0)
        return out


def _gauss_newton_terms(J: np.ndarray, rw: np.ndarray):
    """Per-row J^T J (n, d, d) and J^T r (n, d) for 2-row Jacobians J (n, 2, d)."""
    H = J[:, 0, :, None] * J[:, 0, None, :] + J[:, 1, :, None] * J[:, 1, None, :]
    g = J[:, 0, :] * rw[:, :1] + J[:, 1, :] * rw[:, 1:]
    return H, g


def _converged(cost, new_cost, better, lam, tol=1e-9):
    """Per group: an accepted step gained < tol relative, or damping grew hopeless."""
    gain = (cost - new_cost) / np.maximum(cost, 1e-300)
    return np.where(better, gain < tol, lam > 1e4)


def refine_poses(world_T_body: np.ndarray, body: np.ndarray, cam_T_body: np.ndarray, K: np.ndarray,
                 world_p: np.ndarray, uv: np.ndarray, S: np.ndarray, iterations: int = 15, kernel=None):
    """Batched Levenberg-Marquardt of many independent body poses (right perturbation).

    Each body stops as soon as it has converged, and only the observations of bodies still
    moving are evaluated, so a few slow frames cost little. With ``kernel`` (a recipe Kernel) the cost
    is the graph's, sum of 2 rho(|whitened residual|), minimised by reweighted steps; a body whose last
    step gained less than ROBUST_NEWTON_GAIN (relative) steps with each row's curvature along its
    residual put back (Triggs' correction, at least ROBUST_MIN_CURVATURE of its weight, so an outlier's
    negative curvature is no step). Reweighting alone converges linearly: a 2,100-frame scan's seeds
    took 15 iterations to 1e-6 relative gain (0.84 s; least squares 0.41 s). Far from the optimum the
    corrected steps overshoot (a frame seeded at 2x its optimal cost was still 12 % above it after 15).

    Args:
        world_T_body: (F, 4, 4) initial poses.
        body: (n,) index of the body each observation belongs to.
        cam_T_body: (n, 4, 4) camera of each observation relative to its body.
        K: (n, 3, 3) ideal pinhole camera matrices.
        world_p: (n, 3) known world points; uv: (n, 2) ideal px; S: (n, 2, 2) sqrt information.
    Returns:
        (F, 4, 4) refined poses and (F,) whitened cost per body (robust with ``kernel``).
    """
    from .graph.build import kernel_loss, kernel_weight_slopes, kernel_weights
    T = world_T_body.copy()
    F = len(T)
    lam = np.full(F, 1e-4)
    K = np.broadcast_to(K, (len(body), 3, 3))
    robust = is_robust(kernel)
    newton = np.zeros(F, bool)

    def evaluate(Tb, rows):
        """Cost per body, whitened residuals, body-frame points, d uv / d p_cam and (robust) each row's
        weight w and w'/u (clamped: w + u^2 w'/u >= ROBUST_MIN_CURVATURE w)."""
        b = body[rows]
        R = Tb[b, :3, :3]
        body_p = np.einsum("nji,nj->ni", R, world_p[rows] - Tb[b, :3, 3])      # R^T (p - t)
        pc = np.einsum("nij,nj->ni", cam_T_body[rows, :3, :3], body_p) + cam_T_body[rows, :3, 3]
        pred, Juv = project_ideal(pc, K[rows])
        rw = _whitened(S[rows], pred - uv[rows])
        if not robust:
            return np.bincount(b, (rw**2).sum(1), minlength=F), rw, body_p, Juv, None
        u = np.linalg.norm(rw, axis=1)
        w = kernel_weights(kernel, u)
        c = np.maximum(kernel_weight_slopes(kernel, u), -(1 - ROBUST_MIN_CURVATURE) * w / np.maximum(u * u, 1e-300))
        return np.bincount(b, 2 * kernel_loss(kernel, u), minlength=F), rw, body_p, Juv, np.stack([w, c], 1)

    def system(rows, rw, Juv, wc):
        """The step's whitened rows: A J and y with sum (A J)^T (A J) = sum J^T M J and sum (A J)^T y =
        sum J^T w r, M = w I + (w'/u) r r^T (the row's Hessian of rho, halved) where its body steps with
        the correction, else w I (reweighting): A = L^T, y = L^-1 w r for M = L L^T."""
        SJR = S[rows] @ Juv @ cam_T_body[rows, :3, :3]                       # (n, 2, 3)
        if wc is None:
            return SJR, rw
        w, c = wc[:, 0], np.where(newton[body[rows]], wc[:, 1], 0.0)
        l11 = np.sqrt(np.maximum(w + c * rw[:, 0] ** 2, 1e-300))
        l21 = c * rw[:, 0] * rw[:, 1] / l11
        l22 = np.sqrt(np.maximum(w + c * rw[:, 1] ** 2 - l21 * l21, 1e-300))
        y1 = w * rw[:, 0] / l11
        y = np.stack([y1, (w * rw[:, 1] - l21 * y1) / l22], 1)
        A = np.zeros((len(rows), 2, 2))
        A[:, 0, 0], A[:, 0, 1], A[:, 1, 1] = l11, l21, l22
        return A @ SJR, y

    rows = np.arange(len(body))
    cost, rw, body_p, Juv, wc = evaluate(T, rows)
    active = np.ones(F, bool)
    for _ in range(iterations):
        SJR, y = system(rows, rw, Juv, wc)
        J = np.concatenate([SJR @ skew(body_p), -SJR], axis=2)              # (n, 2, 6)
        Hn, gn = _gauss_newton_terms(J, y)
        gsum = _GroupSum(body[rows], F)
        H, g = gsum(Hn), gsum(gn)
        diag = np.einsum("fii->fi", H)
        Hd = H + lam[:, None, None] * (np.eye(6) * (diag[:, :, None] + 1e-9)) + np.eye(6) * (~active)[:, None, None]
        xi = -np.linalg.solve(Hd, g[..., None])[..., 0]
        Tn = T @ se3_exp(xi)
        cn, rw_n, body_p_n, Juv_n, wc_n = evaluate(Tn, rows)
        better = active & (cn < cost)
        done = _converged(cost, cn, better, lam, ROBUST_REFINE_TOL if robust else 1e-9)
        if robust:     # the correction near the optimum; a step it spoils goes back to reweighting
            gain = (cost - cn) / np.maximum(cost, 1e-300)
            newton = np.where(better, gain < ROBUST_NEWTON_GAIN, False)
        T[better] = Tn[better]
        cost = np.where(better, cn, cost)
        lam = np.where(better, lam * 0.1, lam * 10.0)
        active &= ~done
        if not active.any():
            break
        # the next step's terms at T: the trial's where it was taken, the last ones where not (evaluating
        # T again cost a second pass over the corners each iteration, 0.2 s of a 2,100-frame scan's seeds)
        new = better[body[rows]]
        keep = active[body[rows]]
        rw = np.where(new[:, None], rw_n, rw)[keep]
        body_p = np.where(new[:, None], body_p_n, body_p)[keep]
        Juv = np.where(new[:, None, None], Juv_n, Juv)[keep]
        wc = None if wc is None else np.where(new[:, None], wc_n, wc)[keep]
        rows = rows[keep]
    return T, cost


def refine_points(points: np.ndarray, point: np.ndarray, cam_T_world: np.ndarray, K: np.ndarray,
                  uv: np.ndarray, S: np.ndarray, iterations: int = 15):
    """Batched Levenberg-Marquardt of many independent 3-D points seen by known cameras.

    points: (P, 3) initial; point: (n,) index per observation; cam_T_world: (n, 4, 4); K: (n, 3, 3);
    uv: (n, 2) ideal px; S: (n, 2, 2). Returns refined (P, 3) and per-point cost (P,).
    """
    X = points.copy()
    P = len(X)
    lam = np.full(P, 1e-4)
    gsum = _GroupSum(point, P)
    R = cam_T_world[:, :3, :3]

    def cost_of(Xp):
        pc = np.einsum("nij,nj->ni", R, Xp[point]) + cam_T_world[:, :3, 3]
        pred, Juv = project_ideal(pc, K)
        rw = _whitened(S, pred - uv)
        return np.bincount(point, (rw**2).sum(1), minlength=P), rw, Juv

    cost, rw, Juv = cost_of(X)
    for _ in range(iterations):
        J = S @ Juv @ R
        Hn, gn = _gauss_newton_terms(J, rw)
        H, g = gsum(Hn), gsum(gn)
        Hd = H + lam[:, None, None] * (np.eye(3) * (np.einsum("pii->pi", H)[:, :, None] + 1e-12))
        dx = -np.linalg.solve(Hd, g[..., None])[..., 0]
        Xn = X + dx
        cn, rwn, Juvn = cost_of(Xn)
        better = cn < cost
        done = _converged(cost, cn, better, lam)
        X[better] = Xn[better]
        lam = np.where(better, lam * 0.1, lam * 10.0)
        cost = np.where(better, cn, cost)
        ob = better[point]
        rw[ob], Juv[ob] = rwn[ob], Juvn[ob]
        if np.all(done):
            break
    return X, cost


def triangulate_dlt(point: np.ndarray, n_points: int, cam_T_world: np.ndarray, K: np.ndarray, uv: np.ndarray):
    """Linear (DLT) triangulation in normalised coordinates; (P, 3), nan where < 2 views."""
    xn = (uv - K[:, :2, 2]) / K[:, [0, 1], [0, 1]]
    P34 = cam_T_world[:, :3, :]
    rows = np.concatenate([xn[:, :1] * P34[:, 2] - P34[:, 0], xn[:, 1:] * P34[:, 2] - P34[:, 1]], 0)
    pid = np.concatenate([point, point])
    out = np.full((n_points, 3), np.nan)
    order = np.argsort(pid, kind="stable")
    rows, pid = rows[order], pid[order]
    cuts = np.flatnonzero(np.diff(pid)) + 1
    for grp_rows, p in zip(np.split(rows, cuts), pid[np.r_[0, cuts]] if len(pid) else []):
        if len(grp_rows) < 4:
            continue
        _, _, Vt = np.linalg.svd(grp_rows)
        h = Vt[-1]
        if abs(h[3]) > 1e-12:
            out[p] = h[:3] / h[3]
    return out


def pnp_candidates(obj_p: np.ndarray, uv: np.ndarray, K: np.ndarray, solvers=PNP_SOLVERS) -> list[np.ndarray]:
    """Every cam_T_world (4, 4) the PnP solvers return with all points in front: both of IPPE's
    solutions for a planar target (the flipped one can reproject as well in one view)."""
    obj_p = np.ascontiguousarray(obj_p, float)
    img = np.ascontiguousarray(uv, float)
    out = []
    for flag in solvers:
        if flag == cv2.SOLVEPNP_IPPE and len(obj_p) < 4:
            continue
        try:
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj_p, img, K, None, flags=flag)
        except cv2.error:
            continue
        for rvec, tvec in zip(rvecs[:n], tvecs[:n]):
            if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
                continue
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
            if np.all((obj_p @ T[:3, :3].T + T[:3, 3])[:, 2] > 0):
                out.append(T)
    return out


def best_pnp(obj_p: np.ndarray, uv: np.ndarray, K: np.ndarray, solvers=PNP_SOLVERS):
    """cam_T_world (4, 4) from the PnP solution with the lowest reprojection error, and that RMS (ideal px)."""
    best, best_err = None, np.inf
    obj_p = np.asarray(obj_p, float)
    for T in pnp_candidates(obj_p, uv, K, solvers):
        pred = project_ideal(obj_p @ T[:3, :3].T + T[:3, 3], K)[0]
        err = np.sqrt(np.mean(np.sum((pred - uv) ** 2, 1)))
        if err < best_err:
            best, best_err = T, err
    return best, best_err


MIN_SPREAD_M = 1e-3    # one frame's stereo keypoints seed its pose only if they spread this far off one line (2nd singular value)
TRIM_SIGMAS = 4.0      # a click farther than this many robust sigmas from its triangulated point is not used to seed it
CONSENSUS_MAX_CLICKS = 10    # up to this many clicks in a view, the seed's PnP also tries every subset lacking 1 or 2
CONSENSUS_MARGIN = -2.0 * float(np.log(1e-3))   # 13.8: chi-square 2 dof at 0.999, the default click outlier test's threshold (fixed: the seed does not read the recipe)


def consensus_pnp(obj_p: np.ndarray, uv: np.ndarray, K: np.ndarray, S: np.ndarray, trim: float = TRIM_SIGMAS,
                  solvers=PNP_SOLVERS[1:]):
    """cam_T_object from one view's clicks that a gross click among them does not spoil, and which clicks
    it agrees with: (T or None, inlier mask).

    A least-squares PnP of 5-10 clicks with one 60 px off is pulled tens of mm, and the joint fit from
    there leans on the gross click so that the outlier test flags good ones instead (a warm start from a
    good pose flagged the right one). So besides the least-squares fit of all of them, every solution
    for every subset without one (5 or more clicks) or two (6 or more) is tried, up to
    CONSENSUS_MAX_CLICKS, and scored by the truncated cost sum(min(e^2, trim^2)) over all clicks (MSAC;
    e the whitened residual). A subset's pose is kept only if it beats the fit of all clicks by
    CONSENSUS_MARGIN, one default outlier test's worth of evidence: 4 of 5 clean clicks are fitted exactly by a
    wrong pose too, and an unlucky draw (chi-square 21 on 4 dof) made a good click at 5.6 px look like
    the outlier, the seed 82 mm off and the solve with it (the fit of all 5: 17 mm). Inliers: within
    ``trim`` sigmas. With 4 clicks a gross one cannot be told (2 redundant measurements: every click's
    test is the same), so all are used."""
    from itertools import combinations
    n = len(uv)
    obj_p = np.ascontiguousarray(obj_p, float)
    img = np.ascontiguousarray(uv, float)

    def scored(T):
        pc = obj_p @ T[:3, :3].T + T[:3, 3]
        if np.any(pc[:, 2] <= 1e-9):
            return np.inf, None
        e2 = np.sum(np.einsum("nij,nj->ni", S, project_ideal(pc, K)[0] - uv) ** 2, 1)
        return float(np.sum(np.minimum(e2, trim ** 2))), e2

    full, c_full = None, np.inf
    for T in pnp_candidates(obj_p, img, K, solvers):       # each solver's solution, polished on all clicks
        rv, tv = cv2.solvePnPRefineLM(obj_p, img, K, None, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3].copy())
        Tr = np.eye(4)
        Tr[:3, :3], Tr[:3, 3] = cv2.Rodrigues(rv)[0], tv.ravel()
        for X in (Tr, T):
            c, _ = scored(X)
            if c < c_full:
                full, c_full = X, c
    every = np.ones(n, bool)
    if not 5 <= n <= CONSENSUS_MAX_CLICKS or c_full <= CONSENSUS_MARGIN:
        return full, every      # (a subset's cost is >= 0: none could beat a fit this good by the margin)
    best, c_best, e_best = None, np.inf, None
    for sub in (np.array(c) for k in (1, 2) if n - k >= 4 for c in combinations(range(n), n - k)):
        for T in pnp_candidates(obj_p[sub], img[sub], K, solvers):
            c, e2 = scored(T)
            if c < c_best:
                best, c_best, e_best = T, c, e2
    if best is None or c_best > c_full - CONSENSUS_MARGIN or np.sum(e_best <= trim ** 2) < 4:
        return full, every
    return best, e_best <= trim ** 2


def _groups(keys: np.ndarray):
    """Sorted unique keys and, for each, the indices of its rows."""
    order = np.argsort(keys, kind="stable")
    k = keys[order]
    cuts = np.flatnonzero(np.diff(k)) + 1
    return k[np.r_[0, cuts]] if len(k) else k, np.split(order, cuts) if len(k) else []


# --------------------------------------------------------------------------- stages
def init_static_cameras(scene: Scene, meas: Measurements) -> dict[str, np.ndarray]:
    st = meas.static
    board = scene.spec.board_corners_world()
    out = {}
    for ci, cname in enumerate(scene.spec.static_cameras):
        m = (st.cam == ci) & (st.target == BOARD)
        if m.sum() < 4:
            path = Path(scene.root) / "detections" / f"{cname}.jsonl"
            if (Path(scene.root) / "scene.json").is_file() and not path.exists():    # (a scene read from disk)
                raise InitializationError(f"{path}: file not found: static camera {cname!r} of scene.json must see "
                                          f"the board (frames with target 'board') to be placed in the world")
            raise InitializationError(
                f"static camera {cname!r}: {int(m.sum())} board corners detected; it must see the board "
                f"({path} frames with target 'board') to be placed in the world")
        wp = corner_points(board, st.tag[m], st.corner[m])
        K = scene.camera(cname).K
        cam_T_world, err = best_pnp(wp, st.uv[m], K)
        if cam_T_world is None:
            raise InitializationError(f"static camera {cname!r}: PnP from the board failed")
        n = int(m.sum())
        T, _ = refine_poses(inv_T(cam_T_world)[None], np.zeros(n, int), np.broadcast_to(np.eye(4), (n, 4, 4)),
                            np.broadcast_to(K, (n, 3, 3)), wp, st.uv[m], st.sqrt_info[m])
        out[cname] = T[0]
    return out


def init_markers(scene: Scene, meas: Measurements, world_T_static: dict[str, np.ndarray]):
    """Triangulated marker corners (tag -> (4, 3)), their square fits, and markers left unused."""
    st = meas.static
    m = st.target == MARKERS
    names = scene.spec.static_cameras
    cam_T_world = np.array([inv_T(world_T_static[n]) for n in names])
    Ks = np.array([scene.camera(n).K for n in names])
    tags = np.unique(st.tag[m])
    corners, squares, unused = {}, {}, {}
    for t in scene.spec.markers:
        if t not in tags:
            unused[int(t)] = "seen by no static camera"
    pid = st.tag[m] * 4 + st.corner[m]
    cams = st.cam[m]
    # markers seen by >= 2 static cameras: triangulate; by exactly one: IPPE_SQUARE from it
    n_cams = {int(t): len(np.unique(cams[st.tag[m] == t])) for t in tags}
    uid, inv = np.unique(pid, return_inverse=True)
    X = triangulate_dlt(inv, len(uid), cam_T_world[cams], Ks[cams], st.uv[m])
    single = [t for t, k in n_cams.items() if k == 1]
    for t in single:
        sel = np.flatnonzero(st.tag[m] == t)
        sel = sel[np.argsort(st.corner[m][sel])]
        ci = cams[sel[0]]
        local = tag_corners_local(scene.spec.markers[t])
        ok, rvec, tvec = cv2.solvePnP(local, st.uv[m][sel], Ks[ci], None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        R, _ = cv2.Rodrigues(rvec)
        world = transform_points(world_T_static[names[ci]], (local @ R.T + tvec.ravel())[None])[0]
        for c in range(4):
            X[np.searchsorted(uid, t * 4 + c)] = world[c]
    good = np.all(np.isfinite(X), 1)
    # a marker one camera sees keeps its IPPE square: refined as four free points from one view, its
    # corners slid along their rays (sides 0.4 mm off at the median, 8 mm at worst, for no gain)
    good &= ~np.isin(uid // 4, single)
    X[good], _ = refine_points(X[good], np.searchsorted(np.flatnonzero(good), inv[good[inv]]),
                               cam_T_world[cams][good[inv]], Ks[cams][good[inv]], st.uv[m][good[inv]],
                               st.sqrt_info[m][good[inv]]) if good.any() else (X[good], None)
    for t in tags:
        idx = [np.searchsorted(uid, t * 4 + c) for c in range(4)]
        if any(i >= len(uid) or uid[i] != t * 4 + c for c, i in enumerate(idx)) or not np.all(np.isfinite(X[idx])):
            unused[int(t)] = "not all four corners triangulated from the static cameras"
            continue
        corners[int(t)] = X[idx]
        squares[int(t)] = kabsch(tag_corners_local(scene.spec.markers[t]), X[idx])
    return corners, squares, unused


def _placed_counts(meas: Measurements, marker_world: dict, frames: np.ndarray):
    """Per frame (sorted), what the valid-frame rule counts of the corners of placed markers only."""
    rc = meas.rig
    m = np.isin(rc.tag, list(marker_world)) & np.isin(rc.frame, frames)
    return frame_counts(np.searchsorted(frames, rc.frame[m]), rc.tag[m], len(frames), 1)


def init_rig(scene: Scene, meas: Measurements, marker_world: dict[int, np.ndarray], skip=None):
    """world_T_left (F, 4, 4) for the valid frames that PnP can pose; frames; left-out list.
    ``skip``: frames not to pose (a warm start has them)."""
    rc = meas.rig
    usable = np.isin(rc.tag, list(marker_world))
    if skip is not None and len(skip):
        usable &= ~np.isin(rc.frame, skip)
    frame, view, tag, corner = rc.frame[usable], rc.view[usable], rc.tag[usable], rc.corner[usable]
    uv, S, sigma_px = rc.uv[usable], rc.sqrt_info[usable], rc.sigma_px[usable]
    wp = corner_points(marker_world, tag, corner)
    rig = scene.spec.rig
    K2 = np.array([scene.camera(rig.left).K, scene.camera(rig.right).K])
    cam_T_left2 = np.array([np.eye(4), inv_T(rig.left_T_right)])
    frames, groups = _groups(frame)
    # a valid frame whose markers the static cameras all left unplaced (summary.unused_markers) has no
    # corner to pose it by: it is left out, and says why (it went unlisted, its clicks uncounted)
    todo = rc.frame if skip is None or not len(skip) else rc.frame[~np.isin(rc.frame, skip)]
    left_out = [{"frame": int(f), "reason": "sees only markers the static cameras did not place (unused_markers)"}
                for f in np.setdiff1d(todo, frames)]
    poses, kept = [], []
    prev = None
    rule = meas.rule
    robust = is_robust(meas.rig_kernel)

    def candidates(idx, prev, wide):
        """left_T_world candidates of a frame's rows idx, and whether to score them robustly: every PnP
        solution in each view with 4 or more corners (both of IPPE's) and the previous frame's pose; the
        one that reprojects best in BOTH views wins (one small tag's flipped pose can fit one view as well
        as the true one, and a corner detected off spoils one view's PnP: the other view's is then the one
        near the truth). The other view's PnP only where the view with more corners has 2 tags or fewer
        (PnP of more is not turned by one corner; the other view's costs a third of the stage), unless
        ``wide``: then both views' and each tag's alone (a frame's second chance)."""
        cands = [] if prev is None else [prev]
        major = LEFT if 2 * int(np.sum(view[idx] == LEFT)) >= len(idx) else RIGHT
        fragile = np.sum(view[idx] == major) <= RIG_BOTH_VIEWS_CORNERS
        for v in (major, 1 - major):
            sv = idx[view[idx] == v]
            to_left = (lambda c_T_w: c_T_w) if v == LEFT else (lambda c_T_w: rig.left_T_right @ c_T_w)
            if len(sv) >= 4 and (v == major or fragile or wide):
                cands += [to_left(c) for c in pnp_candidates(wp[sv], uv[sv], K2[v], RIG_PNP_SOLVERS)]
            if wide and len(np.unique(tag[sv])) > 1:
                for t in np.unique(tag[sv]):
                    st = sv[tag[sv] == t]
                    if len(st) == 4:
                        cands += [to_left(c) for c in pnp_candidates(wp[st], uv[st], K2[v], (cv2.SOLVEPNP_IPPE,))]
        return cands, fragile or wide or robust

    def best(idx, cands, robust_score):
        """The candidate's index that reprojects best (inf if every one puts a marker behind a camera)."""
        A = cam_T_left2[view[idx]] @ np.array(cands)[:, None]                  # (C, n, 4, 4) cam_T_world
        pc = np.einsum("cnij,nj->cni", A[..., :3, :3], wp[idx]) + A[..., :3, 3]
        front = np.all(pc[..., 2] > 0, axis=1)
        Kn = K2[view[idx]]
        z = np.where(pc[..., 2:] > 0, pc[..., 2:], 1.0)
        pred = pc[..., :2] / z * Kn[:, [0, 1], [0, 1]] + Kn[:, :2, 2]
        e2 = np.sum((pred - uv[idx]) ** 2, axis=2)                              # (C, n) px^2 per corner
        if robust_score:
            # a robust score where the frame is a tag or two: one corner detected far off made the flipped
            # pose fit both views better in least squares (2.4 px at every corner against 15 px at one);
            # and wherever the graph's rig corners have a kernel: a tag read as another marker's id made a
            # pose 1.4 m off, 134 deg turned, fit a frame's 16 corners better than the true one
            c2 = (RIG_CANDIDATE_CAUCHY_SIGMAS * float(np.mean(sigma_px[idx]))) ** 2
            e2 = np.log1p(e2 / c2)
        errs = np.where(front, np.sum(e2, axis=1), np.inf)
        return int(np.argmin(errs)), bool(np.isfinite(errs.min()))

    def refine(Ts, fs):
        rows = np.isin(frame, fs)
        body = np.searchsorted(fs, frame[rows])
        return refine_poses(np.array(Ts), body, cam_T_left2[view[rows]], K2[view[rows]], wp[rows], uv[rows],
                            S[rows], kernel=meas.rig_kernel)[0]

    # the valid-frame rule again, on the corners of placed markers only: one tag left in one view has two
    # poses (IPPE's) that fit it alike, and the flipped one had been kept 84 deg, 0.95 m off
    n_placed = _placed_counts(meas, marker_world, frames)
    ok = np.ones(len(frames), bool) if rule is None else rule.passes(*n_placed)
    rows_of = dict(zip(frames.tolist(), groups))
    for fi, (f, idx) in enumerate(zip(frames, groups)):
        if not ok[fi]:
            n_m, n_c = int(n_placed[0][fi]), int(n_placed[1][fi])
            left_out.append({"frame": int(f), "reason": f"{n_m} placed marker{'s' if n_m != 1 else ''}, "
                             f"{n_c} corners of placed markers (needs {rule.min_markers} markers or "
                             f"{rule.min_corners} corners; see unused_markers)"})
            continue
        cands, robust_score = candidates(idx, prev, False)
        i, front = best(idx, cands, robust_score) if cands else (0, False)
        if robust and not front:
            # the second chance below, at once (a misread id in the fuller view had failed its PnP)
            cands, robust_score = candidates(idx, prev, True)
            i, front = best(idx, cands, robust_score) if cands else (0, False)
        if not cands:
            left_out.append({"frame": int(f), "reason": "PnP failed in both views"})
            continue
        if not front:
            left_out.append({"frame": int(f), "reason": "PnP put markers behind the camera"})
            continue
        prev = cands[i]
        poses.append(inv_T(prev))
        kept.append(f)
    kept = np.array(kept, np.int64)
    if len(kept) == 0:
        return np.zeros((0, 4, 4)), kept, left_out
    T = refine(poses, kept)
    ok, rms_px, n_in, n_all = _consistent(scene, meas, marker_world, kept, T)
    if robust and (not ok.all() or (n_in < n_all).any()):
        # a second chance where the graph's kernel will weigh the corners: each tag's PnP alone, in both
        # views, for a frame left out (a misread id in the fuller view had spoiled its PnP) and for one
        # kept with corners beyond MAX_FRAME_RMS_PX, which takes the new pose if more of its corners agree
        # with it (two misread ids among 11 tags had drawn every PnP 160 mm off, where 23 of 44 corners
        # still agreed: consistent, and the joint LM stayed there)
        again = np.flatnonzero(~ok | (n_in < n_all))
        T2 = []
        for j in again:
            idx = rows_of[int(kept[j])]
            cands, _ = candidates(idx, inv_T(T[j]), True)
            T2.append(inv_T(cands[best(idx, cands, True)[0]]))
        T2 = refine(T2, kept[again])
        ok2, rms2, n_in2, _ = _consistent(scene, meas, marker_world, kept[again], T2)
        better = ok2 & (~ok[again] | (n_in2 > n_in[again]))
        take = again[better]
        T[take], ok[take], rms_px[take], n_in[take] = T2[better], True, rms2[better], n_in2[better]
    for f, r, a, b in zip(kept[~ok], rms_px[~ok], n_in[~ok], n_all[~ok]):
        why = f"reprojection RMS {r:.1f} px" if a == b else \
            f"{a} of its {b} corners within {MAX_FRAME_RMS_PX:g} px, RMS {r:.1f} px"
        left_out.append({"frame": int(f), "reason": f"no consistent pose ({why})"})
    return T[ok], kept[ok], left_out




def _click_cameras(scene: Scene, ck, rows, frames, world_T_left):
    rig = scene.spec.rig
    K2 = np.array([scene.camera(rig.left).K, scene.camera(rig.right).K])
    cam_T_left2 = np.array([np.eye(4), inv_T(rig.left_T_right)])
    fi = np.searchsorted(frames, ck.frame[rows])
    return cam_T_left2[ck.view[rows]] @ inv_T(world_T_left[fi]), K2[ck.view[rows]]


def triangulate_keypoints(scene: Scene, meas: Measurements, frames: np.ndarray, world_T_left: np.ndarray,
                          clicks=None):
    """object name -> (n_kp, 3) world keypoints (nan where fewer than 2 usable views).

    DLT, then batched LM, then the clicks farther than TRIM_SIGMAS robust sigmas from their
    point (gross mis-clicks, symmetric swaps) are set aside and the point is fitted again.
    """
    ck = meas.clicks if clicks is None else clicks
    names = list(scene.spec.objects)
    out = {n: np.full((len(o.keypoints), 3), np.nan) for n, o in scene.spec.objects.items()}
    rows = np.flatnonzero(np.isin(ck.frame, frames))
    if len(rows) == 0:
        return out
    cam_T_world, Kv = _click_cameras(scene, ck, rows, frames, world_T_left)
    uid, inv = np.unique(ck.obj[rows] * 100000 + ck.keypoint[rows], return_inverse=True)
    use = np.ones(len(rows), bool)
    for _ in range(3):
        X = triangulate_dlt(inv[use], len(uid), cam_T_world[use], Kv[use], ck.uv[rows][use])
        good = np.all(np.isfinite(X), 1)
        sel = use & good[inv]
        if sel.any():
            X[good], _ = refine_points(X[good], np.searchsorted(np.flatnonzero(good), inv[sel]), cam_T_world[sel],
                                       Kv[sel], ck.uv[rows][sel], ck.sqrt_info[rows][sel])
        # whitened residual of every click against its point; robust scale over all of them
        ok = good[inv]
        e = np.full(len(rows), np.inf)
        if ok.any():
            pc = np.einsum("nij,nj->ni", cam_T_world[ok, :3, :3], X[inv[ok]]) + cam_T_world[ok, :3, 3]
            front = pc[:, 2] > 0
            pred = np.full((int(ok.sum()), 2), np.nan)
            pred[front] = project_ideal(pc[front], Kv[ok][front])[0]
            e[ok] = np.linalg.norm(_whitened(ck.sqrt_info[rows][ok], pred - ck.uv[rows][ok]), axis=1)
        e = np.where(np.isfinite(e), e, np.inf)
        fin = np.isfinite(e)
        scale = np.sqrt(np.median(e[fin] ** 2) / 1.386) if fin.any() else 1.0
        new_use = e < TRIM_SIGMAS * max(scale, 1e-9)
        new_use |= ~ok          # points not triangulated keep all their clicks for the next try
        if np.array_equal(new_use, use):
            break
        use = new_use
    for u, x in zip(uid, X):
        out[names[u // 100000]][u % 100000] = x
    return out


def object_frame_poses(scene: Scene, ck, frames: np.ndarray, world_T_left: np.ndarray, oi: int,
                       aside: list | None = None, stereo: bool = False) -> dict:
    """frame -> world_T_object from that frame's clicks alone (PnP in the view with most clicks,
    refined on both views); frames with fewer than 4 clicks in every view are skipped, or with ``stereo``
    (a body of revolution, placed from one frame's clicks only) posed from 3 or more keypoints clicked in
    both views (:func:`_stereo_pose`). ``aside`` gets the annotation rows (ck.row) of the clicks the PnP's
    consensus left out."""
    obj = list(scene.spec.objects.values())[oi]
    rows = np.flatnonzero((ck.obj == oi) & np.isin(ck.frame, frames))
    out = {}
    if len(rows) == 0:
        return out
    cam_T_world, Kv = _click_cameras(scene, ck, rows, frames, world_T_left)
    init_T, fr = [], []
    off_pnp = np.zeros(len(rows), bool)          # clicks the PnP's consensus leaves out of the refinement
    for f in np.unique(ck.frame[rows]):
        mf = ck.frame[rows] == f
        counts = [int(np.sum(mf & (ck.view[rows] == v))) for v in (LEFT, RIGHT)]
        v = int(np.argmax(counts))
        if counts[v] < 4:
            w_T_o = _stereo_pose(obj, ck, rows, mf, cam_T_world, Kv) if stereo else None
            if w_T_o is not None:
                init_T.append(w_T_o)
                fr.append(f)
            continue
        sel = np.flatnonzero(mf & (ck.view[rows] == v))
        kp_sel = obj.keypoints[ck.keypoint[rows][sel]]
        c_T_o, inl = consensus_pnp(kp_sel, ck.uv[rows][sel], Kv[sel[0]], ck.sqrt_info[rows][sel])
        if c_T_o is None:
            continue
        w_T_o = inv_T(cam_T_world[sel[0]]) @ c_T_o
        other = np.flatnonzero(mf & (ck.view[rows] != v))
        if len(other) and inl.all():
            # with clicks in the other view too, every PnP solution of this view is a start of a fit to both,
            # and the best fit is kept: 4 clicks in one view are fitted exactly by poses turned far from the
            # true one (a seed 103 mm off; refined on both views from there it stayed 103 mm off, the joint
            # fit flagged 2 good clicks instead and the object went unsolved)
            both = np.r_[sel, other]
            cands = [w_T_o] + [inv_T(cam_T_world[sel[0]]) @ T
                               for T in pnp_candidates(kp_sel, ck.uv[rows][sel], Kv[sel[0]], PNP_SOLVERS[1:])]
            nb, nc = len(both), len(cands)
            T, cost = refine_poses(inv_T(np.array(cands)), np.repeat(np.arange(nc), nb),
                                   np.tile(cam_T_world[both], (nc, 1, 1)), np.tile(Kv[both], (nc, 1, 1)),
                                   np.tile(obj.keypoints[ck.keypoint[rows][both]], (nc, 1)),
                                   np.tile(ck.uv[rows][both], (nc, 1)), np.tile(ck.sqrt_info[rows][both], (nc, 1, 1)))
            w_T_o = inv_T(T[int(np.argmin(cost))])
        init_T.append(w_T_o)
        fr.append(f)
        off_pnp[sel[~inl]] = True
        if aside is not None:
            aside.extend(int(r) for r in ck.row[rows[sel[~inl]]])
    if not fr:
        return out
    fr = np.array(fr)
    m = np.isin(ck.frame[rows], fr) & ~off_pnp
    body = np.searchsorted(fr, ck.frame[rows][m])
    # refine on both views of its frame. refine_poses fits world_T_body for known points seen by cameras
    # fixed to the body; taking body = the world seen from the object (world_T_body := object_T_world),
    # the "known points" are the CAD points and the cameras' cam_T_body is cam_T_world.
    obj_p = obj.keypoints[ck.keypoint[rows][m]]
    T, _ = refine_poses(inv_T(np.array(init_T)), body, cam_T_world[m], Kv[m], obj_p, ck.uv[rows][m],
                        ck.sqrt_info[rows][m])
    T = inv_T(T)
    for f, Tf in zip(fr, T):
        out[int(f)] = Tf
    return out


def _stereo_pose(obj, ck, rows, mf, cam_T_world, Kv):
    """world_T_object from one frame's keypoints clicked in both views (at least 3, not on one line):
    each triangulated from its two clicks, the CAD keypoints fitted to them (Kabsch); None if too few.
    The placement rule's "3 in both views of one frame" (can_place) for a frame with under 4 clicks in
    either view: a body of revolution is placed from one frame's clicks only."""
    sl, sr = (np.flatnonzero(mf & (ck.view[rows] == v)) for v in (LEFT, RIGHT))
    # (a keypoint is clicked once per frame and view: the reader refuses a repeat)
    ks, il, ir = np.intersect1d(ck.keypoint[rows][sl], ck.keypoint[rows][sr], return_indices=True)
    if len(ks) < 3:
        return None
    src = obj.keypoints[ks]
    if np.linalg.svd(src - src.mean(0), compute_uv=False)[1] < MIN_SPREAD_M:
        return None                     # on one line: the fit would turn freely about it
    idx = np.r_[sl[il], sr[ir]]
    X = triangulate_dlt(np.tile(np.arange(len(ks)), 2), len(ks), cam_T_world[idx], Kv[idx], ck.uv[rows][idx])
    if not np.all(np.isfinite(X)):
        return None
    return kabsch(src, X)


def resolve_symmetric_labels(scene: Scene, ck, frames: np.ndarray, world_T_left: np.ndarray) -> dict:
    """(object index, frame) -> permutation, for discretely symmetric objects, before triangulation.

    Per-frame PnP poses vote. Modulo the symmetries every frame's pose is close to every other's, so
    that alone cannot pick the labels: the reference is the frame whose labels, as clicked, agree
    with the most other frames' (the identity is the permutation that brings those frames closest to
    it), ties broken by closeness modulo the symmetries (the medoid); every frame's click set is then
    read with the permutation that fits the reference best. So one swapped frame is relabelled, not
    all the others.
    """
    from .robust import best_permutations, permutations
    out = {}
    for oi, obj in enumerate(scene.spec.objects.values()):
        if obj.symmetry.type != "discrete":
            continue
        poses = object_frame_poses(scene, ck, frames, world_T_left, oi)
        if not poses:
            continue
        perms = permutations(obj)
        kp = obj.keypoints
        P = np.array([transform_points(T, kp[None])[0] for T in poses.values()])          # (F, n, 3)
        # D[p, f, g]: RMS distance between frame f's pose read with permutation p and frame g's
        D = np.stack([np.sqrt(np.mean(np.sum((P[:, None, p, :] - P[None, :, :, :]) ** 2, -1), -1)) for p in perms])
        d = D.min(0)
        agree = np.sum(np.argmin(D, 0) == 0, 1)           # frames whose labels fit frame f's as clicked
        central = np.sum(np.minimum(d, 0.05), 1)
        ref = list(poses.values())[int(np.lexsort((central, -agree))[0])]
        est = SceneEstimate({}, {}, {obj.name: ref}, frames, world_T_left)
        rows = np.flatnonzero((ck.obj == oi) & np.isin(ck.frame, frames))
        out.update(best_permutations(scene, est, ck, rows, world_T_object={obj.name: ref}))
    return out


def init_continuous(scene: Scene, ck, frames: np.ndarray, world_T_left: np.ndarray, oi: int):
    """world_T_object and per-frame phases of a continuous-symmetry object.

    Its labels agree only within a frame (rim points cannot be told apart around the axis), so
    keypoints are not triangulated across frames: each frame's clicks give that frame's pose by PnP;
    the best-supported frame is the object's pose, and every frame's phase is its rotation about
    the axis from there (frames without a PnP pose: the phase that reprojects best, on a 1-degree grid).
    """
    obj = list(scene.spec.objects.values())[oi]
    tw = obj.symmetry_twist
    poses = object_frame_poses(scene, ck, frames, world_T_left, oi, stereo=True)
    rows = np.flatnonzero((ck.obj == oi) & np.isin(ck.frame, frames))
    if not poses:
        return None, {}
    counts = {f: int(np.sum(ck.frame[rows] == f)) for f in poses}
    T = poses[max(counts, key=counts.get)]
    phases = {}
    for f in np.unique(ck.frame[rows]):
        f = int(f)
        if f in poses:
            xi = se3_log(inv_T(T) @ poses[f])
            phases[f] = float(xi @ tw / (tw @ tw))
    phases.update(fit_frame_phases(scene, ck, rows, frames, world_T_left, oi, T, skip=phases))
    return T, phases


PHASE_GRID = np.radians(np.arange(-180.0, 180.0, 1.0))
PHASE_KEEP_CHI2 = 1.0      # a warm start's phase is kept while it fits within this of the fitted one
PHASE_CAP_SIGMAS = 10.0    # a click's residual counts up to this many sigmas in a phase's fit


def points_about_axis(obj, p: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """Object points (n, 3) rotated about obj's symmetry axis by each phase: (len(phases), n, 3), the
    points of Exp(phase * symmetry_twist) (Rodrigues about the axis through its point)."""
    a = obj.symmetry.axis / np.linalg.norm(obj.symmetry.axis)
    v = p - obj.symmetry.point
    c, s = np.cos(phases)[:, None, None], np.sin(phases)[:, None, None]
    return obj.symmetry.point + c * v + s * np.cross(a, v) + (1 - c) * (v @ a)[:, None] * a


def fit_phase(obj, world_T_object: np.ndarray, cam_T_world: np.ndarray, K: np.ndarray, keypoints: np.ndarray,
              uv: np.ndarray, sqrt_info: np.ndarray, rival_chi2: float | None = None):
    """The phase about a continuous-symmetry object's axis (rad) at which one frame's clicks reproject
    best: cam_T_world (n, 4, 4) and K (n, 3, 3) per click, keypoints (n,) ids, uv (n, 2) ideal px,
    sqrt_info (n, 2, 2). A 1-degree grid over the circle, then a 0.01-degree one about its best (LM
    crawls to turn a frame's pose the last half degree against the rigid ties). A phase that puts a
    clicked keypoint behind its camera is out.

    rival_chi2: also return a rival, (phase, rival or None): the best other local minimum of the cost
    over the circle that fits within rival_chi2 of the best (a rim seen edge-on: its near and far sides
    project to the same pixels, so one click cannot tell them apart)."""
    def cost(phases):
        return phase_costs(obj, world_T_object, cam_T_world, K, keypoints, uv, sqrt_info, phases)

    c = cost(PHASE_GRID)
    i = int(np.argmin(c))
    best = float(PHASE_GRID[i])
    fine = best + np.radians(np.arange(-1.0, 1.0 + 1e-9, 0.01))
    phase = float(fine[int(np.argmin(cost(fine)))])
    if rival_chi2 is None:
        return phase
    return phase, _rival_minimum(c, i, rival_chi2)


def _rival_minimum(c: np.ndarray, i: int, chi2: float) -> float | None:
    """The phase of the best local minimum of grid costs c (over PHASE_GRID, cyclic) other than the one
    at i, if it is within chi2 of c[i] and the cost rises by at least 1 (a sigma) between them."""
    lo = (c < np.roll(c, 1)) & (c <= np.roll(c, -1))
    best = None
    for j in np.flatnonzero(lo):
        if j == i or c[j] > c[i] + chi2:
            continue
        # the highest cost on the shorter arc between the two minima: a real hill, not a flat valley
        a, b = sorted((i, j))
        arcs = (c[a:b + 1], np.concatenate([c[b:], c[:a + 1]]))
        hill = min(float(np.max(arc)) for arc in arcs)
        if hill < max(c[i], c[j]) + 1.0:
            continue
        if best is None or c[j] < c[best]:
            best = j
    return None if best is None else float(PHASE_GRID[best])


def phase_costs(obj, T, cam_T_world, K, keypoints, uv, sqrt_info, phases) -> np.ndarray:
    """(len(phases),) sum of squared whitened residuals of one frame's clicks at each phase (see
    :func:`fit_phase`), each capped at PHASE_CAP_SIGMAS^2 so a gross click does not pull the phase (one
    the solve dropped is still among a warm start's clicks); 1e12 per click behind its camera."""
    pts = points_about_axis(obj, obj.keypoints[keypoints], np.asarray(phases, float)) @ T[:3, :3].T + T[:3, 3]
    pc = np.einsum("nij,gnj->gni", cam_T_world[:, :3, :3], pts) + cam_T_world[:, :3, 3]
    front = pc[..., 2] > 1e-9
    h = np.einsum("nij,gnj->gni", K, np.where(front[..., None], pc, 1.0))
    e = np.einsum("nij,gnj->gni", sqrt_info, h[..., :2] / h[..., 2:] - uv)
    return np.where(front, np.minimum(np.sum(e ** 2, -1), PHASE_CAP_SIGMAS ** 2), 1e12).sum(1)


def fit_frame_phases(scene: Scene, ck, rows, frames, world_T_left, oi: int, world_T_object, skip=(),
                     prefer: dict | None = None) -> dict:
    """frame -> :func:`fit_phase` for each frame of object oi's click rows (posed frames; not those in skip).

    prefer: frame -> a phase kept unless the fitted one fits the frame's clicks better by more than
    PHASE_KEEP_CHI2 (summed squared whitened residuals): e.g. a phase no click fixed until now, or one a
    few degrees off, which LM takes many iterations to turn against the rigid ties."""
    obj = list(scene.spec.objects.values())[oi]
    rows = np.asarray(rows, int)
    rows = rows[(ck.obj[rows] == oi) & np.isin(ck.frame[rows], frames)]
    out = {}
    for f in np.unique(ck.frame[rows]):
        if int(f) in skip:
            continue
        r = rows[ck.frame[rows] == f]
        cTw, K = _click_cameras(scene, ck, r, frames, world_T_left)
        args = (obj, world_T_object, cTw, K, ck.keypoint[r], ck.uv[r])
        phi = fit_phase(*args, ck.sqrt_info[r])
        if prefer is not None and int(f) in prefer:
            c_old, c_fit = phase_costs(*args, ck.sqrt_info[r], [prefer[int(f)], phi])
            if c_old <= c_fit + PHASE_KEEP_CHI2:
                phi = prefer[int(f)]
        out[int(f)] = float(phi)
    return out


def click_support(frames, views, keypoints) -> tuple[int, int, int]:
    """How far one object's clicks (frame, view, keypoint each) can pose it: the most keypoints clicked in
    one view of one frame (PnP needs 4), the keypoints clicked in two or more views or frames (Procrustes
    of triangulated ones needs 3), and the most keypoints clicked in both views of one frame."""
    per_view: dict[tuple, set] = {}
    for f, v, k in zip(frames, views, keypoints):
        per_view.setdefault((int(f), int(v)), set()).add(int(k))
    seen: dict[int, int] = {}
    for ks in per_view.values():
        for k in ks:
            seen[k] = seen.get(k, 0) + 1
    both = max((len(ks & per_view.get((f, 1 - v), set())) for (f, v), ks in per_view.items()), default=0)
    return max(map(len, per_view.values()), default=0), sum(n >= 2 for n in seen.values()), both


def can_place(obj, frames, views, keypoints) -> bool:
    """Whether one object's clicks (frame, view, keypoint each) meet the placement rule: 4 keypoints in
    one view of a frame, or 3 in both views of one; or, but for a continuous-symmetry object (whose
    frames each have a phase of their own), 3 keypoints each clicked in two views or frames."""
    one_view, multi_view, both_views = click_support(frames, views, keypoints)
    return one_view >= 4 or both_views >= 3 or (obj.symmetry.type != "continuous" and multi_view >= 3)


def placement_rule(obj) -> str:
    """:func:`can_place`'s rule for ``obj``, in words for a message."""
    return ("4 keypoints in one view of a frame, or 3 in both views of one" if obj.symmetry.type == "continuous"
            else "4 keypoints in one view, or 3 in two views")


def fit_objects(scene: Scene, keypoints_world: dict[str, np.ndarray], ck=None, frames=None,
                world_T_left=None, phases_out: dict | None = None,
                unplaced_out: dict | None = None, aside_out: list | None = None) -> dict[str, np.ndarray]:
    """Procrustes of the CAD keypoints to the triangulated ones; with fewer than 3, the pose from
    the frame whose clicks alone give one (PnP), if any. Continuous-symmetry objects: see
    :func:`init_continuous` (their phases go to ``phases_out``). An object that cannot be placed (no
    click in a posed frame yet, or too few) is left out, its reason in ``unplaced_out`` (without it:
    InitializationError); the rest of the scene solves without it."""
    out = {}

    def wait(name, why):
        if unplaced_out is None:
            raise InitializationError(f"object {name!r}: {why}")
        unplaced_out[name] = why

    for oi, (name, obj) in enumerate(scene.spec.objects.items()):
        if ck is not None and frames is not None and not np.any((ck.obj == oi) & np.isin(ck.frame, frames)):
            if unplaced_out is not None:
                unplaced_out[name] = "no click in a posed rig frame yet"
            continue
        if obj.symmetry.type == "continuous" and ck is not None:
            T, ph = init_continuous(scene, ck, frames, world_T_left, oi)
            if T is not None:
                out[name] = T
                if phases_out is not None:
                    phases_out[name] = ph
                continue
            # its labels agree only within a frame: keypoints triangulated across frames would place it wrong
            wait(name, "cannot be placed yet: a continuous-symmetry object needs one frame whose clicks give its "
                       "pose (4 keypoints in one view, or 3 in both views)")
            continue
        kw = keypoints_world[name]
        ok = np.all(np.isfinite(kw), 1)
        if ok.sum() >= 3:
            out[name] = (kabsch(obj.keypoints[ok], kw[ok]) if ck is None else
                         _consensus_kabsch(scene, ck, frames, world_T_left, oi, kw, ok))
            continue
        aside = []
        poses = object_frame_poses(scene, ck, frames, world_T_left, oi, aside) if ck is not None else {}
        if poses:
            if aside_out is not None:
                aside_out.extend(aside)
            counts = {f: int(np.sum((ck.obj == oi) & (ck.frame == f))) for f in poses}
            out[name] = poses[max(counts, key=counts.get)]
            continue
        n_clicks = int(np.sum(ck.obj == oi)) if ck is not None else 0
        wait(name, f"cannot be placed yet: {n_clicks} clicks, {int(ok.sum())} keypoints clicked in two or more views "
                   f"of posed frames and no view with 4 clicked keypoints (Procrustes needs 3 triangulated keypoints, "
                   f"PnP 4 clicks in one view)")
    return out


KABSCH_MAX_TRIPLES = 300    # a consensus seed tries every triple of triangulated keypoints up to this many (else a fixed sample)


def _click_costs(scene: Scene, ck, rows, cam, T: np.ndarray) -> np.ndarray:
    """(c, n): per candidate pose T (c, 4, 4) of a rigid object, each of its clicks ``rows``' whitened squared
    residual capped at CONSENSUS_MARGIN (a click behind its camera: the cap)."""
    obj_kp = scene.spec.objects[list(scene.spec.objects)[int(ck.obj[rows[0]])]].keypoints[ck.keypoint[rows]]
    cTw, K = cam
    wp = obj_kp[None] @ T[:, :3, :3].transpose(0, 2, 1) + T[:, None, :3, 3]                # (c, n, 3)
    pc = (cTw[None, :, :3, :3] @ wp[..., None])[..., 0] + cTw[None, :, :3, 3]
    front = pc[..., 2] > 1e-9
    z = np.where(front, pc[..., 2], 1.0)
    uv = np.stack([K[None, :, 0, 0] * pc[..., 0] / z + K[None, :, 0, 2],
                   K[None, :, 1, 1] * pc[..., 1] / z + K[None, :, 1, 2]], -1)
    e = (ck.sqrt_info[rows][None] @ (uv - ck.uv[rows][None])[..., None])[..., 0]
    e2 = np.where(front, np.sum(e ** 2, -1), np.inf)
    return np.minimum(e2, CONSENSUS_MARGIN)


def _consensus_kabsch(scene: Scene, ck, frames, world_T_left, oi: int, kw: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Object oi's pose from its triangulated keypoints ``kw[ok]`` (3 or more), robust to a wrong one.

    A click off along the stereo baseline triangulates far off with no residual to show it (two views
    leave no redundancy along the epipolar line), and Procrustes of all the points took it at face value:
    one such click 120-200 px off put the seed 0.17-1 m off and lost the object. So every triple of the
    points is tried as well (all of them up to KABSCH_MAX_TRIPLES), each pose scored by the object's clicks
    (capped whitened squared residuals, the PnP consensus's cap), and the best is refitted on the points
    whose clicks it explains."""
    obj = list(scene.spec.objects.values())[oi]
    idx = np.flatnonzero(ok)
    T_all = kabsch(obj.keypoints[idx], kw[idx])
    if len(idx) < 4:
        return T_all
    rows = np.flatnonzero((ck.obj == oi) & np.isin(ck.frame, frames))
    if len(rows) == 0:
        return T_all
    from itertools import combinations
    from math import comb
    if comb(len(idx), 3) <= KABSCH_MAX_TRIPLES:
        triples = np.array(list(combinations(range(len(idx)), 3)))
    else:
        g = np.random.default_rng(0)
        triples = np.array([g.choice(len(idx), 3, replace=False) for _ in range(KABSCH_MAX_TRIPLES)])
    src, dst = obj.keypoints[idx[triples]], kw[idx[triples]]                            # (t, 3, 3) each
    src_c, dst_c = src - src.mean(1, keepdims=True), dst - dst.mean(1, keepdims=True)
    spread = np.linalg.svd(src_c, compute_uv=False)[:, 1]
    src, dst, src_c, dst_c = (a[spread >= MIN_SPREAD_M] for a in (src, dst, src_c, dst_c))   # a line fixes no rotation
    U, _, Vt = np.linalg.svd(src_c.transpose(0, 2, 1) @ dst_c)                           # Kabsch of every triple
    D = np.tile(np.eye(3), (len(U), 1, 1))
    D[:, 2, 2] = np.sign(np.linalg.det(Vt.transpose(0, 2, 1) @ U.transpose(0, 2, 1)))
    R = Vt.transpose(0, 2, 1) @ D @ U.transpose(0, 2, 1)
    Ts = np.tile(np.eye(4), (len(R) + 1, 1, 1))
    Ts[0] = T_all
    Ts[1:, :3, :3] = R
    Ts[1:, :3, 3] = dst.mean(1) - (R @ src.mean(1)[..., None])[..., 0]
    cam = _click_cameras(scene, ck, rows, frames, world_T_left)
    e2 = _click_costs(scene, ck, rows, cam, Ts)
    costs = e2.sum(1)
    b = int(np.argmin(costs))
    if b == 0:
        return T_all
    # refit on the points every click of which the best pose explains
    keep = ~np.isin(idx, ck.keypoint[rows[e2[b] >= CONSENSUS_MARGIN]])
    if keep.sum() >= 3:
        T_in = kabsch(obj.keypoints[idx[keep]], kw[idx[keep]])
        if _click_costs(scene, ck, rows, cam, T_in[None]).sum() <= costs[b]:
            return T_in
    return Ts[b]


def _consistent(scene: Scene, meas: Measurements, marker_world: dict, frames: np.ndarray, world_T_left: np.ndarray):
    """Per frame (sorted ``frames`` posed at ``world_T_left``): whether its corners agree with its pose,
    the RMS (ideal px per axis) of the corners that count, and how many of how many count. Without a
    robust kernel on the rig corners all count, and the frame is consistent if their RMS is at most
    MAX_FRAME_RMS_PX. With one, a corner that far off is left to the kernel (a misread id, a corner
    detected far off: least squares had left such a frame out, or posed it cm off) and the frame is
    consistent if more than half its corners are within it (one tag's flipped pose fits one view's four
    of its eight). The valid-frame rule stays one of detections: a frame of one tag in both views with one
    corner far off is posed by its seven others (as well as without that corner: 2-6 mm)."""
    fi, e2 = _frame_errors(scene, meas, marker_world, frames, world_T_left)
    F = len(frames)
    n = np.bincount(fi, minlength=F)
    kern = meas.rig_kernel
    if not is_robust(kern):
        rms = np.sqrt(np.bincount(fi, e2, minlength=F) / np.maximum(2 * n, 1))
        return rms <= MAX_FRAME_RMS_PX, rms, n, n
    inl = e2 <= MAX_FRAME_RMS_PX ** 2
    n_in = np.bincount(fi[inl], minlength=F)
    rms = np.sqrt(np.bincount(fi[inl], e2[inl], minlength=F) / np.maximum(2 * n_in, 1))
    # a corner behind its camera is no outlier the kernel can take: the graph refuses the whole estimate
    # (a warm start's frame with a misread id naming a marker behind the camera had failed the solve)
    behind = np.bincount(fi[np.isinf(e2)], minlength=F) > 0
    return (2 * n_in > n) & ~behind, rms, n_in, n


def _frame_errors(scene: Scene, meas: Measurements, marker_world: dict, frames: np.ndarray, world_T_left: np.ndarray):
    """The corners of placed markers in ``frames`` reprojected through world_T_left: (frame index, squared
    error in ideal px (inf behind the camera)) per corner."""
    rc = meas.rig
    m = np.flatnonzero(np.isin(rc.frame, frames) & np.isin(rc.tag, list(marker_world)))
    rig = scene.spec.rig
    K2 = np.array([scene.camera(rig.left).K, scene.camera(rig.right).K])
    cTl = np.array([np.eye(4), inv_T(rig.left_T_right)])[rc.view[m]]
    fi = np.searchsorted(frames, rc.frame[m])
    wp = corner_points(marker_world, rc.tag[m], rc.corner[m])
    cTw = cTl @ inv_T(world_T_left[fi])
    pc = np.einsum("nij,nj->ni", cTw[:, :3, :3], wp) + cTw[:, :3, 3]
    front = pc[:, 2] > 1e-9
    uv, _ = project_ideal(np.where(front[:, None], pc, 1.0), K2[rc.view[m]])
    e2 = np.where(front, np.sum((uv - rc.uv[m]) ** 2, 1), np.inf)
    return fi, e2


def _stale(rms_start: float, rms_fresh: float) -> bool:
    """A warm start's value fits its measurements far worse than a fresh seed (the seed fits them alone,
    so it may fit them a little better than an optimum does)."""
    return not rms_start <= STALE_FACTOR * rms_fresh + STALE_PX


def _reproject_rms(K: np.ndarray, cam_T_world: np.ndarray, wp: np.ndarray, uv: np.ndarray) -> float:
    pc = wp @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    if len(pc) == 0:
        return 0.0
    if np.any(pc[:, 2] <= 1e-9):
        return np.inf
    pred, _ = project_ideal(pc, K)
    return float(np.sqrt(np.mean((pred - uv) ** 2)))


def _static_rms(scene: Scene, meas: Measurements, cname: str, world_T_cam: np.ndarray) -> float:
    """RMS (ideal px per axis) of a static camera's board corners for the pose world_T_cam."""
    st = meas.static
    m = (st.cam == scene.spec.static_cameras.index(cname)) & (st.target == BOARD)
    board = scene.spec.board_corners_world()
    wp = corner_points(board, st.tag[m], st.corner[m])
    return _reproject_rms(scene.camera(cname).K, inv_T(np.asarray(world_T_cam)), wp, st.uv[m])


def _marker_rms(scene: Scene, meas: Measurements, statics: dict, tag: int, corners: np.ndarray) -> float:
    """RMS (ideal px per axis) of a marker's corners in the static cameras for the world corners given."""
    st = meas.static
    e2, n = 0.0, 0
    for ci, cname in enumerate(scene.spec.static_cameras):
        m = (st.cam == ci) & (st.target == MARKERS) & (st.tag == tag)
        if m.any():
            r = _reproject_rms(scene.camera(cname).K, inv_T(statics[cname]), np.asarray(corners)[st.corner[m]],
                               st.uv[m])
            e2, n = e2 + r ** 2 * int(m.sum()), n + int(m.sum())
    return float(np.sqrt(e2 / n)) if n else 0.0


def _click_rms(scene: Scene, ck, oi: int, frames: np.ndarray, world_T_left: np.ndarray, T: np.ndarray, phases):
    """The median residual (ideal px per axis) of object oi's clicks in the posed frames for the pose T
    (inf if one is behind its camera)."""
    rows = np.flatnonzero((ck.obj == oi) & np.isin(ck.frame, frames))
    if len(rows) == 0:
        return 0.0
    obj = list(scene.spec.objects.values())[oi]
    cTw, K = _click_cameras(scene, ck, rows, frames, world_T_left)
    kp = obj.keypoints[ck.keypoint[rows]]
    Tf = np.array([obj.pose_in_frame(T, phases, int(f)) for f in ck.frame[rows]])
    wp = np.einsum("nij,nj->ni", Tf[:, :3, :3], kp) + Tf[:, :3, 3]
    pc = np.einsum("nij,nj->ni", cTw[:, :3, :3], wp) + cTw[:, :3, 3]
    if np.any(pc[:, 2] <= 1e-9):
        return np.inf
    uv, _ = project_ideal(pc, K)
    # robust (the median click's residual, per axis): one gross click must not excuse a wrong start pose
    return float(np.median(np.linalg.norm(uv - ck.uv[rows], axis=1)) / np.sqrt(2))


def sequential_pipeline(scene: Scene, meas: Measurements, resolve_symmetry: bool = True,
                        start: SceneEstimate | None = None) -> Initialization:
    """Run the paper's five stages; returns :class:`Initialization`.

    ``start`` (a warm start, e.g. the previous solve's estimate): wherever it has a static camera, a
    marker, a rig frame or an object that these stages would seed, its value is taken instead; only the
    rest is seeded here (PnP of the rig frames it lacks, triangulation of objects it lacks). Which frames,
    markers and objects take part is decided by the measurements exactly as without it."""
    tm = {}
    t0 = time.perf_counter()
    statics = init_static_cameras(scene, meas)
    if start is not None:           # the start's pose of a static camera unless it fits the board far worse
        for n in statics:
            if n in start.world_T_static and not _stale(_static_rms(scene, meas, n, start.world_T_static[n]),
                                                         _static_rms(scene, meas, n, statics[n])):
                statics[n] = np.array(start.world_T_static[n])
    tm["static_pnp"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    corners, squares, unused = init_markers(scene, meas, statics)
    if not corners:
        raise InitializationError("no marker could be triangulated from the static cameras (marker-phase frames)")
    if start is not None:           # and of a marker unless its corners fit the static cameras far worse
        for t in corners:
            if t in start.marker_corners_world and not _stale(
                    _marker_rms(scene, meas, statics, t, start.marker_corners_world[t]),
                    _marker_rms(scene, meas, statics, t, corners[t])):
                corners[t] = np.array(start.marker_corners_world[t])
                squares[t] = kabsch(tag_corners_local(scene.spec.markers[t]), corners[t])
    tm["marker_triangulation"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if start is None:
        world_T_left, frames, left_out = init_rig(scene, meas, corners)
    else:
        # the start's frames that are still valid and still see a marker in use keep their poses
        seen = np.unique(meas.rig.frame[np.isin(meas.rig.tag, list(corners))])
        kept = np.isin(start.rig_frames, seen)
        # ... and reproject their corners as a posed frame must (else PnP poses them again: a stale start)
        kept[kept] = _consistent(scene, meas, corners, start.rig_frames[kept],
                                 np.asarray(start.world_T_left)[kept])[0]
        # ... and pass the valid-frame rule on the corners of placed markers, as init_rig's frames must
        if meas.rule is not None:
            kept[kept] = meas.rule.passes(*_placed_counts(meas, corners, start.rig_frames[kept]))
        T_new, f_new, left_out = init_rig(scene, meas, corners, skip=start.rig_frames[kept])
        frames = np.concatenate([start.rig_frames[kept], f_new])
        order = np.argsort(frames, kind="stable")
        frames = frames[order].astype(np.int64)
        world_T_left = np.concatenate([np.asarray(start.world_T_left)[kept], T_new])[order]
    if len(frames) == 0:
        n = len(scene.rig.frame_numbers)
        out = sorted(meas.left_out + left_out, key=lambda d: d["frame"])
        raise InitializationError(f"no rig frame could be posed: detections/rig.jsonl lists {n} frame(s), "
                                  f"{len(out)} left out (the valid-frame rule, or PnP)"
                                  + (f"; first: frame {out[0]['frame']}, {out[0]['reason']}" if out else ""))
    tm["rig_pnp"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    relabels = resolve_symmetric_labels(scene, meas.clicks, frames, world_T_left) if resolve_symmetry else {}
    from .robust import apply_permutations
    ck = apply_permutations(meas.clicks, relabels)
    kw = triangulate_keypoints(scene, meas, frames, world_T_left, ck)
    phases, unplaced, aside = {}, {}, []
    objects = fit_objects(scene, kw, ck, frames, world_T_left, phases, unplaced, aside)
    kept_objects = []
    if start is not None:
        for n in objects:
            if n not in start.world_T_object:
                continue
            ph = None
            T = np.array(start.world_T_object[n])
            oi = list(scene.spec.objects).index(n)
            if n in phases:       # a continuous object's phases are relative to its pose: the start's where
                ph = fit_frame_phases(scene, ck, np.flatnonzero(ck.obj == oi), frames, world_T_left, oi, T,
                                      prefer=start.phases.get(n, {}))   # they fit, a new or stale frame's fitted
            # the start's pose unless it fits the object's clicks far worse than the fresh seed (a stale
            # start; the seed fits the clicks alone, so it may fit them a little better than an optimum)
            if _stale(_click_rms(scene, ck, oi, frames, world_T_left, T, ph),
                      _click_rms(scene, ck, oi, frames, world_T_left, objects[n], phases.get(n))):
                continue
            objects[n] = T
            if ph is not None:
                phases[n] = ph
            kept_objects.append(n)
    tm["object_triangulation_procrustes"] = time.perf_counter() - t0
    est = SceneEstimate(statics, corners, objects, frames, world_T_left, {}, phases)
    warm = None if start is None else {"rig_frames": int(kept.sum()), "objects": sorted(kept_objects)}
    return Initialization(est, squares, kw, left_out, unused, tm, relabels, unplaced, warm,
                          np.array(sorted(aside), int))
