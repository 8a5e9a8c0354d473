"""Reprojection residuals in raw image pixels, per measurement family (numpy only).

Residuals are computed through the full OpenCV lens model (not the graph's
ideal pixels), so they are what a person measuring on the image would see.
"""
from __future__ import annotations

import numpy as np

from .clickgeom import click_cameras, click_world_points
from .frames import corner_points, inv_T
from .measurements import Measurements
from .scene import BOARD, Scene, SceneEstimate

FAMILIES = ("static_corners", "rig_corners", "clicks")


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
                wp = corner_points(board, st.tag[m], st.corner[m])
            else:
                m &= np.isin(st.tag, list(est.marker_corners_world))
                wp = corner_points(est.marker_corners_world, st.tag[m], st.corner[m])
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
    wp = corner_points(est.marker_corners_world, rc.tag[m], rc.corner[m])
    for v, cname in enumerate((rig.left, rig.right)):
        sel = rc.view[m] == v
        cTw = cam_T_left[v] @ inv_T(est.world_T_left[fi[sel]])
        res[sel] = _project_raw(scene.camera(cname), cTw, wp[sel]) - rc.uv_raw[m][sel]
    out["rig_corners"] = res
    ck = meas.clicks
    rows = np.flatnonzero(np.isin(ck.frame, est.rig_frames)) if click_rows is None else np.asarray(click_rows, int)
    res = np.full((len(rows), 2), np.nan)
    wp = click_world_points(scene, est, ck, rows)
    cTw, _, posed = click_cameras(scene, est, ck, rows)
    for v, cname in enumerate((rig.left, rig.right)):
        sel = (ck.view[rows] == v) & posed & np.all(np.isfinite(wp), 1)
        res[sel] = _project_raw(scene.camera(cname), cTw[sel], wp[sel]) - ck.uv_raw[rows][sel]
    out["clicks"] = res
    return out


def residual_summary(res: dict) -> dict:
    return {k: _stats(v) for k, v in res.items()}




def residual_rows(meas: Measurements, est: SceneEstimate, click_rows=None) -> dict:
    """Row indices into each measurement table, aligned with :func:`residuals`'s arrays."""
    st, rc, ck = meas.static, meas.rig, meas.clicks
    used = np.flatnonzero((st.target == BOARD) | np.isin(st.tag, list(est.marker_corners_world)))
    m = np.flatnonzero(np.isin(rc.frame, est.rig_frames) & np.isin(rc.tag, list(est.marker_corners_world)))
    rows = np.flatnonzero(np.isin(ck.frame, est.rig_frames)) if click_rows is None else np.asarray(click_rows, int)
    return {"static_corners": used, "rig_corners": m, "clicks": rows}


def row_sigmas(meas: Measurements) -> dict:
    """family -> each measurement row's recipe sigma (px), as :func:`whitened_chi2` whitens by."""
    return {"static_corners": meas.static.sigma_px, "rig_corners": meas.rig.sigma_px, "clicks": meas.clicks.sigma_px}


def whitened_chi2(scene: Scene, meas: Measurements, est: SceneEstimate, click_rows=None, res=None) -> dict:
    """family -> (sum of squared residuals over the recipe's sigmas, number of scalar measurements)."""
    res = residuals(scene, meas, est, click_rows) if res is None else res
    rows = residual_rows(meas, est, click_rows)
    sig = row_sigmas(meas)
    out = {}
    for fam in FAMILIES:
        r = res[fam]
        s = sig[fam][rows[fam]]
        ok = np.isfinite(r[:, 0])
        out[fam] = (float(np.sum((r[ok] / s[ok, None]) ** 2)), int(2 * ok.sum()))
    return out
