"""Timing of the rig's control loop at Ts = 25 ms: wake-up jitter and the share of the period each stage uses.

The loop (the code of `cdpr-ti rig drive`) drives a `cdpr-ti rig twin` running in a process of its own, over its
TCP or pty ports, with the trained agent of RUN_DIR computing every action (its full cost is paid each period) while
the rope command is held at zero, so the robot stays valid for as many periods as asked (the compensator alone
keeps it at Pos0). Baseline, in the same process: the deadline scheduler with no work, for as many periods.

    python benchmarks/rig_loop.py RUN_DIR [--periods 400] [--transport tcp|pty]
"""

from __future__ import annotations

import argparse
import signal
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from cdpr_ti.agent.policy import Agent
from cdpr_ti.config import load_config
from rig.drive import drive_agent, drive_settings
from rig.log import timing_summary
from rig.loop import STAGES, DeadlineScheduler
from rig.twin import spawn_twin

PERIOD = 0.025


class AgentCostHold:
    """Runs the agent every period (its cost is what is measured) and commands no motion."""

    def __init__(self, agent: Agent):
        self.agent = agent

    def act(self, obs):
        return 0.0 * self.agent.act(obs)


def scheduler_only(periods: int) -> np.ndarray:
    """(periods,) s wake-up lateness of the bare scheduler."""
    s = DeadlineScheduler(PERIOD, max_overruns=None)
    s.start(time.monotonic())
    return np.array([s.wait()[1] for _ in range(periods)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--periods", type=int, default=400)
    parser.add_argument("--transport", default="tcp", choices=["tcp", "pty"])
    args = parser.parse_args()
    console = Console()
    agent = Agent.load(args.run_dir, "best")
    work = Path(tempfile.mkdtemp(prefix="rig_loop_"))
    baseline = scheduler_only(args.periods)
    proc, config = spawn_twin([f"rig.twin.transport={args.transport}", "rig.daq.scale=0.001"], work)
    try:
        cfg = load_config(path=config, overrides={"rig.safety.stop_file": str(work / "rig.stop"),
                                                  "rig.safety.latch_file": str(work / "rig.fault"),
                                                  "rig.logging.rerun": False})
        outcome = drive_agent(drive_settings(cfg, agent), AgentCostHold(agent), "benchmark", work / "drive",
                              steps=args.periods)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    result = outcome.result
    t = timing_summary(result.timings, result.lateness, PERIOD, STAGES)
    base = baseline * 1e3
    console.print(f"{result.periods} periods of {PERIOD * 1e3:g} ms against the twin ({args.transport}), "
                  f"{result.skipped} deadlines skipped, {result.overruns} overruns; stop: "
                  f"{'none' if result.fault is None else result.fault.reason}")
    table = Table(title="Loop stages (share of the 25 ms period)")
    for col in ("stage", "mean (ms)", "p99 (ms)", "max (ms)", "share of Ts"):
        table.add_column(col, justify="right")
    for name in (*STAGES, "total"):
        s = t[name]
        table.add_row(name, f"{s['mean_ms']:.2f}", f"{s['p99_ms']:.2f}", f"{s['max_ms']:.2f}", f"{s['share']:.1%}")
    console.print(table)
    jitter = Table(title="Wake-up lateness after the deadline (jitter)")
    for col in ("loop", "mean (ms)", "p99 (ms)", "max (ms)"):
        jitter.add_column(col, justify="right")
    j = t["jitter_ms"]
    jitter.add_row("rig loop (with the twin and devices)", f"{j['mean']:.3f}", f"{j['p99']:.3f}", f"{j['max']:.3f}")
    jitter.add_row("baseline: scheduler alone", f"{base.mean():.3f}", f"{np.percentile(base, 99):.3f}", f"{base.max():.3f}")
    console.print(jitter)
    console.print(f"ratio of mean jitter rig / baseline: {j['mean'] / max(base.mean(), 1e-9):.2f}x; "
                  f"the loop's work uses {t['total']['share']:.1%} of Ts on average, "
                  f"{t['total']['p99_ms'] / (PERIOD * 1e3):.1%} at the 99th percentile")


if __name__ == "__main__":
    main()
