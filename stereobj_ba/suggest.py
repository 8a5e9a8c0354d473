"""Which frames to annotate next.

Two methods, both over the solved rig frames in which the object is well in view (at least 60 % of
its keypoints visible in the left image: inside it, in front, not hidden by any object's mesh):

- ``fps``: the paper's, farthest point sampling of the left camera's positions, seeded by the
  frames already annotated for that object;
- ``information`` (the default once the object has clicks in two frames): greedily, the frame whose
  clicks would shrink the object's keypoint covariance the most, given the current solve; never one
  that sees the object from within ``MIN_VIEW_ANGLE_DEG`` (5 degrees) of a frame annotated or suggested
  before it. The model takes each frame's click errors as independent, which they are not between
  near-identical views (the annotator reads the same image the same way): unchecked, it proposes runs
  of consecutive frames (2094-2098 of a 2,100-frame scan) and predicts for them a gain they would
  not give.

The information model (both methods' predicted RMSEs use it). A candidate frame's clicks are
expected projection factors on [world_T_object O, that frame's rig pose X_f] (left view always, the
right view with probability ``right_p``: its information is weighted by it; by default the share of
frames the annotator has clicked in both views so far, :func:`right_view_share`). They are combined
with the current solve's joint Gaussian over
z = (O, the other objects' poses, every marker corner), taken from the report's Bayes tree, and each
candidate's rig pose as an exact linear regression on z plus an error of its own:
X_f = A_f z + e_f, with e_f independent across unannotated frames (their rig poses meet the rest of
the graph only through tag corners on the markers, or clicks of other objects). So after any set of
clicked frames the posterior of z is exact in the linearised graph, cross-frame correlations through
the shared markers and static cameras included: a frame whose rig pose shares its marker errors with
frames already chosen is worth less. Each greedy step is a rank-12 update of z's covariance.

Every suggestion carries the predicted keypoint RMSE after clicking it (and those before it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .camera import ideal_sqrt_information
from .covariance import (CovarianceReport, best_move_projector, is_sequential, keypoint_jacobian, marker_squares,
                         require_joint)
from .errors import StereoObjBAError
from .frames import corner_points, inv_T, skew, transform_points
from .graph.build import PHASE_PRIOR_SIGMA, kernel_weights, row_sqrt_weights, square_corners
from .initialize import placement_rule, project_ideal
from .io.mesh import load_mesh
from .measurements import build_measurements
from .recipe import solved_recipe
from .scene import LEFT, RIGHT, Scene, SceneEstimate
from .visibility import KEYPOINT_HIT_TOL, ImageView, Occluder

WELL_IN_VIEW = 0.6
MIN_VIEW_ANGLE_DEG = 5.0   # information: no two frames seeing the object from directions closer than this
RIGHT_VIEW_P = 0.6      # prior share of annotated frames whose right view is clicked too
RIGHT_VIEW_PRIOR_FRAMES = 4.0   # the prior's weight, in annotated frames (right_view_share)


@dataclass(frozen=True)
class Suggestion:
    """One frame :func:`suggest_frames` proposes to annotate next: its number, the object's keypoints
    visible in its left view, and the keypoint RMSE predicted after clicking it (information method)."""

    frame: int
    visible_keypoints: int | None               # in the left view (None: the object has no pose yet)
    predicted_keypoint_rmse_m: float | None     # after clicking this frame and the ones listed before it


def _meshes(scene: Scene, sol: SceneEstimate):
    out = []
    for n, o in scene.spec.objects.items():
        m = load_mesh(scene.root, o.model, keypoints=o.keypoints) if n in sol.world_T_object else None
        if m is not None:
            out.append(m.apply_transform(sol.world_T_object[n]))
    return out


def visible_keypoints(scene: Scene, sol: SceneEstimate, name: str, view: int = 0, frames=None):
    """(frames (F,), visible (F, n_kp) bool, raw uv (F, n_kp, 2)) of an object in the solved frames."""
    obj = scene.spec.objects[name]
    rig = scene.spec.rig
    cam = scene.camera(rig.left if view == 0 else rig.right)
    iv = ImageView(cam)
    frames = sol.rig_frames if frames is None else np.asarray(frames)
    idx = np.searchsorted(sol.rig_frames, frames)
    world_T_cam = sol.world_T_left[idx] @ (np.eye(4) if view == 0 else rig.left_T_right)
    kw = transform_points(sol.world_T_object[name], obj.keypoints)
    uv, inside = iv.project(transform_points(inv_T(world_T_cam), kw[None]))
    vis = inside.copy()
    meshes = _meshes(scene, sol)
    if meshes and vis.any():
        occ = Occluder(meshes)
        f_i, k_i = np.nonzero(vis)
        vis[f_i, k_i] = occ.visible(world_T_cam[f_i, :3, 3], kw[k_i], KEYPOINT_HIT_TOL)
    return frames, vis, uv


def _rig_regression(scene: Scene, meas, sol: SceneEstimate, frames: np.ndarray, col: dict, nz: int, scale: float,
                    kernel=None):
    """Exact X_f = A_f z + e_f for frames whose rig pose is tied to the rest of the graph by its tag corners
    alone (markers' corners in z at columns col[(tag, corner)]): A (F, 6, nz), Cov(e_f) (F, 6, 6), and
    which frames' corners determine the pose well enough for this (F,) bool. Under a robust ``kernel`` each
    corner counts with its weight at the solution, as GTSAM linearises a robust factor (sqrt(w) on its
    whitened row), at the covariance graph's own marker corners (covariance.marker_squares): its own
    linearisation."""
    rc = meas.rig
    rig = scene.spec.rig
    K2 = np.array([scene.camera(rig.left).K, scene.camera(rig.right).K])
    c_T_l = np.array([np.eye(4), inv_T(rig.left_T_right)])
    m = np.flatnonzero(np.isin(rc.frame, frames) & np.isin(rc.tag, list(sol.marker_corners_world)))
    W = np.zeros((len(frames), 6, 6))
    C = np.zeros((len(frames), 6, nz))
    if len(m):
        Tl = sol.world_T_left[np.searchsorted(sol.rig_frames, rc.frame[m])]
        wp = corner_points(square_corners(scene, marker_squares(scene, sol)), rc.tag[m], rc.corner[m])
        cTl = c_T_l[rc.view[m]]
        S = rc.sqrt_info[m] / scale
        JX = rig_pose_jacobian(wp, Tl, cTl, K2[rc.view[m]], S)
        p_left = np.einsum("nji,nj->ni", Tl[:, :3, :3], wp - Tl[:, :3, 3])
        uv, Juv = project_ideal(np.einsum("nij,nj->ni", cTl[:, :3, :3], p_left) + cTl[:, :3, 3], K2[rc.view[m]])
        JN = S @ Juv @ cTl[:, :3, :3] @ np.swapaxes(Tl[:, :3, :3], 1, 2)          # d uv / d world corner
        sw = row_sqrt_weights(kernel, S, uv - rc.uv[m])[:, None, None]
        JX, JN = JX * sw, JN * sw
        fi = np.searchsorted(frames, rc.frame[m])
        np.add.at(W, fi, np.einsum("nki,nkj->nij", JX, JX))
        cols = np.array([col[(int(t), int(c))] for t, c in zip(rc.tag[m], rc.corner[m])])[:, None] + np.arange(3)
        np.add.at(C, (fi[:, None, None], np.arange(6)[None, :, None], cols[:, None, :]),
                  np.einsum("nki,nkj->nij", JX, JN))
    ok = np.linalg.cond(W) < 1e12                  # else left to the caller's general path
    P = np.zeros_like(W)
    P[ok] = np.linalg.inv(W[ok])
    return -P @ C, P, ok


def rig_pose_jacobian(wp, world_T_left, cam_T_left, K, S):
    """Whitened d uv / d xi_X (n, 2, 6) of world points for right perturbations of world_T_left."""
    p_left = np.einsum("nji,nj->ni", world_T_left[:, :3, :3], wp - world_T_left[:, :3, 3])
    pc = np.einsum("nij,nj->ni", cam_T_left[:, :3, :3], p_left) + cam_T_left[:, :3, 3]
    _, Juv = project_ideal(pc, K)
    dpl = np.concatenate([skew(p_left), -np.broadcast_to(np.eye(3), (len(wp), 3, 3))], 2)
    return S @ Juv @ cam_T_left[:, :3, :3] @ dpl


def frame_information(scene: Scene, meas, sol: SceneEstimate, name: str, frames: np.ndarray, click_sigma_px: float,
                      right_p: float = RIGHT_VIEW_P, left=None):
    """Expected information blocks (F, 6, 6) of clicking each frame's visible keypoints, about
    [world_T_object, that frame's world_T_left]: H_OO, H_OX, H_XX; and the left-view visible counts (F,).
    left: (visible, uv) of the frames in the left view if already known (:func:`visible_keypoints`)."""
    obj = scene.spec.objects[name]
    T = sol.world_T_object[name]
    rig = scene.spec.rig
    c_T_l = [np.eye(4), inv_T(rig.left_T_right)]
    # per view, the information on [O, X, phase]: a body of revolution's clicked frame gets its own phase
    # about the axis in the graph (build.phased_frame_ties), which its clicks pay for; others ignore it
    H = np.zeros((2, len(frames), 13, 13))
    n_left = np.zeros(len(frames), int)
    Jkp = keypoint_jacobian(T, obj.keypoints)                       # (n_kp, 3, 6)
    kw = transform_points(T, obj.keypoints)
    cont = obj.symmetry.type == "continuous"
    for v, weight in ((0, 1.0), (1, right_p)):
        if weight <= 0:
            continue
        vis, uv = left if v == 0 and left is not None else visible_keypoints(scene, sol, name, v, frames)[1:]
        if v == 0:
            n_left = vis.sum(1)
        f_i, k_i = np.nonzero(vis)
        if len(f_i) == 0:
            continue
        cam = scene.camera(rig.left if v == 0 else rig.right)
        Tl = sol.world_T_left[np.searchsorted(sol.rig_frames, frames[f_i])]
        cTl = np.broadcast_to(c_T_l[v], (len(f_i), 4, 4))
        K = np.broadcast_to(cam.K, (len(f_i), 3, 3))
        ideal = cam.to_ideal(uv[f_i, k_i])
        S = ideal_sqrt_information(cam, ideal, np.full(len(f_i), click_sigma_px))
        JX = rig_pose_jacobian(kw[k_i], Tl, cTl, K, S)
        cTw = cTl @ inv_T(Tl)
        pc = np.einsum("nij,nj->ni", cTw[:, :3, :3], kw[k_i]) + cTw[:, :3, 3]
        _, Juv = project_ideal(pc, K)
        JO = S @ Juv @ cTw[:, :3, :3] @ Jkp[k_i]
        J = np.concatenate([JO, JX, (JO @ obj.symmetry_twist)[:, :, None] if cont else np.zeros((len(f_i), 2, 1))], 2)
        np.add.at(H[v], f_i, np.einsum("nki,nkj->nij", J, J))
    if cont:       # the phase integrated out, over the two outcomes (right view clicked with p, or not)
        def phase_out(h):
            return h[:, :12, :12] - h[:, :12, 12:] @ h[:, 12:, :12] / (h[:, 12:, 12:] + PHASE_PRIOR_SIGMA ** -2)
        Hm = (1 - right_p) * phase_out(H[0]) + right_p * phase_out(H[0] + H[1])
    else:
        Hm = H[0, :, :12, :12] + right_p * H[1, :, :12, :12]
    return Hm[:, :6, :6], Hm[:, :6, 6:], Hm[:, 6:, 6:], n_left


def expected_weight(kernel) -> float:
    """E[w(r)] of a robust kernel for a 2-D click residual of unit Gaussian noise (r Rayleigh): the share of
    its information a good click gives on average once linearised with its weight, as the solve's graph
    does (Huber 1.345: 0.896)."""
    from .variance import rayleigh_mean
    return rayleigh_mean(lambda u: kernel_weights(kernel, u))


def _rmse(Jkp, Sigma):
    """Expected keypoint RMSE for (..., 6, 6) pose covariances."""
    kp = np.einsum("kij,...jl,kml->...kim", Jkp, Sigma, Jkp)
    return np.sqrt(np.mean(np.trace(kp, axis1=-2, axis2=-1), -1))


def _fps(positions: np.ndarray, seeds: np.ndarray, k: int) -> list[int]:
    """Farthest point sampling: up to ``k`` indices into ``positions`` (n, 3), each once, every next one the
    farthest from the seeds (m, 3) and those chosen before it (without seeds, the first is the one nearest
    the centroid). Positions that coincide with a seed or a chosen one come last, in index order."""
    n = len(positions)
    chosen: list[int] = []
    if n == 0 or k <= 0:
        return chosen
    if len(seeds):
        d = np.min(np.linalg.norm(positions[:, None] - np.asarray(seeds)[None], axis=2), 1)
    else:
        first = int(np.argmin(np.linalg.norm(positions - positions.mean(0), axis=1)))
        chosen.append(first)
        d = np.linalg.norm(positions - positions[first], axis=1)
        d[first] = -np.inf
    while len(chosen) < min(k, n):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(positions - positions[i], axis=1))
        d[chosen] = -np.inf
    return chosen


class InformationModel:
    """The linearised joint Gaussian of z = (the object's pose, the other objects' poses, the marker
    corners) at a solve, and every candidate frame's expected click information (module docstring).

    ``cand`` (F,) are the candidate frames; ``n_left`` (F,) their left-view visible keypoints.
    A state is z's covariance (nz, nz) plus D = A Sigma (F, 6, nz), the candidates' regressions times it.
    """

    def __init__(self, scene: Scene, solution: SceneEstimate, name: str, cand: np.ndarray, report: CovarianceReport,
                 right_p: float = RIGHT_VIEW_P, left=None):
        import gtsam

        from . import keys
        self.cand = np.asarray(cand)
        recipe = report.recipe if report.recipe is not None else solved_recipe(solution)
        meas = build_measurements(scene, recipe)
        scale = report.sigma_scales["clicks"]
        sigma_px = float(np.median(meas.clicks.sigma_px)) * scale if len(meas.clicks) else recipe.noise.click_px * scale
        sigma_px /= math.sqrt(expected_weight(recipe.robust["clicks"]))      # a good click's robust weight
        HOO, HOX, HXX, self.n_left = frame_information(scene, meas, solution, name, self.cand, sigma_px, right_p, left)
        names = list(scene.spec.objects)
        oi = names.index(name)
        tags = sorted(solution.marker_corners_world)
        zk = [keys.O(oi)] + [keys.O(i) for i, n in enumerate(names) if n in solution.world_T_object and i != oi]
        zk += [keys.N(t, c) for t in tags for c in range(4)]
        dims = [6] * (len(zk) - 4 * len(tags)) + [3] * (4 * len(tags))
        off = np.cumsum([0] + dims)
        nz = int(off[-1])
        col = {(t, c): int(off[zk.index(keys.N(t, c))]) for t in tags for c in range(4)}
        bt = report.bayes_tree
        jm = bt.jointMarginalCovariance(gtsam.KeyVector(zk))
        Szz = np.zeros((nz, nz))
        for i, ka in enumerate(zk):
            for j in range(i, len(zk)):
                blk = np.asarray(jm.at(ka, zk[j]))
                Szz[off[i]:off[i + 1], off[j]:off[j + 1]] = blk
                Szz[off[j]:off[j + 1], off[i]:off[i + 1]] = blk.T
        # X_f = A_f z + e_f: from its tag corners where those are its only factors (exact, each corner with
        # its kernel weight), otherwise by regression on z of the Bayes tree's joint marginal (frames with
        # other objects' clicks, fixed rig poses; 2 ms a frame, 3.8 s of 5.2 when every candidate took it)
        analytic = recipe.free.rig
        clicked = np.unique(meas.clicks.frame) if len(meas.clicks) else np.zeros(0, int)
        easy = np.isin(self.cand, clicked, invert=True) & analytic
        A = np.zeros((len(self.cand), 6, nz))
        P = np.zeros((len(self.cand), 6, 6))
        if easy.any():
            e = np.flatnonzero(easy)
            A[e], P[e], ok = _rig_regression(scene, meas, solution, self.cand[e], col, nz,
                                             report.sigma_scales["rig_corners"], recipe.robust["rig_corners"])
            easy[e[~ok]] = False
        if (~easy).any():
            d = np.sqrt(np.diag(Szz))
            w, V = np.linalg.eigh(Szz / np.outer(d, d))
            keep = w > 1e-12 * w[-1]
            Sinv = (V[:, keep] / w[keep]) @ V[:, keep].T / np.outer(d, d)
            for n in np.flatnonzero(~easy):
                x = keys.X(int(self.cand[n]))
                jx = bt.jointMarginalCovariance(gtsam.KeyVector(zk + [x]))
                SzX = np.concatenate([np.asarray(jx.at(k, x)) for k in zk], 0)          # (nz, 6)
                A[n] = SzX.T @ Sinv
                P[n] = np.asarray(jx.at(x, x)) - A[n] @ SzX
        P = (P + np.swapaxes(P, 1, 2)) / 2
        # the clicks' information on (O, X0 = A z) once e_f is integrated out
        Lam = np.zeros((len(self.cand), 12, 12))
        Lam[:, :6, :6], Lam[:, :6, 6:], Lam[:, 6:, 6:] = HOO, HOX, HXX
        Lam[:, 6:, :6] = np.swapaxes(HOX, 1, 2)
        LX = Lam[:, :, 6:]
        Lam = Lam - LX @ P @ np.linalg.solve(np.eye(6) + HXX @ P, np.swapaxes(LX, 1, 2))
        self.Lam = (Lam + np.swapaxes(Lam, 1, 2)) / 2
        self.A, self.P, self.Sigma0 = A, P, Szz
        self.Jkp = keypoint_jacobian(solution.world_T_object[name], scene.spec.objects[name].keypoints)
        # the error left after the best move along an unobservable direction, as the report's RMSE
        self.Q = best_move_projector(scene.spec.objects[name].keypoints, report.objects[name].unobservable)

    def start(self):
        return self.Sigma0.copy(), self.A @ self.Sigma0

    def _parts(self, Sig, D, idx):
        """G Sigma[:, :6] (n, 12, 6) and G Sigma G^T (n, 12, 12) of candidates idx, G = [[I, 0], A_f]."""
        n = len(idx)
        GSO = np.concatenate([np.broadcast_to(Sig[:6, :6], (n, 6, 6)), D[idx, :, :6]], 1)
        GSG = np.zeros((n, 12, 12))
        GSG[:, :, :6] = GSO
        GSG[:, :6, 6:] = np.swapaxes(D[idx, :, :6], 1, 2)
        GSG[:, 6:, 6:] = D[idx] @ np.swapaxes(self.A[idx], 1, 2)
        return GSO, (GSG + np.swapaxes(GSG, 1, 2)) / 2

    def scores(self, state, idx=None) -> np.ndarray:
        """Predicted keypoint RMSE (m) after clicking each candidate idx (default: all) on top of state."""
        Sig, D = state
        idx = np.arange(len(self.cand)) if idx is None else np.asarray(idx)
        GSO, GSG = self._parts(Sig, D, idx)
        Lam = self.Lam[idx]
        # (Sig^-1 + G^T Lam G)^-1 = Sig - Sig G^T (I + Lam G Sig G^T)^-1 Lam G Sig: well conditioned for tiny Sig
        PO = Sig[:6, :6] - np.swapaxes(GSO, 1, 2) @ np.linalg.solve(np.eye(12) + Lam @ GSG, Lam @ GSO)
        return _rmse(self.Jkp, self.Q @ PO @ self.Q.T)

    def add(self, state, i: int):
        """The state after clicking candidate i."""
        Sig, D = state
        GSO, GSG = self._parts(Sig, D, np.array([i]))
        B = np.concatenate([Sig[:6], D[i]], 0)                          # G Sigma (12, nz)
        K = np.linalg.solve(np.eye(12) + self.Lam[i] @ GSG[0], self.Lam[i] @ B)
        Sig = Sig - B.T @ K
        D = D - np.einsum("fij,kj->fik", self.A, B) @ K
        return (Sig + Sig.T) / 2, D

    def rmse(self, state) -> float:
        return float(_rmse(self.Jkp, self.Q @ state[0][:6, :6] @ self.Q.T))

    def state_of(self, idx):
        st = self.start()
        for i in idx:
            st = self.add(st, int(i))
        return st

    def greedy(self, k: int, state=None, avail=None, near=None) -> tuple[list[int], list[float]]:
        """Up to k candidates, each the best on top of those before it. near(i): (F,) bool, the candidates
        too near candidate i to take both (a pick takes its near ones out)."""
        st = self.start() if state is None else state
        avail = np.ones(len(self.cand), bool) if avail is None else avail.copy()
        out, r = [], []
        while len(out) < k and avail.any():
            s = np.where(avail, self.scores(st), np.inf)
            i = int(np.argmin(s))
            avail[i] = False
            if near is not None:
                avail &= ~near(i)
            out.append(i)
            r.append(float(s[i]))
            st = self.add(st, i)
        return out, r


def candidate_frames(scene: Scene, solution: SceneEstimate, name: str) -> np.ndarray:
    """Solved rig frames with the object well in view in the left image and not yet annotated for it."""
    return _candidates(scene, solution, name)[0]


def _candidates(scene: Scene, solution: SceneEstimate, name: str):
    """:func:`candidate_frames` and their left-view (visible, uv) (the ray casts are the cost)."""
    ann = scene.annotations
    done = np.unique(ann.frame[ann.object == name])
    frames, vis, uv = visible_keypoints(scene, solution, name, 0)
    n_kp = len(scene.spec.objects[name].keypoints)
    m = (vis.sum(1) >= WELL_IN_VIEW * n_kp) & ~np.isin(frames, done)
    return frames[m], (vis[m], uv[m])


def right_view_share(annotations) -> float:
    """The expected share of a suggested frame's right view clicked too, from the annotator's habit so
    far: of the (object, frame) pairs clicked in the left view, the share clicked in the right view as
    well, shrunk toward ``RIGHT_VIEW_P`` by ``RIGHT_VIEW_PRIOR_FRAMES`` pseudo-frames (so a first few
    frames do not make it 0 or 1)."""
    a = annotations
    pairs = {(str(o), int(f)) for o, f, v in zip(a.object, a.frame, a.view) if v == LEFT}
    right = {(str(o), int(f)) for o, f, v in zip(a.object, a.frame, a.view) if v == RIGHT} & pairs
    return (len(right) + RIGHT_VIEW_P * RIGHT_VIEW_PRIOR_FRAMES) / (len(pairs) + RIGHT_VIEW_PRIOR_FRAMES)


def view_directions(solution: SceneEstimate, name: str, frames) -> np.ndarray:
    """(F, 3) unit directions from each frame's left camera to the object's origin (world)."""
    c = solution.world_T_left[np.searchsorted(solution.rig_frames, frames), :3, 3]
    d = solution.world_T_object[name][:3, 3] - c
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def default_method(scene: Scene, solution: SceneEstimate, name: str) -> str:
    """"information" once the object is solved and clicked in two frames, else "fps" (always for a
    sequential solution: it has no covariance to predict with)."""
    if is_sequential(solution):
        return "fps"
    done = np.unique(scene.annotations.frame[scene.annotations.object == name])
    return "information" if len(done) >= 2 and name in solution.world_T_object else "fps"


def _holds(solution: SceneEstimate, report) -> bool:
    """Whether the solution's recipe holds a family (covariance refuses it: no predicted RMSE)."""
    from .solve import holds_a_family
    recipe = report.recipe if report is not None and report.recipe is not None else solved_recipe(solution)
    return holds_a_family(recipe)


# require_joint's words for the information method (the command line says them with the solution's path)
INFORMATION_NEEDS_JOINT = ("a measure of which frames would inform it most",
                           "use --method fps, or solve with the default recipe")


def suggest_frames(scene: Scene, solution: SceneEstimate, name: str, k: int, method: str | None = None,
                   report: CovarianceReport | None = None, right_p: float | None = None,
                   min_angle_deg: float = MIN_VIEW_ANGLE_DEG) -> list[Suggestion]:
    """The next ``k`` frames to annotate for object ``name`` (see module docstring). ``right_p``: the
    expected share of their right views clicked too (default :func:`right_view_share` of the scene's
    clicks). ``min_angle_deg`` (information only): no two frames, suggested or annotated, that see the
    object from directions closer than this (module docstring)."""
    from .scene import as_estimate, as_scene
    scene, solution = as_scene(scene, "suggest_frames"), as_estimate(solution, "suggest_frames")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
        raise StereoObjBAError(f"suggest_frames: k (how many frames) must be a non-negative integer, got {k!r}")
    if name not in scene.spec.objects:
        raise StereoObjBAError(f"unknown object {name!r} (scene.json lists {sorted(scene.spec.objects)})")
    ann = scene.annotations
    done = np.unique(ann.frame[ann.object == name])
    method = method or default_method(scene, solution, name)
    if method not in ("fps", "information"):
        raise StereoObjBAError(f"unknown method {method!r} (fps, information)")

    if method == "information":            # before any early answer: a sequential solution is refused
        require_joint(solution, *INFORMATION_NEEDS_JOINT)

    def positions(frames):                 # left camera positions of solved frames
        return solution.world_T_left[np.searchsorted(solution.rig_frames, frames), :3, 3]
    seeds = positions(done[np.isin(done, solution.rig_frames)])
    if name not in solution.world_T_object:
        if method == "information":
            raise StereoObjBAError(f"object {name!r} is not in the solution: the information method needs its pose "
                                   f"(click {placement_rule(scene.spec.objects[name])}, and solve), or use --method fps")
        # not placed yet: the paper's way, over every solved frame not annotated for it (where it is in view
        # is not known)
        free = np.flatnonzero(~np.isin(solution.rig_frames, done))
        return [Suggestion(int(solution.rig_frames[free[i]]), None, None)
                for i in _fps(solution.world_T_left[free, :3, 3], seeds, k)]
    cand, left = _candidates(scene, solution, name)
    if len(cand) == 0 or k <= 0:
        return []
    order = _fps(positions(cand), seeds, k) if method == "fps" else None
    if method == "fps" and (is_sequential(solution) or _holds(solution, report)):
        # no covariance to predict the RMSEs with (require_joint, covariance.require_all_free say why)
        return [Suggestion(int(cand[i]), int(left[0][i].sum()), None) for i in order]
    if report is None or report.bayes_tree is None:
        from .covariance import covariance
        report = covariance(scene, solution)
    if name not in report.objects:
        raise StereoObjBAError(f"object {name!r} has no clicks in the solved frames: annotate it in two frames and "
                               f"solve first")
    right_p = right_view_share(ann) if right_p is None else right_p
    model = InformationModel(scene, solution, name, cand, report, right_p, left)
    if method == "fps":
        st, r = model.start(), []
        for i in order:
            st = model.add(st, i)
            r.append(model.rmse(st))
    else:
        avail = near = None
        if min_angle_deg > 0:
            cos = np.cos(np.radians(min_angle_deg))
            d = view_directions(solution, name, cand)

            def near(i):
                return d @ d[i] > cos
            ann_f = done[np.isin(done, solution.rig_frames)]
            avail = np.ones(len(cand), bool)
            for a in view_directions(solution, name, ann_f):
                avail &= d @ a <= cos
        order, r = model.greedy(k, avail=avail, near=near)
    return [Suggestion(int(cand[i]), int(model.n_left[i]), float(x)) for i, x in zip(order, r)]
