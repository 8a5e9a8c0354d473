"""Graph recipes: the shipped ones, TOML files, and rejection of malformed recipes."""
from __future__ import annotations

import tomllib
from dataclasses import replace

import pytest

from stereobj_ba.errors import RecipeError, StereoObjBAError
from stereobj_ba.recipe import FAMILIES, KERNELS, GraphRecipe, Kernel, Noise, _recipes_dir, load_recipe, parse_recipe, shipped_recipes


def test_shipped_recipes_are_found():
    graphs = _recipes_dir()
    names = sorted(p.name for p in graphs.iterdir() if p.name.endswith(".toml"))
    assert names == ["default.toml", "sequential.toml"]
    assert shipped_recipes() == ["default", "sequential"]
    for n in names:
        data = tomllib.loads((graphs / n).read_text(encoding="utf-8"))
        assert data["name"] == n[:-5]


def test_default_recipe():
    r = load_recipe()
    assert r == load_recipe("default")
    assert isinstance(r, GraphRecipe)
    assert r.name == "default" and r.mode == "joint" and r.source == "<shipped>/default.toml"
    assert r.robust["clicks"].name == "huber" and r.robust["clicks"].k == 1.345
    assert r.robust["static_corners"].name == "none"
    assert r.robust["rig_corners"].name == "cauchy" and r.robust["rig_corners"].k == 4.0
    assert set(r.robust) == set(FAMILIES)
    assert r.noise.click_px == 1.0 and r.noise.rig_corner_px == 0.3
    assert r.free.static_cameras and r.free.markers and r.free.rig and r.free.objects
    assert (r.valid_frames.min_markers, r.valid_frames.min_corners) == (2, 8)
    assert r.optimizer.max_iterations == 100 and r.optimizer.lambda_upper_bound == 1e12
    assert isinstance(r.optimizer.lambda_upper_bound, float)


def test_sequential_recipe():
    r = load_recipe("sequential")
    assert r.name == "sequential" and r.mode == "sequential"
    assert r.description.startswith("The StereOBJ-1M paper")


def test_recipes_found_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert load_recipe("sequential").mode == "sequential"
    assert load_recipe("default").robust["clicks"].name == "huber"


def test_shipped_name_not_shadowed_by_a_directory(tmp_path, monkeypatch):
    (tmp_path / "default").mkdir()          # e.g. an output folder
    monkeypatch.chdir(tmp_path)
    assert load_recipe("default").mode == "joint"


def test_shipped_name_not_shadowed_by_a_file_of_that_name(tmp_path, monkeypatch):
    # a bare name is the shipped recipe: a file "default" in the current directory had replaced it (an
    # invalid one failed every solve, a valid one was used without a word); ./default is the file
    (tmp_path / "default").write_text('mode = "sequential"\n')
    monkeypatch.chdir(tmp_path)
    assert load_recipe("default").mode == "joint"
    assert load_recipe("./default").mode == "sequential"


def test_a_kernel_named_alone_takes_its_own_parameter():
    # Tukey at Huber's 1.345 gave every click beyond 1.345 sigma no weight (40 % of good 2-D clicks)
    from stereobj_ba.recipe import DEFAULT_K, Kernel
    for name, k in DEFAULT_K.items():
        assert parse_recipe({"robust": {"clicks": {"name": name}}}).robust["clicks"].k == k
        assert Kernel(name).k == k
    assert DEFAULT_K["tukey"] == pytest.approx(4.6851) and DEFAULT_K["cauchy"] == pytest.approx(2.3849)
    assert parse_recipe({"robust": {"clicks": {"k": 2}}}).robust["clicks"] == Kernel("huber", 2.0)
    assert parse_recipe({"robust": {"clicks": {"name": "tukey", "k": 3}}}).robust["clicks"] == Kernel("tukey", 3.0)


def test_a_huge_integer_is_an_error_not_an_overflow_traceback():
    with pytest.raises(RecipeError, match=r"noise.click_px: must be finite, got an integer of 401 digits"):
        parse_recipe({"noise": {"click_px": 10 ** 400}})
    with pytest.raises(RecipeError, match=r"robust.clicks.k: must be finite"):
        parse_recipe({"robust": {"clicks": {"k": 10 ** 400}}})


