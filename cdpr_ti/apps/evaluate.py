"""``cdpr-ti evaluate``: trained agents and model-based baselines drive the same unknown robots (paper Section 4-5).

Every driver (an agent, an agent without compensator, an agent on rotated robots, a baseline at one speed)
drives the same seeded robots in drive mode for Tf/Ts steps. Drivers are gathered in groups (one member
per target); each member gets the drive metrics of :func:`drive_metrics`, each group the same over its
members plus how its trajectories together cover the workspace (:func:`coverage`).
"""

from __future__ import annotations

import io
import json
import math
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from cdpr_ti.agent.policy import Agent
from cdpr_ti.apps.baselines import ModelBasedController
from cdpr_ti.apps.drive_quality import (END_CAUSES, Drives, drive, drive_config, end_causes, evaluation_anchors,
                                        policy_controller, quality)
from cdpr_ti.atomic import atomic_write_bytes
from cdpr_ti.config import Config, to_toml
from cdpr_ti.config.loader import build_config
from cdpr_ti.envs.task import constraint_bounds
from cdpr_ti.sim.geometry import rotate_pose_z, rotation_z

TRAJECTORY_FORMAT = 1
SECTORS = 8  # azimuth sectors of the coverage evenness
MIN_RADIUS = 0.05  # m: points closer than this to Pos0 (in x-y) have no meaningful azimuth


@dataclass
class DriveSet:
    """One driver on all evaluation robots: who drove (group, label, kind), how, and what happened."""

    group: str  # e.g. "agent", "agent, no compensator", "nominal model, 1.0 mm/step"
    label: str  # the member within the group, e.g. the agent's run name or its target
    kind: str  # "agent" | "nominal" | "true"
    target: np.ndarray  # (3,) m, world frame
    compensator: bool
    frame_yaw_deg: float
    speed: float | None  # baselines: cruise rope change per step, m
    drives: Drives
    metrics: dict = field(default_factory=dict)


@dataclass
class Evaluation:
    config: Config
    sets: list[DriveSet]
    groups: dict[str, dict]
    seconds: float


# -- metrics --------------------------------------------------------------------------------------


def in_robot_frame(drives: Drives, frame_yaw_deg: float) -> Drives:
    """The drives with poses expressed in the robot's own frame (turned back by ``frame_yaw_deg`` about z)."""
    if not frame_yaw_deg:
        return drives
    poses = rotate_pose_z(drives.poses, -math.radians(frame_yaw_deg))
    return Drives(poses, drives.tensions, drives.rope_commands, drives.valid, drives.anchors)


def drive_metrics(drives: Drives, target, mechanism, frame_yaw_deg: float = 0.0, pose_bounds=None) -> dict:
    """The drive quality of :func:`quality` plus, for one driver on R robots:

    ends_below_min / ends_above_max / ends_outside_pose / ends_other: the drives that ended early on each
    constraint (:func:`cdpr_ti.apps.drive_quality.end_causes`, in the robot's frame; the pose against
    ``pose_bounds`` (6,), default mechanism.pose_bounds);

    tension_min / tension_max (N) and in_range (fraction of all driven points, 1..T of every robot, with every
    tension in [F_min, F_max]) — over the whole horizon, also after a first violation; orientation ranges
    (alpha/beta/gamma min and max, rad) over the valid points, in the robot's frame; rope_speed (mean over valid
    steps of the largest rope change, m/step, compensator included); heading_deg (world azimuth of the mean
    displacement, deg).
    """
    q = quality(drives, target)
    own = in_robot_frame(drives, frame_yaw_deg)
    steps = drives.valid_steps
    R, T = len(steps), drives.max_steps
    t = drives.tensions[:, 1:]
    in_range = ((t >= mechanism.tension_min) & (t <= mechanism.tension_max)).all(axis=2)
    prefix = np.arange(T + 1)[None, :] <= steps[:, None]  # (R, T + 1): start and valid points
    angles = own.poses[..., 3:][prefix]
    rope_step = np.abs(np.diff(drives.rope_commands, axis=1)).max(axis=2)  # (R, T)
    moving = prefix[:, 1:]
    end = drives.positions[np.arange(R), steps]
    mean_disp = (end - drives.positions[:, 0]).mean(axis=0)
    q.update({
        "tension_min": float(t.min()),
        "tension_max": float(t.max()),
        "in_range": float(in_range.mean()),
        "rope_speed": float(rope_step[moving].mean()) if moving.any() else 0.0,
        "heading_deg": float(np.degrees(np.arctan2(mean_disp[1], mean_disp[0]))) if np.hypot(*mean_disp[:2]) > 1e-9 else 0.0,
    })
    bounds = mechanism.pose_bounds if pose_bounds is None else pose_bounds
    q.update({f"ends_{cause}": count for cause, count in end_causes(own, mechanism, bounds).items()})
    for j, name in enumerate(("alpha", "beta", "gamma")):
        q[f"{name}_min"], q[f"{name}_max"] = float(angles[:, j].min()), float(angles[:, j].max())
    return q


