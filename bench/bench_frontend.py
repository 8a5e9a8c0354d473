"""From pixels: render a simulated scene, detect its tags, solve, and compare with the solve from the
simulator's own detections (same clicks).

For each seed: `simulate` (small preset) -> render every image (stereobj_ba.render) -> `detect`
(default detector) -> `solve`; and `solve` on the simulator's detections. Prints both keypoint RMSEs
(vs ground truth) and their ratio, and the detection time.

Usage:
    python bench/bench_frontend.py [--seeds 1 2 3] [--out bench/out/frontend]
"""
from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np

import stereobj_ba as sb
from stereobj_ba.detect import detect_scene
from stereobj_ba.render import render_scene_images
from stereobj_ba.simulate import simulate, write_scene


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--out", type=Path, default=Path("bench/out/frontend"))
    ap.add_argument("--preset", default="small")
    args = ap.parse_args()
    ratios = []
    for seed in args.seeds:
        sim = simulate(args.preset, seed)
        exact, pix = args.out / f"{seed}_exact", args.out / f"{seed}_pixels"
        for d in (exact, pix):
            if d.exists():
                shutil.rmtree(d)
        write_scene(sim, exact)
        write_scene(sim, pix)
        shutil.rmtree(pix / "detections")
        t0 = time.perf_counter()
        n = render_scene_images(sim, pix, seed=seed, workers=2)["images"]
        t_render = time.perf_counter() - t0
        t0 = time.perf_counter()
        s = detect_scene(pix, progress=False)
        t_detect = time.perf_counter() - t0
        ev = {}
        for name, d in (("exact", exact), ("pixels", pix)):
            scene = sb.load_scene(d)
            r = sb.solve(scene)
            ev[name] = sb.evaluate(scene, r.estimate, sim.truth)
            ev[name]["frames"] = len(r.estimate.rig_frames)
        ratio = ev["pixels"]["mean_keypoint_rmse_mm"] / ev["exact"]["mean_keypoint_rmse_mm"]
        ratios.append(ratio)
        print(f"seed {seed}: {n} images rendered in {t_render:.0f} s, detected in {t_detect:.0f} s "
              f"({s['rig_valid_frames']} valid rig frames); keypoint RMSE from pixels "
              f"{ev['pixels']['mean_keypoint_rmse_mm']:.3f} mm ({ev['pixels']['frames']} frames) vs exact detections "
              f"{ev['exact']['mean_keypoint_rmse_mm']:.3f} mm ({ev['exact']['frames']} frames): ratio {ratio:.3f}",
              flush=True)
    print(f"\nfrom pixels / from exact detections, mean keypoint RMSE: mean ratio {np.mean(ratios):.3f}, "
          f"max {np.max(ratios):.3f} (target <= 1.2)")


if __name__ == "__main__":
    main()
