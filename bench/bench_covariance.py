"""Is the covariance honest? NEES and coverage over many simulated scenes, Monte Carlo, speed.

For each scene (different seeds, presets, and true noise levels drawn per
family, log-uniform in [0.5x, 2x] of the recipe's), solve with the default
recipe, compute the covariance (noise estimated from the residuals), and
compare with the ground truth:
- NEES = xi^T Sigma^-1 xi, xi = Logmap(est^-1 * true) for every object pose
  (closest symmetric twin) and static camera pose: mean should be 6, and the
  95% ellipsoid (chi2_6 = 12.59) should hold the truth 95% of the time;
- predicted keypoint RMSE vs the actual keypoint error, averaged.
Then the Monte Carlo check on data_samples/small, and the time of
`stereobj-ba covariance` on a paperlike scene.

Usage:
    python bench/bench_covariance.py [--scenes 60] [--paperlike-every 6] [--mc 200] [--out bench/out/cov]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import stereobj_ba as sb
from stereobj_ba.evaluate import closest_twin, pose_nees as nees
from stereobj_ba.frames import transform_points
from stereobj_ba.montecarlo import monte_carlo
from stereobj_ba.simulate import SimNoise, simulate, write_scene

CHI2_6_95 = 12.591587243743977


def one_scene(i, seed, preset, out: Path, rng):
    f = {k: float(np.exp(rng.uniform(np.log(0.5), np.log(2.0)))) for k in ("static", "rig", "click")}
    noise = SimNoise().family_scaled(f["static"], f["rig"], f["click"])
    d = out / f"{preset}_{seed}"
    write_scene(simulate(preset, seed, noise), d)
    scene = sb.load_scene(d)
    truth = sb.load_ground_truth(d / "ground_truth.json")
    result = sb.solve(scene)
    rep = sb.covariance(scene, result.estimate)
    rows = []
    for n, o in rep.objects.items():
        obj = scene.spec.objects[n]
        Tt = closest_twin(obj, result.estimate.world_T_object[n], truth.world_T_object[n])
        e, dof = nees(result.estimate.world_T_object[n], Tt, o.pose, o.unobservable)
        kp_e = transform_points(result.estimate.world_T_object[n], obj.keypoints[None])[0]
        kp_t = transform_points(Tt, obj.keypoints[None])[0]
        actual = float(np.sqrt(np.mean(np.sum((kp_e - kp_t) ** 2, 1))))
        rows.append(dict(kind="object", name=n, nees=e, dof=dof, predicted=o.keypoint_rmse_m, actual=actual))
    for n, c in rep.static_cameras.items():
        e, dof = nees(result.estimate.world_T_static[n], truth.world_T_static[n], c)
        rows.append(dict(kind="static", name=n, nees=e, dof=dof))
    est = {fam: nz.estimated_sigma_px for fam, nz in rep.noise.items()}
    true = {"static_corners": float(np.sqrt(noise.static_bias_px**2 + noise.static_jitter_px**2 / 150
                                            if preset == "paperlike" else noise.static_bias_px**2 + noise.static_jitter_px**2 / 30)),
            "rig_corners": noise.rig_corner_px, "clicks": noise.click_px}
    return rows, est, true


def summarise(rows, kind):
    r = [x for x in rows if x["kind"] == kind]
    e = np.array([x["nees"] for x in r])
    dof = np.array([x["dof"] for x in r])
    from scipy.stats import chi2
    inside = np.mean([x["nees"] <= chi2.ppf(0.95, x["dof"]) for x in r])
    return len(r), float(np.mean(e)), float(np.mean(dof)), float(inside)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=60)
    ap.add_argument("--paperlike-every", type=int, default=6)
    ap.add_argument("--mc", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("bench/out/cov"))
    args = ap.parse_args()
    rng = np.random.default_rng(2026)
    rows, noise_rows = [], []
    t0 = time.perf_counter()
    for i in range(args.scenes):
        preset = "paperlike" if args.paperlike_every and i % args.paperlike_every == 0 else "small"
        r, est, true = one_scene(i, 500 + i, preset, args.out, rng)
        rows += r
        noise_rows.append((est, true))
        print(f"scene {i + 1}/{args.scenes} ({preset}): object NEES "
              + " ".join(f"{x['nees']:.1f}" for x in r if x["kind"] == "object")
              + "; noise est/true " + ", ".join(f"{f} {est[f]:.3f}/{true[f]:.3f}" for f in est), flush=True)
    print(f"({time.perf_counter() - t0:.0f} s)")
    print()
    for kind in ("object", "static"):
        n, m, dof, inside = summarise(rows, kind)
        print(f"{kind} poses: n={n}, mean NEES {m:.2f} (expectation {dof:.2f}), inside the 95% ellipsoid "
              f"{100 * inside:.1f}%")
    obj = [x for x in rows if x["kind"] == "object"]
    pred = np.array([x["predicted"] for x in obj])
    act = np.array([x["actual"] for x in obj])
    print(f"keypoint RMSE over {len(obj)} objects: predicted mean {pred.mean() * 1e3:.3f} mm, actual mean "
          f"{act.mean() * 1e3:.3f} mm (predicted/actual {pred.mean() / act.mean():.3f}); RMS predicted "
          f"{np.sqrt(np.mean(pred**2)) * 1e3:.3f} vs RMS actual {np.sqrt(np.mean(act**2)) * 1e3:.3f} mm "
          f"(ratio {np.sqrt(np.mean(pred**2) / np.mean(act**2)):.3f})")
    ratios = {f: np.array([e[f] / t[f] for e, t in noise_rows]) for f in noise_rows[0][0]}
    print("estimated/true sigma per family: " + ", ".join(
        f"{f} median {np.median(r):.3f} (range {r.min():.3f}-{r.max():.3f})" for f, r in ratios.items()))

    # Monte Carlo on the sample scene
    d = Path("data_samples/small")
    scene = sb.load_scene(d)
    result = sb.solve(scene)
    rep = sb.covariance(scene, result.estimate)
    t0 = time.perf_counter()
    mc = monte_carlo(scene, result.estimate, rep, args.mc, workers=2)
    print()
    print(f"Monte Carlo on {d} ({args.mc} re-solves, 2 workers, {time.perf_counter() - t0:.1f} s):")
    for n, v in mc["objects"].items():
        print(f"  {n:<12} MC {v['keypoint_rmse_m'] * 1e3:.3f} mm, analytic {v['analytic_keypoint_rmse_m'] * 1e3:.3f} mm,"
              f" MC/analytic {v['ratio']:.3f}")
    print(f"  mean: MC {mc['mean_keypoint_rmse_m'] * 1e3:.3f} mm, analytic {mc['mean_analytic_keypoint_rmse_m'] * 1e3:.3f}"
          f" mm, ratio {mc['mean_keypoint_rmse_m'] / mc['mean_analytic_keypoint_rmse_m']:.3f}")

    # speed of the CLI on a paperlike scene
    p = args.out / "paperlike_500"
    walls = []
    for _ in range(3):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "stereobj_ba.cli", "solve", str(p)], check=True, capture_output=True)
        t1 = time.perf_counter()
        cp = subprocess.run([sys.executable, "-m", "stereobj_ba.cli", "covariance", str(p)], check=True,
                            capture_output=True, text=True)
        walls.append(time.perf_counter() - t1)
    print()
    print(f"`stereobj-ba covariance` on {p} (2,100 frames, 5 objects): wall {min(walls):.2f} s best, "
          f"{np.mean(walls):.2f} s mean of 3; " + cp.stdout.strip().splitlines()[-2])
    (args.out / "bench_covariance.json").write_text(json.dumps({"rows": rows, "mc": mc}, indent=1, default=float))


if __name__ == "__main__":
    main()
