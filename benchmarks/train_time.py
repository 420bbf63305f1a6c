"""Wall time and environment steps for agents to reach the drive-quality goal, per target and seed, beside the paper's.

    python benchmarks/train_time.py [--targets paper | x,y,z;x,y,z] [--seeds 0,1,2] [--total-steps N]
                                    [--grid] [--no-anchor-comparison] [--preset NAME] [--set KEY=VALUE ...]
                                    [--json FILE]
    python benchmarks/train_time.py --summarize FILE [FILE ...]

Trains one agent per target and seed with the default configuration (or --preset, e.g. robust; plus any --set) and reads its evaluation
rows (``training.eval_robots`` robots of ``training.eval_seed``, drive-mode constraints and compensator): the
first row whose latest, averaged or slow-averaged actor meets training.goal (by default: valid points >= 98%, directionality
>= 0.9, progress >= 0.5 m) gives the time and steps to reach it; if none does, the best row is reported. The best
policy is then checked on 100 held-out robots (seed 999) at the nominal physics (at ``training.eval_substeps``
where set, the step that chose it), with the issue's full nominal
bar (also <= 2 drives under 150 points and |alpha|, |beta| <= 0.3 rad over valid points); with --grid also on the
default robustness grid (worst cell, cells with >= 95% valid and >= 0.4 m). Per target: every seed, the mean and
the worst over seeds. With one target and one seed and unless --no-anchor-comparison, the same budget (steps) is
trained with the other ``training.anchors`` setting and both are reported side by side, with the ratio of their
wall times measured in this process. ``--json`` keeps every finished run's figures (and grid rows) in a file,
rewritten atomically after each run, so that runs split over several processes (one per core) can be printed as
one table with ``--summarize``.

The paper's reference (Zhang & Guo 2024): 800 episodes in about 30 minutes on a 6-thread
i7-8700K (TF-Agents, one robot). That is another machine, so the ratio printed against it is only
an order of magnitude, not a like-for-like speed-up.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from cdpr_ti.agent import Agent
from cdpr_ti import run_dir as rd
from cdpr_ti.atomic import atomic_write_text
from cdpr_ti.apps.drive_quality import SHORT_DRIVE_LABEL, drive_config, evaluation_anchors, policy_controller
from cdpr_ti.apps.robustness import GridAxes, drive_cells, meets, robustness_grid
from cdpr_ti.apps.train import meets_goal, parse_targets, row_qualities, scoring_config, train
from cdpr_ti.config import load_config

NOMINAL_BAR = {"short_drives": 2, "max_tilt": 0.3}  # at most (of 100 robots), with training.goal's at-least figures
PAPER_EPISODES, PAPER_WALL_S = 800, 30 * 60
NOMINAL_CELL = {"sensors": "none", "delay": 0}  # with the configuration's own k, c and rope-law reading


def goal_quality(row: dict, goal) -> dict | None:
    """The quality of the row's latest, averaged or slow-averaged actor that meets the goal (None if none does)."""
    return next((q for q in row_qualities(row).values() if meets_goal(q, goal)), None)


def run_one(overrides: list[str], run_dir: Path, preset: str | None = None) -> dict:
    cfg = load_config(preset=preset, overrides=overrides)
    start = time.perf_counter()
    summary = train(cfg, run_dir)
    wall = time.perf_counter() - start
    rows = rd.read_metrics(run_dir / rd.METRICS_FILE)
    first = next(({**r, **q} for r in rows if (q := goal_quality(r, cfg.training.goal))), None)
    agent = Agent.load(run_dir, which="best")
    held_out = held_out_nominal(cfg, agent)
    return {"cfg": cfg, "wall_s": wall, "summary": summary, "first_goal": first, "best": summary["best"],
            "held_out": held_out, "episodes": summary["episodes"], "agent": agent}


def held_out_nominal(cfg, agent) -> dict:
    """The agent on 100 held-out robots (seed 999) at the nominal physics, at ``training.eval_substeps`` where set
    (the step that chose the policy): quality plus max |alpha|, |beta| (rad)."""
    dcfg = drive_config(scoring_config(cfg))
    cell = {"reading": cfg.simulation.damping_rate, "damping": cfg.mechanism.rope_damping,
            "stiffness": cfg.mechanism.rope_stiffness, **NOMINAL_CELL}
    row = drive_cells(dcfg, policy_controller(agent.act), evaluation_anchors(dcfg, 100, 999), [cell])[0]
    row["nominal_goal"] = meets_goal(row, cfg.training.goal.model_copy(update=NOMINAL_BAR))
    return row


def fmt_quality(q: dict) -> str:
    tilt = f", tilt {q['max_tilt']:.2f} rad" if "max_tilt" in q else ""
    return (f"{q['valid_fraction']:.1%} valid, {q['short_drives']} {SHORT_DRIVE_LABEL}, dir {q['directionality']:.2f}, "
            f"{q['progress']:.3f} m{tilt}")


