"""The robustness grid: the same evaluation robots driven under every combination of rope-law reading, rope damping,
rope stiffness, sensor noise and observation delay.

Each driver (an agent, a model-based baseline) drives all cells in one simulation: the evaluation robots are tiled
once per cell, each copy with its cell's per-robot physics (:class:`cdpr_ti.sim.model.RobotPhysics`) and sensors
(:mod:`cdpr_ti.envs.sensors`). Drives run in drive mode with the compensator, as ``cdpr-ti evaluate`` does; the
compensator, like the agent, sees the delayed, noisy tensions. A cell's row: valid fraction of the planned points,
drives under 150 of 200 valid points, directionality, progress toward the target (m) and the largest |alpha|,
|beta| (rad) over valid points.
"""

from __future__ import annotations

import itertools
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from cdpr_ti.apps.baselines import ModelBasedController
from cdpr_ti.apps.planner import PlannedController
from cdpr_ti.apps.drive_quality import (SHORT_DRIVE_SHARE, Controller, count_end_causes, drive_config,
                                        evaluation_anchors, policy_controller)
from cdpr_ti.atomic import atomic_write_text
from cdpr_ti.config import Config
from cdpr_ti.envs.observation import configured_rope_model
from cdpr_ti.envs.sensors import SensorSettings
from cdpr_ti.envs.task import DriveTask
from cdpr_ti.sim.model import RobotPhysics

READINGS = ("geometric", "elongation")  # rope damping on dL/dt / on the total elongation rate (winch speed included)
SENSOR_LEVELS = {
    "none": {},
    "noisy": {"pose_noise_mm": 1.0, "pose_noise_deg": 0.1, "tension_noise": 0.5},
}
CELL_KEYS = ("reading", "damping", "stiffness", "sensors", "delay")
TOLD_ROPE_MODELS = ("cell", "configured")  # what an agent observing the rope model is told in a cell


@dataclass(frozen=True)
class GridAxes:
    """The values of each axis of the grid (the issue's grid by default: 2 x 3 x 3 x 2 x 3 = 108 cells).

    readings: rope-law readings ('geometric': damping on dL/dt; 'elongation': on the total elongation rate);
    damping: c, N s/m; stiffness: k, N/m; sensors: names in SENSOR_LEVELS; delays: age of the pose and tension
    measurements, control steps.
    """

    readings: tuple[str, ...] = READINGS
    damping: tuple[float, ...] = (100.0, 300.0, 1000.0)
    stiffness: tuple[float, ...] = (5.0e3, 1.0e4, 2.0e4)
    sensors: tuple[str, ...] = ("none", "noisy")
    delays: tuple[int, ...] = (0, 1, 2)

    def problems(self) -> list[tuple[str, str]]:
        """(axis, message) for every bad value (empty when the axes are usable)."""
        out = []
        for name, values in asdict(self).items():
            if not values:
                out.append((name, "needs at least one value"))
        out += [("readings", f"{r!r} is not one of {', '.join(READINGS)}") for r in self.readings if r not in READINGS]
        out += [("sensors", f"{s!r} is not one of {', '.join(SENSOR_LEVELS)}") for s in self.sensors if s not in SENSOR_LEVELS]
        out += [("damping", f"{c:g} N s/m must be >= 0") for c in self.damping if c < 0]
        out += [("stiffness", f"{k:g} N/m must be > 0") for k in self.stiffness if k <= 0]
        out += [("delays", f"{d} must be 0..8 control steps") for d in self.delays if not 0 <= d <= 8]
        return out

    def cells(self) -> list[dict]:
        """Every combination, as dicts with CELL_KEYS."""
        return [dict(zip(CELL_KEYS, values)) for values in
                itertools.product(self.readings, self.damping, self.stiffness, self.sensors, self.delays)]


CORNER_AXES = GridAxes(damping=(100.0, 1000.0), stiffness=(1.0e4, 2.0e4), sensors=("none",), delays=(0, 2))
"""The grid's 16 corner cells without sensor noise: both readings x the extreme dampings, stiffnesses and delays."""


def cell_robots(cells: list[dict], robots: int) -> tuple[RobotPhysics, SensorSettings]:
    """Per-robot physics and sensors for ``robots`` robots per cell, cell-major (robot j of cell i at i * robots + j);
    platform mass nominal."""
    rep = lambda values: np.repeat(np.asarray(values), robots)  # noqa: E731
    physics = RobotPhysics(rep([float(c["stiffness"]) for c in cells]), rep([float(c["damping"]) for c in cells]),
                           np.ones(len(cells) * robots), rep([c["reading"] == "elongation" for c in cells]))
    sensors = SensorSettings.concatenate([
        SensorSettings.uniform(robots, **SENSOR_LEVELS[c["sensors"]], pose_delay=c["delay"], tension_delay=c["delay"])
        for c in cells])
    return physics, sensors


