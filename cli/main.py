"""``cdpr-ti``: every command reads the same configuration (--preset, --config FILE, --set a.b=v)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from cdpr_ti.config import ConfigError, load_config, to_toml
from cdpr_ti.run_dir import RunFileError
from cli.common import (ConfigOpt, PresetOpt, SetOpt, check_backend, check_output_path, driving_config, err, fail,
                        fail_run_file, load_agent, load_run_config, out, progress_bar, resolve, warn_compensator_changes)

app = typer.Typer(help="Drive cable-driven parallel robots of unknown geometry. Every command reads the same configuration (--preset, --config FILE, --set a.b=v).", no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
config_app = typer.Typer(help="Show or check configurations.", no_args_is_help=True)
app.add_typer(config_app, name="config")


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
    check_backend(cfg)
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


def parse_seeds(text: str) -> list[int]:
    """'0,1,2' -> [0, 1, 2]; a clear error naming --seeds otherwise."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values or len(set(values)) != len(values) or min(values) < 0:
        fail([("--seeds", f"must be distinct non-negative integers separated by commas (e.g. 0,1,2), got {text!r}")])
    return values


@app.command()
def train(
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    target: Annotated[Optional[str], typer.Option(help="Target position x,y,z in m (default: environment.target).")] = None,
    targets: Annotated[Optional[str], typer.Option(help="'paper': train the paper's four agents, one run each.")] = None,
    seeds: Annotated[Optional[str], typer.Option(help="Training seeds, e.g. 0,1,2: one run per seed (DIR/seed_N) and, "
                                                 "per target, the run to keep (ranked as training.selection ranks policies).")] = None,
    run_dir: Annotated[Optional[Path], typer.Option("--run-dir", "-o", help="Output folder (default: runs/<name>).")] = None,
    resume: Annotated[Optional[Path], typer.Option(help="Continue the interrupted run in this folder.")] = None,
    jobs_at_once: Annotated[int, typer.Option("--jobs", "-j", min=1, help="Runs trained at once (several --seeds or "
                                              "--targets), each in a process of its own with an equal share of the cores.")] = 1,
):
    """Train DDPG agents against the batched simulator; writes a run directory per agent.

    --resume DIR goes on from DIR's last checkpoint with DIR's config.toml (a run killed before its first
    checkpoint starts over); --set training.total_steps=N (or training.stop_at_goal=false for a run that stopped
    at its goal) extends it, nothing else may change. With several
    --seeds the table names, per target, the run whose best policy ranks first (under training.selection =
    'robust': the most corner cells met): the training seed often decides more than any setting."""
    import time as _time

    from cdpr_ti.apps.drive_quality import SHORT_DRIVE_LABEL
    from cdpr_ti.apps.train import PAPER_TARGETS, RESUME_CHANGES, run_to_keep, training_device, unvaried_rope_model
    from cdpr_ti.run_dir import has_checkpoint

    if resume is not None:
        given = {"--preset": preset, "--config": config, "--target": target, "--targets": targets, "--seeds": seeds,
                 "--run-dir": run_dir}
        for option, value in given.items():
            if value is not None:
                fail([(option, "cannot be combined with --resume: a resumed run keeps its own config.toml and folder "
                       "(only --set training.total_steps=N or training.stop_at_goal=false may extend it)")])
        for item in set_ or []:
            if item.split("=", 1)[0].strip() not in RESUME_CHANGES:
                fail([(f"--set {item}", f"cannot be combined with --resume: only {' and '.join(RESUME_CHANGES)} may "
                       "change (to extend the run)")])
        if not resume.is_dir():
            fail([("--resume", f"no such run directory: {resume}")])
        jobs = [(load_run_config(resume, set_, "--resume"), resume)]
        if not has_checkpoint(resume):
            err.print(f"{escape(str(resume))} has no checkpoint yet: the run starts over from its config.toml")
    else:
        cfg = resolve(preset, config, set_)
        if targets not in (None, "paper"):
            fail([("--targets", f"only 'paper' is known, got {targets!r}")])
        goals = [list(t) for t in PAPER_TARGETS] if targets == "paper" else [parse_target(target) if target else cfg.environment.target]
        seed_list = parse_seeds(seeds) if seeds is not None else [None]
        base = run_dir or Path("runs") / _time.strftime("%Y%m%d-%H%M%S")
        jobs = []
        for goal in goals:
            for seed in seed_list:
                extra = [f"environment.target={goal}"] + ([] if seed is None else [f"training.seed={seed}"])
                try:
                    job_cfg = load_config(preset=preset, path=config, overrides=[*(set_ or []), *extra])
                except ConfigError as e:
                    fail(e.problems)
                parts = (["target_" + "_".join(f"{g:+.2f}" for g in goal)] if len(goals) > 1 else []) + (
                    [f"seed_{seed}"] if len(seed_list) > 1 else [])
                jobs.append((job_cfg, base.joinpath(*parts)))
    for job_cfg, _ in jobs:
        try:
            training_device(job_cfg)
        except ConfigError as e:
            fail(e.problems)
    if unvaried := unvaried_rope_model(jobs[0][0]):
        err.print(f"[yellow]warning[/]: environment.observation.rope_model observes {', '.join(unvaried)}, which this "
                  "training never varies (randomization.physics: total_rate_share strictly between 0 and 1 for the "
                  "law, a damping or stiffness range): the agent sees one value, and on a robot with another it may "
                  "fail (docs/robustness.md)")
    if jobs_at_once > 1 and len(jobs) > 1:
        trained, failures = _train_side_by_side(jobs, jobs_at_once)
    else:
        trained = [(job_cfg, folder, _train_one(job_cfg, folder, resume is not None)) for job_cfg, folder in jobs]
        failures = {}
    robots = sorted({c.training.eval_robots for c, _ in jobs})
    title = f"{', '.join(map(str, robots))} unknown robots" if robots else "unknown robots"
    table = Table(title=f"Drive quality ({title}, drive constraints, compensator; best: latest, averaged or slow-averaged actor)")
    for col in ("run", "valid points", f"drives {SHORT_DRIVE_LABEL}", "directionality", "progress (m)", "max tilt (rad)", "wall (s)"):
        table.add_column(col, justify="right")
    for _, folder, s in trained:
        table.add_row(str(folder), f"{s.get('valid_fraction', float('nan')):.1%}", str(s.get("short_drives", "-")),
                      f"{s.get('directionality', float('nan')):.2f}", f"{s.get('progress', float('nan')):.3f}",
                      f"{s.get('max_tilt', float('nan')):.2f}", f"{s['wall_s']:.0f}")
        if s.get("best"):
            b = s["best"]
            corners = f", {b['corner_cells_met']} of 16 corner cells" if "corner_cells_met" in b else ""
            table.add_row(f"  best @ {b['steps']:,} ({b.get('actor', 'latest')}{corners})", f"{b['valid_fraction']:.1%}", str(b["short_drives"]),
                          f"{b['directionality']:.2f}", f"{b['progress']:.3f}", f"{b.get('max_tilt', float('nan')):.2f}", "")
        if s.get("stopped_at_goal"):
            table.add_row(f"  stopped at {s['steps']:,}: best meets training.goal", "", "", "", "", "", "")
    out.print(table)
    by_target: dict[tuple, dict] = {}
    for job_cfg, folder, s in trained:
        if s.get("best"):
            by_target.setdefault(tuple(job_cfg.environment.target), {})[folder] = s["best"]
    training = jobs[0][0].training  # one configuration but for target and seed
    for goal, bests in by_target.items():
        if len(bests) > 1:
            out.print(f"target {goal}: keep {run_to_keep(bests, training)} (of {len(bests)} seeds; its best "
                      f"policy ranks first under training.selection = {training.selection!r})")
    if failures:
        fail([(str(run), why) for run, why in failures.items()], code=1, title="training failed")


