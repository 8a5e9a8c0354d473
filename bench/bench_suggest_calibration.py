"""Is the predicted keypoint RMSE honest in bench_suggest.py's setting? Its frame sets, fresh click draws.

For each scene of a bench_suggest.py run (its bench_suggest.json), the object's clicks are those of the
simulated annotator (stereobj_ba.simulate.annotate) in the FPS-chosen and the information-chosen frames,
drawn again --draws times with other click noise; each is solved and its predicted keypoint RMSE
(covariance) compared with the actual one (ground truth). Printed: mean actual MSE / mean predicted MSE per
method (1 if calibrated), with a bootstrap 90% interval over the scenes. By default the camera and marker
errors are one draw per scene, so with few scenes this is weak evidence; --redraw-cameras draws the static
and rig corner noise afresh for every draw too (simulate(noise_seed=)), which tests the whole covariance.
--camera-noise F scales the static and rig corner noise of the scenes (0.02: the clicks' part alone).

Usage:
    python bench/bench_suggest.py --frames 2100 --seeds 6 7 8 9 10 --out /tmp/bs
    python bench/bench_suggest_calibration.py /tmp/bs/bench_suggest.json --frames 2100 [--draws 4]
        [--camera-noise 0.02] [--methods fps info] [--redraw-cameras]
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np

import stereobj_ba as sb
from stereobj_ba.scene import Annotations
from stereobj_ba.simulate import SimNoise, annotate, simulate


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", help="bench_suggest.json of a bench_suggest.py run")
    ap.add_argument("--frames", type=int, required=True, help="the --frames of that run")
    ap.add_argument("--object", default="bracket")
    ap.add_argument("--draws", type=int, default=4)
    ap.add_argument("--camera-noise", type=float, default=1.0, help="scale of the static and rig corner noise")
    ap.add_argument("--methods", nargs="+", default=["fps", "info"], choices=["fps", "info"])
    ap.add_argument("--redraw-cameras", action="store_true",
                    help="draw the static and rig corner noise afresh for every draw as well")
    args = ap.parse_args()
    name = args.object
    tot = {"fps": [], "info": []}
    noise = SimNoise().family_scaled(args.camera_noise, args.camera_noise, 1.0)
    for r in json.loads(open(args.results).read()):
        seed = r["seed"]
        if args.redraw_cameras:
            sims = [simulate("paperlike", seed, noise, n_frames=args.frames, noise_seed=1000 + d)
                    for d in range(args.draws)]
        else:                              # one draw of the camera side per scene: one simulation
            sims = [simulate("paperlike", seed, noise, n_frames=args.frames)] * args.draws
        for lab, frames in ((m, r[f"{m}_frames"]) for m in args.methods):
            for d in range(args.draws):
                sim = sims[d]
                base = sim.scene.annotations.select(sim.scene.annotations.object != name)
                parts = [base] + [annotate(sim, name, [f], np.random.default_rng([seed, f, 1000 + d])) for f in frames]
                ann = Annotations(*(np.concatenate([getattr(a, f) for a in parts]) for f in base.__dataclass_fields__))
                sc = replace(sim.scene, annotations=replace(ann, line=np.arange(1, len(ann) + 1)))
                res = sb.solve(sc)
                p = sb.covariance(sc, res.estimate).objects[name].keypoint_rmse_m
                a = sb.evaluate(sc, res.estimate, sim.truth)["objects"][name]["keypoint_rmse_mm"] / 1e3
                tot[lab].append((seed, p, a))
                print(f"seed {seed} {lab} draw {d}: predicted {p * 1e3:.3f} mm, actual {a * 1e3:.3f} mm", flush=True)
    rng = np.random.default_rng(0)
    for lab, v in tot.items():
        if not v:
            continue
        v = np.array(v)
        seeds = np.unique(v[:, 0])

        def ratio(sel):
            w = np.concatenate([v[v[:, 0] == s] for s in sel])
            return np.mean(w[:, 2] ** 2) / np.mean(w[:, 1] ** 2)

        boot = [ratio(rng.choice(seeds, len(seeds))) for _ in range(2000)]
        print(f"{lab}: mean actual MSE / mean predicted MSE {ratio(seeds):.2f} over {len(v)} solves "
              f"(bootstrap over the {len(seeds)} scenes, 90%: {np.quantile(boot, 0.05):.2f}-{np.quantile(boot, 0.95):.2f})")


if __name__ == "__main__":
    main()
