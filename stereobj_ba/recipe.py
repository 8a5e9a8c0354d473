"""Graph recipes: graphs/*.toml parsed into a frozen :class:`GraphRecipe`.

A recipe is data: noise sigmas in pixels, a robust kernel per measurement
family, which variables are free, the valid-frame rule and the optimiser's
settings. ``load_recipe("default")`` finds a shipped recipe by name;
``load_recipe("my.toml")`` reads a file. graphs/README.md documents every key.
"""
from __future__ import annotations

import math
import os
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from importlib import resources
from pathlib import Path

from .errors import RecipeError

FAMILIES = ("static_corners", "rig_corners", "clicks")
KERNELS = ("none", "huber", "cauchy", "tukey", "geman_mcclure")
MODES = ("joint", "sequential")


@dataclass(frozen=True)
class Noise:
    """Measurement noise (1-sigma). Pixels are raw image pixels."""

    static_bias_px: float = 0.25     # a static camera's per-corner error that repeats in every frame
    static_jitter_px: float = 0.05   # its frame-to-frame part, averaged away over the frames
    rig_corner_px: float = 0.3
    click_px: float = 1.0
    board_corner_m: float = 1e-6     # board corner positions (caliper-measured): known
    rigid_m: float = 1e-6            # keypoint / tag corner to its rigid body (CAD exact)
    estimate: bool = True            # estimate each family's noise from its residuals and re-solve with it


# each kernel's parameter (in sigmas) where a recipe names the kernel without one: 95 % asymptotic efficiency
# at Gaussian noise in one dimension, in GTSAM's parametrisation (Huber 1.345, Cauchy 2.3849, Tukey 4.6851;
# Geman-McClure's weight c^4 / (c^2 + r^2)^2 gives 3.7874). Tukey at Huber's 1.345 gave every click beyond
# 1.345 sigma no weight at all.
DEFAULT_K = {"none": 1.345, "huber": 1.345, "cauchy": 2.3849, "tukey": 4.6851, "geman_mcclure": 3.7874}


@dataclass(frozen=True)
class Kernel:
    """A robust kernel: name in KERNELS and its parameter in sigmas (left out or nan: DEFAULT_K's)."""

    name: str = "none"
    k: float = math.nan

    def __post_init__(self):
        if isinstance(self.k, float) and math.isnan(self.k):
            object.__setattr__(self, "k", DEFAULT_K.get(self.name, DEFAULT_K["none"]))


def is_robust(kernel: Kernel | None) -> bool:
    """Whether a family's kernel (None: no kernel) downweights large residuals at all."""
    return kernel is not None and kernel.name != "none"


DEFAULT_KERNELS = {"static_corners": Kernel(), "rig_corners": Kernel("cauchy", 4.0), "clicks": Kernel("huber", 1.345)}


@dataclass(frozen=True)
class Free:
    """Which variable families are optimised (False: held at the initial value)."""

    static_cameras: bool = True
    markers: bool = True
    rig: bool = True
    objects: bool = True


@dataclass(frozen=True)
class ValidFrames:
    """The paper's rule for usable rig frames: at least min_markers distinct tags or min_corners corners,
    counted over the left and right views together."""

    min_markers: int = 2
    min_corners: int = 8

    def passes(self, n_markers, n_corners):
        """Whether frames with these counts (ints or arrays) are valid: the rule, in one place."""
        return (n_markers >= self.min_markers) | (n_corners >= self.min_corners)


@dataclass(frozen=True)
class Outliers:
    """The click outlier test: chi-square of each click's whitened residual (2 dof) at `confidence`.

    action: "dropped" (the click leaves the graph) or "downweighted" (its sigma times `downweight`).
    """

    enabled: bool = True
    confidence: float = 0.999
    action: str = "dropped"
    downweight: float = 10.0


@dataclass(frozen=True)
class Symmetry:
    """resolve: pick, per (object, frame), the keypoint permutation of a discretely symmetric object
    that fits best, and report it (flags.json relabels)."""

    resolve: bool = True


