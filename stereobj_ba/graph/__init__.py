"""Pure builders: measurement tables + an estimate -> GTSAM graph fragments and Values.

One small function per factor family (static.py, markers.py, rig.py,
objects.py). Each returns a :class:`Fragment`: a NonlinearFactorGraph plus the
measurement rows its factors came from, so residuals, robust flags and an
incremental session can map factors back to file lines. :func:`build_graph`
composes the fragments a recipe asks for.
"""
from .build import Fragment, GraphBundle, build_graph, initial_values, noise_models

__all__ = ["Fragment", "GraphBundle", "build_graph", "initial_values", "noise_models"]
