"""Which frames to annotate next.

Two methods, both over the solved rig frames in which the object is well in view (at least 60 % of
its keypoints visible in the left image: inside it, in front, not hidden by any object's mesh):

- ``fps``: the paper's, farthest point sampling of the left camera's positions, seeded by the
  frames already annotated for that object;
- ``information`` (the default once the object has clicks in two frames): greedily, the frame whose
  clicks would shrink the object's keypoint covariance the most, given the current solve. A frame's
  clicks add the expected information of their projection factors about the object pose, with that
  frame's rig pose as a nuisance (its uncertainty from its own tag corners); the camera/marker side of
  the current covariance is a floor that clicks cannot lower:
  Sigma_after = Sigma_camera + (H_clicks + sum of added H)^-1.

Every suggestion carries the predicted keypoint RMSE after clicking it (and those before it).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import ideal_sqrt_information
from .covariance import CovarianceReport, keypoint_jacobian
from .errors import StereoObjBAError
from .frames import inv_T, skew, transform_points
from .initialize import project_ideal
from .measurements import build_measurements
from .recipe import load_recipe
from .scene import Scene, SceneEstimate
from .visibility import KEYPOINT_HIT_TOL, ImageView, Occluder

WELL_IN_VIEW = 0.6
RIGHT_VIEW_P = 0.6      # expected share of annotated frames whose right view is clicked too


@dataclass(frozen=True)
class Suggestion:
    frame: int
    visible_keypoints: int               # in the left view
    predicted_keypoint_rmse_m: float     # after clicking this frame and the ones listed before it


def _meshes(scene: Scene, sol: SceneEstimate):
    import trimesh
    out = []
    for n, o in scene.spec.objects.items():
        p = Path(scene.root) / o.model
        if p.exists() and n in sol.world_T_object:
            m = trimesh.load(p, force="mesh", process=False)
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


def _frame_rig_information(scene: Scene, meas, sol: SceneEstimate, frames: np.ndarray, scale: float) -> np.ndarray:
    """(F, 6, 6) information of each rig pose from its own tag corners (markers taken as known)."""
    rc = meas.rig
    rig = scene.spec.rig
    K2 = np.array([scene.camera(rig.left).K, scene.camera(rig.right).K])
    c_T_l = np.array([np.eye(4), inv_T(rig.left_T_right)])
    m = np.isin(rc.frame, frames) & np.isin(rc.tag, list(sol.marker_corners_world))
    H = np.zeros((len(frames), 6, 6))
    if not m.any():
        return H
    fi = np.searchsorted(sol.rig_frames, rc.frame[m])
    wp = np.array([sol.marker_corners_world[t][c] for t, c in zip(rc.tag[m], rc.corner[m])])
    J = _dX(wp, sol.world_T_left[fi], c_T_l[rc.view[m]], K2[rc.view[m]], rc.sqrt_info[m] / scale)
    np.add.at(H, np.searchsorted(frames, rc.frame[m]), np.einsum("nki,nkj->nij", J, J))
    return H


def _dX(wp, world_T_left, cam_T_left, K, S):
    """Whitened d uv / d xi_X (n, 2, 6) of world points for right perturbations of world_T_left."""
    p_left = np.einsum("nji,nj->ni", world_T_left[:, :3, :3], wp - world_T_left[:, :3, 3])
    pc = np.einsum("nij,nj->ni", cam_T_left[:, :3, :3], p_left) + cam_T_left[:, :3, 3]
    _, Juv = project_ideal(pc, K)
    dpl = np.concatenate([skew(p_left), -np.broadcast_to(np.eye(3), (len(wp), 3, 3))], 2)
    return S @ Juv @ cam_T_left[:, :3, :3] @ dpl


def frame_information(scene: Scene, meas, sol: SceneEstimate, name: str, frames: np.ndarray, click_sigma_px: float,
                      right_p: float = RIGHT_VIEW_P):
    """Expected information blocks (F, 6, 6) of clicking each frame's visible keypoints, about
    [world_T_object, that frame's world_T_left]: H_OO, H_OX, H_XX; and the left-view visible counts (F,)."""
    obj = scene.spec.objects[name]
    T = sol.world_T_object[name]
    rig = scene.spec.rig
    c_T_l = [np.eye(4), inv_T(rig.left_T_right)]
    HOO = np.zeros((len(frames), 6, 6))
    HOX = np.zeros((len(frames), 6, 6))
    HXX = np.zeros((len(frames), 6, 6))
    n_left = np.zeros(len(frames), int)
    Jkp = keypoint_jacobian(T, obj.keypoints)                       # (n_kp, 3, 6)
    kw = transform_points(T, obj.keypoints)
    for v, weight in ((0, 1.0), (1, right_p)):
        if weight <= 0:
            continue
        _, vis, uv = visible_keypoints(scene, sol, name, v, frames)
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
        JX = _dX(kw[k_i], Tl, cTl, K, S)
        cTw = cTl @ inv_T(Tl)
        pc = np.einsum("nij,nj->ni", cTw[:, :3, :3], kw[k_i]) + cTw[:, :3, 3]
        _, Juv = project_ideal(pc, K)
        JO = S @ Juv @ cTw[:, :3, :3] @ Jkp[k_i]
        np.add.at(HOO, f_i, weight * np.einsum("nki,nkj->nij", JO, JO))
        np.add.at(HOX, f_i, weight * np.einsum("nki,nkj->nij", JO, JX))
        np.add.at(HXX, f_i, weight * np.einsum("nki,nkj->nij", JX, JX))
    return HOO, HOX, HXX, n_left


def _rmse(Jkp, Sigma):
    """Expected keypoint RMSE for (..., 6, 6) pose covariances."""
    kp = np.einsum("kij,...jl,kml->...kim", Jkp, Sigma, Jkp)
    return np.sqrt(np.mean(np.trace(kp, axis1=-2, axis2=-1), -1))


def _fps(positions: np.ndarray, seeds: np.ndarray, k: int) -> list[int]:
    chosen = []
    if len(seeds):
        d = np.min(np.linalg.norm(positions[:, None] - seeds[None], axis=2), 1)
    else:
        d = np.full(len(positions), np.inf)
        first = int(np.argmin(np.linalg.norm(positions - positions.mean(0), axis=1)))
        chosen.append(first)
        d = np.minimum(d, np.linalg.norm(positions - positions[first], axis=1))
    while len(chosen) < min(k, len(positions)):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(positions - positions[i], axis=1))
    return chosen