def grid_figures(cfg, agent) -> dict:
    """The default robustness grid on 100 held-out robots (seed 999): worst cell and cells meeting the bar."""
    from cdpr_ti.config import make_config

    ecfg = make_config(cfg, overrides={"evaluation.robots": 100, "evaluation.seed": 999})
    rows = robustness_grid(ecfg, [("agent", agent)], GridAxes(), baselines=False).rows
    worst = min(rows, key=lambda r: (r["valid_fraction"], r["progress"]))
    return {"cells": len(rows), "meeting": sum(meets(r) for r in rows), "worst_valid": worst["valid_fraction"],
            "min_progress": min(r["progress"] for r in rows),
            "mean_valid": sum(r["valid_fraction"] for r in rows) / len(rows), "rows": rows}


def json_record(target, seed: int, res: dict) -> dict:
    """The JSON-serializable part of one run's result (figures only, no config or agent)."""
    keep = ("wall_s", "first_goal", "best", "held_out", "episodes", "grid")
    return {"target": list(target), "seed": seed, **{k: res[k] for k in keep if k in res}}


def load_records(paths: list[Path]) -> dict:
    """{target tuple: {seed: record}} from --json files (one recipe: a target and seed twice is refused)."""
    results: dict = {}
    for path in paths:
        for rec in json.loads(path.read_text()):
            runs = results.setdefault(tuple(rec["target"]), {})
            if rec["seed"] in runs:
                raise SystemExit(f"{path}: target {tuple(rec['target'])} seed {rec['seed']} is already in an earlier "
                                 "file; summarize the runs of one recipe at a time")
            runs[rec["seed"]] = rec
    return results