@dataclass(frozen=True)
class Optimizer:
    max_iterations: int = 100
    relative_error_tol: float = 1e-7    # a chi2 change of 1e-7 relative is statistically nothing
    absolute_error_tol: float = 1e-9
    lambda_upper_bound: float = 1e12   # GTSAM's 1e5 default stalls at iteration 0 with tight rigid sigmas
    lambda_initial: float = 1e-5


@dataclass(frozen=True)
class GraphRecipe:
    """A declarative recipe for the scene's graph (graphs/*.toml, :func:`load_recipe`): joint or
    sequential, the noise model, robust kernels, outlier test, valid-frame rule, which families are free,
    and the optimizer's settings. Frozen; change one with dataclasses.replace or ``with_noise``."""

    name: str
    description: str = ""
    mode: str = "joint"
    noise: Noise = field(default_factory=Noise)
    robust: dict[str, Kernel] = field(default_factory=lambda: dict(DEFAULT_KERNELS))
    free: Free = field(default_factory=Free)
    valid_frames: ValidFrames = field(default_factory=ValidFrames)
    outliers: Outliers = field(default_factory=Outliers)
    symmetry: Symmetry = field(default_factory=Symmetry)
    optimizer: Optimizer = field(default_factory=Optimizer)
    source: str = ""

    def with_noise(self, **kw) -> "GraphRecipe":
        return replace(self, noise=replace(self.noise, **kw))

    def settings_only(self) -> "GraphRecipe":
        """The recipe without what it is called or where its file is: two recipes with equal
        ``settings_only()`` build the same graph."""
        return replace(self, source="", name="", description="")


def _section(cls, data, source: str, section: str, base=None):
    """The table ``section`` of a recipe as a ``cls``, each key checked; keys it leaves out are ``base``'s
    (default: cls's defaults)."""
    where = f"{source}: {section}"
    if not isinstance(data, dict):
        raise RecipeError(f"{where}: expected a table", section)
    names = {f.name: f for f in fields(cls)}
    out = {}
    for k, v in data.items():
        key = f"{section}.{k}"
        if k not in names:
            raise RecipeError(f"{where}: unknown key '{k}' (known: {', '.join(names)})", key)
        default = names[k].default
        want = type(default)
        if want is float and isinstance(v, int) and not isinstance(v, bool):
            try:
                v = float(v)
            except OverflowError:
                raise RecipeError(f"{where}.{k}: must be finite, got an integer of {len(str(abs(v)))} digits",
                                  key) from None
        if not isinstance(v, want) or (want is not bool and isinstance(v, bool)):
            raise RecipeError(f"{where}.{k}: expected {_TOML_TYPES[want]}, got {_toml_type(v)}", key)
        if want is float and not math.isfinite(v):
            raise RecipeError(f"{where}.{k}: must be finite, got {v}", key)
        if want in (int, float) and v <= 0:
            raise RecipeError(f"{where}.{k}: must be positive, got {v}", key)
        if want is int and v > MAX_INT:
            raise RecipeError(f"{where}.{k}: must be at most {MAX_INT}, got {v}", key)
        out[k] = v
    return replace(base, **out) if base is not None else cls(**out)


_TOML_TYPES = {bool: "true or false", int: "an integer", float: "a number", str: "a string", dict: "a table",
               list: "an array"}


def _toml_type(v) -> str:
    """A TOML value's kind in words, as the scene reader names JSON's (an integer, a table, ...)."""
    return next((w for t, w in _TOML_TYPES.items() if isinstance(v, t)), "a date or time")