def suggest_frames(scene: Scene, solution: SceneEstimate, name: str, k: int, method: str | None = None,
                   report: CovarianceReport | None = None, right_p: float = RIGHT_VIEW_P) -> list[Suggestion]:
    """The next ``k`` frames to annotate for object ``name`` (see module docstring)."""
    if name not in scene.spec.objects:
        raise StereoObjBAError(f"unknown object {name!r} (scene.json lists {sorted(scene.spec.objects)})")
    if name not in solution.world_T_object:
        raise StereoObjBAError(f"object {name!r} is not in the solution: annotate it in two frames and solve first")
    ann = scene.annotations
    done = np.unique(ann.frame[ann.object == name])
    if method is None:
        method = "information" if len(done) >= 2 else "fps"
    if method not in ("fps", "information"):
        raise StereoObjBAError(f"unknown method {method!r} (fps, information)")
    frames, vis, _ = visible_keypoints(scene, solution, name, 0)
    n_kp = len(scene.spec.objects[name].keypoints)
    cand = frames[(vis.sum(1) >= WELL_IN_VIEW * n_kp) & ~np.isin(frames, done)]
    if len(cand) == 0:
        return []
    if report is None or report.bayes_tree is None:
        from .covariance import covariance
        report = covariance(scene, solution)
    recipe = load_recipe(solution.extra.get("summary", {}).get("recipe", "default").replace("sequential", "default"))
    meas = build_measurements(scene, recipe)
    oc = report.objects[name]
    scale = report.sigma_scales["clicks"]
    sigma_px = float(np.median(meas.clicks.sigma_px)) * scale if len(meas.clicks) else recipe.noise.click_px * scale
    HOO, HOX, HXX, n_left = frame_information(scene, meas, solution, name, cand, sigma_px, right_p)
    Jkp = keypoint_jacobian(solution.world_T_object[name], scene.spec.objects[name].keypoints)
    U = oc.unobservable
    Q = np.eye(6) - (U.T @ np.linalg.pinv(U @ U.T) @ U if len(U) else 0)
    oi = list(scene.spec.objects).index(name)
    # the current joint marginal of (world_T_object, world_T_left of each candidate frame)
    from . import keys
    from .covariance import joint_marginal

    SOX = np.zeros((len(cand), 6, 6))
    SXX = np.zeros((len(cand), 6, 6))
    for i, f in enumerate(cand):
        J = joint_marginal(report, [keys.O(oi), keys.X(int(f))])
        SOO_full = J[:6, :6]
        SOX[i], SXX[i] = J[:6, 6:], J[6:, 6:]
    # express X's covariance relative to the observable O (the report's pose covariance is projected)
    reg = 1e-12 * np.eye(12)

    def predicted(S_OO, S_OX, S_XX, i_sel):
        """O-block after adding the candidates' click information (exact for one frame)."""
        Sig = np.zeros((len(i_sel), 12, 12))
        Sig[:, :6, :6] = S_OO if S_OO.ndim == 3 else S_OO[None]
        Sig[:, :6, 6:] = S_OX[i_sel]
        Sig[:, 6:, :6] = np.swapaxes(S_OX[i_sel], 1, 2)
        Sig[:, 6:, 6:] = S_XX[i_sel]
        Lam = np.zeros((len(i_sel), 12, 12))
        Lam[:, :6, :6], Lam[:, :6, 6:], Lam[:, 6:, 6:] = HOO[i_sel], HOX[i_sel], HXX[i_sel]
        Lam[:, 6:, :6] = np.swapaxes(HOX[i_sel], 1, 2)
        # (Sig^-1 + Lam)^-1 = Sig - Sig (I + Lam Sig)^-1 Lam Sig, well conditioned for tiny Sig
        post = Sig - Sig @ np.linalg.solve(np.eye(12) + Lam @ Sig + reg, Lam @ Sig)
        P = post[:, :6, :6]
        return Q @ P @ Q.T, post

    out = []
    idx_all = np.arange(len(cand))
    if method == "fps":
        pos = solution.world_T_left[np.searchsorted(solution.rig_frames, cand), :3, 3]
        seeds = solution.world_T_left[np.searchsorted(solution.rig_frames, done[np.isin(done, solution.rig_frames)]), :3, 3]
        order = _fps(pos, seeds, k)
    else:
        order = None
    S_OO_cur, S_OX_cur, S_XX_cur = SOO_full, SOX.copy(), SXX.copy()
    avail = np.ones(len(cand), bool)
    for step in range(min(k, len(cand))):
        P, post = predicted(S_OO_cur, S_OX_cur, S_XX_cur, idx_all)
        r = _rmse(Jkp, P)
        if order is not None:
            i = order[step]
        else:
            i = int(np.argmin(np.where(avail, r, np.inf)))
        avail[i] = False
        out.append(Suggestion(int(cand[i]), int(n_left[i]), float(r[i])))
        # condition the other candidates on the new O covariance, through their regression on O
        new_OO = post[i, :6, :6]
        A = np.linalg.solve(S_OO_cur + 1e-18 * np.eye(6), np.eye(6))
        B = np.einsum("ij,njk->nik", A, S_OX_cur)                     # regression of X on O
        S_XX_cur = S_XX_cur - np.einsum("nji,jk,nkl->nil", B, S_OO_cur - new_OO, B)
        S_OX_cur = np.einsum("ij,njk->nik", new_OO, B)
        S_OO_cur = new_OO
    return out
