"""Score a solution against ground truth (simulated scenes).

Per object: rotation error (deg), translation error (mm), keypoint RMSE (mm,
world frame), ADD and ADD-S (mm) over the CAD mesh's vertices, every one as the file
stores them, as the BOP toolkit reads them (``add_mm``,
``adds_mm``: both for every object with a mesh, so every row has the same keys;
``add_metric`` names the one the BOP convention reports, "adds" for a symmetric
object, "add" else); for a symmetric object the closest symmetric twin of the
truth counts (the contract's "scorers take the closest"): the twin nearest in keypoints for the
keypoint RMSE, translation, ADD and ADD-S (so a faceted body of revolution's ADD-S is against the
twin at its best phase, not BOP's against the listed pose), the smallest rotation error over the
symmetries for the rotation (a continuous symmetry's: the angle between the axes). Rig poses: error percentiles. Labels: the keypoint RMSE (mm) of each object's
left_T_object labels in the left camera, pooled over its frames.

A metric with nothing to compare (no rig frame in both, an object without a mesh) is left
out of the dict, never NaN: the dict always passes ``json.dumps(..., allow_nan=False)``.
"""
from __future__ import annotations


import numpy as np
from scipy.spatial import cKDTree

from .errors import StereoObjBAError
from .frames import inv_T, kabsch, make_T, rodrigues, rotation_angle, skew, transform_points
from .io.mesh import load_mesh
from .scene import ObjectModel, Scene, SceneEstimate


def symmetry_transforms(obj: ObjectModel) -> list[np.ndarray]:
    """The object's discrete symmetries S (object frame, 4x4), identity first."""
    out = [np.eye(4)]
    if obj.symmetry.type == "discrete":
        for perm in obj.symmetry.keypoint_permutations:
            out.append(kabsch(obj.keypoints, obj.keypoints[perm]))   # S kp[i] = kp[p[i]]
    return out


def _axis_rotation(obj: ObjectModel, theta: float) -> np.ndarray:
    a, p = obj.symmetry.axis / np.linalg.norm(obj.symmetry.axis), obj.symmetry.point
    R = rodrigues(a * theta)
    return make_T(R, p - R @ p)


def closest_twin(obj: ObjectModel, world_T_est: np.ndarray, world_T_true: np.ndarray) -> np.ndarray:
    """The symmetric twin of the true pose closest to the estimate in keypoint distance (a discrete
    symmetry's twins, or in closed form the phase about a continuous symmetry's axis); for keypoints all
    on the axis, which leave the phase free, the twin nearest in rotation."""
    kp = obj.keypoints
    if obj.symmetry.type == "continuous":
        a = obj.symmetry.axis / np.linalg.norm(obj.symmetry.axis)
        p = obj.symmetry.point
        q = kp - p                                               # about the axis point, object frame
        e = transform_points(world_T_est, kp[None])[0]
        g = (e - world_T_true[:3, 3]) @ world_T_true[:3, :3] - p  # the estimate's keypoints, same frame
        # sum |R(t) q - g|^2 = const - 2 (A cos t + B sin t): R(t) the rotation by t about a
        A = float(np.sum(g * q) - np.sum((q @ a) * (g @ a)))
        B = float(np.sum(g * np.cross(a, q)))
        if np.hypot(A, B) > 1e-9 * np.sum(np.linalg.norm(g, axis=1) * np.linalg.norm(np.cross(a, q), axis=1)) + 1e-300:
            return world_T_true @ _axis_rotation(obj, float(np.arctan2(B, A)))
        M = world_T_true[:3, :3].T @ world_T_est[:3, :3]         # no keypoint off the axis: by rotation
        return world_T_true @ _axis_rotation(obj, float(np.arctan2(np.sum(skew(a) * M), np.trace(M) - a @ M @ a)))
    est = transform_points(world_T_est, kp[None])[0]

    def err(T):
        return np.sum((transform_points(T, kp[None])[0] - est) ** 2)

    return min((world_T_true @ S for S in symmetry_transforms(obj)), key=err)


def axis_angle_deg(obj: ObjectModel, world_T_est: np.ndarray, world_T_true: np.ndarray) -> float:
    """A continuous-symmetry object's rotation error: the angle between the two poses' axes (deg), the
    rotation about the axis being no error."""
    a = obj.symmetry.axis / np.linalg.norm(obj.symmetry.axis)
    c = float((world_T_est[:3, :3] @ a) @ (world_T_true[:3, :3] @ a))
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(world_T_est[:3, :3] @ a, world_T_true[:3, :3] @ a)), c)))


