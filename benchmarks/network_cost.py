"""Wall time of a training against the width of its networks, as ratios to the first width, in this process.

    python benchmarks/network_cost.py [--hidden 256,256 128,128] [--total-steps 40000] [--repeats 2]
                                      [--set KEY=VALUE ...]

Trains the same short run (:func:`cdpr_ti.apps.train.train`, default configuration plus any --set: simulation,
gradient steps, evaluations and checkpoints) once per ``agent.hidden`` and repeat, interleaved so that a change
in the machine's load falls on every width alike, and prints each width's median wall time and its ratio to the
first width's. The gradient steps dominate a training (``benchmarks/train_profile.py``), and their cost grows
with the square of the hidden width; how well each width learns is a separate question (docs/training.md).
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


def parse_hidden(text: str) -> list[int]:
    return [int(v) for v in text.split(",")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hidden", nargs="+", type=parse_hidden, default=[[256, 256], [128, 128]])
    parser.add_argument("--total-steps", type=int, default=40_000)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    walls: dict[tuple, list[float]] = {tuple(h): [] for h in args.hidden}
    with tempfile.TemporaryDirectory() as tmp:
        # Untimed: compiles the simulator's kernels and warms torch, which the first timed run would pay alone.
        train(load_config(overrides=[*args.overrides, "training.total_steps=2000", "agent.learning_starts=1000",
                                     "training.eval_every=2000"]), Path(tmp) / "warm-up")
        for repeat in range(args.repeats):
            for hidden in args.hidden:
                cfg = load_config(overrides=[*args.overrides, f"agent.hidden={hidden}",
                                             f"training.total_steps={args.total_steps}"])
                start = time.perf_counter()
                train(cfg, Path(tmp) / f"{'x'.join(map(str, hidden))}_{repeat}")
                walls[tuple(hidden)].append(time.perf_counter() - start)
    table = Table(title=f"{args.total_steps:,} transitions per training, median of {args.repeats}, this process")
    for col in ("agent.hidden", "wall s", "ratio to the first"):
        table.add_column(col, justify="right")
    base = statistics.median(walls[tuple(args.hidden[0])])
    for hidden, times in walls.items():
        wall = statistics.median(times)
        table.add_row(" x ".join(map(str, hidden)), f"{wall:.1f}", f"{wall / base:.2f}")
    Console().print(table)


if __name__ == "__main__":
    main()