def parse_recipe(data: dict, source: str = "<recipe>") -> GraphRecipe:
    known = {"name", "description", "mode", "noise", "robust", "free", "valid_frames", "outliers", "symmetry",
             "optimizer"}
    for k in data:
        if k not in known:
            raise RecipeError(f"{source}: unknown key '{k}' (known: {', '.join(sorted(known))})", k)
    for k in ("name", "description", "mode"):
        if k in data and not isinstance(data[k], str):
            raise RecipeError(f"{source}: {k}: expected a string, got {_toml_type(data[k])}", k)
    if "name" in data and not (data["name"].strip() and data["name"].isprintable()):
        raise RecipeError(f"{source}: name: must be printable text on one line, got {data['name']!r}", "name")
    if "robust" in data and not isinstance(data["robust"], dict):
        raise RecipeError(f"{source}: robust: expected a table of families", "robust")
    mode = data.get("mode", "joint")
    if mode not in MODES:
        raise RecipeError(f"{source}: mode: must be {' or '.join(repr(m) for m in MODES)}, got {mode!r}", "mode")
    robust = dict(DEFAULT_KERNELS)
    for fam, kd in data.get("robust", {}).items():
        if fam not in FAMILIES:
            raise RecipeError(f"{source}: robust.{fam}: unknown family (known: {', '.join(FAMILIES)})", f"robust.{fam}")
        if isinstance(kd, dict) and "k" not in kd and kd.get("name") in DEFAULT_K:
            kd = {**kd, "k": DEFAULT_K[kd["name"]]}              # a kernel named alone takes its own k
        kern = _section(Kernel, kd, source, f"robust.{fam}", DEFAULT_KERNELS[fam])     # { k = 2 } keeps Huber
        if kern.name not in KERNELS:
            raise RecipeError(f"{source}: robust.{fam}.name: unknown kernel {kern.name!r} (known: {', '.join(KERNELS)})",
                              f"robust.{fam}.name")
        robust[fam] = kern
    return GraphRecipe(
        name=str(data.get("name", Path(source).stem)),
        description=str(data.get("description", "")),
        mode=mode,
        noise=_noise(data.get("noise", {}), source),
        robust=robust,
        free=_section(Free, data.get("free", {}), source, "free"),
        valid_frames=_section(ValidFrames, data.get("valid_frames", {}), source, "valid_frames"),
        outliers=_outliers(data.get("outliers", {}), source),
        symmetry=_section(Symmetry, data.get("symmetry", {}), source, "symmetry"),
        optimizer=_optimizer(data.get("optimizer", {}), source),
        source=source,
    )


def _optimizer(data, source) -> "Optimizer":
    o = _section(Optimizer, data, source, "optimizer")
    if not 0 < o.lambda_initial <= o.lambda_upper_bound:
        # the line to name: the one of the two the recipe sets (lambda_initial if both)
        which = "lambda_upper_bound" if isinstance(data, dict) and "lambda_initial" not in data else "lambda_initial"
        raise RecipeError(f"{source}: optimizer: lambda_initial ({o.lambda_initial:g}) must be positive and at most "
                          f"lambda_upper_bound ({o.lambda_upper_bound:g})", f"optimizer.{which}")
    return o


MAX_INT = 1_000_000                 # iterations, frame-rule counts: more is a typo, and overflows GTSAM's int
PX_RANGE = (1e-4, 1e4)              # a pixel sigma outside this is a typo (and breaks the arithmetic)
M_RANGE = (1e-12, 1.0)


def _noise(data, source) -> Noise:
    n = _section(Noise, data, source, "noise")
    for k in n.__dataclass_fields__:
        if not k.endswith(("_px", "_m")):         # e.g. the flag `estimate`
            continue
        lo, hi = PX_RANGE if k.endswith("_px") else M_RANGE
        v = getattr(n, k)
        if not lo <= v <= hi:
            raise RecipeError(f"{source}: noise.{k}: must be between {lo:g} and {hi:g}, got {v:g}", f"noise.{k}")
    return n