def _mesh_points(scene: Scene, obj: ObjectModel, n: int | None = None) -> np.ndarray | None:
    """The model's vertices as the file stores them (the BOP toolkit's ADD points): every one, or a fixed
    random n of them (for an expectation over many poses)."""
    mesh = load_mesh(scene.root, obj.model, process=False, keypoints=obj.keypoints)
    if mesh is None:
        return None
    v = np.asarray(mesh.vertices, float)
    return v if n is None else _subsample(v, n)


def _subsample(v: np.ndarray, n: int) -> np.ndarray:
    """A fixed random n of the points (all of them if there are no more)."""
    return v[np.random.default_rng(0).choice(len(v), n, replace=False)] if len(v) > n else v


def _percentiles(x: np.ndarray) -> dict:
    if len(x) == 0:
        return {}
    return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90)), "p99": float(np.percentile(x, 99)),
            "max": float(np.max(x))}


def evaluate(scene: Scene, est: SceneEstimate, truth: SceneEstimate) -> dict:
    """Errors of ``est`` against ``truth``: a plain dict (see module docstring)."""
    from .scene import as_estimate, as_scene
    scene, est = as_scene(scene, "evaluate"), as_estimate(est, "evaluate")
    truth = as_estimate(truth, "evaluate", "ground truth")
    out = {"objects": {}, "rig": {}, "static_cameras": {}, "markers": {}}
    # the rig frames solved in both (none: no label or rig metrics, left out rather than NaN)
    common, ie, it = np.intersect1d(np.asarray(est.rig_frames, np.int64), np.asarray(truth.rig_frames, np.int64),
                                    return_indices=True)
    for name, obj in scene.spec.objects.items():
        if name not in est.world_T_object:
            out["objects"][name] = {"solved": False}
            continue
        if name not in truth.world_T_object:
            raise StereoObjBAError(f"ground truth: no pose for object {name!r} (ground_truth.json objects), which "
                                   f"the solution has")
        T = est.world_T_object[name]
        Tt = closest_twin(obj, T, truth.world_T_object[name])
        kp_e = transform_points(T, obj.keypoints[None])[0]
        kp_t = transform_points(Tt, obj.keypoints[None])[0]
        # the rotation error modulo the symmetries: the smallest over the group (BOP's), which is the keypoint
        # twin's for errors under ~90 degrees, not always beyond
        row = {
            "rotation_deg": (axis_angle_deg(obj, T, Tt) if obj.symmetry.type == "continuous" else min(
                float(np.degrees(rotation_angle((inv_T(truth.world_T_object[name] @ S) @ T)[:3, :3])))
                for S in symmetry_transforms(obj))),
            "translation_mm": float(np.linalg.norm(T[:3, 3] - Tt[:3, 3]) * 1e3),
            "keypoint_rmse_mm": float(np.sqrt(np.mean(np.sum((kp_e - kp_t) ** 2, 1))) * 1e3),
        }
        pts = _mesh_points(scene, obj)
        if pts is not None:
            pe = transform_points(T, pts[None])[0]
            pt = transform_points(Tt, pts[None])[0]
            row["add_mm"] = float(np.mean(np.linalg.norm(pe - pt, axis=1)) * 1e3)
            # against the closest twin too (the contract: scorers take the closest), which for a faceted body
            # of revolution is not BOP's ADD-S of the listed pose (its mesh is no symmetry of itself at the
            # twin's phase: 0.07 against 0.17 mm on the simulator's 32-sided cup)
            row["adds_mm"] = float(np.mean(cKDTree(pt).query(pe)[0]) * 1e3)
            row["add_metric"] = "add" if obj.symmetry.type == "none" else "adds"
        # the labels a network sees: left_T_object in every frame solved in both
        if len(common):
            Le = inv_T(est.world_T_left[ie]) @ T
            Lt = inv_T(truth.world_T_left[it]) @ Tt
            ke = transform_points(Le, obj.keypoints[None])
            kt = transform_points(Lt, obj.keypoints[None])
            row["label_keypoint_rmse_mm"] = float(np.sqrt(np.mean(np.sum((ke - kt) ** 2, -1))) * 1e3)
        out["objects"][name] = row
    rot = trans = np.zeros(0)                     # no frame in both: empty percentiles ({}), not NaN
    if len(common):
        d = inv_T(truth.world_T_left[it]) @ est.world_T_left[ie]
        rot, trans = np.degrees(rotation_angle(d[:, :3, :3])), np.linalg.norm(d[:, :3, 3], axis=1) * 1e3
    out["rig"] = {"frames_compared": int(len(common)), "frames_in_truth": int(len(truth.rig_frames)),
                  "rotation_deg": _percentiles(rot), "translation_mm": _percentiles(trans)}
    for n, T in est.world_T_static.items():
        if n in truth.world_T_static:
            d = inv_T(truth.world_T_static[n]) @ T
            out["static_cameras"][n] = {"rotation_deg": float(np.degrees(rotation_angle(d[:3, :3]))),
                                        "translation_mm": float(np.linalg.norm(d[:3, 3]) * 1e3)}
    for t, c in est.marker_corners_world.items():
        if t in truth.marker_corners_world:
            out["markers"][str(t)] = {"corner_rmse_mm": float(np.sqrt(np.mean(np.sum(
                (c - truth.marker_corners_world[t]) ** 2, 1))) * 1e3)}
    kr = [r["keypoint_rmse_mm"] for r in out["objects"].values() if "keypoint_rmse_mm" in r]
    out["mean_keypoint_rmse_mm"] = float(np.mean(kr)) if kr else None
    return out