def valid_points(drives: Drives) -> np.ndarray:
    """(M, 3) positions of every start and valid point of every drive, m."""
    prefix = np.arange(drives.max_steps + 1)[None, :] <= drives.valid_steps[:, None]
    return drives.positions[prefix]


def coverage(all_drives: list[Drives], mechanism, cell: float) -> dict:
    """How evenly a group's trajectories together cover the workspace, from their valid points:

    cells: x-y cells of edge ``cell`` inside Pos0 +- Pos_b holding at least one valid point, and cells_fraction
    of all such cells; evenness: normalized Shannon entropy (0: one direction, 1: all 8 azimuth sectors of 45 deg
    around Pos0, centred on +x, equally) of the valid points farther than 5 cm from Pos0 in x-y.
    """
    pts = np.concatenate([valid_points(d) for d in all_drives])
    pose0, bounds = np.asarray(mechanism.initial_pose), np.asarray(mechanism.pose_bounds)
    rel = pts[:, :2] - pose0[:2]
    per_axis = np.maximum(np.ceil(2 * bounds[:2] / cell).astype(int), 1)
    idx = np.floor((rel + bounds[:2]) / cell).astype(int)
    inside = ((idx >= 0) & (idx < per_axis)).all(axis=1)
    cells = len(np.unique(idx[inside], axis=0))
    radius = np.hypot(rel[:, 0], rel[:, 1])
    far = rel[radius > MIN_RADIUS]
    evenness = 0.0
    if len(far):
        width = 2 * np.pi / SECTORS  # sectors centred on +x, +x+45 deg, ... so the axes do not fall on an edge
        sector = np.floor((np.arctan2(far[:, 1], far[:, 0]) + 0.5 * width) / width).astype(int) % SECTORS
        p = np.bincount(sector, minlength=SECTORS) / len(far)
        p = p[p > 0]
        evenness = float(abs((p * np.log(p)).sum()) / np.log(SECTORS))
    return {"cells": int(cells), "cells_fraction": cells / int(per_axis.prod()), "evenness": evenness}


def group_metrics(sets: list[DriveSet], mechanism, cell: float) -> dict:
    """Metrics of a group: valid points, short drives and in_range pooled over its members; directionality and
    progress averaged; tension and orientation extremes; coverage of all members together (in the robots' frame)."""
    planned = sum(len(s.drives.valid_steps) * s.drives.max_steps for s in sets)
    out = {
        "members": len(sets),
        "valid_fraction": sum(int(s.drives.valid_steps.sum()) for s in sets) / planned,
        "short_drives": sum(s.metrics["short_drives"] for s in sets),
        "directionality": float(np.mean([s.metrics["directionality"] for s in sets])),
        "progress": float(np.mean([s.metrics["progress"] for s in sets])),
        "in_range": float(np.mean([s.metrics["in_range"] for s in sets])),
        "rope_speed": float(np.mean([s.metrics["rope_speed"] for s in sets])),
        "tension_min": min(s.metrics["tension_min"] for s in sets),
        "tension_max": max(s.metrics["tension_max"] for s in sets),
        **{f"ends_{cause}": sum(s.metrics[f"ends_{cause}"] for s in sets) for cause in END_CAUSES},
    }
    for name in ("alpha", "beta", "gamma"):
        out[f"{name}_min"] = min(s.metrics[f"{name}_min"] for s in sets)
        out[f"{name}_max"] = max(s.metrics[f"{name}_max"] for s in sets)
    out.update(coverage([in_robot_frame(s.drives, s.frame_yaw_deg) for s in sets], mechanism, cell))
    return out


# -- driving --------------------------------------------------------------------------------------


DRIVING_SECTIONS = ("mechanism", "randomization", "simulation", "compensator", "evaluation")  # from the evaluation


