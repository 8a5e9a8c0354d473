"""Fuzz the readers through the CLI: every generated bad input is one line naming the file, exit 2,
no traceback, and no solution written."""
from __future__ import annotations

import copy
import math
import shutil
import tempfile
from pathlib import Path

from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import tiny_scene_files, write_scene
from stereobj_ba.cli import main

JSONL = ["detections/static_1.jsonl", "detections/static_2.jsonl", "detections/rig.jsonl", "annotations.jsonl"]
WRONG_TYPES = ["a string", None, True, [], {}, [[1, 2]]]


def _paths(obj, prefix=()):
    """Every (path, value) inside a JSON value."""
    yield prefix, obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


def _set(obj, path, value):
    for p in path[:-1]:
        obj = obj[p]
    obj[path[-1]] = value


def _del(obj, path):
    for p in path[:-1]:
        obj = obj[p]
    del obj[path[-1]]


# keys whose removal the contract forbids (optional ones: stamp, sigma_px, symmetry, a rig view)
REQUIRED = {"format", "name", "tag_family", "cameras", "static_cameras", "rig", "board", "markers", "objects",
            "width", "height", "K", "dist", "left", "right", "left_T_right", "tags", "size", "world_T_tag",
            "model", "keypoints", "type", "keypoint_permutations", "frame", "target", "object", "view",
            "keypoint", "uv"}