def pose_nees(est_T: np.ndarray, true_T: np.ndarray, cov: np.ndarray, unobservable=None) -> tuple[float, int]:
    """Normalised estimation error squared xi^T Sigma^-1 xi, xi = Log(est^-1 true) (right perturbation),
    over the observable directions; returns (NEES, degrees of freedom)."""
    from .frames import se3_log
    xi = se3_log(inv_T(est_T) @ true_T)
    if unobservable is not None and len(unobservable):
        U = np.asarray(unobservable)
        xi = xi - (xi @ U.T) @ np.linalg.pinv(U @ U.T) @ U
        return float(xi @ np.linalg.pinv(cov) @ xi), 6 - len(U)
    return float(xi @ np.linalg.solve(cov, xi)), 6


def object_nees(scene: Scene, est: SceneEstimate, truth: SceneEstimate, report) -> dict[str, float]:
    """object -> NEES of its pose against the closest symmetric twin of the truth."""
    out = {}
    for n, o in report.objects.items():
        Tt = closest_twin(scene.spec.objects[n], est.world_T_object[n], truth.world_T_object[n])
        out[n] = pose_nees(est.world_T_object[n], Tt, o.pose, o.unobservable)[0]
    return out


def _num(x, fmt: str = ".3f") -> str:
    """A metric for the table, or "-" when it is missing (None, absent) or not finite: never "nan"."""
    if x is None or not np.isfinite(x):
        return "-"
    return f"{x:{fmt}}"


def format_evaluation(ev: dict) -> str:
    lines = [f"{'object':<16}{'rot deg':>9}{'trans mm':>10}{'kp RMSE mm':>12}{'ADD(-S) mm':>12}{'label kp mm':>13}"]
    for n, r in ev["objects"].items():
        if not r.get("solved", True):
            lines.append(f"{n:<16}  not solved")
            continue
        add = r.get(f"{r.get('add_metric', 'add')}_mm")
        lines.append(f"{n:<16}{_num(r.get('rotation_deg')):>9}{_num(r.get('translation_mm')):>10}"
                     f"{_num(r.get('keypoint_rmse_mm')):>12}{_num(add):>12}{_num(r.get('label_keypoint_rmse_mm')):>13}")
    if ev.get("mean_keypoint_rmse_mm") is not None:
        lines.append(f"mean keypoint RMSE: {ev['mean_keypoint_rmse_mm']:.3f} mm")
    rg = ev.get("rig", {})
    if not rg.get("rotation_deg"):
        if "frames_compared" in rg:
            lines.append(f"rig frames: {rg['frames_compared']} of {rg.get('frames_in_truth', 0)} compared "
                         f"(no rig frame solved in both: no rig or label errors)")
    else:
        lines.append(f"rig frames: {rg['frames_compared']} of {rg['frames_in_truth']} compared; translation mm "
                     f"median {rg['translation_mm']['median']:.2f} p90 {rg['translation_mm']['p90']:.2f} "
                     f"max {rg['translation_mm']['max']:.2f}; rotation deg median {rg['rotation_deg']['median']:.3f} "
                     f"p90 {rg['rotation_deg']['p90']:.3f}")
    for n, r in ev.get("static_cameras", {}).items():
        lines.append(f"static camera {n}: {_num(r.get('rotation_deg'), '.4f')} deg, "
                     f"{_num(r.get('translation_mm'))} mm")
    return "\n".join(lines)