def per_target_table(console, results: dict, with_grid: bool) -> None:
    """One row per target and seed, then the mean and the worst over seeds."""
    table = Table(title="Time to the goal and the chosen policy on 100 held-out robots (seed 999), nominal physics")
    cols = ["target", "seed", "goal first met", "wall s", "held-out", "nominal bar"] + (["grid cells ok", "grid worst"] if with_grid else [])
    for col in cols:
        table.add_column(col)
    for target, runs in results.items():
        for seed, res in runs.items():
            first, h = res["first_goal"], res["held_out"]
            reached = f"{first['wall_s']:.0f} s, {first['steps']:,} steps" if first else "never"
            extra = [f"{res['grid']['meeting']}/{res['grid']['cells']}", f"{res['grid']['worst_valid']:.1%}, "
                     f"{res['grid']['min_progress']:.2f} m"] if with_grid else []
            table.add_row(str(target), str(seed), reached, f"{res['wall_s']:.0f}", fmt_quality(h),
                          "yes" if h["nominal_goal"] else "no", *extra)
        held = [r["held_out"] for r in runs.values()]
        times = [r["first_goal"]["wall_s"] if r["first_goal"] else float("inf") for r in runs.values()]
        mean = {k: sum(h[k] for h in held) / len(held) for k in ("valid_fraction", "directionality", "progress", "max_tilt")}
        worst = {"valid_fraction": min(h["valid_fraction"] for h in held), "directionality": min(h["directionality"] for h in held),
                 "progress": min(h["progress"] for h in held), "max_tilt": max(h["max_tilt"] for h in held)}
        grids = [r["grid"] for r in runs.values()] if with_grid else []
        grid_summary = {"mean": [f"{sum(g['meeting'] for g in grids) / len(grids):.1f}/{grids[0]['cells']}",
                                 f"mean valid {sum(g['mean_valid'] for g in grids) / len(grids):.1%}"],
                        "worst": [f"{min(g['meeting'] for g in grids)}/{grids[0]['cells']}",
                                  f"{min(g['worst_valid'] for g in grids):.1%}, {min(g['min_progress'] for g in grids):.2f} m"]
                        } if grids else {"mean": [], "worst": []}
        for name, q, t in (("mean", mean, sum(times) / len(times)), ("worst", worst, max(times))):
            table.add_row(str(target), name, f"{t:.0f} s" if t != float("inf") else "never", "",
                          f"{q['valid_fraction']:.1%} valid, dir {q['directionality']:.2f}, {q['progress']:.3f} m, "
                          f"tilt {q['max_tilt']:.2f} rad", f"{sum(h['nominal_goal'] for h in held)}/{len(held)}",
                          *grid_summary[name], style="bold")
    console.print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", "--target", dest="targets", default="0.8,0,0.75", help="'paper' (the four targets) or x,y,z;x,y,z in m")
    parser.add_argument("--seeds", default="0", help="training seeds, comma-separated")
    parser.add_argument("--grid", action="store_true", help="also drive each chosen policy on the robustness grid")
    parser.add_argument("--total-steps", type=int, default=None, help="transitions (default: training.total_steps)")
    parser.add_argument("--no-anchor-comparison", action="store_true")
    parser.add_argument("--preset", default=None, help="start from this shipped preset (default: paper)")
    parser.add_argument("--set", dest="sets", action="append", default=[], help="config override KEY=VALUE")
    parser.add_argument("--out", type=Path, default=None, help="keep the run directories here (default: a temp dir)")
    parser.add_argument("--json", type=Path, default=None, help="write the finished runs' figures here after each run")
    parser.add_argument("--summarize", type=Path, nargs="+", default=None, help="print the table of --json files and stop")
    args = parser.parse_args()
    if args.summarize:
        results = load_records(args.summarize)
        per_target_table(Console(width=160), results, all("grid" in r for runs in results.values() for r in runs.values()))
        return
    targets = parse_targets(args.targets)
    seeds = [int(v) for v in args.seeds.split(",")]
    console = Console(width=160)
    base = args.out or Path(tempfile.mkdtemp(prefix="cdpr_train_time_"))
    console.print(f"torch threads: {torch.get_num_threads()}; run directories under {base}")
    if len(targets) > 1 or len(seeds) > 1 or args.json:
        results: dict = {}
        records: list[dict] = []
        for target in targets:
            for seed in seeds:
                sets = [*args.sets, f"environment.target={list(target)}", f"training.seed={seed}"]
                if args.total_steps:
                    sets.append(f"training.total_steps={args.total_steps}")
                res = run_one(sets, base / f"target_{'_'.join(f'{v:g}' for v in target)}_seed{seed}", args.preset)
                if args.grid:
                    res["grid"] = grid_figures(res["cfg"], res["agent"])
                results.setdefault(target, {})[seed] = res
                if args.json:
                    records.append(json_record(target, seed, res))
                    atomic_write_text(args.json, json.dumps(records, indent=1, default=float))
                console.print(f"target {target} seed {seed}: {res['wall_s']:.0f} s, held-out {fmt_quality(res['held_out'])}")
        per_target_table(console, results, args.grid)
        return
    target = list(targets[0])
    overrides = [*args.sets, f"environment.target={target}", f"training.seed={seeds[0]}"]
    if args.total_steps:
        overrides.append(f"training.total_steps={args.total_steps}")
    default = run_one(overrides, base / "default", args.preset)
    cfg = default["cfg"]
    tr = cfg.training
    console.print(f"[bold]target {tuple(target)}[/]: {tr.total_steps:,} transitions, {tr.num_envs} robots per step, "
                  f"anchors {tr.anchors}, evaluation every {tr.eval_every:,} on {tr.eval_robots} robots (seed {tr.eval_seed})")
    first = default["first_goal"]
    if first:
        console.print(f"goal first reached after {first['wall_s']:.0f} s, {first['steps']:,} environment steps, "
                      f"{first['episodes']:,} episodes: {fmt_quality(first)}")
    else:
        best = default["best"]
        console.print(f"goal NOT reached in {default['wall_s']:.0f} s; best at {best['steps']:,} steps: {fmt_quality(best)}")
    console.print(f"best policy on 100 held-out robots (seed 999): {fmt_quality(default['held_out'])}")
    console.print(f"paper: {PAPER_EPISODES} episodes in ~{PAPER_WALL_S / 60:.0f} min on a 6-thread i7-8700K; here "
                  f"{default['episodes']:,} episodes ({tr.total_steps:,} transitions) in {default['wall_s'] / 60:.1f} min")
    if first:
        console.print(f"to the goal: {first['wall_s'] / 60:.1f} min, {PAPER_WALL_S / first['wall_s']:.1f}x less wall time "
                      "than the paper's training (different machines: an order of magnitude, not a like-for-like ratio)")
    else:
        console.print("the goal was not reached, so there is no time-to-goal to set beside the paper's")

    if args.no_anchor_comparison:
        return
    other = "fixed" if tr.anchors == "per_episode" else "per_episode"
    alt = run_one([*overrides, f"training.anchors={other!r}", f"training.total_steps={tr.total_steps}"], base / other, args.preset)
    table = Table(title=f"anchors: same budget ({tr.total_steps:,} transitions), same process")
    for col in ("training.anchors", "wall s", "goal reached at", "best (eval seed)", "held-out (seed 999)"):
        table.add_column(col)
    for name, res in ((tr.anchors, default), (other, alt)):
        reached = f"{res['first_goal']['steps']:,} steps" if res["first_goal"] else "never"
        table.add_row(name, f"{res['wall_s']:.0f}", reached, fmt_quality(res["best"]), fmt_quality(res["held_out"]))
    console.print(table)
    console.print(f"wall-time ratio {other} / {tr.anchors}: {alt['wall_s'] / default['wall_s']:.2f}")


if __name__ == "__main__":
    main()