def _train_one(job_cfg, folder: Path, resume: bool) -> dict:
    """Train one run in this process with a progress bar; its summary."""
    from cdpr_ti.apps.train import TrainingDiverged
    from cdpr_ti.apps.train import train as run_training

    with progress_bar(str(folder)) as bar:
        task = bar.add_task("train", total=job_cfg.training.total_steps, info="")

        def show(p):
            q = p.quality or {}
            info = f"ep {p.episodes} | {p.steps_per_second:,.0f} steps/s | return {p.recent_return:.1f}"
            if q:
                info += f" | valid {q['valid_fraction']:.1%} dir {q['directionality']:.2f} prog {q['progress']:.2f} m"
                if "max_tilt" in q:
                    info += f" tilt {q['max_tilt']:.2f} rad"
            bar.update(task, completed=p.steps, total=p.total, info=info)

        try:
            return run_training(job_cfg, folder, resume=resume, on_progress=show)
        except FileNotFoundError as e:
            fail([("--resume", str(e))])
        except FileExistsError as e:
            fail([("--run-dir", str(e))])
        except RunFileError as e:
            fail_run_file(e)
        except ConfigError as e:
            fail(e.problems)
        except TrainingDiverged as e:
            fail([(str(folder), str(e))], code=1, title="training diverged")


