"""Benchmark of `solve` on paperlike scenes: stage times, joint vs sequential accuracy, Cramer-Rao bound.

For each seed: simulate a paperlike scene (2,100 stereo frames, 5 objects), run
`stereobj-ba solve` end to end in a subprocess (load, initialise, build,
optimise, write; wall time measured outside), the same with `--graph
sequential`, score both against the ground truth, and compute the Cramer-Rao
bound: the marginal covariance of the same joint graph linearised at the
ground truth with the simulator's true noise (no robust kernel), as the
expected keypoint RMSE sqrt(mean_k trace Sigma_k) per object.

Usage:
    python bench/bench_solve.py [--seeds 1 2 3 4 5] [--out bench/out]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

import stereobj_ba as sb
from stereobj_ba.covariance import covariance_at
from stereobj_ba.simulate import simulate, write_scene


def true_noise_recipe(truth):
    nz = truth.extra["noise"]
    return sb.load_recipe("default").with_noise(static_bias_px=nz["static_bias_px"],
                                                static_jitter_px=nz["static_jitter_px"],
                                                rig_corner_px=nz["rig_corner_px"], click_px=nz["click_px"])


def cramer_rao(scene, truth, frames):
    """Expected keypoint RMSE (m) per object at the truth with the true noise."""
    i = np.searchsorted(truth.rig_frames, frames)
    at = replace(truth, rig_frames=truth.rig_frames[i], world_T_left=truth.world_T_left[i])
    return {n: c.keypoint_rmse_m for n, c in covariance_at(scene, true_noise_recipe(truth), at).items()}


def run_solve(scene_dir: Path, graph: str, out: Path):
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "stereobj_ba.cli", "solve", str(scene_dir), "--graph", graph,
                        "--out", str(out)], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode:
        raise SystemExit(f"solve failed: {p.stderr}")
    return wall, sb.load_solution(out / "solution.json")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--out", type=Path, default=Path("bench/out"))
    ap.add_argument("--preset", default="paperlike")
    args = ap.parse_args()
    rows = []
    for seed in args.seeds:
        d = args.out / f"{args.preset}_{seed}"
        write_scene(simulate(args.preset, seed), d)
        scene = sb.load_scene(d)
        truth = sb.load_ground_truth(d / "ground_truth.json")
        wall_j, sol_j = run_solve(d, "default", d / "solution")
        wall_s, sol_s = run_solve(d, "sequential", d / "solution_sequential")
        ev_j, ev_s = sb.evaluate(scene, sol_j, truth), sb.evaluate(scene, sol_s, truth)
        crb = cramer_rao(scene, truth, sol_j.rig_frames)
        crb_mm = float(np.mean(list(crb.values()))) * 1e3
        t = sol_j.extra["summary"]["timings_s"]
        rows.append(dict(seed=seed, joint=ev_j["mean_keypoint_rmse_mm"], seq=ev_s["mean_keypoint_rmse_mm"],
                         crb=crb_mm, wall=wall_j, wall_seq=wall_s, timings=t,
                         iterations=sol_j.extra["summary"]["iterations"],
                         label_joint=np.mean([r["label_keypoint_rmse_mm"] for r in ev_j["objects"].values()]),
                         label_seq=np.mean([r["label_keypoint_rmse_mm"] for r in ev_s["objects"].values()])))
        r = rows[-1]
        print(f"seed {seed}: keypoint RMSE joint {r['joint']:.3f} mm, sequential {r['seq']:.3f} mm "
              f"(ratio {r['seq'] / r['joint']:.2f}x), CRB {r['crb']:.3f} mm (joint/CRB {r['joint'] / r['crb']:.3f}); "
              f"label RMSE joint {r['label_joint']:.3f} / seq {r['label_seq']:.3f} mm; solve wall {wall_j:.2f} s "
              f"({r['iterations']} LM iterations)", flush=True)
    print()
    print("stage times of `stereobj-ba solve` (s, mean over seeds):")
    stages = [k for k in rows[0]["timings"] if "." not in k]
    for k in stages:
        print(f"  {k:<14}{np.mean([r['timings'][k] for r in rows]):7.3f}")
    print(f"  {'wall (process)':<14}{np.mean([r['wall'] for r in rows]):7.3f}   max {max(r['wall'] for r in rows):.3f}")
    j = np.array([r["joint"] for r in rows])
    s = np.array([r["seq"] for r in rows])
    c = np.array([r["crb"] for r in rows])
    print()
    print(f"mean keypoint RMSE over {len(rows)} seeds: joint {j.mean():.3f} mm, sequential {s.mean():.3f} mm, "
          f"CRB {c.mean():.3f} mm")
    print(f"joint better than sequential on every seed: {bool(np.all(j < s))}; sequential/joint (mean of ratios) "
          f"{np.mean(s / j):.2f}x, (ratio of means) {s.mean() / j.mean():.2f}x")
    print(f"joint / CRB: {j.mean() / c.mean():.3f} (ratio of means), per seed "
          + ", ".join(f"{x:.2f}" for x in j / c))
    (args.out / "bench_solve.json").write_text(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    main()
