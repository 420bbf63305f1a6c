"""``cdpr-ti robustness``: agents and baselines on the same robots under every rope law, damping, stiffness, sensor
noise and delay (see :mod:`cdpr_ti.apps.robustness`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from cli.common import (ConfigOpt, PresetOpt, SetOpt, check_output_path, driving_config, err, fail, load_agent, out,
                        progress_bar, warn_compensator_changes)


def _values(option: str, text: str | None, convert, default: tuple) -> tuple:
    """Comma-separated values of ``option`` (None: ``default``), or exit 2 naming the option."""
    if text is None:
        return default
    try:
        return tuple(convert(v.strip()) for v in text.split(",") if v.strip())
    except ValueError:
        fail([(option, f"{text!r} is not a comma-separated list of {convert.__name__} values")], title="invalid option")


def _print_grid(grid) -> None:
    from cdpr_ti.apps.drive_quality import END_CAUSES, SHORT_DRIVE_LABEL
    from cdpr_ti.apps.robustness import meets, summary

    cfg = grid.config
    table = Table(title=f"Robustness grid: {cfg.evaluation.robots} robots (seed {cfg.evaluation.seed}), "
                        f"{cfg.environment.max_steps} steps; red: below 95% valid or 0.4 m", title_justify="left")
    for col in ("driver", "damping on", "c N s/m", "k N/m", "sensors", "delay", "valid", SHORT_DRIVE_LABEL,
                "direction", "progress m", "max |α|,|β| rad", "ended: F_min/F_max/pose/other"):
        table.add_column(col, justify="left" if col in ("driver", "damping on", "sensors") else "right")
    for r in grid.rows:
        style = None if meets(r) else "red"
        table.add_row(escape(r["driver"]), "de/dt" if r["reading"] == "elongation" else "dL/dt", f"{r['damping']:g}",
                      f"{r['stiffness']:g}", r["sensors"], str(r["delay"]), f"{r['valid_fraction']:.1%}",
                      str(r["short_drives"]), f"{r['directionality']:.2f}", f"{r['progress']:.3f}",
                      f"{r['max_tilt']:.2f}", "/".join(str(r[f"ends_{cause}"]) for cause in END_CAUSES), style=style)
    out.print(table)
    worst = Table(title=f"Per driver (wall time {grid.wall_s:.0f} s)", title_justify="left")
    for col in ("driver", "cells meeting the bar", "worst valid", "worst cell", "least progress m"):
        worst.add_column(col, justify="left" if col in ("driver", "worst cell") else "right")
    for label, d in summary(grid)["drivers"].items():
        cell = d["worst_cell"]
        worst.add_row(escape(label), f"{d['cells_meeting_bar']} / {d['cells']}", f"{d['worst_valid_fraction']:.1%}",
                      f"{cell['reading']}, c={cell['damping']:g}, k={cell['stiffness']:g}, {cell['sensors']}, "
                      f"{cell['delay']} step", f"{d['min_progress']:.3f}")
    out.print(worst)


def register(app: typer.Typer) -> None:
    @app.command()
    def robustness(
        runs: Annotated[Optional[list[Path]], typer.Argument(help="Run directories of trained agents (none: baselines only).")] = None,
        preset: PresetOpt = None,
        config: ConfigOpt = None,
        set_: SetOpt = None,
        robots: Annotated[Optional[int], typer.Option(help="Robots per cell (evaluation.robots, default 100).")] = None,
        seed: Annotated[Optional[int], typer.Option(help="Seed of the robots (evaluation.seed).")] = None,
        which: Annotated[Optional[str], typer.Option("--which", help="'best' or 'last' policy of each run.")] = None,
        readings: Annotated[Optional[str], typer.Option(help="Rope-law readings: geometric (damping on dL/dt), elongation (on de/dt, winch speed included).")] = None,
        damping: Annotated[Optional[str], typer.Option(help="Rope damping values c, N s/m (default 100,300,1000).")] = None,
        stiffness: Annotated[Optional[str], typer.Option(help="Rope stiffness values k, N/m (default 5000,10000,20000).")] = None,
        sensors: Annotated[Optional[str], typer.Option(help="Sensor levels: none, noisy (1 mm / 0.1 deg pose, 0.5 N tension).")] = None,
        delays: Annotated[Optional[str], typer.Option(help="Age of the pose and tension measurements, control steps (default 0,1,2).")] = None,
        no_baselines: Annotated[bool, typer.Option("--no-baselines", help="Skip the model-based baselines.")] = False,
        json_path: Annotated[Optional[Path], typer.Option("--json", help="Write the rows and per-driver summary as JSON here.")] = None,
        png: Annotated[Optional[Path], typer.Option(help="Write a heat map PNG here.")] = None,
        told_rope_model: Annotated[str, typer.Option(
            "--told-rope-model", help="What agents that observe the rope model (environment.observation.rope_model) "
            "are told: 'cell', each cell's own (a rig whose rope model was identified), or 'configured', the "
            "configuration's in every cell (a rig nobody identified).")] = "cell",
    ):
        """Drive unknown robots under every combination of rope law, damping, stiffness, sensor noise and delay."""
        from cdpr_ti.apps.evaluate import agent_config
        from cdpr_ti.apps.robustness import TOLD_ROPE_MODELS, GridAxes, robustness_grid, save_json

        default = GridAxes()
        axes = GridAxes(
            readings=_values("--readings", readings, str, default.readings),
            damping=_values("--damping", damping, float, default.damping),
            stiffness=_values("--stiffness", stiffness, float, default.stiffness),
            sensors=_values("--sensors", sensors, str, default.sensors),
            delays=_values("--delays", delays, int, default.delays),
        )
        problems = axes.problems()
        if told_rope_model not in TOLD_ROPE_MODELS:
            problems.append(("told-rope-model", f"{told_rope_model!r} is not one of {', '.join(TOLD_ROPE_MODELS)}"))
        if problems:
            fail([(f"--{axis}", msg) for axis, msg in problems], title="invalid option")
        options = {k: v for k, v in (("robots", robots), ("seed", seed), ("policy", which)) if v is not None}
        runs = runs or []
        cfg = driving_config(runs, preset, config, set_, options)
        if not runs and no_baselines:
            fail([("RUN_DIR", "nothing to drive: give run directories of trained agents or drop --no-baselines")])
        for option, path in (("--json", json_path), ("--png", png)):
            check_output_path(option, path)
        labels = [run.name for run in runs]
        if len(set(labels)) < len(labels):
            labels = [str(run) for run in runs]
        agents = [(label, load_agent(run, cfg.evaluation.policy)) for label, run in zip(labels, runs)]
        try:
            for _, agent in agents:
                agent_config(cfg, agent)
        except ValueError as e:
            fail([("RUN_DIR", str(e))])
        warn_compensator_changes(cfg, agents)
        cells = len(axes.cells())
        err.print(f"{cells} cells x {cfg.evaluation.robots} robots = {cells * cfg.evaluation.robots:,} robots per driver")
        with progress_bar("robustness", transient=True) as bar:
            task = bar.add_task("grid", total=None, info="")
            grid = robustness_grid(cfg, agents, axes, baselines=not no_baselines, told_rope_model=told_rope_model,
                                   on_progress=lambda label, j, n, t, T: bar.update(
                                       task, completed=j * T + t, total=n * T, info=f"driver {j + 1}/{n}: {escape(label)}"))
        _print_grid(grid)
        written = []
        if json_path:
            written.append(save_json(grid, json_path))
        if png:
            from cdpr_ti.adapters.robustness_png import write_png

            written.append(write_png(grid, png))
        for path in written:
            out.print(f"wrote {escape(str(path))}")
