"""How far a drive that knows the robot gets within an episode, per target: the fastest quasi-static drives.

    python benchmarks/fastest_drives.py [--targets paper | x,y,z;x,y,z] [--robots 100] [--tilt 0.3]
        [--headings 0,-20,20] [--sweep 0.5] [--accel 0.5] [--floor N] [--set KEY=VALUE ...] [--json out.json]

For the nominal robot and ``evaluation.robots`` robots of ``evaluation.seed`` (the held-out robots of
`cdpr-ti evaluate`), known exactly: the distance toward each target covered within the episode (max_steps x Ts)
by the fastest drive from rest (see cdpr_ti/apps/envelope.py) along the straight line at Pos0's orientation,
and the best over straight lines at each heading (deg off the target direction) whose alpha and beta move from 0
to any of {-tilt, 0, tilt} over the first ``sweep`` m and stay. Tensions stay in [floor (default F_min), F_max];
the episode's physics from the configuration (damping law and c, winch speed action_bound / Ts). Compare with the
drive goal (progress >= 0.5 m with |alpha|, |beta| <= 0.3 rad). A reference, not a bound: drives that curve, yaw,
change height, turn back and forth or use inertia may go farther.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from cdpr_ti.apps.drive_quality import evaluation_anchors
from cdpr_ti.apps.envelope import path_arrival_times, path_speed_limits, progress_within, tilt_paths
from cdpr_ti.apps.train import parse_targets
from cdpr_ti.config import load_config

GOAL_PROGRESS = 0.5  # m, the drive goal's progress


def robot_progress(cfg, anchors, paths, target, points, accel, floor) -> np.ndarray:
    """(len(paths),) m toward ``target`` within the episode along each path, robot with ``anchors`` (n, 3)."""
    pose0 = np.asarray(cfg.mechanism.initial_pose[:3], dtype=float)
    arc = np.linspace(0.0, np.linalg.norm(np.asarray(target) - pose0), points)
    duration = cfg.environment.max_steps * cfg.environment.control_period
    out = []
    for path in paths:
        times = path_arrival_times(arc, path_speed_limits(cfg, anchors, path, target, arc, floor), accel)
        out.append(float(np.interp(progress_within(arc, times, duration), arc, path.toward_target(arc))))
    return np.asarray(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--targets", default="paper", help="'paper' (the four targets) or x,y,z;x,y,z in m")
    parser.add_argument("--robots", type=int, default=None, help="held-out robots (default: evaluation.robots)")
    parser.add_argument("--tilt", type=float, default=0.3, help="largest |alpha|, |beta| of the tilted paths, rad")
    parser.add_argument("--headings", default="0,-20,20", help="line headings off the target direction, deg")
    parser.add_argument("--sweep", type=float, default=0.5, help="m of path over which the tilt is reached")
    parser.add_argument("--accel", type=float, default=0.5, help="acceleration and braking limit, m/s^2")
    parser.add_argument("--floor", type=float, default=None, help="lowest allowed tension, N (default: F_min)")
    parser.add_argument("--points", type=int, default=21, help="path points where the speed limit is taken")
    parser.add_argument("--set", dest="sets", action="append", default=[], help="config override KEY=VALUE")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    cfg = load_config(overrides=args.sets)
    robots = args.robots or cfg.evaluation.robots
    held_out = evaluation_anchors(cfg, robots, cfg.evaluation.seed)
    nominal = np.asarray(cfg.mechanism.anchors, dtype=float)
    paths = tilt_paths(cfg, args.tilt, np.radians([float(h) for h in args.headings.split(",")]), args.sweep)
    targets = parse_targets(args.targets)
    console = Console()
    console.print(f"{cfg.simulation.damping_rate} damping law, c = {cfg.mechanism.rope_damping:g} N s/m, winch "
                  f"{cfg.environment.action_bound / cfg.environment.control_period * 1e3:g} mm/s, episode "
                  f"{cfg.environment.max_steps * cfg.environment.control_period:g} s; {len(paths)} paths; "
                  f"{robots} held-out robots (seed {cfg.evaluation.seed})")
    table = Table(title=f"progress m within the episode: mean / worst (robots >= {GOAL_PROGRESS} m)")
    for col in ("target", "nominal: straight / best", "held out: straight, held 0", f"held out: best path, |tilt| <= {args.tilt:g}",
                "most often best"):
        table.add_column(col)
    report = {"args": vars(args) | {"json": str(args.json)}, "paths": [p.name for p in paths], "targets": []}
    start = time.perf_counter()
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task("robots", total=len(targets) * (robots + 1))
        for target in targets:
            rows = []
            for anchors in [nominal, *held_out]:
                rows.append(robot_progress(cfg, anchors, paths, target, args.points, args.accel, args.floor))
                bar.advance(task)
            rows = np.asarray(rows)  # (1 + robots, paths)
            own, best = rows[1:, 0], rows[1:].max(axis=1)
            favourite = paths[int(np.bincount(rows[1:].argmax(axis=1), minlength=len(paths)).argmax())].name

            def cell(v):
                return f"{v.mean():.3f} / {v.min():.3f} ({int((v >= GOAL_PROGRESS).sum())})"

            table.add_row(str(target), f"{rows[0, 0]:.3f} / {rows[0].max():.3f}", cell(own), cell(best), favourite)
            report["targets"].append({"target": list(target), "nominal": rows[0].tolist(), "held_out": rows[1:].tolist()})
    console.print(table)
    console.print(f"{time.perf_counter() - start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(report))


if __name__ == "__main__":
    main()
