"""``cdpr-ti sweep``: many trainings and evaluations from one sweep file (:mod:`cdpr_ti.config.sweep`).

Sweep directory: plan.json (the sweep file and every trial's fields and resolved configuration), trials/<name>/
(one ordinary run directory per trial, resumable on its own with ``cdpr-ti train --resume``; sweep_result.json in
it once the trial has finished), results.json and results.csv (one row per trial: fields, status, metrics, wall
time, run directory), summary.json (mean, spread and worst over seeds per setting; the best trial per metric) and
summary.png. Every file is written atomically.

The trials run in other processes (:mod:`cdpr_ti.apps.sweep_backends`); :func:`run_trial` is what each runs.
"""

from __future__ import annotations

import copy
import csv
import fcntl
import io
import itertools
import json
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cdpr_ti.atomic import atomic_write_bytes, atomic_write_text
from cdpr_ti.config import Config, ConfigError
from cdpr_ti.config.loader import apply_overrides, build_config, resolve_tree
from cdpr_ti.config.sweep import ROBOT_FIELDS, SEED_FIELD, Axis, SweepFile

PLAN_FILE, RESULTS_JSON, RESULTS_CSV = "plan.json", "results.json", "results.csv"
SUMMARY_JSON, SUMMARY_PNG, TRIAL_RESULT, TRIAL_EVALUATION = "summary.json", "summary.png", "sweep_result.json", "sweep_evaluation.json"
TRIALS_DIR = "trials"
# The metrics the summary and the PNG show by default (each under the prefixes train., train_best. and eval.).
MAIN_METRICS = ("valid_fraction", "directionality", "progress", "short_drives", "in_range", "evenness", "cells_fraction")
LOWER_IS_BETTER = ("short_drives",)


# -- the plan -------------------------------------------------------------------------------------


@dataclass
class TrialPlan:
    """One trial: its position in the plan, its name (and folder under trials/) and its swept field values."""

    index: int
    name: str
    fields: dict[str, Any]


def _draw(axis: Axis, rng: np.random.Generator) -> Any:
    if axis.values is not None:
        return copy.deepcopy(axis.values[int(rng.integers(len(axis.values)))])
    x = math.exp(rng.uniform(math.log(axis.low), math.log(axis.high))) if axis.log else rng.uniform(axis.low, axis.high)
    return round(x) if axis.integer else float(x)


def plan(sweep: SweepFile) -> list[TrialPlan]:
    """The trials of a sweep: the product of its dimensions, the first axis varying slowest.

    Each grid axis is one dimension; the axes of one zip group together are one (at the place of the group's first
    axis); all random axes together are one, of ``random.samples`` points drawn with ``random.seed``."""
    dims: list[list[dict[str, Any]]] = []
    zipped: dict[str, list[dict[str, Any]]] = {}
    random_points: list[dict[str, Any]] | None = None
    for axis in sweep.axes:
        if axis.kind == "grid":
            dims.append([{axis.field: v} for v in axis.values])
        elif axis.kind == "zip":
            if axis.group not in zipped:
                zipped[axis.group] = [{} for _ in axis.values]
                dims.append(zipped[axis.group])
            for point, v in zip(zipped[axis.group], axis.values):
                point[axis.field] = v
        elif random_points is None:
            random_points = [{} for _ in range(sweep.random.samples)]
            dims.append(random_points)
    if random_points is not None:
        rng = np.random.default_rng(sweep.random.seed)
        random_axes = [a for a in sweep.axes if a.kind == "random"]
        for point in random_points:
            for axis in random_axes:
                point[axis.field] = _draw(axis, rng)
    trials = []
    for index, parts in enumerate(itertools.product(*dims)):
        fields: dict[str, Any] = {}
        for part in parts:
            fields.update(copy.deepcopy(part))
        trials.append(TrialPlan(index, f"t{index:04d}", fields))
    return trials


