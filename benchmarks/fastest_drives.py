"""How far a drive that knows the robot gets within an episode, per target: the fastest quasi-static drives.

    python benchmarks/fastest_drives.py [--targets paper | x,y,z;x,y,z] [--robots 100] [--tilt 0.3]
        [--headings 0,-20,20] [--sweep 0.5] [--accel 0.5] [--floor N] [--preset NAME] [--set KEY=VALUE ...]
        [--json out.json] [--drive [--share 0.95]]

For the nominal robot and ``evaluation.robots`` robots of ``evaluation.seed`` (the held-out robots of
`cdpr-ti evaluate`), known exactly: the distance toward each target covered within the episode (max_steps x Ts)
by the fastest drive from rest (see cdpr_ti/apps/envelope.py) along the straight line at Pos0's orientation,
and the best over straight lines at each heading (deg off the target direction) whose alpha and beta move from 0
to any of {-tilt, 0, tilt} over the first ``sweep`` m and stay. Tensions stay in [floor (default F_min), F_max];
the episode's physics from the configuration (damping law and c, winch speed action_bound / Ts). Compare with the
drive goal (progress >= 0.5 m with |alpha|, |beta| <= 0.3 rad). A reference, not a bound: drives that curve, yaw,
change height, turn back and forth or use inertia may go farther.

``--drive``: also drive each robot's best path in the simulator, as configured (drive mode, compensator on,
winch acceleration limit if set), with the planner's rope commands (cdpr_ti/apps/planner.py): the drive at
``--share`` of the limits taken within the planner's margins (f >= F_min + margin + c dL/dt, f <= F_max - margin,
``--floor`` raising the lower one). Whether an environment lets a controller that knows the robot keep that
drive valid: its valid points, drives under 150 points, progress and largest tilt.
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

from cdpr_ti.apps.drive_quality import drive_config, evaluation_anchors, quality
from cdpr_ti.apps.envelope import (drive_poses, margin_drive, path_arrival_times, path_speed_limits, progress_within,
                                   tilt_paths)
from cdpr_ti.apps.train import parse_targets
from cdpr_ti.config import load_config

GOAL_PROGRESS = 0.5  # m, the drive goal's progress


def target_arc(cfg, target, points: int) -> np.ndarray:
    """(points,) m of path from Pos0 to the distance of ``target`` (3,) m, where the speed limits are taken."""
    return np.linspace(0.0, np.linalg.norm(np.asarray(target) - np.asarray(cfg.mechanism.initial_pose[:3])), points)


def robot_progress(cfg, anchors, paths, target, points, accel, floor) -> np.ndarray:
    """(len(paths),) m toward ``target`` within the episode along each path, robot with ``anchors`` (n, 3)."""
    arc = target_arc(cfg, target, points)
    duration = cfg.environment.max_steps * cfg.environment.control_period
    out = []
    for path in paths:
        times = path_arrival_times(arc, path_speed_limits(cfg, anchors, path, target, arc, floor), accel)
        out.append(float(np.interp(progress_within(arc, times, duration), arc, path.toward_target(arc))))
    return np.asarray(out)


def drive_best_paths(cfg, anchors, paths, target, points, accel, floor, share) -> dict:
    """Drive each robot (anchors (R, n, 3) m) along its best of ``paths`` within the planner's margins at ``share``
    of the limits in the simulator (drive mode, as configured); its drive quality, predicted progress (m, mean)
    and largest |alpha|, |beta| over valid points (rad)."""
    dcfg = drive_config(cfg)
    arc = target_arc(cfg, target, points)
    fine = np.linspace(arc[0], arc[-1], 40 * points)  # the drive's timing on a fine grid: smooth rope commands
    poses, predicted = [], []
    for a in anchors:
        candidates = [margin_drive(dcfg, a, path, target, arc, fine, accel, share, floor) + (path,) for path in paths]
        best_poses, reach, path = max(candidates, key=lambda c: c[1])
        poses.append(best_poses)
        predicted.append(float(path.toward_target(reach)))
    drives = drive_poses(dcfg, anchors, np.stack(poses), floor)
    return {**quality(drives, target), "predicted": float(np.mean(predicted)),
            "tilt": float(np.abs(drives.poses[..., 3:5])[drives.valid].max())}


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
    parser.add_argument("--preset", default=None, help="configuration preset (default: paper)")
    parser.add_argument("--set", dest="sets", action="append", default=[], help="config override KEY=VALUE")
    parser.add_argument("--drive", action="store_true", help="also drive the best paths in the simulator")
    parser.add_argument("--share", type=float, default=0.95, help="--drive: share of the speed limits driven")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    cfg = load_config(preset=args.preset, overrides=args.sets)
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
    driven = Table(title=f"held out, best path driven in the simulator within the planner's margins at {args.share:g} of the limits")
    for col in ("target", "predicted m", "valid", "drives < 150", "progress m", "max tilt rad"):
        driven.add_column(col)
    report = {"args": vars(args) | {"json": str(args.json)}, "paths": [p.name for p in paths], "targets": []}
    start = time.perf_counter()
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task("robots", total=len(targets) * (2 * robots + 1 if args.drive else robots + 1))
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
            if args.drive:
                q = drive_best_paths(cfg, held_out, paths, target, args.points, args.accel, args.floor, args.share)
                bar.advance(task, robots)
                driven.add_row(str(target), f"{q['predicted']:.3f}", f"{q['valid_fraction']:.1%}", str(q["short_drives"]),
                               f"{q['progress']:.3f}", f"{q['tilt']:.2f}")
                report["targets"][-1]["driven"] = q
    console.print(table)
    if args.drive:
        console.print(driven)
    console.print(f"{time.perf_counter() - start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(report))


if __name__ == "__main__":
    main()
