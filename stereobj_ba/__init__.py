"""stereobj-ba: one joint GTSAM factor graph per scene for 6D object-pose labels.

Example:
    >>> import stereobj_ba as sb
    >>> scene = sb.load_scene("data_samples/small")                 # doctest: +SKIP
    >>> result = sb.solve(scene)                                    # doctest: +SKIP
    >>> sb.write_solution(result, "data_samples/small/solution")    # doctest: +SKIP
    >>> report = sb.covariance(scene, result.estimate)              # doctest: +SKIP

The detector and frame suggestion load on first use. solve, covariance and evaluate load at once:
their functions share their modules' names, and a lazy attribute would be shadowed by the
submodule as soon as anything imported it.
"""
from importlib import import_module

from .errors import (InitializationError, RecipeError, SceneFormatError, SolveError, StereoObjBAError,
                     UnderconstrainedError)
from .io.outputs import write_solution
from .io.scene_io import (load_annotations, load_flags, load_ground_truth, load_poses, load_rig_detections,
                          load_scene, load_scene_spec, load_solution, load_static_detections, save_annotations,
                          save_flags, save_ground_truth, save_poses, save_rig_detections, save_scene, save_scene_spec,
                          save_solution, save_static_detections)
from .recipe import GraphRecipe, load_recipe
from .scene import Annotations, Flags, PoseLabels, RigDetections, Scene, SceneEstimate, SceneSpec, StaticDetections
from .solve import SolveResult, solve                      # noqa: E402  (after the light imports)
from .covariance import CovarianceReport, covariance       # noqa: E402
from .evaluate import evaluate                             # noqa: E402

__version__ = "0.1.0"

_LAZY = {
    "detect_tags": "detect", "detect_scene": "detect", "TagDetection": "detect",
    "suggest_frames": "suggest", "Suggestion": "suggest",
    "monte_carlo": "montecarlo",
    "Session": "session", "ClickPrediction": "session", "ClickResult": "session",
}


def __getattr__(name):
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'stereobj_ba' has no attribute {name!r}")


__all__ = [
    "Annotations", "ClickPrediction", "ClickResult", "CovarianceReport", "Flags", "GraphRecipe", "InitializationError", "PoseLabels", "RecipeError",
    "RigDetections", "Scene", "SceneEstimate", "SceneFormatError", "SceneSpec", "Session", "SolveError", "SolveResult",
    "StaticDetections", "StereoObjBAError", "Suggestion", "TagDetection", "UnderconstrainedError", "covariance",
    "detect_scene", "detect_tags", "evaluate", "load_annotations", "load_flags", "load_ground_truth", "load_poses",
    "load_recipe", "load_rig_detections", "load_scene", "load_scene_spec", "load_solution", "load_static_detections",
    "monte_carlo", "save_annotations", "save_flags", "save_ground_truth", "save_poses", "save_rig_detections",
    "save_scene", "save_scene_spec", "save_solution", "save_static_detections", "solve", "suggest_frames",
    "write_solution",
]
