"""Which frames to annotate: the paper's FPS vs the information method, with a simulated annotator.

For each seed: a paperlike scene (shortened to --frames rig frames); one object's clicks are removed,
then a simulated annotator (stereobj_ba.simulate.annotate: every visible keypoint in the left view,
the right view with probability 0.6, click noise of the scene) clicks frames chosen by
- fps: farthest point sampling of the camera positions (the paper's way), or
- information: `suggest_frames(..., method="information")` after each re-solve,
starting from the same 2 FPS frames. After each addition the scene is re-solved and the object's
predicted keypoint RMSE (covariance) and actual RMSE (vs ground truth) recorded. The figure of merit:
how many information-chosen frames reach the RMSE that 20 FPS-chosen frames give.

Usage:
    python bench/bench_suggest.py [--seeds 1 2 3 4 5] [--frames 700] [--object bracket] [--target 20]
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

import stereobj_ba as sb
from stereobj_ba.scene import Annotations
from stereobj_ba.simulate import annotate, simulate, write_scene
from stereobj_ba.suggest import suggest_frames


def concat(a: Annotations, b: Annotations) -> Annotations:
    out = Annotations(*(np.concatenate([getattr(a, f), getattr(b, f)]) for f in a.__dataclass_fields__))
    return replace(out, line=np.arange(1, len(out) + 1))


def run(scene, sim, name, frames, clicks_for):
    ann = scene.annotations.select(scene.annotations.object != name)
    for f in frames:
        ann = concat(ann, clicks_for(f))
    sc = replace(scene, annotations=ann)
    r = sb.solve(sc)
    rep = sb.covariance(sc, r.estimate)
    ev = sb.evaluate(sc, r.estimate, sim.truth)
    return sc, r, rep.objects[name].keypoint_rmse_m, ev["objects"][name]["keypoint_rmse_mm"] / 1e3, rep


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--frames", type=int, default=700)
    ap.add_argument("--object", default="bracket")
    ap.add_argument("--target", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("bench/out/suggest"))
    args = ap.parse_args()
    results = []
    for seed in args.seeds:
        sim = simulate("paperlike", seed, n_frames=args.frames)
        d = args.out / f"seed{seed}"
        write_scene(sim, d)
        scene = sb.load_scene(d)
        name = args.object
        cache = {}

        def clicks_for(f, seed=seed, sim=sim, name=name, cache=cache):
            if f not in cache:
                cache[f] = annotate(sim, name, [f], np.random.default_rng([seed, f]))
            return cache[f]

        # the two seed frames, and the FPS order, from a solve of the scene without this object's clicks
        # but with the seed frames (FPS needs only camera positions)
        base = replace(scene, annotations=scene.annotations.select(scene.annotations.object != name))
        first = sim.truth.extra["noise"]["annotated_frames"][name][:2]
        sc, r, _, _, rep = run(scene, sim, name, first, clicks_for)
        fps_order = list(first) + [s.frame for s in suggest_frames(sc, r.estimate, name, args.target - 2, "fps",
                                                                    report=rep)]
        curve_fps = {}
        for n in range(2, args.target + 1, 2):
            _, _, pred, act, _ = run(scene, sim, name, fps_order[:n], clicks_for)
            curve_fps[n] = (pred, act)
        goal = curve_fps[args.target][0]
        chosen = list(first)
        curve_info = {}
        sc, r, pred, act, rep = run(scene, sim, name, chosen, clicks_for)
        curve_info[2] = (pred, act)
        while len(chosen) < args.target and pred > goal:
            nxt = suggest_frames(sc, r.estimate, name, 1, "information", report=rep)
            if not nxt:
                break
            chosen.append(nxt[0].frame)
            sc, r, pred, act, rep = run(scene, sim, name, chosen, clicks_for)
            curve_info[len(chosen)] = (pred, act)
        reached = min((n for n, (p, _) in curve_info.items() if p <= goal), default=None)
        results.append(dict(seed=seed, fps=curve_fps, info=curve_info, goal=goal, reached=reached))
        print(f"seed {seed}: {args.target} FPS frames -> predicted {goal * 1e3:.3f} mm (actual "
              f"{curve_fps[args.target][1] * 1e3:.3f}); information reaches it with "
              f"{reached if reached else '>' + str(args.target)} frames", flush=True)
        print("   FPS  n: " + "  ".join(f"{n}:{p * 1e3:.3f}" for n, (p, _) in curve_fps.items()))
        print("   info n: " + "  ".join(f"{n}:{p * 1e3:.3f}" for n, (p, _) in curve_info.items()))
        del base
    need = [r["reached"] or args.target for r in results]
    print()
    print(f"frames needed to reach the keypoint RMSE of {args.target} FPS frames: information "
          f"{', '.join(str(n) for n in need)} (mean {np.mean(need):.1f}; {100 * (1 - np.mean(need) / args.target):.0f}% "
          f"fewer on average, {100 * (1 - max(need) / args.target):.0f}% fewer in the worst scene)")
    (args.out / "bench_suggest.json").write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