@pytest.mark.parametrize("make, match", [
    (lambda R: R(name="x", noise=Noise(click_px=-1.0)), r"noise.click_px: must be positive"),
    (lambda R: R(name=""), r"name: must be printable text"),
    (lambda R: R(name="x", robust={"clicks": Kernel("hubr")}), r"unknown kernel 'hubr'"),
])
def test_a_recipe_made_in_code_is_checked_as_a_files(make, match):
    from stereobj_ba.recipe import checked_recipe
    with pytest.raises(RecipeError, match=match):
        checked_recipe(make(GraphRecipe))
    # a family it gives no kernel takes default.toml's (the graph builder had raised KeyError)
    r = checked_recipe(GraphRecipe(name="x", robust={"clicks": Kernel("cauchy")}))
    assert r.robust["rig_corners"] == load_recipe("default").robust["rig_corners"]
    assert checked_recipe(load_recipe("default")) == load_recipe("default")


def test_toml_path(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('mode = "sequential"\n[noise]\nclick_px = 2\n[robust]\nrig_corners = { name = "cauchy", k = 2.5 }\n'
                 '[free]\nstatic_cameras = false\n[valid_frames]\nmin_markers = 3\n')
    r = load_recipe(p)
    assert r.name == "mine" and r.mode == "sequential" and r.source == str(p)
    assert r.noise.click_px == 2.0 and isinstance(r.noise.click_px, float)
    assert r.noise.rig_corner_px == 0.3                 # unspecified keys keep their defaults
    assert r.robust["rig_corners"].name == "cauchy" and r.robust["rig_corners"].k == 2.5
    assert r.robust["clicks"] == load_recipe("default").robust["clicks"]    # a family left out: default.toml's
    assert r.free.static_cameras is False and r.free.rig is True
    assert r.valid_frames.min_markers == 3
    assert load_recipe(str(p)) == r


def test_shipped_file_by_path_equals_by_name():
    path = _recipes_dir() / "default.toml"
    r = load_recipe(str(path))
    assert r.noise == load_recipe("default").noise and r.robust == load_recipe("default").robust


def test_with_noise():
    r = load_recipe("default")
    r2 = r.with_noise(click_px=3.0)
    assert r2.noise.click_px == 3.0 and r.noise.click_px == 1.0 and r2.robust == r.robust


@pytest.mark.parametrize("kernel", KERNELS)
def test_every_kernel_name_accepted(kernel):
    assert parse_recipe({"robust": {"clicks": {"name": kernel}}}).robust["clicks"].name == kernel


BAD = {
    "unknown-top": ({"nosie": {}}, "nosie"),
    "unknown-noise": ({"noise": {"click_sigma": 1.0}}, "click_sigma"),
    "unknown-free": ({"free": {"camera": True}}, "camera"),
    "unknown-optimizer": ({"optimizer": {"iterations": 5}}, "iterations"),
    "unknown-kernel-key": ({"robust": {"clicks": {"name": "huber", "c": 1}}}, "robust.clicks"),
    "unknown-family": ({"robust": {"board": {"name": "huber"}}}, "robust.board"),
    "unknown-kernel": ({"robust": {"clicks": {"name": "l1"}}}, "robust.clicks.name"),
    "unknown-mode": ({"mode": "batch"}, "mode"),
    "sigma-string": ({"noise": {"click_px": "1.0"}}, "noise.click_px"),
    "sigma-bool": ({"noise": {"click_px": True}}, "noise.click_px"),
    "sigma-negative": ({"noise": {"rig_corner_px": -0.3}}, "noise.rig_corner_px"),
    "sigma-zero": ({"noise": {"static_bias_px": 0}}, "noise.static_bias_px"),
    "kernel-k-negative": ({"robust": {"clicks": {"name": "huber", "k": -1.0}}}, "robust.clicks.k"),
    "kernel-name-int": ({"robust": {"clicks": {"name": 3}}}, "robust.clicks.name"),
    "kernel-not-table": ({"robust": {"clicks": "huber"}}, "robust.clicks"),
    "free-int": ({"free": {"rig": 1}}, "free.rig"),
    "free-string": ({"free": {"rig": "yes"}}, "free.rig"),
    "min-markers-float": ({"valid_frames": {"min_markers": 2.5}}, "valid_frames.min_markers"),
    "min-corners-zero": ({"valid_frames": {"min_corners": 0}}, "valid_frames.min_corners"),
    "iterations-string": ({"optimizer": {"max_iterations": "100"}}, "optimizer.max_iterations"),
    "noise-not-table": ({"noise": [1, 2]}, "noise"),
}

BAD_MORE = {
    "robust-not-table": (({"robust": ["huber"]}, "robust")),
    "robust-int": (({"robust": 3}, "robust")),
    "name-int": (({"name": 3}, "name")),
    "description-list": (({"description": ["x"]}, "description")),
    "sigma-nan": (({"noise": {"click_px": float("nan")}}, "noise.click_px")),
    "sigma-inf": (({"noise": {"rig_corner_px": float("inf")}}, "noise.rig_corner_px")),
    "sigma-huge": (({"noise": {"rig_corner_px": 1e300}}, "noise.rig_corner_px")),
    "sigma-tiny": (({"noise": {"click_px": 1e-300}}, "noise.click_px")),
    "rigid-huge": (({"noise": {"rigid_m": 5.0}}, "noise.rigid_m")),
    "iterations-huge": (({"optimizer": {"max_iterations": 2**63 - 1}}, "optimizer.max_iterations")),
    "name-two-lines": (({"name": "a\nb"}, "name")),           # printed in the solve's one-line summary
    "name-blank": (({"name": "  "}, "name")),
    "lambda-bound-below-initial": (({"optimizer": {"lambda_upper_bound": 1e-9}}, "lambda_upper_bound")),
    "lambda-initial-zero": (({"optimizer": {"lambda_initial": 0.0}}, "lambda_initial")),
}


@pytest.mark.parametrize("data,key", [pytest.param(*v, id=k) for k, v in BAD.items()]
                         + [pytest.param(*v, id=k) for k, v in BAD_MORE.items()])
def test_bad_recipe(data, key):
    with pytest.raises(RecipeError) as ei:
        parse_recipe(data, "mine.toml")
    assert key in str(ei.value) and "mine.toml" in str(ei.value), str(ei.value)
    assert isinstance(ei.value, StereoObjBAError) and isinstance(ei.value, ValueError)


def test_bad_toml_file(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[noise\nclick_px = 1\n")
    with pytest.raises(RecipeError, match="broken.toml.*invalid TOML"):
        load_recipe(p)
    p.write_text("[noise]\nclick_px = -2.0\n")
    with pytest.raises(RecipeError, match=r"broken.toml.*noise.click_px"):
        load_recipe(p)
    p.write_text('[robust]\nclicks = { name = "hubber" }\n')
    with pytest.raises(RecipeError, match=r"robust.clicks.name.*hubber"):
        load_recipe(p)


def test_bad_toml_nan_literal(tmp_path):
    p = tmp_path / "nan.toml"
    p.write_text("[noise]\nclick_px = nan\n")
    with pytest.raises(RecipeError, match="noise.click_px"):
        load_recipe(p)


def test_unknown_recipe_name():
    with pytest.raises(RecipeError) as ei:
        load_recipe("fancy")
    assert "fancy" in str(ei.value) and "default" in str(ei.value) and "sequential" in str(ei.value)


def test_missing_recipe_file(tmp_path):
    with pytest.raises(RecipeError, match="nope.toml: recipe file not found"):
        load_recipe(tmp_path / "nope.toml")
    (tmp_path / "dir.toml").mkdir()
    with pytest.raises(RecipeError, match="dir.toml: not a regular file"):
        load_recipe(tmp_path / "dir.toml")


def test_unreadable_recipe_file(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(RecipeError, match="latin1.toml: cannot read"):
        load_recipe(p)


def test_noise_estimate_flag_is_not_a_sigma():
    assert parse_recipe({"noise": {"estimate": False}}).noise.estimate is False


@pytest.mark.parametrize("name", shipped_recipes())
def test_recipe_settings_round_trip_through_json(name):
    import json
    from dataclasses import replace

    from stereobj_ba.recipe import recipe_to_dict
    r = load_recipe(name).with_noise(click_px=1.7)
    back = parse_recipe(json.loads(json.dumps(recipe_to_dict(r))), "summary")
    assert replace(back, source="") == replace(r, source="")
    assert repr(replace(back, source="")) == repr(replace(r, source=""))


@pytest.mark.parametrize("factor", [0.5, 1e-300, 1e7])
def test_downweight_is_a_factor_of_at_least_one(factor):
    with pytest.raises(RecipeError, match="outliers.downweight"):
        parse_recipe({"outliers": {"downweight": factor}}, "mine.toml")


def test_every_key_left_out_is_default_tomls():
    """graphs/README.md: every key is optional and its default is default.toml's, the robust kernels too
    (a family's table giving only k keeps that family's kernel)."""
    d = load_recipe("default")
    assert parse_recipe({}, "x.toml").settings_only() == replace(d, mode="joint").settings_only()
    r = parse_recipe({"robust": {"clicks": {"k": 2.0}}})
    assert r.robust["clicks"].name == "huber" and r.robust["clicks"].k == 2.0
    assert r.robust["rig_corners"] == d.robust["rig_corners"]


@pytest.mark.parametrize("text, match", [
    ('name = "x"\n\n[noise]\nclick_px = 2.0\n\n[robust]\nclicks = { name = "hubr" }\n\n[optimizer]\nmax_iteration = 5\n',
     r"mine.toml:7: robust.clicks.name: unknown kernel 'hubr'"),
    ('name = "x"\n\n[noise]\nclick_px = 2.0\n\n[optimizer]\nmax_iteration = 5\n',
     r"mine.toml:7: optimizer: unknown key 'max_iteration'"),
    ('nam = "x"\n', r"mine.toml:1: unknown key 'nam'"),
    ('[noise]\n# sigma\nclick_px = -1\n', r"mine.toml:3: noise.click_px: must be positive"),
    ('description = """\nmode = joint\n[noise]\n"""\nmode = "both"\n', r"mine.toml:5: mode: must be 'joint' or 'sequential'"),
    ("[noise]\n'click_px' = -1\n", r"mine.toml:2: noise.click_px"),
    ('[noise]\nclick_px = "1"\n', r"mine.toml:2: noise.click_px: expected a number, got a string$"),
    ('[optimizer]\nmax_iterations = 2.5\n', r"mine.toml:2: optimizer.max_iterations: expected an integer, got a number$"),
    ('name = ["x"]\n', r"mine.toml:1: name: expected a string, got an array$"),
    # a literal string holding triple quotes opens no multi-line string; the bound the recipe sets is named
    ("description = 'quote \"\"\" here'\n[noise]\nclick_px = -1\n", r"mine.toml:3: noise.click_px: must be positive"),
    ('optimizer.lambda_upper_bound = 1e-6\n', r"mine.toml:1: optimizer: lambda_initial"),
])
def test_a_recipe_error_names_the_line_of_its_key(tmp_path, text, match):
    """The file's line of the key (multi-line strings are no keys; quoted keys are read unquoted)."""
    p = tmp_path / "mine.toml"
    p.write_text(text)
    with pytest.raises(RecipeError, match=match):
        load_recipe(p)


def test_a_recipe_nested_too_deep_is_one_error_not_a_traceback(tmp_path):
    p = tmp_path / "deep.toml"
    p.write_text("click_px = " + "[" * 600 + "]" * 600 + "\n")
    with pytest.raises(RecipeError, match="deep.toml: invalid TOML"):
        load_recipe(p)


@pytest.mark.parametrize("name", KERNELS)
def test_vectorised_kernel_weights_are_gtsams(name):
    import numpy as np

    from stereobj_ba.graph.build import _kernel, kernel_weights
    for k in (0.5, 1.345, 4.6851):
        kern = Kernel(name, k)
        u = np.r_[0.0, np.geomspace(1e-6, 100, 400), k]
        m = _kernel(kern)
        want = np.ones_like(u) if m is None else np.array([m.weight(float(x)) for x in u])
        np.testing.assert_allclose(kernel_weights(kern, u), want, rtol=1e-12, atol=1e-15)
