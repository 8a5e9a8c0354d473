"""Where a click should be: the one place that maps click rows to world points and cameras.

A click of keypoint k of object o in frame f, view v, is the projection of
``pose_in_frame(world_T_object, phases, f) * keypoint_k`` into camera v of rig
frame f (the right camera through left_T_right). For a continuous-symmetry
object the pose in frame f carries that frame's phase about the axis.
"""
from __future__ import annotations

import numpy as np

from .frames import inv_T, transform_points
from .scene import Scene, SceneEstimate


def click_world_points(scene: Scene, est: SceneEstimate, ck, rows: np.ndarray, keypoint: np.ndarray | None = None,
                       world_T_object: dict | None = None) -> np.ndarray:
    """(n, 3) world positions of the clicked keypoints (``keypoint`` overrides the labels); nan if unknown."""
    rows = np.asarray(rows, int)
    kp = ck.keypoint[rows] if keypoint is None else np.asarray(keypoint)
    Tobj = est.world_T_object if world_T_object is None else world_T_object
    out = np.full((len(rows), 3), np.nan)
    for oi, obj in enumerate(scene.spec.objects.values()):
        m = ck.obj[rows] == oi
        if not m.any() or obj.name not in Tobj:
            continue
        T = Tobj[obj.name]
        ph = est.phases.get(obj.name)
        if obj.symmetry.type == "continuous" and ph:
            idx = np.flatnonzero(m)
            for f in np.unique(ck.frame[rows][idx]):
                sel = idx[ck.frame[rows][idx] == f]
                out[sel] = transform_points(obj.pose_in_frame(T, ph, int(f)), obj.keypoints[kp[sel]][None])[0]
        else:
            out[m] = transform_points(T, obj.keypoints[kp[m]][None])[0]
    return out


def click_cameras(scene: Scene, est: SceneEstimate, ck, rows: np.ndarray):
    """(cam_T_world (n, 4, 4), K (n, 3, 3), posed (n,) bool) of each click's camera."""
    rows = np.asarray(rows, int)
    rig = scene.spec.rig
    K2 = np.array([scene.camera(rig.left).K, scene.camera(rig.right).K])
    c_T_l = np.array([np.eye(4), inv_T(rig.left_T_right)])
    fi = np.searchsorted(est.rig_frames, ck.frame[rows])
    fi_c = np.minimum(fi, max(len(est.rig_frames) - 1, 0))
    posed = (fi < len(est.rig_frames)) & (est.rig_frames[fi_c] == ck.frame[rows]) if len(est.rig_frames) else \
        np.zeros(len(rows), bool)
    cTw = np.broadcast_to(np.eye(4), (len(rows), 4, 4)).copy()
    if posed.any():
        cTw[posed] = c_T_l[ck.view[rows][posed]] @ inv_T(est.world_T_left[fi[posed]])
    return cTw, K2[ck.view[rows]], posed