def _flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    """{"a": {"b": 1}} -> {"a.b": 1}: inline sections as overrides (a sub-table merges, a value replaces)."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def base_tree(sweep: SweepFile) -> dict[str, Any]:
    """The raw configuration tree every trial starts from (preset, file, inline sections, overrides)."""
    tree = resolve_tree(sweep.base.preset, sweep.base.config)
    apply_overrides(tree, _flatten(sweep.base.inline()))
    return apply_overrides(tree, sweep.base.overrides)


def _move_robot(tree: dict[str, Any], fields: dict[str, Any]) -> None:
    """Apply robot.rotate_deg (about the world z axis) and then robot.offset (m) to the nominal anchors."""
    from cdpr_ti.sim.geometry import rotation_z

    rotate, offset = fields.get("robot.rotate_deg", 0.0), fields.get("robot.offset", [0.0, 0.0, 0.0])
    if not (isinstance(rotate, (int, float)) and not isinstance(rotate, bool)):
        raise ConfigError([("robot.rotate_deg", f"must be a number of degrees, got {rotate!r}")])
    if not (isinstance(offset, list) and len(offset) == 3 and all(isinstance(v, (int, float)) for v in offset)):
        raise ConfigError([("robot.offset", f"must be [dx, dy, dz] in m, got {offset!r}")])
    anchors = np.asarray(tree["mechanism"]["anchors"], dtype=float) @ rotation_z(math.radians(rotate)).T
    tree["mechanism"]["anchors"] = (anchors + np.asarray(offset, dtype=float)).tolist()


def trial_config(sweep: SweepFile, trial: TrialPlan, base: dict[str, Any] | None = None) -> Config:
    """The resolved configuration of one trial; a problem names the trial and its fields."""
    tree = copy.deepcopy(base if base is not None else base_tree(sweep))
    try:
        apply_overrides(tree, {k: v for k, v in trial.fields.items() if k not in ROBOT_FIELDS})
        if any(k in trial.fields for k in ROBOT_FIELDS):
            _move_robot(tree, trial.fields)
        return build_config(tree)
    except ConfigError as e:
        where = f"trial {trial.name} ({', '.join(f'{k} = {_label(v)}' for k, v in trial.fields.items())})"
        raise ConfigError([(f"{where}: {p}", m) for p, m in e.problems]) from None


# -- one trial (runs in a worker process) ---------------------------------------------------------


def _slug(group: str) -> str:
    """A fixed metric prefix per evaluation group: '' for the agent, then no_compensator, rotated (through the
    turned frame), rotated_raw (without it), nominal_1mm ..."""
    if group == "agent":
        return ""
    if group.startswith("agent, robots rotated"):
        return "rotated_raw." if group.endswith("no transform") else "rotated."
    if group.startswith("agent, "):
        return group.removeprefix("agent, ").replace(" ", "_") + "."
    kind, speed = group.split(" model, ")
    return f"{kind}_{speed.removesuffix('/step').replace(' ', '').replace('.', 'p')}."


def evaluation_metrics(groups: dict[str, dict]) -> dict[str, float]:
    """The held-out evaluation's group metrics as flat ``eval.[group.]metric`` numbers."""
    return {f"eval.{_slug(g)}{k}": v for g, gm in groups.items() for k, v in gm.items() if k != "members"}


def _quality(prefix: str, q: dict | None) -> dict[str, float]:
    return {f"{prefix}.{k}": q[k] for k in ("valid_fraction", "short_drives", "directionality", "progress", "max_tilt")
            if q and k in q}


