"""Wall time and environment steps for one agent to reach the drive-quality goal, beside the paper's training time.

    python benchmarks/train_time.py [--target 0.8,0,0.75] [--total-steps N] [--no-anchor-comparison] [--set KEY=VALUE ...]

Trains one agent with the default configuration (plus any --set) and reads its evaluation rows
(``training.eval_robots`` robots of ``training.eval_seed``, drive-mode constraints and compensator):
the first row whose latest, averaged or slow-averaged actor meets the goal (valid points >= 98%, directionality
>= 0.9, progress >= 0.5 m) gives the time and steps to reach it; if none does, the best row is reported. The best policy is
then checked on 100 held-out robots (seed 999). Then, unless --no-anchor-comparison, the same
budget (steps) is trained with the other ``training.anchors`` setting (fixed nominal anchors, the
paper's method, vs anchors redrawn per episode) and both are reported side by side, with the ratio
of their wall times measured in this process.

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
from cdpr_ti.apps.train import evaluate_policy, row_qualities, train
from cdpr_ti.config import load_config

GOAL = {"valid_fraction": 0.98, "directionality": 0.9, "progress": 0.5}
PAPER_EPISODES, PAPER_WALL_S = 800, 30 * 60


def meets_goal(quality: dict) -> bool:
    return all(quality[key] >= value for key, value in GOAL.items())


def goal_quality(row: dict) -> dict | None:
    """The quality of the row's latest, averaged or slow-averaged actor that meets the goal (None if none does)."""
    return next((q for q in row_qualities(row).values() if meets_goal(q)), None)


def run_one(overrides: list[str], run_dir: Path) -> dict:
    cfg = load_config(overrides=overrides)
    start = time.perf_counter()
    summary = train(cfg, run_dir)
    wall = time.perf_counter() - start
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line]
    first = next(({**r, **goal_quality(r)} for r in rows if goal_quality(r)), None)
    held_out = evaluate_policy(cfg, Agent.load(run_dir, which="best").act, 100, 999)
    return {"cfg": cfg, "wall_s": wall, "summary": summary, "first_goal": first, "best": summary["best"],
            "held_out": held_out, "episodes": summary["episodes"]}


def fmt_quality(q: dict) -> str:
    return f"{q['valid_fraction']:.1%} valid, {q['short_drives']} < 150, dir {q['directionality']:.2f}, {q['progress']:.3f} m"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--target", default="0.8,0,0.75", help="x,y,z in m")
    parser.add_argument("--total-steps", type=int, default=None, help="transitions (default: training.total_steps)")
    parser.add_argument("--no-anchor-comparison", action="store_true")
    parser.add_argument("--set", dest="sets", action="append", default=[], help="config override KEY=VALUE")
    parser.add_argument("--out", type=Path, default=None, help="keep the run directories here (default: a temp dir)")
    args = parser.parse_args()
    target = [float(v) for v in args.target.split(",")]
    overrides = [*args.sets, f"environment.target={target}"]
    if args.total_steps:
        overrides.append(f"training.total_steps={args.total_steps}")
    console = Console(width=160)
    base = args.out or Path(tempfile.mkdtemp(prefix="cdpr_train_time_"))
    console.print(f"torch threads: {torch.get_num_threads()}; run directories under {base}")

    default = run_one(overrides, base / "default")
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
    alt = run_one([*overrides, f"training.anchors={other!r}", f"training.total_steps={tr.total_steps}"], base / other)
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