@st.composite
def bad_scene(draw):
    files = copy.deepcopy(tiny_scene_files())
    kind = draw(st.sampled_from(["truncate", "delete", "wrong_type", "version", "unknown_object", "bad_keypoint",
                                 "shape", "non_rigid", "negative_size", "non_finite", "three_corners",
                                 "duplicate_frame", "bad_view", "bad_target", "bad_dist", "garbage_line"]))
    scene = files["scene.json"]
    if kind == "truncate":
        name = draw(st.sampled_from(JSONL))
        i = draw(st.integers(0, len(files[name]) - 1))
        import json
        text = json.dumps(files[name][i])
        files[name][i] = text[:draw(st.integers(1, len(text) - 1))]
        return files, name
    if kind == "garbage_line":
        name = draw(st.sampled_from(JSONL))
        files[name].insert(draw(st.integers(0, len(files[name]))),
                           draw(st.sampled_from(["[1, 2]", "42", '"text"', "null", "{'single': 'quotes'}", "{,}"])))
        return files, name
    if kind == "delete":
        name = draw(st.sampled_from(["scene.json"] + JSONL))
        paths = [p for p, _ in _paths(files[name]) if p and isinstance(p[-1], str) and p[-1] in REQUIRED
                 and not (name == "detections/rig.jsonl" and p[-1] in ("left", "right"))
                 and not (name == "scene.json" and len(p) >= 2 and p[-2] == "tags")]
        _del(files[name], draw(st.sampled_from(paths)))
        return files, name
    if kind == "wrong_type":
        name = draw(st.sampled_from(["scene.json"] + JSONL))
        leaves = [p for p, v in _paths(files[name]) if p and (isinstance(v, (int, float, str)) and not isinstance(v, bool))
                  and not (isinstance(p[-1], str) and p[-1] in ("name", "model", "tag_family"))]
        path = draw(st.sampled_from(leaves))
        old = None
        obj = files[name]
        for p in path:
            obj = obj[p]
        old = obj
        choices = [w for w in WRONG_TYPES if type(w) is not type(old)]
        if isinstance(old, (int, float)):
            choices = [w for w in choices if not isinstance(w, bool)] + [True]
        _set(files[name], path, draw(st.sampled_from(choices)))
        return files, name
    if kind == "version":
        target = draw(st.sampled_from(["stereobj-ba.scene/2", "stereobj-ba.scene/0", "other/1", ""]))
        scene["format"] = target
        return files, "scene.json"
    if kind == "unknown_object":
        i = draw(st.integers(0, len(files["annotations.jsonl"]) - 1))
        files["annotations.jsonl"][i]["object"] = draw(st.sampled_from(["nail", "Hammer", "", "plate "]))
        return files, "annotations.jsonl"
    if kind == "bad_keypoint":
        i = draw(st.integers(0, len(files["annotations.jsonl"]) - 1))
        files["annotations.jsonl"][i]["keypoint"] = draw(st.sampled_from([4, 5, 100, -1]))
        return files, "annotations.jsonl"
    if kind == "shape":
        what = draw(st.sampled_from(["K", "T", "kp", "uv", "lTr"]))
        if what == "K":
            cam = draw(st.sampled_from(sorted(scene["cameras"])))
            scene["cameras"][cam]["K"] = scene["cameras"][cam]["K"][:2]
        elif what == "T":
            t = draw(st.sampled_from(sorted(scene["board"]["tags"])))
            scene["board"]["tags"][t]["world_T_tag"] = scene["board"]["tags"][t]["world_T_tag"][:3]
        elif what == "kp":
            scene["objects"]["hammer"]["keypoints"][1] = [0.1, 0.2]
        elif what == "lTr":
            scene["rig"]["left_T_right"] = [row[:3] for row in scene["rig"]["left_T_right"]]
        else:
            files["annotations.jsonl"][0]["uv"] = [1.0, 2.0, 3.0]
            return files, "annotations.jsonl"
        return files, "scene.json"
    if kind == "non_rigid":
        s = draw(st.floats(1.01, 3.0))
        which = draw(st.sampled_from(["board", "rig"]))
        T = scene["board"]["tags"]["0"]["world_T_tag"] if which == "board" else scene["rig"]["left_T_right"]
        T[0][0] *= s
        return files, "scene.json"
    if kind == "negative_size":
        v = draw(st.sampled_from([0.0, -0.045, -1]))
        if draw(st.booleans()):
            scene["markers"]["3"]["size"] = v
        else:
            scene["board"]["tags"]["1"]["size"] = v
        return files, "scene.json"
    if kind == "non_finite":
        bad = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        name = draw(st.sampled_from(["scene.json", "annotations.jsonl", "detections/rig.jsonl", "detections/static_1.jsonl"]))
        if name == "scene.json":
            scene["cameras"]["left"]["K"][0][2] = bad
        elif name == "annotations.jsonl":
            files[name][draw(st.integers(0, len(files[name]) - 1))]["uv"][draw(st.integers(0, 1))] = bad
        elif name == "detections/rig.jsonl":
            files[name][0]["left"]["3"][draw(st.integers(0, 3))][0] = bad
        else:
            files[name][0]["tags"]["0"][draw(st.integers(0, 3))][1] = bad
        return files, name
    if kind == "three_corners":
        name = draw(st.sampled_from(["detections/rig.jsonl", "detections/static_1.jsonl"]))
        if name == "detections/rig.jsonl":
            files[name][0]["left"]["3"] = files[name][0]["left"]["3"][:3]
        else:
            files[name][0]["tags"]["2"] = files[name][0]["tags"]["2"][:3]
        return files, name
    if kind == "duplicate_frame":
        name = draw(st.sampled_from(["detections/rig.jsonl", "detections/static_1.jsonl", "detections/static_2.jsonl"]))
        files[name].append(copy.deepcopy(files[name][draw(st.integers(0, len(files[name]) - 1))]))
        return files, name
    if kind == "bad_view":
        files["annotations.jsonl"][0]["view"] = draw(st.sampled_from(["middle", "LEFT", "", "l"]))
        return files, "annotations.jsonl"
    if kind == "bad_target":
        files["detections/static_2.jsonl"][0]["target"] = draw(st.sampled_from(["wall", "Board", "marker"]))
        return files, "detections/static_2.jsonl"
    # bad_dist
    scene["cameras"]["static_1"]["dist"] = [0.1] * draw(st.sampled_from([1, 2, 3, 6, 7, 9, 13, 15]))
    return files, "scene.json"


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=bad_scene())
def test_bad_input_is_one_line_exit_2(case):
    files, name = case
    root = Path(tempfile.mkdtemp(prefix="fuzz-"))
    try:
        write_scene(root, files)
        r = CliRunner().invoke(main, ["solve", str(root)])
        assert r.exit_code == 2, (name, r.output, r.exception)
        msg = r.output.strip()
        assert "Traceback" not in r.output and len(msg.splitlines()) == 1, r.output
        assert Path(name).name in msg, (name, msg)
        assert not (root / "solution").exists()
    finally:
        shutil.rmtree(root, ignore_errors=True)
