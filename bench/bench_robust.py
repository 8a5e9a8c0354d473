"""Robustness: gross mis-clicks, symmetric swaps and bad rig detections, on simulated scenes with a clean twin.

For each seed the simulator makes the same scene five times (same geometry and
noise streams): clean, with 10% of the clicks replaced by gross errors
(15-60 px), with 20% of the symmetric object's (frame) click sets labelled
with its symmetric permutation, with 1% of the rig's tag detections having one
corner 5-40 px off, and with 1% of them reported with another marker's id. All
are solved with the default recipe; the last two also without its kernel on the
rig corners (least squares), for comparison.

Usage:
    python bench/bench_robust.py [--seeds 1 2 3 4 5] [--preset paperlike]
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

import stereobj_ba as sb
from stereobj_ba.recipe import Kernel, load_recipe
from stereobj_ba.simulate import SimNoise, simulate, write_scene


def solve_dir(d, recipe="default"):
    scene = sb.load_scene(d)
    truth = sb.load_ground_truth(d / "ground_truth.json")
    r = sb.solve(scene, recipe)
    return scene, truth, r, sb.evaluate(scene, r.estimate, truth)


def label_rmse(ev):
    """The mean over objects of the label keypoint RMSE (left_T_object in every frame), mm."""
    return float(np.mean([o["label_keypoint_rmse_mm"] for o in ev["objects"].values()]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--preset", default="paperlike")
    ap.add_argument("--out", type=Path, default=Path("bench/out/robust"))
    args = ap.parse_args()
    tot = dict(bad=0, bad_flagged=0, good=0, good_flagged=0)
    ratios_out, ratios_sym, swaps_found, swaps_true, wrong_relabels = [], [], 0, 0, 0
    d0 = load_recipe("default")
    least_squares = replace(d0, name="default-without-rig-kernel",
                            robust={**d0.robust, "rig_corners": Kernel()})
    det = {(k, rec): [] for k in ("corners", "ids") for rec in ("default", "least squares")}
    clean_frames, clean_worst = [], []
    for seed in args.seeds:
        base = SimNoise()
        variants = {"clean": base, "outliers": replace(base, outlier_click_fraction=0.10),
                    "swaps": replace(base, swapped_symmetric_fraction=0.20),
                    "corners": replace(base, outlier_corner_fraction=0.01),
                    "ids": replace(base, misread_id_fraction=0.01)}
        res = {}
        for k, nz in variants.items():
            d = args.out / f"{args.preset}_{seed}_{k}"
            write_scene(simulate(args.preset, seed, nz), d)
            res[k] = solve_dir(d)
            if k in ("corners", "ids"):
                res[k, "least squares"] = solve_dir(d, least_squares)
        clean = res["clean"][3]["mean_keypoint_rmse_mm"]
        clean_label = label_rmse(res["clean"][3])
        n_frames = res["clean"][3]["rig"]["frames_in_truth"]
        clean_frames.append(res["clean"][3]["rig"]["frames_compared"] / n_frames)
        clean_worst.append(res["clean"][3]["rig"]["translation_mm"]["max"])
        for k in ("corners", "ids"):
            for rec, key in (("default", k), ("least squares", (k, "least squares"))):
                ev = res[key][3]
                det[k, rec].append((ev["mean_keypoint_rmse_mm"] / clean, label_rmse(ev) / clean_label,
                                    ev["rig"]["translation_mm"]["max"], ev["rig"]["frames_compared"] / n_frames))
        # outliers
        scene, truth, r, ev = res["outliers"]
        bad_lines = set(truth.extra["noise"]["outlier_lines"])
        flagged = {c["line"] for c in r.flags.clicks}
        n_all = len(scene.annotations)
        tot["bad"] += len(bad_lines)
        tot["bad_flagged"] += len(bad_lines & flagged)
        tot["good"] += n_all - len(bad_lines)
        tot["good_flagged"] += len(flagged - bad_lines)
        ratios_out.append(ev["mean_keypoint_rmse_mm"] / clean)
        # symmetric swaps
        scene, truth, r, ev = res["swaps"]
        true_sets = {(s["object"], s["frame"]) for s in truth.extra["noise"]["swapped_sets"]}
        found = {(x["object"], x["frame"]) for x in r.flags.relabels}
        # the solve may settle on the symmetric twin as a whole: then the unswapped sets are the relabelled ones
        sym = [n for n, o in scene.spec.objects.items() if o.symmetry.type == "discrete"][0]
        annotated = {(sym, f) for f in truth.extra["noise"]["annotated_frames"][sym]}
        if len(found & true_sets) < len(found - true_sets):
            found = annotated - found
        swaps_true += len(true_sets)
        swaps_found += len(found & true_sets)
        wrong_relabels += len(found - true_sets)
        sym_clean = res["clean"][3]["objects"][sym]["keypoint_rmse_mm"]
        ratios_sym.append(ev["objects"][sym]["keypoint_rmse_mm"] / sym_clean)
        print(f"seed {seed}: clean {clean:.3f} mm; 10% gross clicks -> {res['outliers'][3]['mean_keypoint_rmse_mm']:.3f} mm "
              f"(x{ratios_out[-1]:.3f}), flagged {len(bad_lines & flagged)}/{len(bad_lines)} bad, "
              f"{len(flagged - bad_lines)}/{n_all - len(bad_lines)} good; swaps: {sym} "
              f"{ev['objects'][sym]['keypoint_rmse_mm']:.3f} vs clean {sym_clean:.3f} mm (x{ratios_sym[-1]:.3f}), "
              f"{len(found & true_sets)}/{len(true_sets)} swapped sets reported, {len(found - true_sets)} wrong", flush=True)
    print()
    print(f"gross mis-clicks: keypoint RMSE / clean: mean {np.mean(ratios_out):.3f}, max {np.max(ratios_out):.3f} "
          f"(target <= 1.25); bad flagged {100 * tot['bad_flagged'] / tot['bad']:.1f}% (target >= 95%), "
          f"good flagged {100 * tot['good_flagged'] / tot['good']:.2f}% (target <= 1%)")
    print(f"symmetric swaps: symmetric object's keypoint RMSE / clean: mean {np.mean(ratios_sym):.3f}, max "
          f"{np.max(ratios_sym):.3f} (target <= 1.1); swapped sets reported {swaps_found}/{swaps_true}, "
          f"wrongly relabelled {wrong_relabels}")
    print(f"bad rig detections (clean twins: worst rig frame {max(clean_worst):.1f} mm, frames solved "
          f"{100 * min(clean_frames):.1f}-{100 * max(clean_frames):.1f}%):")
    for k, what in (("corners", "1% rig detections with a corner 5-40 px off"),
                    ("ids", "1% rig detections with another marker's id")):
        for rec in ("default", "least squares"):
            a = np.array(det[k, rec])
            print(f"  {what}, {rec:13s}: keypoint RMSE / clean mean {a[:, 0].mean():.3f} max {a[:, 0].max():.3f}; "
                  f"label keypoint RMSE / clean mean {a[:, 1].mean():.3f} max {a[:, 1].max():.3f}; worst rig "
                  f"frame {a[:, 2].max():.1f} mm; frames solved {100 * a[:, 3].min():.1f}-{100 * a[:, 3].max():.1f}%")


if __name__ == "__main__":
    main()
