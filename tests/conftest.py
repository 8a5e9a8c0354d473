"""Shared fixtures: a tiny valid scene directory built from plain JSON dicts.

``tiny_scene_files()`` returns {relative path: content}; a ``.json`` file is a
dict (or a raw str), a ``.jsonl`` file is a list of rows, each a dict (or a raw
str, written verbatim, e.g. a truncated line). Tests corrupt one key and then
call ``write_scene``. ``json.dumps`` writes NaN/Infinity literals, as a careless
outside tool would.
"""
from __future__ import annotations

import copy
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(autouse=True, scope="session")
def _ctrl_c_delivered_as_from_a_terminal():
    """The Ctrl-C tests need SIGINT delivered as a terminal delivers it. A suite started in the background
    of a non-interactive shell (``nohup bash run.sh &``) inherits it ignored, and so does every subprocess
    it starts: three Ctrl-C tests then failed, with nothing wrong in the code. Python's own handler is set
    for the session in that case (a subprocess then starts with the default disposition, as from a shell)."""
    import signal
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield


def _eye(t=(0.0, 0.0, 0.0)):
    return [[1.0, 0.0, 0.0, t[0]], [0.0, 1.0, 0.0, t[1]], [0.0, 0.0, 1.0, t[2]], [0.0, 0.0, 0.0, 1.0]]


def _cam(w, h, f, dist):
    return {"width": w, "height": h, "K": [[f, 0.0, w / 2 - 0.5], [0.0, f + 2.0, h / 2 + 0.25], [0.0, 0.0, 1.0]],
            "dist": dist}


def _quad(u, v, r=9.5):
    """Four raw pixel corners TL, TR, BR, BL around (u, v)."""
    return [[u - r, v - r], [u + r, v - r + 0.25], [u + r, v + r], [u - r + 0.125, v + r]]