def run_trial(payload: dict, on_progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Run one trial in this process: train and/or evaluate as ``payload["run"]`` says; returns
    {"metrics": {name: number}, "wall_s": s, "resumed": bool} and writes it to the run directory."""
    from cdpr_ti.agent import Agent

    start = time.perf_counter()
    cfg = build_config(payload["config"])
    run_dir = Path(payload["run_dir"])
    metrics: dict[str, float] = {}
    if payload["run"] in ("train", "train_evaluate"):
        from cdpr_ti.apps.train import evaluate_policy, train

        def show(p):
            if on_progress:
                q = p.quality or {}
                on_progress(p.steps, p.total, f"valid {q['valid_fraction']:.0%}" if q else "")

        summary = train(None if payload["resume"] else cfg, run_dir, resume=payload["resume"], on_progress=show)
        if "valid_fraction" not in summary:  # resumed after its last checkpoint: score the final policy again
            agent = Agent.load(run_dir, "last")
            summary.update(evaluate_policy(cfg, agent.act, cfg.training.eval_robots, cfg.training.eval_seed))
        metrics.update(_quality("train", summary))
        metrics.update(_quality("train_best", summary.get("best")))
    if payload["run"] in ("evaluate", "train_evaluate"):
        from cdpr_ti.apps.evaluate import evaluate, save_json

        agent = Agent.load(payload["agent"] or run_dir, payload["policy"])
        if on_progress:
            on_progress(0, 1, "evaluating")
        result = evaluate(cfg, [(payload["name"], agent)])
        run_dir.mkdir(parents=True, exist_ok=True)
        save_json(result, run_dir / TRIAL_EVALUATION)
        metrics.update(evaluation_metrics(result.groups))
    out = {"metrics": metrics, "wall_s": time.perf_counter() - start, "resumed": payload["resume"]}
    atomic_write_text(run_dir / TRIAL_RESULT, json.dumps(out, indent=2))
    return out


# -- the sweep ------------------------------------------------------------------------------------


@dataclass
class Event:
    """What the progress display hears: kind is 'kept' (finished before, --resume) | 'start' | 'progress' | 'done' |
    'failed'."""

    kind: str
    trial: str
    steps: int = 0
    total: int = 0
    info: str = ""
    pid: int | None = None  # local backend: the worker process of a started trial


@dataclass
class SweepResult:
    directory: Path
    rows: list[dict]
    summary: dict
    written: list[Path] = field(default_factory=list)


def _label(value: Any) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(_label(v) for v in value) + "]"
    return f"{value:g}" if isinstance(value, float) else str(value)


def _write_results(directory: Path, rows: list[dict]) -> None:
    atomic_write_text(directory / RESULTS_JSON, json.dumps(rows, indent=2))
    fields = list(dict.fromkeys(k for r in rows for k in r["fields"]))
    metrics = sorted({k for r in rows for k in r["metrics"]})
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["trial", "status", *fields, *metrics, "wall_s", "run_dir", "error"])
    for r in rows:
        writer.writerow([r["trial"], r["status"], *(_label(r["fields"].get(f, "")) for f in fields),
                         *(repr(r["metrics"][m]) if m in r["metrics"] else "" for m in metrics),
                         "" if r["wall_s"] is None else f"{r['wall_s']:.2f}", r["run_dir"], r["error"] or ""])
    atomic_write_text(directory / RESULTS_CSV, buf.getvalue())


def _check_plan(directory: Path, planned: dict) -> None:
    """Refuse to resume a sweep directory planned from another sweep file (other base, axes or trials).

    The resolved configurations are not compared: a newer cdpr-ti may add fields or change defaults; a resumed
    training goes on with the configuration in its own run directory."""
    try:
        saved = json.loads((directory / PLAN_FILE).read_text())
    except (OSError, ValueError) as e:
        raise ConfigError([("--resume", f"{directory / PLAN_FILE} cannot be read ({e})")]) from None
    if len(saved.get("trials", [])) != len(planned["trials"]):
        raise ConfigError([("--resume", f"{directory} holds a sweep of {len(saved.get('trials', []))} trials, the sweep file "
                                        f"plans {len(planned['trials'])}: run it into another -o folder")])
    for old, new in zip(saved["trials"], planned["trials"]):
        if (old.get("name"), old.get("fields")) != (new["name"], new["fields"]):
            raise ConfigError([("--resume", f"trial {new['name']} of {directory} was planned with other fields than the "
                                            "sweep file gives now: run it into another -o folder")])
    if saved.get("sweep", {}).get("base") != planned["sweep"]["base"] or saved["sweep"].get("trial") != planned["sweep"]["trial"]:
        raise ConfigError([("--resume", f"{directory} was planned from another [base] or [trial] than the sweep file "
                                        "gives now: run it into another -o folder")])


def metric_names(rows: list[dict], wanted: list[str] | None = None) -> list[str]:
    """The metrics to summarize: those asked for, else the main ones present in the rows (in a fixed order)."""
    present = dict.fromkeys(k for r in rows for k in r["metrics"])
    if wanted:
        return [m for m in wanted if m in present]
    return [f"{p}.{m}" for p in ("eval", "train_best", "train") for m in MAIN_METRICS if f"{p}.{m}" in present]


def summarize(rows: list[dict], metrics: list[str]) -> dict:
    """Per setting (the fields other than training.seed): trials, failed, and per metric mean, std (over the
    finished trials), worst and best; per metric the best finished trial with its run directory."""
    settings: dict[str, dict] = {}
    for r in rows:
        setting = {k: v for k, v in r["fields"].items() if k != SEED_FIELD}
        entry = settings.setdefault(json.dumps(setting, sort_keys=True), {"fields": setting, "trials": [], "failed": 0})
        if r["status"] == "done":
            entry["trials"].append(r)
        else:
            entry["failed"] += 1
    out_settings = []
    for entry in settings.values():
        stats = {}
        for m in metrics:
            values = np.array([r["metrics"][m] for r in entry["trials"] if m in r["metrics"]], dtype=float)
            if len(values):
                lower = m.endswith(LOWER_IS_BETTER)
                stats[m] = {"mean": float(values.mean()), "std": float(values.std()), "n": len(values),
                            "worst": float(values.max() if lower else values.min()),
                            "best": float(values.min() if lower else values.max())}
        out_settings.append({"fields": entry["fields"], "trials": len(entry["trials"]), "failed": entry["failed"],
                             "metrics": stats})
    best = {}
    for m in metrics:
        done = [r for r in rows if r["status"] == "done" and m in r["metrics"]]
        if done:
            sign = -1 if m.endswith(LOWER_IS_BETTER) else 1
            r = max(done, key=lambda r: sign * r["metrics"][m])
            best[m] = {"trial": r["trial"], "value": r["metrics"][m], "fields": r["fields"], "run_dir": r["run_dir"]}
    return {"trials": len(rows), "done": sum(r["status"] == "done" for r in rows),
            "failed": sum(r["status"] == "failed" for r in rows), "metrics": metrics, "settings": out_settings, "best": best}


def write_png(rows: list[dict], swept: list[str], metrics: list[str], path: Path) -> Path:
    """Each metric against each swept field (every trial a dot, the mean over the rest a line); with two swept
    fields besides the seed, a heat map of the mean per pair of values."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in rows if r["status"] == "done"]
    shown = metrics[:4]
    fields = [f for f in swept if f != SEED_FIELD] or swept[:1]
    cols = 1 if len(fields) == 2 else max(len(fields), 1)
    fig, axes = plt.subplots(len(shown) or 1, cols, figsize=(4.2 * cols, 3.0 * max(len(shown), 1)), squeeze=False)
    for i, m in enumerate(shown):
        have = [r for r in done if m in r["metrics"]]
        if len(fields) == 2:
            ax = axes[i][0]
            xs = list(dict.fromkeys(_label(r["fields"][fields[1]]) for r in rows))
            ys = list(dict.fromkeys(_label(r["fields"][fields[0]]) for r in rows))
            grid = np.full((len(ys), len(xs)), np.nan)
            for y, ly in enumerate(ys):
                for x, lx in enumerate(xs):
                    vals = [r["metrics"][m] for r in have
                            if _label(r["fields"][fields[0]]) == ly and _label(r["fields"][fields[1]]) == lx]
                    grid[y, x] = np.mean(vals) if vals else np.nan
            image = ax.imshow(grid, aspect="auto", cmap="viridis")
            fig.colorbar(image, ax=ax)
            for (y, x), v in np.ndenumerate(grid):
                if np.isfinite(v):
                    ax.text(x, y, f"{v:.2f}", ha="center", va="center", color="w", fontsize=7)
            ax.set_xticks(range(len(xs)), xs, rotation=30, fontsize=7)
            ax.set_yticks(range(len(ys)), ys, fontsize=7)
            ax.set_xlabel(fields[1])
            ax.set_ylabel(fields[0])
            ax.set_title(f"{m} (mean)", fontsize=9)
            continue
        for j, f in enumerate(fields):
            ax = axes[i][j]
            labels = list(dict.fromkeys(_label(r["fields"].get(f, "")) for r in rows))
            pos = [labels.index(_label(r["fields"].get(f, ""))) for r in have]
            ax.scatter(pos, [r["metrics"][m] for r in have], s=14, alpha=0.7)
            means = [np.mean([r["metrics"][m] for r, p in zip(have, pos) if p == k] or [np.nan]) for k in range(len(labels))]
            ax.plot(range(len(labels)), means, "k-", lw=1)
            ax.set_xticks(range(len(labels)), labels, rotation=30, fontsize=7)
            ax.set_xlabel(f or "trial")
            ax.set_ylabel(m, fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


class SweepLock:
    """An exclusive lock on a sweep directory (released by the kernel when the process dies)."""

    def __init__(self, directory: Path):
        directory.mkdir(parents=True, exist_ok=True)
        self._file = (directory / ".lock").open("w")
        try:
            fcntl.flock(self._file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._file.close()
            raise ConfigError([("-o", f"another sweep is running in {directory}")]) from None

    def release(self) -> None:
        self._file.close()


def _rows_and_payloads(sweep: SweepFile, directory: Path, trials: list[TrialPlan], configs: list[Config],
                       on_event: Callable[[Event], None] | None) -> tuple[list[dict], list[dict]]:
    """A results row per trial (finished ones read back from their run directory) and a worker payload per trial
    still to run (from its checkpoint, or from nothing after its folder is cleared)."""
    rows, payloads = [], []
    for t, c in zip(trials, configs):
        run_dir = directory / TRIALS_DIR / t.name
        row = {"trial": t.name, "index": t.index, "fields": t.fields, "status": "pending", "metrics": {},
               "wall_s": None, "run_dir": str(run_dir.relative_to(directory)), "error": None, "pid": None}
        rows.append(row)
        if (run_dir / TRIAL_RESULT).is_file():
            done = json.loads((run_dir / TRIAL_RESULT).read_text())
            row.update(status="done", metrics=done["metrics"], wall_s=done["wall_s"])
            if on_event:
                on_event(Event("kept", t.name))
            continue
        trains = sweep.trial.run != "evaluate"
        from_checkpoint = trains and sweep.trial.interrupted == "resume" and (run_dir / "checkpoint.pt").is_file()
        if run_dir.exists() and not from_checkpoint:
            shutil.rmtree(run_dir)  # a trial that never checkpointed starts again from nothing
        payloads.append({"name": t.name, "index": t.index, "fields": t.fields, "config": c.model_dump(mode="json"),
                         "run": sweep.trial.run, "agent": str(sweep.trial.agent) if sweep.trial.agent else None,
                         "policy": sweep.trial.policy, "run_dir": str(run_dir), "resume": from_checkpoint})
    return rows, payloads


def run_sweep(sweep: SweepFile, directory: Path, backend, resume: bool = False,
              on_event: Callable[[Event], None] | None = None) -> SweepResult:
    """Run every trial of ``sweep`` that has not finished into ``directory`` on ``backend`` (a backend of
    :mod:`cdpr_ti.apps.sweep_backends`); write the results, the summary and the PNG; return them.

    Without ``resume`` the directory must not hold a sweep yet. With it, finished trials are kept; interrupted
    or failed ones run again, from their checkpoint when ``trial.interrupted`` is 'resume'."""
    directory = Path(directory).resolve()
    trials = plan(sweep)
    base = base_tree(sweep)
    configs = [trial_config(sweep, t, base) for t in trials]
    planned = json.loads(json.dumps({"sweep": sweep.model_dump(mode="json"),
                                     "trials": [{"name": t.name, "fields": t.fields, "config": c.model_dump(mode="json")}
                                                for t, c in zip(trials, configs)]}))
    if (directory / PLAN_FILE).exists() and not resume:
        raise FileExistsError(f"{directory} already holds a sweep: continue it with --resume or choose another -o")
    lock = SweepLock(directory)
    try:
        if (directory / PLAN_FILE).exists():
            _check_plan(directory, planned)
        else:
            atomic_write_text(directory / PLAN_FILE, json.dumps(planned, indent=2))
        rows, payloads = _rows_and_payloads(sweep, directory, trials, configs, on_event)
        by_name = {r["trial"]: r for r in rows}
        _write_results(directory, rows)

        def hear(event: Event, result: dict | None = None) -> None:
            row = by_name[event.trial]
            if event.kind == "start":
                row.update(status="running", error=None, pid=event.pid)
            elif event.kind == "done":
                row.update(status="done", metrics=result["metrics"], wall_s=result["wall_s"], pid=None)
            elif event.kind == "failed":
                row.update(status="failed", error=event.info, pid=None)
            if event.kind != "progress":
                _write_results(directory, rows)
            if on_event:
                on_event(event)

        try:
            backend.run(payloads, hear)
        finally:
            for row in rows:
                if row["status"] == "running":
                    row.update(status="interrupted", pid=None)
            _write_results(directory, rows)
        metrics = metric_names(rows, sweep.report.metrics)
        summary = summarize(rows, metrics)
        written = [directory / RESULTS_JSON, directory / RESULTS_CSV,
                   atomic_write_text(directory / SUMMARY_JSON, json.dumps(summary, indent=2))]
        if metrics and summary["done"]:
            written.append(write_png(rows, [a.field for a in sweep.axes], metrics, directory / SUMMARY_PNG))
        return SweepResult(directory, rows, summary, written)
    finally:
        lock.release()