def agent_config(evaluation_cfg: Config, agent: Agent) -> Config:
    """The agent's own environment (observation layout, target, action bound) on the evaluation's robots."""
    ev, own = evaluation_cfg.mechanism, agent.config.mechanism
    if (ev.num_cables, ev.dof) != (own.num_cables, own.dof):
        raise ValueError(
            f"mechanism: the agent was trained on a {own.num_cables}-rope {own.dof} robot, the evaluation robots have "
            f"{ev.num_cables} ropes ({ev.dof}); evaluate it with its own configuration (no --preset/--config)"
        )
    return agent.config.model_copy(update={s: getattr(evaluation_cfg, s) for s in DRIVING_SECTIONS})


def compensator_changes(evaluation_cfg: Config, agent: Agent) -> list[str]:
    """'field: trained X, driven Y' for every compensator field the evaluation sets otherwise than the agent's
    training did (the compensator is in the loop the agent learned: another gain changes the dynamics it drives)."""
    own, driven = agent.config.compensator.model_dump(), evaluation_cfg.compensator.model_dump()
    return [f"compensator.{key}: trained {own[key]!r}, driven {driven[key]!r}" for key in own if own[key] != driven[key]]


def evaluate(
    cfg: Config,
    agents: list[tuple[str, Agent]],
    on_progress: Callable[[int, int, str], None] | None = None,
) -> Evaluation:
    """Drive ``cfg.evaluation.robots`` seeded unknown robots with every agent (and the configured variants and
    baselines). ``agents``: (label, agent) pairs; with none, the baselines drive toward ``environment.target``."""
    ev = cfg.evaluation
    if not agents and not ev.baselines:
        raise ValueError("nothing to drive: give run directories of trained agents or keep the baselines on")
    start = time.perf_counter()
    anchors = evaluation_anchors(cfg, ev.robots, ev.seed)
    jobs: list[tuple[dict, Callable[[], Drives]]] = []
    targets: list[tuple[str, np.ndarray]] = []
    for label, agent in agents:
        acfg = agent_config(cfg, agent)
        target = np.asarray(acfg.environment.target, dtype=float)
        targets.append((label, target))
        variants = [("agent", ev.compensator)]
        if ev.compare_compensator:
            variants.append(("agent, no compensator" if ev.compensator else "agent, compensator", not ev.compensator))
        for group, comp in variants:
            jobs.append((dict(group=group, label=label, kind="agent", target=target, compensator=comp, frame_yaw_deg=0.0,
                              speed=None),
                         lambda a=agent, c=drive_config(acfg, comp): drive(c, policy_controller(a.act), anchors)))
        if ev.rotate_deg:
            yaw = math.radians(ev.rotate_deg)
            turned = anchors @ rotation_z(yaw).T
            jobs.append((dict(group=f"agent, robots rotated {ev.rotate_deg:g} deg", label=label, kind="agent",
                              target=target @ rotation_z(yaw).T, compensator=ev.compensator, frame_yaw_deg=ev.rotate_deg,
                              speed=None),
                         lambda a=agent, c=drive_config(acfg, ev.compensator), w=turned, y=yaw:
                         drive(c, policy_controller(a.act), w, frame_yaw=y)))
            if ev.rotate_without_transform:
                jobs.append((dict(group=f"agent, robots rotated {ev.rotate_deg:g} deg, no transform", label=label,
                                  kind="agent", target=target, compensator=ev.compensator, frame_yaw_deg=0.0, speed=None),
                             lambda a=agent, c=drive_config(acfg, ev.compensator), w=turned:
                             drive(c, policy_controller(a.act), w)))
    if ev.baselines:
        dcfg = drive_config(cfg, ev.compensator)
        nominal = np.asarray(cfg.mechanism.anchors, dtype=float)[None]
        for speed in ev.baseline_speeds:
            for kind, believed in (("nominal", nominal), ("true", anchors)):
                for label, target in targets or [("target", np.asarray(cfg.environment.target, dtype=float))]:
                    jobs.append((dict(group=f"{kind} model, {speed * 1e3:g} mm/step", label=label, kind=kind, target=target,
                                      compensator=ev.compensator, frame_yaw_deg=0.0, speed=speed),
                                 lambda b=believed, g=target, s=speed: drive(dcfg, ModelBasedController(dcfg, b, g, s), anchors)))
    sets: list[DriveSet] = []
    for k, (meta, run) in enumerate(jobs):
        if on_progress:
            on_progress(k, len(jobs), f"{meta['group']}: {meta['label']}")
        drives = run()
        s = DriveSet(drives=drives, **meta)
        s.metrics = drive_metrics(drives, s.target, cfg.mechanism, s.frame_yaw_deg, constraint_bounds(cfg))
        sets.append(s)
    if cfg.identification.evaluate_planner and agents:
        from cdpr_ti.apps.identify import planner_baselines

        if on_progress:
            on_progress(len(jobs), len(jobs) + 1, "planner: identify from the agents' drives, then drive")
        own = [(s.label, s.target, s.drives) for s in sets if s.group == "agent"]
        for group, label, kind, target, drives in planner_baselines(cfg, anchors, own):
            s = DriveSet(group=group, label=label, kind=kind, target=target, compensator=True, frame_yaw_deg=0.0,
                         speed=cfg.identification.planner.speed, drives=drives)
            s.metrics = drive_metrics(drives, target, cfg.mechanism, pose_bounds=constraint_bounds(cfg))
            sets.append(s)
    if on_progress:
        on_progress(len(jobs), len(jobs), "done")
    groups: dict[str, dict] = {}
    for name in dict.fromkeys(s.group for s in sets):
        groups[name] = group_metrics([s for s in sets if s.group == name], cfg.mechanism, ev.coverage_cell)
    return Evaluation(cfg, sets, groups, time.perf_counter() - start)


