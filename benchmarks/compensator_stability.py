"""The tension compensator alone on the robustness grid's corner cells: measured hold quality beside its loop gain.

    python benchmarks/compensator_stability.py [--gains 1e-4,3e-5,1.5e-5] [--robots 50] [--seed 999]

Every robot holds Pos0 with zero agent actions, so the only controller is the drive-mode compensator (a rope step
of ``compensator.gain`` times the tension's distance from its set point, each control step). One rope's loop gain
is G = g (k + c / Ts) when the damping acts on the total elongation rate (a rope step delta of one period adds
k delta of stretch and c delta / Ts of damping force) and G = g k when it acts on dL/dt. A proportional loop on
measurements d steps old is stable for G < 2 sin(pi / (2 (2 d + 1))): 2, 1 and 0.62 for d = 0, 1, 2. The paper's
compensator is one-sided (it only reels in below its set point), so above the bound it overshoots into high
tension rather than diverging, and how much that costs depends on how far below the set point the ropes start:
the measured valid fraction is the figure that counts, G and its bound say where to expect trouble. Printed per
cell and gain: the valid fraction of the planned points and G with its bound ("> bound" where G exceeds it). No
timing; the figures are the same on every machine.
"""

from __future__ import annotations

import argparse
import math

from rich.console import Console
from rich.table import Table

from cdpr_ti.apps.drive_quality import drive_config, evaluation_anchors, still_controller
from cdpr_ti.apps.robustness import CORNER_AXES, drive_cells
from cdpr_ti.config import load_config

CORNERS = CORNER_AXES.cells()


def loop_gain(gain: float, cell: dict, control_period: float) -> float:
    """G of one rope under the compensator (dimensionless)."""
    rate = cell["damping"] / control_period if cell["reading"] == "elongation" else 0.0
    return gain * (cell["stiffness"] + rate)


def stability_bound(delay: int) -> float:
    """The largest stable G of a proportional loop on measurements ``delay`` steps old."""
    return 2.0 * math.sin(math.pi / (2 * (2 * delay + 1)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gains", default="1e-4,3e-5,1.5e-5", help="compensator gains, m/N, comma-separated")
    parser.add_argument("--robots", type=int, default=50)
    parser.add_argument("--seed", type=int, default=999)
    args = parser.parse_args()
    gains = [float(v) for v in args.gains.split(",")]
    table = Table(title=f"Compensator alone (zero actions), {args.robots} robots (seed {args.seed}): "
                        "valid fraction / loop gain G (bound)")
    for col in ("damping on", "c N s/m", "k N/m", "delay", *[f"g = {g:g}" for g in gains]):
        table.add_column(col, justify="right")
    results = {}
    for gain in gains:
        cfg = drive_config(load_config(overrides={"compensator.gain": gain}), True)
        anchors = evaluation_anchors(cfg, args.robots, args.seed)
        results[gain] = drive_cells(cfg, still_controller, anchors, CORNERS)
    period = load_config().environment.control_period
    for i, cell in enumerate(CORNERS):
        row = ["dL/dt" if cell["reading"] == "geometric" else "de/dt", f"{cell['damping']:g}", f"{cell['stiffness']:g}",
               str(cell["delay"])]
        for gain in gains:
            big_g, bound = loop_gain(gain, cell, period), stability_bound(cell["delay"])
            flag = " [red]> bound[/]" if big_g > bound else ""
            row.append(f"{results[gain][i]['valid_fraction']:.1%} / {big_g:.2f} ({bound:.2f}){flag}")
        table.add_row(*row)
    Console(width=160).print(table)


if __name__ == "__main__":
    main()
