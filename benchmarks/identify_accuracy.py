"""Anchor identification accuracy from drives: per-anchor position error (median, p95, worst) and std coverage.

    .venv/bin/python benchmarks/identify_accuracy.py DRIVES.npz [DRIVES2.npz ...] [--robots 100] [--only LABEL]
        [--noise 1.0,0.1,0.5] [--model-error] [--json out.json]

DRIVES: trajectory files of `cdpr-ti evaluate --trajectories` (simulation: true anchors inside). Every robot index is
identified from all drives in the files (or those whose label contains --only) twice: without noise and with the
given sensor noise (pose mm, angle deg, tension N) added (seeded). The baseline the ratio refers to is the nominal
geometry (what a user believes before identifying): its anchor error, in the same process. Per anchor: the median
error and the coverage of its reported stds (anchors sharing an attachment point, like the paper robot's rod tip,
are observed alike). --model-error adds a third pass: the noise-free drives weighted as if noisy, whose error is
the bias the model's own error leaves at that weighting.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from cdpr_ti.apps.evaluate import load_trajectories
from cdpr_ti.apps.identify import error_stats, identify_robot, robot_drives
from cdpr_ti.apps.measurement import add_noise
from cdpr_ti.config import make_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("drives", nargs="+", type=Path)
    parser.add_argument("--robots", type=int, default=100)
    parser.add_argument("--only", action="append", default=None)
    parser.add_argument("--noise", default="1.0,0.1,0.5", help="pose mm, angle deg, tension N")
    parser.add_argument("--set", action="append", default=[], help="config override section.field=value")
    parser.add_argument("--model-error", action="store_true", help="also: noise-free data, noisy weights")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    cfg, sets = None, []
    for path in args.drives:
        c, s = load_trajectories(path)
        cfg = cfg or c
        sets += s
    if args.only:
        sets = [(m, d) for m, d in sets if any(o in m["label"] for o in args.only)]
    pose_mm, angle_deg, tension = (float(v) for v in args.noise.split(","))
    robots = range(min(args.robots, len(sets[0][1].anchors)))
    report = {"drives": [m["label"] for m, _ in sets], "robots": len(robots)}
    nominal = np.asarray(cfg.mechanism.anchors)
    passes = [("noise-free", (0.0, 0.0, 0.0), False), ("noisy", (pose_mm, angle_deg, tension), True)]
    if args.model_error:
        passes.append(("model error", (pose_mm, angle_deg, tension), False))
    for name, noise, noisy in passes:
        over = [f"identification.noise.pose_mm={noise[0]}", f"identification.noise.angle_deg={noise[1]}",
                f"identification.noise.tension={noise[2]}", *args.set]
        run_cfg = make_config(cfg, overrides=over)
        data = [(m, add_noise(d, run_cfg.identification.noise, seed=k) if noisy else d)
                for k, (m, d) in enumerate(sets)]
        start = time.perf_counter()
        results, nominal_err = [], []
        for r in robots:
            own, truth, _ = robot_drives(data, r)
            results.append(identify_robot(run_cfg, own, truth))
            nominal_err.append(np.linalg.norm(nominal - truth, axis=1))
        stats = error_stats(results)
        stats["nominal_median_mm"] = float(np.median(np.concatenate(nominal_err)) * 1e3)
        stats["seconds_per_robot"] = (time.perf_counter() - start) / len(robots)
        stats["warned_robots"] = sum(bool(r.warnings) for r in results)
        err = np.stack([r.anchor_error for r in results]) * 1e3
        z = np.stack([np.abs(r.anchors - r.true_anchors) / r.anchor_std for r in results])
        stats["anchor_median_mm"] = np.median(err, axis=0).round(3).tolist()
        stats["anchor_coverage_2std"] = (z < 2).mean(axis=(0, 2)).round(3).tolist()
        report[name] = stats
        print(f"{name:10s} ({noise[0]:g} mm / {noise[1]:g} deg / {noise[2]:g} N) robots {stats['robots']}: median "
              f"{stats['median_mm']:.3f} mm, p95 {stats['p95_mm']:.3f} mm, worst {stats['worst_mm']:.3f} mm, |err|<2std "
              f"{stats['coverage_2std']:.1%}, robots with warnings {stats['warned_robots']}; nominal median "
              f"{stats['nominal_median_mm']:.1f} mm (ratio {stats['nominal_median_mm'] / stats['median_mm']:.0f}x); "
              f"{stats['seconds_per_robot']:.1f} s/robot", flush=True)
        print(f"{'':10s} per anchor: median mm {stats['anchor_median_mm']}, |err|<2std {stats['anchor_coverage_2std']}",
              flush=True)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