def displacement_metrics(start: np.ndarray, end: np.ndarray, target) -> tuple[float, float]:
    """(directionality, progress m): mean cosine between each displacement start -> end (R, 3) and the direction to
    the target, and the mean displacement along that direction (as :func:`cdpr_ti.apps.drive_quality.quality`)."""
    direction = np.asarray(target, dtype=float) - start
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    disp = end - start
    length = np.linalg.norm(disp, axis=1)
    cos = np.where(length > 1e-9, (disp * direction).sum(1) / np.maximum(length, 1e-12), 0.0)
    return float(cos.mean()), float((disp * direction).sum(1).mean())


def drive_cells(cfg: Config, controller: Controller, anchors: np.ndarray, cells: list[dict],
                on_step: Callable[[int, int], None] | None = None, told_rope_model: str = "cell") -> list[dict]:
    """Drive the robots ``anchors`` (R, n, 3) in every cell with ``controller`` (for R * len(cells) robots,
    cell-major) in one simulation of ``cfg`` (a drive configuration); one metrics dict per cell, with
    ``ends_<cause>`` for each of :data:`cdpr_ti.apps.drive_quality.END_CAUSES`: the drives that ended early on that
    constraint at their first violating point (:func:`cdpr_ti.apps.drive_quality.count_end_causes`).
    ``told_rope_model``: what an agent observing ``environment.observation.rope_model`` is told, its cell's rope
    model ('cell', an identified rig) or ``cfg``'s in every cell ('configured', a rig nobody identified)."""
    if told_rope_model not in TOLD_ROPE_MODELS:
        raise ValueError(f"told_rope_model: {told_rope_model!r} is not one of {', '.join(TOLD_ROPE_MODELS)}")
    R, C = len(anchors), len(cells)
    physics, sensors = cell_robots(cells, R)
    told = configured_rope_model(cfg, R * C) if told_rope_model == "configured" else None
    task = DriveTask(cfg, R * C, anchors=np.tile(np.asarray(anchors, dtype=float), (C, 1, 1)), physics=physics,
                     sensors=sensors, told_rope_model=told)
    task.reset()
    T = task.max_steps
    start = task.pose()[:, :3].copy()
    end = start.copy()
    tilt = np.abs(task.pose()[:, 3:5]).max(axis=1)
    valid_steps = np.zeros(R * C, dtype=np.int64)
    running = np.ones(R * C, dtype=bool)  # no violation yet
    first_tension = np.zeros((R * C, cfg.mechanism.num_cables))  # N, and the pose, at each drive's first violation
    first_pose = np.zeros((R * C, 6))
    for t in range(T):
        _, _, _, info = task.step(controller(task, t))
        first = running & ~info["valid"]
        first_tension[first], first_pose[first] = info["tension"][first], info["pose"][first]
        running &= info["valid"]
        valid_steps += running
        end[running] = info["pose"][running, :3]
        tilt[running] = np.maximum(tilt[running], np.abs(info["pose"][running, 3:5]).max(axis=1))
        if on_step:
            on_step(t + 1, T)
    rows = []
    target = cfg.environment.target
    for i, cell in enumerate(cells):
        sl = slice(i * R, (i + 1) * R)
        early = ~running[sl]
        causes = count_end_causes(task.cfg.mechanism, task.bounds, first_tension[sl][early], first_pose[sl][early])
        directionality, progress = displacement_metrics(start[sl], end[sl], target)
        rows.append({**cell, "valid_fraction": float(valid_steps[sl].sum() / (R * T)),
                     "short_drives": int((valid_steps[sl] < SHORT_DRIVE_SHARE * T).sum()),
                     "directionality": directionality, "progress": progress, "max_tilt": float(tilt[sl].max()),
                     **{f"ends_{cause}": count for cause, count in causes.items()}})
    return rows


def tiled(controller: PlannedController, copies: int) -> PlannedController:
    """A planned controller of R robots (actions (R, T, n)) repeated for ``copies`` cells of R robots each; a plan
    shared by all robots ((1, T, n), e.g. under the nominal anchors) stays shared."""
    if len(controller.actions) > 1:
        controller.actions = np.tile(controller.actions, (copies, 1, 1))
    return controller


@dataclass
class Driver:
    """One row group of the grid: a label, its drive configuration and a controller factory (cells -> Controller)."""

    label: str
    kind: str  # 'agent' or 'nominal' / 'true' (the baselines' belief)
    cfg: Config
    controller: Callable[[int], Controller]  # number of cells -> controller for all robots
    speed: float | None = None


@dataclass
class Grid:
    config: Config
    axes: GridAxes
    rows: list[dict] = field(default_factory=list)  # one per driver and cell: label, kind, speed + cell + metrics
    wall_s: float = 0.0
    told_rope_model: str = "cell"