# -- files ----------------------------------------------------------------------------------------


def _meta(s: DriveSet) -> dict:
    return {"group": s.group, "label": s.label, "kind": s.kind, "target": s.target.tolist(), "compensator": s.compensator,
            "frame_yaw_deg": s.frame_yaw_deg, "speed": s.speed}


def summary(evaluation: Evaluation) -> dict:
    """Everything the tables show, as plain JSON-able data."""
    ev = evaluation.config.evaluation
    return {
        "robots": ev.robots,
        "seed": ev.seed,
        "steps": evaluation.config.environment.max_steps,
        "seconds": evaluation.seconds,
        "sets": [{**_meta(s), "metrics": s.metrics} for s in evaluation.sets],
        "groups": evaluation.groups,
    }


def save_json(evaluation: Evaluation, path: str | Path) -> Path:
    return atomic_write_bytes(Path(path), json.dumps(summary(evaluation), indent=2).encode())


def save_trajectories(evaluation: Evaluation, path: str | Path) -> Path:
    """Raw drives as one compressed ``.npz``: per driver k, ``k/poses`` (R, T+1, 6) m/rad, ``k/tensions`` (R, T+1, n) N,
    ``k/rope_commands`` (R, T+1, n) m, ``k/valid`` (R, T+1) bool, ``k/anchors`` (R, n, 3) m (float32 except anchors
    and flags); ``index`` (JSON: one entry per driver: group, label, kind, target, compensator, frame_yaw_deg,
    speed) and ``config`` (the resolved TOML). Read it with :func:`load_trajectories`."""
    arrays: dict[str, np.ndarray] = {
        "format": np.array(TRAJECTORY_FORMAT),
        "index": np.array(json.dumps([_meta(s) for s in evaluation.sets])),
        "config": np.array(to_toml(evaluation.config)),
    }
    for k, s in enumerate(evaluation.sets):
        d = s.drives
        arrays.update({f"{k}/poses": d.poses.astype(np.float32), f"{k}/tensions": d.tensions.astype(np.float32),
                       f"{k}/rope_commands": d.rope_commands.astype(np.float32), f"{k}/valid": d.valid,
                       f"{k}/anchors": d.anchors})
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return atomic_write_bytes(Path(path), buf.getvalue())


def load_trajectories(path: str | Path) -> tuple[Config, list[tuple[dict, Drives]]]:
    """The configuration and the (metadata, drives) pairs written by :func:`save_trajectories`."""
    with np.load(path) as z:
        if int(z["format"]) != TRAJECTORY_FORMAT:
            raise ValueError(f"{path}: trajectory format {int(z['format'])}, this version reads {TRAJECTORY_FORMAT}")
        cfg = build_config(tomllib.loads(str(z["config"])))
        out = []
        for k, meta in enumerate(json.loads(str(z["index"]))):
            drives = Drives(*(np.asarray(z[f"{k}/{name}"], dtype=bool if name == "valid" else float)
                              for name in ("poses", "tensions", "rope_commands", "valid", "anchors")))
            out.append((meta, drives))
    return cfg, out
