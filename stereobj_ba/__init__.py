"""stereobj-ba: one joint GTSAM factor graph per scene for 6D object-pose labels.

Example:
    >>> import stereobj_ba as sb
    >>> scene = sb.load_scene("data_samples/small")                 # doctest: +SKIP
    >>> result = sb.solve(scene)                                    # doctest: +SKIP
    >>> sb.write_solution(result, "data_samples/small/solution")    # doctest: +SKIP
"""
from .errors import (InitializationError, RecipeError, SceneFormatError, SolveError, StereoObjBAError,
                     UnderconstrainedError)
from .covariance import CovarianceReport, covariance
from .evaluate import evaluate
from .io.outputs import write_solution
from .io.scene_io import (load_annotations, load_flags, load_ground_truth, load_poses, load_rig_detections,
                          load_scene, load_scene_spec, load_solution, load_static_detections, save_annotations,
                          save_flags, save_ground_truth, save_poses, save_rig_detections, save_scene, save_scene_spec,
                          save_solution, save_static_detections)
from .recipe import GraphRecipe, load_recipe
from .scene import Annotations, Flags, PoseLabels, RigDetections, Scene, SceneEstimate, SceneSpec, StaticDetections
from .solve import SolveResult, solve

__version__ = "0.1.0"

__all__ = [
    "CovarianceReport", "covariance", "Annotations", "Flags", "GraphRecipe", "InitializationError", "PoseLabels", "RecipeError", "RigDetections",
    "Scene", "SceneEstimate", "SceneFormatError", "SceneSpec", "SolveError", "SolveResult", "StaticDetections",
    "StereoObjBAError", "UnderconstrainedError", "evaluate", "load_annotations", "load_flags", "load_ground_truth",
    "load_poses", "load_recipe", "load_rig_detections", "load_scene", "load_scene_spec", "load_solution",
    "load_static_detections", "save_annotations", "save_flags", "save_ground_truth", "save_poses",
    "save_rig_detections", "save_scene", "save_scene_spec", "save_solution", "save_static_detections", "solve",
    "write_solution",
]
