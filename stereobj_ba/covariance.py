"""Marginal covariances of the joint graph: object poses and keypoints.

Pose covariances are GTSAM's: body frame, tangent [rx, ry, rz, tx, ty, tz] of a
right perturbation, world_T_true = world_T_est * Exp(xi). A keypoint's world
covariance follows through d(world_T_object * p) / d xi = R [-[p]x, I].
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import gtsam
import numpy as np

from . import keys
from .errors import UnderconstrainedError
from .frames import kabsch, skew, tag_corners_local
from .graph import build_graph
from .measurements import build_measurements
from .recipe import GraphRecipe, Kernel
from .scene import Scene, SceneEstimate


@dataclass(frozen=True)
class ObjectCovariance:
    """pose: (6, 6) body-frame covariance; keypoints: (n_kp, 3, 3) world-frame covariances (m^2)."""

    name: str
    pose: np.ndarray
    keypoints: np.ndarray

    @property
    def keypoint_rmse_m(self) -> float:
        """sqrt(mean_k trace(Sigma_k)): the expected keypoint RMSE."""
        return float(np.sqrt(np.mean(np.trace(self.keypoints, axis1=1, axis2=2))))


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


def _marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, scene: Scene) -> gtsam.Marginals:
    try:
        return gtsam.Marginals(graph, values)
    except RuntimeError as e:
        import re
        m = re.search(r"Symbol:\s*([a-zA-Z])(\d+)", str(e))
        label = keys.key_label(gtsam.symbol(m.group(1), int(m.group(2))), scene.spec.static_cameras,
                               list(scene.spec.objects)) if m else "a variable"
        raise UnderconstrainedError(label, "the data does not determine it (indeterminant linear system)") from None


def object_covariances(scene: Scene, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> dict[str, ObjectCovariance]:
    """Marginal pose and keypoint covariances of every object in the graph."""
    marg = _marginals(graph, values, scene)
    out = {}
    for oi, (name, obj) in enumerate(scene.spec.objects.items()):
        k = keys.O(oi)
        if not values.exists(k):
            continue
        P = np.asarray(marg.marginalCovariance(k))
        T = values.atPose3(k).matrix()
        out[name] = ObjectCovariance(name, P, keypoint_covariances(T, obj.keypoints, P))
    return out


def covariance_at(scene: Scene, recipe: GraphRecipe, estimate: SceneEstimate, *, robust: bool = False,
                  meas=None) -> dict[str, ObjectCovariance]:
    """Object covariances of the recipe's graph linearised at ``estimate``.

    With ``estimate`` = the ground truth and the recipe's noise = the true noise, this is the
    Cramer-Rao bound of the joint model (used by bench/bench_solve.py).
    """
    if not robust:
        recipe = replace(recipe, robust={f: Kernel() for f in recipe.robust})
    meas = meas or build_measurements(scene, recipe)
    squares = {t: kabsch(tag_corners_local(scene.spec.markers[t]), c) for t, c in estimate.marker_corners_world.items()}
    bundle = build_graph(scene, meas, recipe, estimate, squares)
    return object_covariances(scene, bundle.graph, bundle.values)