def _train_side_by_side(jobs: list, at_once: int) -> tuple[list, dict]:
    """:func:`cdpr_ti.apps.train.train_side_by_side` with a progress bar per run; (config, folder, summary) per
    run that finished and {folder: reason} per run that failed."""
    from cdpr_ti.apps.train import train_side_by_side

    with progress_bar() as bar:
        tasks = {str(folder): bar.add_task(str(folder), total=job_cfg.training.total_steps, info="waiting", start=False)
                 for job_cfg, folder in jobs}

        def show(event):
            task = tasks[event.trial]
            if event.kind == "start":
                bar.start_task(task)
                bar.update(task, info=f"training ({event.info})")
            elif event.kind == "progress":
                bar.update(task, completed=event.steps, total=event.total, info=event.info)
            elif event.kind in ("done", "failed"):
                bar.update(task, info="done" if event.kind == "done" else "[red]failed")

        try:
            summaries, failures = train_side_by_side(jobs, at_once, show)
        except FileExistsError as e:
            fail([("--run-dir", str(e))])
    return [(job_cfg, folder, summaries[folder]) for job_cfg, folder in jobs if folder in summaries], failures


def _range(lo: float, hi: float) -> str:
    return f"{lo:+.2f}..{hi:+.2f}"


@app.command()
def evaluate(
    runs: Annotated[Optional[list[Path]], typer.Argument(help="Run directories of trained agents (none: baselines only).")] = None,
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    robots: Annotated[Optional[int], typer.Option(help="Robots with unknown anchors (evaluation.robots, default 100).")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Seed of the robots (evaluation.seed).")] = None,
    which: Annotated[Optional[str], typer.Option("--which", help="'best' or 'last' policy of each run (evaluation.policy).")] = None,
    no_compensator: Annotated[bool, typer.Option("--no-compensator", help="Drive without the tension compensator.")] = False,
    rotate: Annotated[Optional[float], typer.Option(help="Also drive robots rotated by DEG about z, through the rotated frame.")] = None,
    no_baselines: Annotated[bool, typer.Option("--no-baselines", help="Skip the model-based baselines.")] = False,
    json_path: Annotated[Optional[Path], typer.Option("--json", help="Write the metrics as JSON here.")] = None,
    rrd: Annotated[Optional[Path], typer.Option(help="Rerun recording (default: recordings/evaluate-<time>.rrd).")] = None,
    no_rrd: Annotated[bool, typer.Option("--no-rrd", help="Do not write a Rerun recording.")] = False,
    trajectories: Annotated[Optional[Path], typer.Option(help="Raw drives, .npz (default: beside the recording, none with --no-rrd).")] = None,
    png: Annotated[Optional[Path], typer.Option(help="Write a PNG summary here.")] = None,
):
    """Drive unknown robots with trained agents and model-based baselines; tables, JSON, .rrd, .npz, PNG."""
    import time as _time

    from cdpr_ti.apps.evaluate import agent_config, compensator_changes, evaluate as run_evaluation, save_json, save_trajectories

    options = {key: value for key, value in (("robots", robots), ("seed", seed), ("policy", which), ("rotate_deg", rotate))
               if value is not None}
    if no_compensator:
        options["compensator"] = False
    if no_baselines:
        options["baselines"] = False
    runs = runs or []
    cfg = driving_config(runs, preset, config, set_, options)
    labels = [run.name for run in runs]
    if len(set(labels)) < len(labels):
        labels = [str(run) for run in runs]
    agents = []
    for label, run in zip(labels, runs):
        agents.append((label, load_agent(run, cfg.evaluation.policy)))
    if not agents and not cfg.evaluation.baselines:
        fail([("RUN_DIR", "nothing to drive: give run directories of trained agents or drop --no-baselines")])
    if rrd is not None and no_rrd:
        fail([("--rrd", "--rrd and --no-rrd exclude each other")])
    for option, path in (("--json", json_path), ("--rrd", rrd), ("--trajectories", trajectories), ("--png", png)):
        check_output_path(option, path)
    try:
        for _, agent in agents:
            agent_config(cfg, agent)
    except ValueError as e:
        fail([("RUN_DIR", str(e))])
    warn_compensator_changes(cfg, agents)
    with Progress(TextColumn("[bold]evaluate"), BarColumn(), MofNCompleteColumn(), TextColumn("drivers {task.fields[info]}"),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=err, transient=True) as bar:
        task = bar.add_task("evaluate", total=None, info="")
        result = run_evaluation(cfg, agents, on_progress=lambda k, n, what: bar.update(task, completed=k, total=n, info=escape(what)))
    _print_evaluation(result)
    stamp = _time.strftime("%Y%m%d-%H%M%S")
    written = []
    if json_path:
        written.append(save_json(result, json_path))
    if not no_rrd:
        from cdpr_ti.adapters.rerun_recording import write_recording

        rrd = rrd or Path("recordings") / f"evaluate-{stamp}.rrd"
        written.append(write_recording(result, rrd))
    if trajectories or not no_rrd:
        written.append(save_trajectories(result, trajectories or rrd.with_suffix(".npz")))
    if png:
        from cdpr_ti.adapters.png_summary import write_png

        written.append(write_png(result, png))
    for path in written:
        out.print(f"wrote {escape(str(path))}")
    if not no_rrd:
        out.print(f"open the recording with: rerun {escape(str(rrd))}")


def _print_evaluation(result) -> None:
    """Three narrow tables: drive quality per driver, tensions and orientation per driver, coverage per group."""
    from cdpr_ti.apps.drive_quality import SHORT_DRIVE_LABEL

    cfg = result.config
    mech, ev = cfg.mechanism, cfg.evaluation
    groups = list(result.groups.items())

    def table(title: str, columns: list[str], cells) -> None:
        t = Table(title=title, title_justify="left")
        for col in columns:
            t.add_column(col, justify="left" if col == "driver" else "right")
        for group, gm in groups:
            members = [s for s in result.sets if s.group == group]
            t.add_row(f"[bold]{escape(group)}[/]", *([""] * (len(columns) - 1)))
            for s in members:
                t.add_row("  " + escape(s.label), *cells(s.metrics))
            if len(members) > 1:
                t.add_row(f"  [bold]all {len(members)}[/]", *cells(gm), style="bold")
        out.print(t)

    table(f"Drive quality: {ev.robots} robots with unknown anchors (seed {ev.seed}), {cfg.environment.max_steps} steps",
          ["driver", "valid", SHORT_DRIVE_LABEL, "direction", "progress m", "heading deg", "rope mm/step"],
          lambda m: [f"{m['valid_fraction']:.1%}", str(m["short_drives"]), f"{m['directionality']:.2f}",
                     f"{m['progress']:.3f}", f"{m['heading_deg']:+.0f}" if "heading_deg" in m else "",
                     f"{m['rope_speed'] * 1e3:.2f}"])
    table("Tensions (all driven points), why drives ended early, orientation (valid points)",
          ["driver", f"in [{mech.tension_min:g}, {mech.tension_max:g}] N", "min..max N", "ended: F_min/F_max/pose/other",
           "alpha rad", "beta rad", "gamma rad"],
          lambda m: [f"{m['in_range']:.1%}", f"{m['tension_min']:.0f}..{m['tension_max']:.0f}",
                     "/".join(str(m[f"ends_{cause}"]) for cause in ("below_min", "above_max", "outside_pose", "other")),
                     _range(m["alpha_min"], m["alpha_max"]), _range(m["beta_min"], m["beta_max"]), _range(m["gamma_min"], m["gamma_max"])])
    cover = Table(title=f"Workspace coverage by each group's valid points ({ev.coverage_cell:g} m x-y cells)", title_justify="left")
    for col in ("group", "valid", "progress m", "cells", "share", "evenness"):
        cover.add_column(col, justify="left" if col == "group" else "right")
    for group, gm in groups:
        cover.add_row(escape(group), f"{gm['valid_fraction']:.1%}", f"{gm['progress']:.3f}", str(gm["cells"]),
                      f"{gm['cells_fraction']:.1%}", f"{gm['evenness']:.2f}")
    out.print(cover)
    out.print(f"{len(result.sets)} drivers x {ev.robots} robots in {result.seconds:.1f} s. valid: points before a drive's first "
              "violated constraint; heading: azimuth of the mean displacement; in range: all driven points, also after a "
              "violation; ended: drives whose first violation broke that constraint (two at once count twice; other: none in "
              "the recorded data, a simulator failure); evenness: spread of the valid points over 8 directions around Pos0 (1 = even).")


@app.command()
def export(
    run_dir: Annotated[Path, typer.Argument(help="Run directory of a trained agent.")],
    policy: Annotated[str, typer.Option("--policy", help="'best' or 'last' policy of the run.")] = "best",
    format_: Annotated[str, typer.Option("--format", "-f", help="'onnx' (ONNX Runtime; C#: Microsoft.ML.OnnxRuntime) or 'torchscript' (libtorch).")] = "onnx",
    output: Annotated[Optional[Path], typer.Option("--output", "-o", help="File to write (default: RUN_DIR/policy.onnx, best_policy.onnx, .ts for torchscript).")] = None,
):
    """Write a trained agent's policy as one file that runs without Python: raw observations -> rope commands."""
    from cdpr_ti.agent.policy import BEST_POLICY_FILE, CONFIG_FILE, ONNX_INPUT, ONNX_OUTPUT, POLICY_FILE

    if policy not in ("best", "last"):
        fail([("--policy", f"must be 'best' or 'last', got {policy!r}")])
    if format_ not in ("onnx", "torchscript"):
        fail([("--format", f"must be 'onnx' or 'torchscript', got {format_!r}")])
    if not run_dir.is_dir():
        fail([("RUN_DIR", f"no such folder: {run_dir}")])
    if not (run_dir / CONFIG_FILE).is_file():
        fail([("RUN_DIR", f"{run_dir} is not a cdpr-ti run directory (no {CONFIG_FILE}); train one with 'cdpr-ti train'")])
    stem = Path(BEST_POLICY_FILE if policy == "best" else POLICY_FILE).stem
    output = output or run_dir / f"{stem}.{'onnx' if format_ == 'onnx' else 'ts'}"
    check_output_path("--output", output)
    hint = "; --policy last exports the latest one" if policy == "best" and (run_dir / POLICY_FILE).is_file() else ""
    agent = load_agent(run_dir, policy, hint)
    if format_ == "onnx":
        try:
            path = agent.export_onnx(output)
        except ImportError as e:
            fail([("--format", str(e))])
        names = (ONNX_INPUT, ONNX_OUTPUT)
    else:
        path = agent.export_torchscript(output)
        names = ("forward(obs)", "returns")
    out.print(f"wrote {escape(str(path))} ({'ONNX' if format_ == 'onnx' else 'TorchScript'}, {policy} policy)")
    out.print(f"  input   {names[0]:<13} (batch, {agent.obs_dim}) float32")
    out.print(f"  output  {names[1]:<13} (batch, {agent.act_dim}) float32 in [-1, 1], one command per rope")
    if format_ == "onnx":
        out.print("  metadata: obs_dim, act_dim, observation layout, action_bound, target, config")


# Command groups of their own modules register here.
from cli.sweep import register as _register_sweep
_register_sweep(app)
from cli.identify import register as _register_identify
_register_identify(app)
from cli.robustness import register as _register_robustness
_register_robustness(app)
from cli.rig import register as _register_rig
_register_rig(app)