def tiny_scene_files() -> dict:
    scene = {
        "format": "stereobj-ba.scene/1",
        "name": "tiny",
        "tag_family": "tag36h11",
        "cameras": {
            "static_1": _cam(1920, 1080, 1400.0, [-0.12, 0.05, 1e-3, -5e-4, -0.01]),
            "static_2": _cam(1920, 1080, 1380.0, []),
            "left": _cam(1280, 720, 900.0, [-0.2, 0.08, 1e-4, 2e-4, 0.0, 0.01, 0.002, 0.001]),
            "right": _cam(1280, 720, 905.0, [-0.21, 0.07, 0.0, 0.0]),
        },
        "static_cameras": ["static_1", "static_2"],
        "rig": {"left": "left", "right": "right", "left_T_right": _eye((0.12, 0.0, 0.001))},
        "board": {"tags": {str(i): {"size": 0.08, "world_T_tag": _eye((0.1 * (i % 2), 0.1 * (i // 2), 0.0))}
                           for i in range(4)}},
        "markers": {"3": {"size": 0.045}, "4": {"size": 0.045}, "5": {"size": 0.03}},
        "objects": {
            "hammer": {"model": "models/hammer.ply",
                       "keypoints": [[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.0, 0.02, 0.01], [0.0, 0.0, 0.03]],
                       "symmetry": {"type": "none"}},
            # 180 deg about z: kp0 <-> kp1, kp2 <-> kp3
            "plate": {"model": "models/plate.ply",
                      "keypoints": [[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0], [0.0, 0.03, 0.01], [0.0, -0.03, 0.01]],
                      "symmetry": {"type": "discrete", "keypoint_permutations": [[1, 0, 3, 2]]}},
        },
    }
    board = {str(i): _quad(800 + 60 * i, 500 + 10 * i) for i in range(4)}
    board_1 = {str(i): _quad(800.5 + 60 * i, 500.5 + 10 * i) for i in range(4)}
    static_1 = [
        {"frame": 0, "target": "board", "tags": board},
        {"frame": 1, "target": "board", "tags": board_1},
        {"frame": 10, "target": "markers", "tags": {"3": _quad(700.25, 400.5), "4": _quad(900.0, 410.0)}},
    ]
    static_2 = [
        {"frame": 3, "target": "board", "tags": {"0": _quad(600, 300), "2": _quad(640, 360)}},
        {"frame": 7, "target": "markers", "tags": {"3": _quad(500, 300), "5": _quad(520, 330)}},
        {"frame": 8, "target": "markers", "tags": {}},
    ]
    rig = [
        {"frame": 100, "stamp": 3.25, "left": {"3": _quad(300, 200), "4": _quad(350, 220), "5": _quad(400, 240)},
         "right": {"3": _quad(260, 201), "4": _quad(310, 221)}},
        {"frame": 101, "left": {"3": _quad(301, 200)}, "right": {}},
        {"frame": 105, "stamp": 3.5, "right": {"5": _quad(410, 250)}},
        {"frame": 106, "stamp": 3.55, "left": {"4": _quad(352, 222), "5": _quad(402, 242)},
         "right": {"4": _quad(312, 223), "5": _quad(362, 243)}},
    ]
    annotations = [
        {"object": "hammer", "frame": 100, "view": "left", "keypoint": 0, "uv": [320.5, 210.25]},
        {"object": "hammer", "frame": 100, "view": "right", "keypoint": 0, "uv": [280.0, 211.0]},
        {"object": "plate", "frame": 100, "view": "left", "keypoint": 3, "uv": [500.0, 300.0], "sigma_px": 2.5},
        {"object": "plate", "frame": 106, "view": "right", "keypoint": 1, "uv": [510.0, 310.0]},
        {"object": "hammer", "frame": 106, "view": "left", "keypoint": 2, "uv": [330.0, 215.0], "sigma_px": 0.75},
    ]
    return {
        "scene.json": scene,
        "detections/static_1.jsonl": static_1,
        "detections/static_2.jsonl": static_2,
        "detections/rig.jsonl": rig,
        "annotations.jsonl": annotations,
    }


def write_scene(root, files: dict) -> Path:
    """Write ``files`` (as from tiny_scene_files, maybe corrupted) under ``root``."""
    root = Path(root)
    for rel, content in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if rel.endswith(".jsonl"):
            p.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in content))
        else:
            p.write_text(content if isinstance(content, str) else json.dumps(content, indent=1))
    return root


@pytest.fixture
def scene_files():
    return copy.deepcopy(tiny_scene_files())


@pytest.fixture
def scene_dir(tmp_path, scene_files):
    return write_scene(tmp_path / "tiny", scene_files)


def nees_over_scenes(tmp_path_factory, n: int, first_seed: int, rng_seed: int, n_frames: int | None = None):
    """Object NEES over n simulated small scenes, each with per-family noise scaled by 0.5-2x (log-uniform):
    simulate, write, load, solve, covariance (the honesty checks of test_covariance and test_slow)."""
    import stereobj_ba as sb
    from stereobj_ba.evaluate import object_nees
    from stereobj_ba.simulate import SimNoise, simulate
    from stereobj_ba.simulate import write_scene as write_sim

    rng = np.random.default_rng(rng_seed)
    nees = []
    for i in range(n):
        f = np.exp(rng.uniform(np.log(0.5), np.log(2.0), 3))
        d = tmp_path_factory.mktemp(f"nees{first_seed + i}")
        sim = simulate("small", first_seed + i, SimNoise().family_scaled(*f), n_frames=n_frames)
        write_sim(sim, d)
        scene = sb.load_scene(d)
        sol = sb.solve(scene).estimate
        nees += list(object_nees(scene, sol, sim.truth, sb.covariance(scene, sol)).values())
    return np.array(nees)


def few_clicks(scene, name: str, n: int, offset=None):
    """``scene`` with object ``name`` clicked only in the first ``n`` left-view clicks of its first
    annotated frame, ``offset`` (px, optional) added to the first of them. Returns (scene, that click's
    row in the new annotations)."""
    ann = scene.annotations
    m = ann.object == name
    keep = ~m
    keep[np.flatnonzero(m & (ann.frame == ann.frame[m][0]) & (ann.view == 0))[:n]] = True
    a = ann.select(keep)
    k = int(np.flatnonzero(a.object == name)[0])
    if offset is not None:
        uv = a.uv.copy()
        uv[k] += offset
        a = replace(a, uv=uv)
    return replace(scene, annotations=a), k


@pytest.fixture(scope="session")
def small(tmp_path_factory):
    """A small simulated scene (seed 11, 80 rig frames) and its truth, shared read-only by the test modules."""
    import stereobj_ba as sb
    from stereobj_ba.simulate import simulate, write_scene
    d = tmp_path_factory.mktemp("small")
    sim = simulate("small", 11, n_frames=80)
    write_scene(sim, d)
    return sb.load_scene(d), sim.truth
