"""What `training.selection = "robust"` costs: training wall time under both selections, same process.

    python benchmarks/selection_cost.py [--total-steps 100000] [--repeats 2] [--set KEY=VALUE ...]

Trains ``--total-steps`` transitions (an evaluation every ``training.eval_every``) once per selection and repeat,
interleaved so that a machine's load drifts over both alike, after one untimed warm-up training per selection
(Taichi compiles the corner cells' kernels on first use). Prints the median wall time of each, its ratio to
'nominal' and the seconds each evaluation adds (the corner drive of one candidate: 16 cells x
``training.selection_robots`` robots). Ratios within one process hold as ratios on other machines; the absolute
times do not.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from cdpr_ti.apps.train import train
from cdpr_ti.config import load_config

SELECTIONS = ("nominal", "robust")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--total-steps", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--set", dest="sets", action="append", default=[], help="config override KEY=VALUE")
    args = parser.parse_args()
    cfgs = {s: load_config(overrides=[*args.sets, f"training.selection={s}", f"training.total_steps={args.total_steps}"])
            for s in SELECTIONS}
    walls: dict[str, list[float]] = {s: [] for s in SELECTIONS}
    with tempfile.TemporaryDirectory() as tmp:
        for s in SELECTIONS:  # warm-up: compile the kernels
            train(load_config(overrides=[*args.sets, f"training.selection={s}", "training.total_steps=2000",
                                         "agent.learning_starts=500", "training.eval_every=1000"]), Path(tmp) / f"warm_{s}")
        for rep in range(args.repeats):
            for s in SELECTIONS:
                start = time.perf_counter()
                train(cfgs[s], Path(tmp) / f"{s}_r{rep}")
                walls[s].append(time.perf_counter() - start)
    tr = cfgs["robust"].training
    evaluations = -(-args.total_steps // tr.eval_every)
    base = statistics.median(walls["nominal"])
    table = Table(title=f"Training {args.total_steps:,} transitions ({evaluations} evaluations, corner cells of "
                        f"{tr.selection_robots} robots); median of {args.repeats}, same process")
    for col in ("training.selection", "wall s", "ratio", "s added per evaluation"):
        table.add_column(col, justify="right")
    for s in SELECTIONS:
        wall = statistics.median(walls[s])
        table.add_row(s, f"{wall:.1f}", f"{wall / base:.3f}", f"{(wall - base) / evaluations:.2f}")
    Console(width=120).print(table)


if __name__ == "__main__":
    main()
