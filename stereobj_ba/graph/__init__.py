"""Pure builders: measurement tables + an estimate -> GTSAM graph fragments and Values.

One small function per factor family, in build.py (static_fragment, markers_fragment,
rig_fragment, clicks_fragment, objects_fragment, gauge_fragment, fixed_fragment). Each returns a :class:`Fragment`: a NonlinearFactorGraph plus the
measurement rows its factors came from, so residuals, robust flags and an
incremental session can map factors back to file lines. :func:`build_graph`
composes the fragments a recipe asks for.
"""
from .build import Fragment, GraphBundle, build_graph, initial_values, noise_models

__all__ = ["Fragment", "GraphBundle", "build_graph", "initial_values", "noise_models"]
