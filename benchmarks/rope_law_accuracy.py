"""Accuracy of both rope-law readings against the independent ODE model, per substep count.

    python benchmarks/rope_law_accuracy.py [--robots 8] [--steps 40] [--substeps 2,8]

For each case (damping on dL/dt or on the total elongation rate at a damping c and stiffness k; random rope
commands of +-0.2 mm per step or a 3 mm/step straight-line drive) the simulator at each substep count, and at
the count ``simulation.substeps = "auto"`` picks for that physics (marked "(auto)"), is compared with
tests/reference_ode.py (scipy Radau, rtol 1e-9) on the same random robots: the largest position error (mm) and tension error (N) over
all steps and robots, beside the issue's goal (0.05 mm, 0.5 N) and the reference's smallest tension (the check
is meant for taut ropes). Under dL/dt damping the 3 mm/step case runs at c = 100 N s/m: at c >= 300 the shortening
ropes go slack at that speed (c dL/dt >= 36 N exceeds their tension), so no taut regime exists to compare.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from reference_ode import ReferenceBatch, simulate, straight_line_commands  # noqa: E402

from cdpr_ti import load_config  # noqa: E402
from cdpr_ti.envs.robots import draw_anchors, make_sim, resolved_substeps  # noqa: E402
from cdpr_ti.sim.geometry import pretension_for  # noqa: E402

CASES = [  # damping on, c N s/m, k N/m, commands
    ("geometric", 1000.0, 1e4, "random 0.2 mm"), ("geometric", 1000.0, 2e4, "random 0.2 mm"),
    ("geometric", 1000.0, 5e3, "random 0.2 mm"), ("geometric", 570.0, 2e4, "random 0.2 mm"),
    ("geometric", 400.0, 1e4, "random 0.2 mm"), ("geometric", 300.0, 1e4, "random 0.2 mm"),
    ("geometric", 300.0, 2e4, "random 0.2 mm"), ("geometric", 300.0, 5e3, "random 0.2 mm"),
    ("geometric", 200.0, 2.5e3, "random 0.2 mm"), ("geometric", 100.0, 1e4, "random 0.2 mm"),
    ("elongation", 1000.0, 1e4, "random 0.2 mm"), ("elongation", 300.0, 1e4, "random 0.2 mm"),
    ("elongation", 1000.0, 1e4, "line 3 mm"), ("geometric", 100.0, 1e4, "line 3 mm"),
    ("elongation", 100.0, 1e4, "line 3 mm"),
]
GOAL_MM, GOAL_N = 0.05, 0.5


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=8)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--substeps", default="2,8")
    args = parser.parse_args()
    substeps = [int(v) for v in args.substeps.split(",")]
    base = load_config(preset="paper")
    rng = np.random.default_rng(7)
    drawn = draw_anchors(base, rng, 5 * args.robots)
    anchors = drawn[pretension_for(base.mechanism, drawn).feasible][: args.robots]
    random_commands = rng.uniform(-2e-4, 2e-4, (args.steps, len(anchors), base.mechanism.num_cables))
    line = straight_line_commands(base.mechanism, anchors, args.steps, 3e-3)
    table = Table(title=f"Simulator vs ODE reference: {len(anchors)} robots, {args.steps} steps of "
                        f"{base.environment.control_period * 1e3:g} ms (goal {GOAL_MM} mm, {GOAL_N} N)")
    for col in ("damping on", "c N s/m", "k N/m", "c/k ms", "commands", "substeps", "position mm", "tension N",
                "goal met", "ref min N"):
        table.add_column(col, justify="left" if col in ("damping on", "commands") else "right")
    console = Console(width=140)
    for reading, damping, stiffness, commands in CASES:
        actions = random_commands if commands.startswith("random") else line
        reference = None
        physics = {"simulation.damping_rate": reading, "mechanism.rope_damping": damping,
                   "mechanism.rope_stiffness": stiffness}
        auto = resolved_substeps(load_config(preset="paper", overrides={**physics, "simulation.substeps": "auto"}))
        for sub in sorted({*substeps, auto}):
            cfg = load_config(preset="paper", overrides={**physics, "simulation.substeps": sub})
            sim = make_sim(cfg, len(anchors), anchors=anchors)
            positions, tensions = [], []
            for a in actions:
                sim.step(a)
                positions.append(sim.position)
                tensions.append(sim.tension)
            if reference is None:
                start = time.perf_counter()
                rest = sim.params.numpy()[:, sim.layout.REST]
                reference = simulate(ReferenceBatch(cfg.mechanism, anchors, rest, damping_on=reading), sim.model.com0,
                                     np.eye(3), actions, cfg.environment.control_period)
                console.print(f"{reading}, c={damping:g}, {commands}: ODE reference in {time.perf_counter() - start:.0f} s")
            ref_pos, _, ref_tension = reference
            pos_err = np.abs(np.array(positions) - ref_pos).max() * 1e3
            f_err = np.abs(np.array(tensions) - ref_tension).max()
            met = pos_err < GOAL_MM and f_err < GOAL_N and ref_tension.min() > 0.5
            table.add_row("de/dt" if reading == "elongation" else "dL/dt", f"{damping:g}", f"{stiffness:g}",
                          f"{damping / stiffness * 1e3:g}", commands,
                          f"{sub} (auto)" if sub == auto else str(sub),
                          f"{pos_err:.4f}", f"{f_err:.3f}", "yes" if met else "[red]no[/]", f"{ref_tension.min():.1f}")
    console.print(table)


if __name__ == "__main__":
    main()
