"""Is the covariance honest when the click noise is estimated from few clicks?

Each object of a `small` scene is clicked in one frame only, left view only, with at most --clicks
keypoints (the rest of the scene as simulated). The click sigma is then estimated from a redundancy of a
few dozen (a few per object), and is itself uncertain: the pose error is Student-t, not Gaussian.
`covariance` widens an estimated family's sigma by sqrt(r / (r - 2)) for it
(variance.FamilyNoise.estimate_inflation). Printed per condition: object-pose NEES (mean, expectation 6)
and the share inside the 95 % ellipsoid (chi2_6), with a scene-bootstrap 95 % interval, for
- estimated: the default (noise estimated, with the inflation);
- no inflation: the same estimate plugged in as if known (what covariance did before);
- known sigma: --fixed-sigmas with the recipe's sigma equal to the true one (the reference).

Usage:
    python bench/bench_sparse_covariance.py [--scenes 80] [--clicks 5 9] [--out bench/out/sparse_cov]
"""
from __future__ import annotations

import argparse
import shutil
from dataclasses import replace
from pathlib import Path
from unittest import mock

import numpy as np

import stereobj_ba as sb
from stereobj_ba.evaluate import closest_twin, pose_nees
from stereobj_ba.simulate import simulate, write_scene
from stereobj_ba.variance import FamilyNoise

CHI2_6_95 = 12.591587243743977


def sparse(scene, n_clicks: int, rng):
    """Each object's clicks of one random annotated frame, left view, its first n_clicks keypoints."""
    a = scene.annotations
    keep = np.zeros(len(a), bool)
    for name in np.unique(a.object):
        m = a.object == name
        f = rng.choice(np.unique(a.frame[m]))
        rows = np.flatnonzero(m & (a.frame == f) & (a.view == 0))
        keep[rows[:n_clicks]] = True
    return replace(scene, annotations=replace(a.select(keep), line=np.arange(1, keep.sum() + 1)))


def nees_rows(scene, result, report, truth):
    out = []
    for n, o in report.objects.items():
        Tt = closest_twin(scene.spec.objects[n], result.estimate.world_T_object[n], truth.world_T_object[n])
        e, dof = pose_nees(result.estimate.world_T_object[n], Tt, o.pose, o.unobservable)
        out.append(e * 6 / dof)
    return out


def summary(per_scene: list[list[float]], rng) -> str:
    e = np.concatenate(per_scene)
    inside = e <= CHI2_6_95
    boot_m, boot_i = [], []
    for _ in range(2000):
        pick = rng.integers(0, len(per_scene), len(per_scene))
        x = np.concatenate([per_scene[i] for i in pick])
        boot_m.append(x.mean())
        boot_i.append(np.mean(x <= CHI2_6_95))
    lo, hi = np.percentile(boot_m, [2.5, 97.5])
    li, hi_i = np.percentile(boot_i, [2.5, 97.5])
    return (f"NEES {e.mean():5.2f} [{lo:.2f}, {hi:.2f}]   inside 95 %: {100 * inside.mean():5.1f} % "
            f"[{100 * li:.1f}, {100 * hi_i:.1f}]   (n = {len(e)})")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=80)
    ap.add_argument("--clicks", type=int, nargs="+", default=[5, 9])
    ap.add_argument("--out", type=Path, default=Path("bench/out/sparse_cov"))
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    for n_clicks in args.clicks:
        res = {"estimated": [], "no inflation": [], "known sigma": []}
        redundancy = []
        for seed in range(1, args.scenes + 1):
            sim = simulate("small", seed)
            d = args.out / f"s{seed}"
            write_scene(sim, d)
            scene = sparse(sb.load_scene(d), n_clicks, np.random.default_rng([seed, n_clicks]))
            r = sb.solve(scene)
            rep = sb.covariance(scene, r.estimate)
            redundancy.append(rep.noise["clicks"].redundancy)
            res["estimated"].append(nees_rows(scene, r, rep, sim.truth))
            with mock.patch.object(FamilyNoise, "estimate_inflation", property(lambda self: 1.0)):
                rep0 = sb.covariance(scene, r.estimate)
            res["no inflation"].append(nees_rows(scene, r, rep0, sim.truth))
            rec = replace(r.recipe, noise=replace(r.recipe.noise, click_px=sim.truth.extra["noise"]["click_px"]))
            rk = sb.solve(scene, rec)
            res["known sigma"].append(nees_rows(scene, rk, sb.covariance(scene, rk.estimate, rec, fixed_sigmas=True),
                                                sim.truth))
            shutil.rmtree(d, ignore_errors=True)
        print(f"{n_clicks} clicks per object, 1 frame, left view; {args.scenes} small scenes; click redundancy "
              f"median {np.median(redundancy):.1f} (range {min(redundancy):.1f}-{max(redundancy):.1f})")
        for k, v in res.items():
            print(f"  {k:13s} {summary(v, rng)}")


if __name__ == "__main__":
    main()
