"""One-control-step tension error of the simulator against many substeps, on the states of a trained agent's drives.

    python benchmarks/substep_accuracy.py RUN_DIR [--robots 100] [--seed 999] [--reference 256] [--substeps 2,4,8,16,32]

The agent of RUN_DIR (best policy) drives ``--robots`` held-out robots in drive mode, simulated with
``--reference`` substeps per control step (the converged physics). At every step, the state before the
step is copied into simulators with fewer substeps, advanced by the same rope commands, and their
tensions compared with the reference's. Only robots that have not yet violated a constraint count.
Drives that keep tensions near the bounds and change rope speeds abruptly hit the slack/snap kink of
the rope law, where no step size converges; this measures how often that matters.
"""

from __future__ import annotations

import argparse

import numpy as np
from rich.console import Console
from rich.table import Table

from cdpr_ti.agent import Agent
from cdpr_ti.apps.drive_quality import drive_config, evaluation_anchors
from cdpr_ti.config import make_config
from cdpr_ti.envs.task import DriveTask
from cdpr_ti.envs.robots import make_sim


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--robots", type=int, default=100)
    parser.add_argument("--seed", type=int, default=999)
    parser.add_argument("--reference", type=int, default=256, help="substeps of the reference simulation")
    parser.add_argument("--substeps", default="2,4,8,16,32", help="comma-separated substep counts to compare")
    args = parser.parse_args()
    agent = Agent.load(args.run_dir, which="best")
    cfg = drive_config(agent.config)
    anchors = evaluation_anchors(cfg, args.robots, args.seed)
    reference = DriveTask(make_config(cfg, overrides={"simulation.substeps": args.reference}), args.robots, anchors=anchors)
    reference.reset()
    counts = [int(k) for k in args.substeps.split(",")]
    sims = {k: make_sim(make_config(cfg, overrides={"simulation.substeps": k}), args.robots, anchors=anchors) for k in counts}
    errors: dict[int, list[np.ndarray]] = {k: [] for k in counts}
    alive = np.ones(args.robots, dtype=bool)
    for _ in range(cfg.environment.max_steps):
        before = reference.sim.state.clone()
        _, _, _, info = reference.step(agent.act(reference.observation()), frozen=~alive)
        for k, sim in sims.items():
            sim.state.copy_(before)
            sim.step(info["delta"])
            errors[k].append(np.abs(sim.tension - info["tension"]).max(axis=1)[alive])
        alive &= info["valid"]
    table = Table(title=f"one-step tension error against {args.reference} substeps: {args.robots} robots (seed {args.seed}), "
                        f"{cfg.environment.max_steps} steps, robots counted until their first violation")
    for col in ("substeps", "median N", "99th pct N", "99.9th pct N", "max N", "steps > 10 N"):
        table.add_column(col, justify="right")
    for k in counts:
        e = np.concatenate(errors[k])
        table.add_row(str(k), f"{np.median(e):.2f}", f"{np.percentile(e, 99):.1f}", f"{np.percentile(e, 99.9):.1f}",
                      f"{e.max():.1f}", f"{np.mean(e > 10.0):.2%}")
    Console(width=140).print(table)


if __name__ == "__main__":
    main()
