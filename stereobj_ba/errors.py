"""The exceptions of stereobj-ba: one base class, specific subclasses.

Every message names what a user can act on: the file, the 1-based line of a
.jsonl file and the key, or the graph variable (see :func:`keys.key_label`).
"""
from __future__ import annotations


class StereoObjBAError(Exception):
    """Base class of every error stereobj-ba raises on purpose."""


class SceneFormatError(StereoObjBAError, ValueError):
    """A scene file breaks the contract of docs/scene-format (file, line, key)."""

    def __init__(self, file: str, message: str, *, line: int | None = None, key: str | None = None):
        self.file = str(file)
        self.line = line
        self.key = key
        self.reason = message
        where = self.file + (f":{line}" if line is not None else "")
        what = f" key '{key}':" if key else ""
        super().__init__(f"{where}:{what} {message}")


class RecipeError(StereoObjBAError, ValueError):
    """A graph recipe (graphs/*.toml) is malformed. key: the dotted key it is about, if one (e.g.
    "noise.click_px"), so the loader can name its line."""

    def __init__(self, message: str, key: str | None = None):
        self.key = key
        super().__init__(message)


class InitializationError(StereoObjBAError):
    """The sequential pipeline could not seed a variable (names it)."""


class UnderconstrainedError(StereoObjBAError):
    """A variable is not determined by the data (names it with key_label)."""

    def __init__(self, label: str, message: str):
        self.label = label
        super().__init__(f"{label}: {message}")


class SolveError(StereoObjBAError):
    """The optimiser failed; wraps GTSAM's bare RuntimeError with the variable named."""
