"""``cdpr-ti``: every command reads the same configuration (--preset, --config FILE, --set a.b=v)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from cdpr_ti.config import PRESETS, Config, ConfigError, load_config, to_toml

app = typer.Typer(help="Drive cable-driven parallel robots of unknown geometry. Every command reads the same configuration (--preset, --config FILE, --set a.b=v).", no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
config_app = typer.Typer(help="Show or check configurations.", no_args_is_help=True)
app.add_typer(config_app, name="config")
out = Console()
err = Console(stderr=True)

PresetOpt = Annotated[Optional[str], typer.Option("--preset", "-p", help=f"Start from a shipped preset: {', '.join(PRESETS)}.")]
ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="TOML file (may name its own 'preset').")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", "-s", help="Override one field: section.field=value (repeatable).")]


def fail(problems: list[tuple[str, str]], code: int = 2):
    err.print("[bold red]invalid configuration[/]")
    for path, msg in problems:
        err.print(f"  [yellow]{escape(path)}[/]: {escape(msg)}")
    raise typer.Exit(code)


def resolve(preset: str | None, config: Path | None, overrides: list[str] | None) -> Config:
    try:
        return load_config(preset=preset, path=config, overrides=overrides or [])
    except ConfigError as e:
        fail(e.problems)


@config_app.command("show")
def config_show(preset: PresetOpt = None, config: ConfigOpt = None, set_: SetOpt = None):
    """Print the resolved configuration as TOML."""
    cfg = resolve(preset, config, set_)
    typer.echo(to_toml(cfg))


@config_app.command("validate")
def config_validate(path: Annotated[Path, typer.Argument(help="TOML file to check.")], set_: SetOpt = None):
    """Check a configuration file; every problem is listed with its field path."""
    cfg = resolve(None, path, set_)
    out.print(f"[green]ok[/]: {escape(str(path))} ({cfg.mechanism.num_cables} ropes, {cfg.mechanism.dof})")


@app.command()
def simulate(
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    num_envs: Annotated[int, typer.Option("--num-envs", "-n", min=1, help="Robots in the batch.")] = 1024,
    steps: Annotated[int, typer.Option(min=0, help="Control steps (0: one episode, Tf/Ts).")] = 0,
    commands: Annotated[str, typer.Option(help="'zero' or 'random' rope commands.")] = "random",
    amplitude: Annotated[float, typer.Option(min=0.0, max=1.0, help="Random commands: fraction of the action bound.")] = 0.1,
    seed: Annotated[int, typer.Option(help="Seed of the random commands.")] = 0,
):
    """Batched open-loop rollout of randomized robots, summarized as a table of tensions and poses."""
    from cdpr_ti.apps.simulate import rollout

    if commands not in ("zero", "random"):
        fail([("--commands", f"must be 'zero' or 'random', got {commands!r}")])
    cfg = resolve(preset, config, set_)
    steps = steps or cfg.environment.max_steps
    with Progress(
        TextColumn("[bold]simulate"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("steps"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err,
        transient=True,
    ) as bar:
        task = bar.add_task("simulate", total=steps)
        summary = rollout(cfg, num_envs, steps, commands, amplitude, seed, on_step=lambda k: bar.update(task, completed=k))
    mech = cfg.mechanism
    out.print(
        f"{summary.num_envs} robots ({summary.feasible} with a feasible pretension, {summary.redraws} redraws), "
        f"{summary.steps} steps of {cfg.environment.control_period * 1e3:g} ms, {commands} commands: "
        f"{summary.steps_per_second:,.0f} control steps/s in the kernel"
    )
    ropes = Table(title="Rope tensions (N)")
    for col in ("rope", "pretension", "min", "mean", "max"):
        ropes.add_column(col, justify="right")
    for i in range(mech.num_cables):
        lo, hi = summary.tension_min[i], summary.tension_max[i]
        style = "red" if lo < mech.tension_min or hi > mech.tension_max else ""
        ropes.add_row(
            str(i + 1), f"{summary.pretension_mean[i]:.2f}", f"{lo:.2f}", f"{summary.tension_mean[i]:.2f}", f"{hi:.2f}", style=style
        )
    out.print(ropes)
    poses = Table(title="Platform pose range")
    for col in ("axis", "Pos0", "min", "max", "bound"):
        poses.add_column(col, justify="right")
    for j, name in enumerate(("x (m)", "y (m)", "z (m)", "alpha (rad)", "beta (rad)", "gamma (rad)")):
        poses.add_row(name, f"{mech.initial_pose[j]:.3f}", f"{summary.pose_min[j]:.4f}", f"{summary.pose_max[j]:.4f}", f"+-{mech.pose_bounds[j]:.3f}")
    out.print(poses)
    out.print(
        f"points with every tension in [{mech.tension_min:g}, {mech.tension_max:g}] N and the pose in bounds: "
        f"[bold]{summary.valid_fraction:.1%}[/]; unstable robots: {summary.unstable}"
    )


def parse_target(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3:
        fail([("--target", f"must be three comma-separated numbers x,y,z in metres, got {text!r}")])
    return values


@app.command()
def train(
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    target: Annotated[Optional[str], typer.Option(help="Target position x,y,z in m (default: environment.target).")] = None,
    targets: Annotated[Optional[str], typer.Option(help="'paper': train the paper's four agents, one run each.")] = None,
    run_dir: Annotated[Optional[Path], typer.Option("--run-dir", "-o", help="Output folder (default: runs/<name>).")] = None,
    resume: Annotated[Optional[Path], typer.Option(help="Continue the interrupted run in this folder.")] = None,
):
    """Train DDPG agents against the batched simulator; writes a run directory per agent."""
    import time as _time

    from cdpr_ti.apps.train import PAPER_TARGETS
    from cdpr_ti.apps.train import train as run_training

    if resume is not None:
        jobs = [(None, resume)]
    else:
        cfg = resolve(preset, config, set_)
        if targets not in (None, "paper"):
            fail([("--targets", f"only 'paper' is known, got {targets!r}")])
        goals = [list(t) for t in PAPER_TARGETS] if targets == "paper" else [parse_target(target) if target else cfg.environment.target]
        base = run_dir or Path("runs") / _time.strftime("%Y%m%d-%H%M%S")
        jobs = []
        for goal in goals:
            try:
                job_cfg = load_config(preset=preset, path=config, overrides=[*(set_ or []), f"environment.target={goal}"])
            except ConfigError as e:
                fail(e.problems)
            name = "target_" + "_".join(f"{g:+.2f}" for g in goal)
            jobs.append((job_cfg, base / name if len(goals) > 1 else base))
    summaries = []
    for job_cfg, folder in jobs:
        total = job_cfg.training.total_steps if job_cfg else None
        with Progress(
            TextColumn(f"[bold]{folder}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=err,
        ) as bar:
            task = bar.add_task("train", total=total, info="")

            def show(p):
                q = p.quality or {}
                info = f"ep {p.episodes} | {p.steps_per_second:,.0f} steps/s | return {p.recent_return:.1f}"
                if q:
                    info += f" | valid {q['valid_fraction']:.1%} dir {q['directionality']:.2f} prog {q['progress']:.2f} m"
                bar.update(task, completed=p.steps, total=p.total, info=info)

            try:
                summary = run_training(job_cfg, folder, resume=job_cfg is None, on_progress=show)
            except FileNotFoundError as e:
                fail([("--resume", str(e))])
        summaries.append((folder, summary))
    table = Table(title="Drive quality (100 unknown robots, drive constraints, compensator)")
    for col in ("run", "valid points", "drives < 150", "directionality", "progress (m)", "wall (s)"):
        table.add_column(col, justify="right")
    for folder, s in summaries:
        table.add_row(str(folder), f"{s.get('valid_fraction', float('nan')):.1%}", str(s.get("short_drives", "-")),
                      f"{s.get('directionality', float('nan')):.2f}", f"{s.get('progress', float('nan')):.3f}", f"{s['wall_s']:.0f}")
        if s.get("best"):
            b = s["best"]
            table.add_row(f"  best @ {b['steps']:,}", f"{b['valid_fraction']:.1%}", str(b["short_drives"]),
                          f"{b['directionality']:.2f}", f"{b['progress']:.3f}", "")
    out.print(table)
