"""Drive quality of trained runs on a held-out set of unknown robots (a seed no training run uses).

    python benchmarks/drive_quality.py RUN_DIR [RUN_DIR ...] [--robots 100] [--seed 999] [--which best|last]

Each run's agent drives the same robots (anchors drawn in the d_rnd cube around nominal) with
drive-mode constraints and the compensator, up to Tf/Ts steps.
"""

from __future__ import annotations

import argparse
import time

from rich.console import Console
from rich.table import Table

from cdpr_ti.agent import Agent
from cdpr_ti.apps.drive_quality import SHORT_DRIVE_LABEL
from cdpr_ti.apps.train import evaluate_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--robots", type=int, default=100)
    parser.add_argument("--seed", type=int, default=999)
    parser.add_argument("--which", choices=["best", "last"], default="best")
    args = parser.parse_args()
    table = Table(title=f"{args.robots} held-out robots (seed {args.seed}), {args.which} policy")
    for col in ("run", "target", "valid points", f"drives {SHORT_DRIVE_LABEL}", "directionality", "progress (m)", "eval s"):
        table.add_column(col, justify="right")
    for run in args.runs:
        agent = Agent.load(run, which=args.which)
        start = time.perf_counter()
        q = evaluate_policy(agent.config, agent.act, args.robots, args.seed)
        table.add_row(run, str(tuple(agent.config.environment.target)), f"{q['valid_fraction']:.1%}", str(q["short_drives"]),
                      f"{q['directionality']:.2f}", f"{q['progress']:.3f}", f"{time.perf_counter() - start:.1f}")
    Console().print(table)


if __name__ == "__main__":
    main()