def _outliers(data, source) -> Outliers:
    o = _section(Outliers, data, source, "outliers")
    if not 0.5 < o.confidence < 1.0:
        raise RecipeError(f"{source}: outliers.confidence: must be between 0.5 and 1, got {o.confidence}",
                          "outliers.confidence")
    if o.action not in ("dropped", "downweighted"):
        raise RecipeError(f"{source}: outliers.action: must be 'dropped' or 'downweighted', got {o.action!r}",
                          "outliers.action")
    if not 1.0 <= o.downweight <= 1e6:
        raise RecipeError(f"{source}: outliers.downweight: a factor on the sigma, between 1 and 1e6, got {o.downweight:g}",
                          "outliers.downweight")
    return o


def _recipes_dir():
    """The shipped recipes: package data when installed; graphs/ beside the package in a source checkout
    (where `python -m pytest` imports the checkout's stereobj_ba, which has no graphs subpackage)."""
    try:
        return resources.files("stereobj_ba.graphs")
    except ModuleNotFoundError:
        return Path(__file__).resolve().parent.parent / "graphs"


# the source of a recipe loaded by its name: no path (a relative "graphs/default.toml" had been taken for a file
# of the current directory, the user's own copy say)
SHIPPED_SOURCE = "<shipped>/"


def shipped_recipes() -> list[str]:
    return sorted(p.name[:-5] for p in _recipes_dir().iterdir() if p.name.endswith(".toml"))


def load_recipe(name_or_path: str | Path = "default") -> GraphRecipe:
    """A shipped recipe by name ("default", "sequential") or a TOML file by path."""
    s = str(name_or_path)
    # a bare shipped name is the shipped recipe, whatever the current directory holds (./default for a file)
    if s.endswith(".toml") or "/" in s or os.sep in s or (Path(s).is_file() and s not in shipped_recipes()):
        p = Path(s)
        if not p.exists():
            raise RecipeError(f"{p}: recipe file not found")
        if not p.is_file():
            raise RecipeError(f"{p}: not a regular file (a recipe is a .toml file)")
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise RecipeError(f"{p}: cannot read: {e}") from None
        source = str(p)
    else:
        res = _recipes_dir() / f"{s}.toml"
        if not res.is_file():
            raise RecipeError(f"no recipe named {s!r} (shipped: {', '.join(shipped_recipes())}; or give a .toml path)")
        text = res.read_text(encoding="utf-8")
        source = f"{SHIPPED_SOURCE}{s}.toml"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise RecipeError(f"{source}: invalid TOML: {e}") from None
    except (RecursionError, ValueError) as e:     # e.g. arrays nested hundreds deep
        raise RecipeError(f"{source}: invalid TOML: {type(e).__name__}: {str(e)[:200]}") from None
    try:
        return parse_recipe(data, source)
    except RecipeError as e:
        line = _toml_line(text, e.key) if e.key else None
        msg = str(e)
        if line is None or not msg.startswith(f"{source}: "):
            raise
        raise RecipeError(f"{source}:{line}: {msg[len(source) + 2:]}", e.key) from None


def _toml_line(text: str, key: str) -> int | None:
    """The 1-based line of a TOML text that sets the dotted ``key`` (e.g. "noise.click_px"), or that sets
    the longest part of it (an inline table ``clicks = {...}`` for "robust.clicks.k", a ``[noise]`` header
    for "noise"); None if none does."""
    want = key.split(".")
    table: list[str] = []
    best, best_len = None, 0
    in_string = None                              # the delimiter of a multi-line string being read

    def names(s):
        return [p.strip().strip('"').strip("'") for p in s.split(".")]
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if in_string:                             # a line inside a multi-line string is no key
            if line.count(in_string) % 2:
                in_string = None
            continue
        if line.startswith("[") and not line.startswith("[["):
            table = names(line.strip("[] \t").split("]")[0])
            path = table
        elif "=" in line and not line.startswith("#"):
            lhs, rhs = line.split("=", 1)
            path = table + names(lhs)
            for q in ('"""', "'''"):
                if rhs.lstrip().startswith(q) and rhs.count(q) % 2:    # opens a multi-line string it does not close
                    in_string = q
        else:
            continue
        m = 0
        while m < min(len(path), len(want)) and path[m] == want[m]:
            m += 1
        if m == len(path) and m > best_len:        # the line sets the key or a table holding it
            best, best_len = n, m
            if m == len(want):
                break
    return best


