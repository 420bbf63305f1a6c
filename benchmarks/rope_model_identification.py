"""Rope law and damping identification (`cdpr-ti identify --rope-model`) on simulated robots of known rope model.

    .venv/bin/python benchmarks/rope_model_identification.py [--robots 3] [--laws geometric,elongation]
        [--damping 100,300,1000] [--targets 4] [--set section.field=value ...] [--json out.json]

For every true law and damping: robots of evaluation seed 999 (anchors random in the configured range) are driven by
the planner with the nominal geometry toward the first --targets paper targets (a user's first drives, as
`cdpr-ti reconstruct` makes them), sensor noise of identification.noise is added, and each robot is identified
under every candidate of identification.rope_model. Printed per true model: how often the law is right, the
identified damping against the true one (median and worst ratio), and the anchor error (each robot's median over
its anchors; median and worst over robots) of the chosen model beside the baseline of assuming the configured model
(simulation.damping_rate and mechanism.rope_damping of the config, what `cdpr-ti identify` does without
--rope-model), from the same drives in the same process.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from cdpr_ti.apps.drive_quality import evaluation_anchors
from cdpr_ti.apps.identify import drive_robots, identify_robot, identify_rope_model, robot_drives, with_rope_model
from cdpr_ti.apps.measurement import add_noise
from cdpr_ti.apps.train import PAPER_TARGETS
from cdpr_ti.config import load_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--laws", default="geometric,elongation")
    parser.add_argument("--damping", default="100,300,1000", help="true dampings c, N s/m")
    parser.add_argument("--targets", type=int, default=4, help="drives per robot: the first N paper targets")
    parser.add_argument("--set", action="append", default=[], help="config override section.field=value")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    console = Console()
    cfg = load_config(preset="paper", overrides=args.set)
    anchors = evaluation_anchors(cfg, args.robots, 999)
    noise = cfg.identification.noise
    assumed = (cfg.simulation.damping_rate, cfg.mechanism.rope_damping)
    rows = []
    for law in args.laws.split(","):
        for damping in (float(c) for c in args.damping.split(",")):
            true_cfg = with_rope_model(cfg, law, damping)
            start = time.perf_counter()
            sets = drive_robots(true_cfg, anchors, [], PAPER_TARGETS[: args.targets])
            sets = [(m, add_noise(d, noise, seed=noise.seed + k)) for k, (m, d) in enumerate(sets)]
            found, ratio, err_best, err_assumed = [], [], [], []
            for r in range(args.robots):
                own, truth, _ = robot_drives(sets, r)
                search = identify_rope_model(cfg, own, truth)
                found.append(search.best.law == law)
                ratio.append(search.best.damping / damping)
                err_best.append(float(np.median(search.best.result.anchor_error)))
                err_assumed.append(float(np.median(identify_robot(cfg, own, truth).anchor_error)))
            rows.append({"law": law, "damping": damping, "robots": args.robots, "law_right": int(sum(found)),
                         "damping_ratio": ratio, "error_best_m": err_best, "error_assumed_m": err_assumed,
                         "wall_s": time.perf_counter() - start})
            console.print(f"{law} c={damping:g}: law right {sum(found)}/{args.robots}, c ratios "
                          f"{', '.join(f'{v:.2f}' for v in ratio)} ({rows[-1]['wall_s']:.0f} s)")
    table = Table(title=f"Rope model identified from {args.targets} planner drives per robot ({args.robots} robots, "
                  f"seed 999, noise {noise.pose_mm:g} mm / {noise.angle_deg:g} deg / {noise.tension:g} N; candidates "
                  f"{cfg.identification.rope_model.laws} x {cfg.identification.rope_model.damping} N s/m)")
    for col in ("true law", "c N s/m", "law right", "c found / true: median (worst)", "anchor error mm, identified "
                "model: median (worst)", f"assuming {assumed[0]} c={assumed[1]:g}: median (worst)"):
        table.add_column(col, justify="right")
    for row in rows:
        ratio = np.asarray(row["damping_ratio"])
        worst = ratio[np.argmax(np.abs(np.log(ratio)))]
        best, base = np.asarray(row["error_best_m"]) * 1e3, np.asarray(row["error_assumed_m"]) * 1e3
        table.add_row(row["law"], f"{row['damping']:g}", f"{row['law_right']}/{row['robots']}",
                      f"{np.median(ratio):.2f} ({worst:.2f})", f"{np.median(best):.1f} ({best.max():.1f})",
                      f"{np.median(base):.1f} ({base.max():.1f})")
    console.print(table)
    if args.json:
        args.json.write_text(json.dumps({"assumed": assumed, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
