"""Speed-up of the local sweep backend: the same sweep of short trainings with 2 workers against 1 worker.

    python benchmarks/sweep_speedup.py [--trials 4] [--steps 20000]

Each worker is pinned to one thread (torch and Taichi). A one-trial warm-up sweep first fills Taichi's kernel
cache, so that neither timed sweep pays the first compile alone. Prints both wall times and the ratio; on a machine
shared with other work the ratio says more about that load than about the sweep.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from cdpr_ti.apps.sweep import run_sweep
from cdpr_ti.apps.sweep_backends import LocalBackend
from cdpr_ti.config.sweep import SweepFile


def short_trainings(trials: int, steps: int) -> SweepFile:
    return SweepFile.model_validate({
        "base": {"preset": "paper", "overrides": {
            "training.num_envs": 8, "training.total_steps": steps, "training.eval_every": steps,
            "training.checkpoint_every": steps, "training.eval_robots": 10, "agent.hidden": [32, 32],
            "agent.learning_starts": 500, "agent.batch_size": 64}},
        "axes": [{"field": "training.seed", "values": list(range(trials))}],
    })


def timed(sweep: SweepFile, directory: Path, workers: int) -> float:
    start = time.perf_counter()
    result = run_sweep(sweep, directory, LocalBackend(workers=workers))
    failed = [r for r in result.rows if r["status"] != "done"]
    if failed:
        raise SystemExit(f"{len(failed)} trials failed: {failed[0]['error']}")
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=4, help="trainings per sweep")
    parser.add_argument("--steps", type=int, default=20000, help="transitions per training")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        timed(short_trainings(1, 200), Path(tmp) / "warm_up", 1)
        sweep = short_trainings(args.trials, args.steps)
        one = timed(sweep, Path(tmp) / "one", 1)
        two = timed(sweep, Path(tmp) / "two", 2)
    print(f"{args.trials} trainings of {args.steps} transitions: 1 worker {one:.1f} s, 2 workers {two:.1f} s, "
          f"speed-up {one / two:.2f}x")


if __name__ == "__main__":
    main()