def held_families(recipe: GraphRecipe) -> list[str]:
    """The variable families the recipe holds at their sequential-pipeline values (``free.*`` false)."""
    return [f.name for f in fields(Free) if not getattr(recipe.free, f.name)]


def checked_recipe(recipe: GraphRecipe) -> GraphRecipe:
    """A recipe made in code, checked as a file's would be (RecipeError naming the key); a family it gives
    no kernel takes default.toml's. Its source is kept."""
    if not isinstance(recipe, GraphRecipe):
        raise RecipeError(f"a recipe is a name, a .toml path or a GraphRecipe, got {type(recipe).__name__}")
    try:
        data = recipe_to_dict(recipe)
    except (TypeError, AttributeError) as e:
        raise RecipeError(f"<recipe made in code>: not a recipe of this version's tables ({e})") from None
    return replace(parse_recipe(data, "<recipe made in code>"), source=recipe.source)


def recipe_to_dict(recipe: GraphRecipe) -> dict:
    """The recipe as the tables of its TOML file: ``parse_recipe`` of it gives the same recipe back.

    A solution's summary keeps it (``recipe_settings``), so covariance and suggestions rebuild the
    very graph the solve used, whether the recipe came from a file, moved since, or was made in code."""
    out = {"name": recipe.name, "description": recipe.description, "mode": recipe.mode}
    for k in ("noise", "free", "valid_frames", "outliers", "symmetry", "optimizer"):
        out[k] = asdict(getattr(recipe, k))
    out["robust"] = {f: asdict(kern) for f, kern in recipe.robust.items()}
    return out


def recipe_source(recipe: GraphRecipe) -> str | None:
    """The file a recipe was read from (absolute), if there is one; None for one made in code or shipped
    (loaded by its name). Informational: later commands rebuild the summary's ``recipe_settings``."""
    src = str(recipe.source)
    if not src or src.startswith(SHIPPED_SOURCE):
        return None
    return str(Path(src).resolve()) if Path(src).is_file() else None


def describe(name: str, source: str | None) -> str:
    """How to name a recipe to the user: 'default' for a shipped one (or one made in code), 'name' (PATH)
    for one from a file (its name is the TOML's ``name`` key, which a copy of a shipped recipe keeps)."""
    src = str(source or "")
    return f"'{name}'" if not src or src.startswith(SHIPPED_SOURCE) else f"'{name}' ({src})"


def solved_recipe(solution, joint: bool = True) -> GraphRecipe:
    """The recipe a solution was solved with: its summary's ``recipe_settings`` (exact), else (older
    solutions) the file ``recipe_source`` or the shipped recipe named ``recipe``.

    joint: a "sequential" solution's graph is the default recipe's (covariance, suggestions)."""
    summary = solution.extra.get("summary") or {}
    name, src, settings = summary.get("recipe", "default"), summary.get("recipe_source"), summary.get("recipe_settings")
    if isinstance(settings, dict):
        recipe = parse_recipe(settings, "solution.json: summary.recipe_settings")
    elif src:
        if not Path(src).is_file():
            raise RecipeError(f"the solution was solved with recipe {name!r} from {src}, which is not there any more: "
                              f"pass that recipe (--graph PATH), or solve again")
        recipe = load_recipe(src)
    elif name in shipped_recipes():
        recipe = load_recipe(name)
    else:
        raise RecipeError(f"the solution was solved with recipe {name!r}, which is not shipped: pass that recipe "
                          f"(--graph PATH)")
    if joint and recipe.mode == "sequential":
        recipe = load_recipe("default")
    return recipe
