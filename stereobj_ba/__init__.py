"""stereobj-ba: one joint GTSAM factor graph per scene for 6D object-pose labels.

Example:
    >>> import stereobj_ba as sb
    >>> scene = sb.load_scene("data_samples/small")                 # doctest: +SKIP
    >>> result = sb.solve(scene)                                    # doctest: +SKIP
    >>> sb.write_solution(result, "data_samples/small/solution")    # doctest: +SKIP
    >>> report = sb.covariance(scene, result.estimate)              # doctest: +SKIP

Every name below but the exceptions loads on first use, so `import stereobj_ba` (and the
command line's start, its --help, a Ctrl-C in its first second) costs no gtsam, OpenCV or
scipy import. Three functions share their modules' names (solve, covariance, evaluate): the
package keeps the function when the import system binds the submodule of that name
(_Package.__setattr__), so `stereobj_ba.solve` is always the function; the modules are
`importlib.import_module("stereobj_ba.solve")` and so on.
"""
import sys
import types
from importlib import import_module

from .errors import (InitializationError, RecipeError, SceneFormatError, SolveError, StereoObjBAError,
                     UnderconstrainedError)

__version__ = "0.1.0"

_SCENE_IO = ("load_annotations", "load_flags", "load_ground_truth", "load_poses", "load_rig_detections",
             "load_scene", "load_scene_spec", "load_solution", "load_static_detections", "save_annotations",
             "save_flags", "save_ground_truth", "save_poses", "save_rig_detections", "save_scene",
             "save_scene_spec", "save_solution", "save_static_detections")
_LAZY = {
    **dict.fromkeys(_SCENE_IO, "io.scene_io"),
    "write_solution": "io.outputs",
    "GraphRecipe": "recipe", "load_recipe": "recipe",
    **dict.fromkeys(("Annotations", "Flags", "PoseLabels", "RigDetections", "Scene", "SceneEstimate", "SceneSpec",
                     "StaticDetections"), "scene"),
    "SolveResult": "solve", "solve": "solve",
    "CovarianceReport": "covariance", "covariance": "covariance",
    "evaluate": "evaluate",
    "detect_tags": "detect", "detect_scene": "detect", "TagDetection": "detect",
    "suggest_frames": "suggest", "Suggestion": "suggest",
    "monte_carlo": "montecarlo",
    "Session": "session", "ClickPrediction": "session", "ClickResult": "session",
}
_SHADOWED = frozenset(name for name, module in _LAZY.items() if name == module)


class _Package(types.ModuleType):
    def __setattr__(self, name, value):
        if name in _SHADOWED and isinstance(value, types.ModuleType):
            return          # the import system binding submodule `solve`: the name stays the function
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


def __getattr__(name):
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'stereobj_ba' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = ["InitializationError", "RecipeError", "SceneFormatError", "SolveError", "StereoObjBAError",
           "UnderconstrainedError"]
__all__ += sorted(_LAZY)