def grid_drivers(cfg: Config, agents: list[tuple[str, object]], anchors: np.ndarray, baselines: bool = True) -> list[Driver]:
    """The agents (label, :class:`cdpr_ti.agent.Agent`) with the compensator, and (if ``baselines``) the model-based
    baselines under nominal and true anchors at every ``evaluation.baseline_speeds``, toward each agent's target."""
    from cdpr_ti.apps.evaluate import agent_config

    drivers, targets = [], []
    for label, agent in agents:
        acfg = drive_config(agent_config(cfg, agent), True)
        targets.append((label, acfg.environment.target))
        drivers.append(Driver(label, "agent", acfg, lambda cells, a=agent: policy_controller(a.act)))
    if baselines:
        dcfg = drive_config(cfg, True)
        nominal = np.asarray(cfg.mechanism.anchors, dtype=float)[None]
        for speed in cfg.evaluation.baseline_speeds:
            for kind, believed in (("nominal", nominal), ("true", anchors)):
                for label, target in targets or [("target", cfg.environment.target)]:
                    name = f"{kind} model {speed * 1e3:g} mm/step" + (f" -> {label}" if targets else "")
                    tcfg = dcfg.model_copy(update={"environment": dcfg.environment.model_copy(update={"target": list(target)})})
                    drivers.append(Driver(name, kind, tcfg, lambda cells, c=tcfg, b=believed, g=target, s=speed:
                                          tiled(ModelBasedController(c, b, g, s), cells), speed))
    return drivers


def robustness_grid(cfg: Config, agents: list[tuple[str, object]], axes: GridAxes = GridAxes(), baselines: bool = True,
                    on_progress: Callable[[str, int, int, int, int], None] | None = None,
                    told_rope_model: str = "cell") -> Grid:
    """Every driver on ``evaluation.robots`` robots of ``evaluation.seed`` in every cell of ``axes``; agents that
    observe the rope model are told ``told_rope_model`` (see :func:`drive_cells`).

    ``on_progress(label, driver, drivers, step, steps)``. Raises ValueError naming a bad axis."""
    bad = axes.problems()
    if bad:
        raise ValueError("; ".join(f"{axis}: {msg}" for axis, msg in bad))
    start = time.perf_counter()
    anchors = evaluation_anchors(cfg, cfg.evaluation.robots, cfg.evaluation.seed)
    cells = axes.cells()
    drivers = grid_drivers(cfg, agents, anchors, baselines)
    grid = Grid(cfg, axes, told_rope_model=told_rope_model)
    for j, d in enumerate(drivers):
        step_cb = (lambda t, T, j=j, d=d: on_progress(d.label, j, len(drivers), t, T)) if on_progress else None
        for row in drive_cells(d.cfg, d.controller(len(cells)), anchors, cells, step_cb, told_rope_model):
            grid.rows.append({"driver": d.label, "kind": d.kind, "speed": d.speed, **row})
    grid.wall_s = time.perf_counter() - start
    return grid


def meets(row: dict, valid: float = 0.95, progress: float = 0.4) -> bool:
    """The issue's bar for a grid cell: at least ``valid`` of the points valid and ``progress`` m of progress."""
    return row["valid_fraction"] >= valid and row["progress"] >= progress


def corner_cells(cfg: Config, act: Callable[[np.ndarray], np.ndarray], robots: int, seed: int) -> dict:
    """``act`` (observations (N, obs_dim) -> actions (N, n)) in the 16 cells of :data:`CORNER_AXES` on ``robots``
    robots of ``seed``, driven as the grid drives them: the cells meeting the grid bar (``corner_cells_met``) and
    the valid fraction averaged over the cells (``corner_mean_valid``)."""
    dcfg = drive_config(cfg)
    rows = drive_cells(dcfg, policy_controller(act), evaluation_anchors(dcfg, robots, seed), CORNER_AXES.cells())
    return {"corner_cells_met": sum(meets(r) for r in rows), "corner_mean_valid": float(np.mean([r["valid_fraction"] for r in rows]))}


def summary(grid: Grid) -> dict:
    """JSON-ready: axes, robots, wall time, the rows and per driver its worst cell and the cells meeting the bar."""
    per_driver = {}
    for label in dict.fromkeys(r["driver"] for r in grid.rows):
        rows = [r for r in grid.rows if r["driver"] == label]
        worst = min(rows, key=lambda r: (r["valid_fraction"], r["progress"]))
        per_driver[label] = {"cells": len(rows), "cells_meeting_bar": sum(meets(r) for r in rows),
                             "worst_valid_fraction": worst["valid_fraction"], "worst_cell": {k: worst[k] for k in CELL_KEYS},
                             "min_progress": min(r["progress"] for r in rows)}
    return {"robots": grid.config.evaluation.robots, "seed": grid.config.evaluation.seed, "axes": asdict(grid.axes),
            "bar": {"valid_fraction": 0.95, "progress_m": 0.4}, "told_rope_model": grid.told_rope_model,
            "wall_s": grid.wall_s, "drivers": per_driver,
            "rows": grid.rows}


def save_json(grid: Grid, path: str | Path) -> Path:
    return atomic_write_text(path, json.dumps(summary(grid), indent=1))
