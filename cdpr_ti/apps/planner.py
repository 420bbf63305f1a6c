"""Model-based control under a believed geometry: rope commands along a planned pose path, batched over robots.

:func:`rope_commands` turns planned platform poses into rope commands: at each pose the rope lengths and a
tension distribution (:func:`cdpr_ti.sim.geometry.tension_distribution`) from the believed anchors, and the
unstretched length ``L - (f - c dL/dt) / k`` that produces those tensions; a lengthening rope, which carries at
least ``c dL/dt``, gets its lower tension bound raised by that much (damping on the geometric rate).

:func:`plan_to_goals` plans the path: a straight line in pose space from Pos0 to a goal pose, traversed with a
speed profile that slows where the feasible tension range narrows — at each of a few path points it finds the
fastest of a ladder of speeds at which a distribution still exists with the damping tension the speed needs
(and with every rope above the compensator's set point where that is possible) — and ends, at rest, before the
first point where no distribution exists at all. :class:`PlannedController` plays the result as actions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpr_ti.config import Config, make_config
from cdpr_ti.envs.task import DriveTask, action_for_step, compensator_active
from cdpr_ti.sim.geometry import rope_lengths, tension_distribution

PATH_POINTS = 21  # points on a path where the speed limit is found (interpolated between)
SPEED_LADDER = 4  # speeds tried per point, geometric from planner.speed down to min_speed_fraction of it
PROFILE_POINTS = 400  # points of the speed profile along a path
SOLVE_EVERY = 8  # control steps between the planner's tension-distribution solves (interpolated between)


def compensator_floor(cfg: Config) -> float:
    """Lowest planned tension that keeps the compensator idle (its set point + margin), or the plain floor, N."""
    mech = cfg.mechanism
    floor = mech.tension_min + mech.pretension_margin
    return max(floor, cfg.compensator.set_point + mech.pretension_margin) if compensator_active(cfg) else floor


def rope_commands(cfg: Config, believed: np.ndarray, poses: np.ndarray, floor: np.ndarray, every: int = 4) -> np.ndarray:
    """Per-step rope commands (R, T, n), m reeled in, that drive planned ``poses`` (R, T+1, 6) under ``believed``
    anchors (R, n, 3) (or (1, n, 3) shared), with lower tension bounds ``floor`` (R, T+1) N per step.

    The distribution is solved every ``every`` steps and interpolated; from the first solve point without a
    distribution the commands hold (the robot stops).
    """
    mech, Ts = cfg.mechanism, cfg.environment.control_period
    R, T1 = poses.shape[:2]
    T, n, k, c = T1 - 1, mech.num_cables, mech.rope_stiffness, mech.rope_damping
    believed = np.broadcast_to(np.asarray(believed, dtype=float), (R, n, 3))
    geometric = cfg.simulation.damping_rate == "geometric"
    L = rope_lengths(mech, np.repeat(believed, T1, 0), poses.reshape(-1, 6)).reshape(R, T1, n)
    rate = np.gradient(L, Ts, axis=1) if T1 > 1 else np.zeros_like(L)  # dL/dt along the plan, m/s
    rate[:, 0] = 0.0  # the robot starts at rest
    solve_at = np.unique(np.r_[np.arange(0, T1, every), T])
    lower = np.repeat(floor[:, solve_at, None], n, axis=2)
    if geometric:
        lower = lower + c * np.maximum(rate[:, solve_at], 0.0)
    dist = tension_distribution(mech, np.repeat(believed, len(solve_at), 0), poses[:, solve_at].reshape(-1, 6),
                                lower=lower.reshape(-1, n))
    feasible = dist.feasible.reshape(R, len(solve_at))
    knots = np.nan_to_num(dist.tension).reshape(R, len(solve_at), n)
    steps = np.arange(T1)
    f = np.stack([np.stack([np.interp(steps, solve_at, knots[r, :, i]) for i in range(n)], -1) for r in range(R)])
    rest = L - (f - (c * rate if geometric else 0.0)) / k
    stop = np.where(feasible.all(axis=1), T1, solve_at[np.argmin(feasible, axis=1)])
    for r in range(R):
        if stop[r] <= T:
            hold = max(stop[r] - every, 0)
            rest[r, hold:] = rest[r, hold]
    return rest[:, :-1] - rest[:, 1:]  # reeling in shortens the unstretched length


@dataclass
class Plan:
    """Planned drives of R robots: poses (R, T+1, 6) m/rad, rope commands (R, T, n) m, reach (R,) fraction of the
    path to the goal that the believed model allows, goals (R, 6)."""

    poses: np.ndarray
    commands: np.ndarray
    reach: np.ndarray
    goals: np.ndarray


def _path_poses(pose0: np.ndarray, goals: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """(R, M, 6) poses at fractions frac (R, M) of the straight lines Pos0 -> goals (R, 6)."""
    return pose0[None, None] + frac[..., None] * (goals - pose0)[:, None]


def goal_poses(cfg: Config, goals: np.ndarray) -> np.ndarray:
    """(R, 6) goal poses from poses (R, 6) or positions (R, 3) (then with the orientation of Pos0)."""
    goals = np.asarray(goals, dtype=float)
    if goals.shape[-1] == 6:
        return goals
    angles = np.broadcast_to(np.asarray(cfg.mechanism.initial_pose, dtype=float)[3:], goals.shape[:-1] + (3,))
    return np.concatenate([goals, angles], axis=-1)


def speed_limits(cfg: Config, believed: np.ndarray, goals: np.ndarray, grid: np.ndarray, arc: np.ndarray):
    """Per path point (R, P): the fastest ladder speed (m of rope per step; 0: no distribution even at a crawl) at
    which a distribution exists, and the lower tension bound it was found with (N)."""
    mech, plan, Ts = cfg.mechanism, cfg.identification.planner, cfg.environment.control_period
    R, P = arc.shape
    n, c = mech.num_cables, mech.rope_damping
    poses = _path_poses(np.asarray(mech.initial_pose, float), goals, np.broadcast_to(grid, (R, P)))
    L = rope_lengths(mech, np.repeat(believed, P, 0), poses.reshape(-1, 6)).reshape(R, P, n)
    dlen = np.gradient(L, axis=1) / np.maximum(np.gradient(arc, axis=1), 1e-12)[..., None]  # dL_i / d arc
    speeds = plan.speed * np.geomspace(1.0, plan.min_speed_fraction, SPEED_LADDER)
    base, comp = mech.tension_min + mech.pretension_margin, compensator_floor(cfg)
    # Last rungs: the compensator's floor given up, then a crawl (a quarter of the slowest speed).
    ladder = [(v, comp) for v in speeds] + ([(speeds[-1], base)] if comp > base else []) + [(speeds[-1] / 4, base)]
    limit, floor = np.zeros((R, P)), np.full((R, P), base)
    todo = np.ones((R, P), dtype=bool)
    for v, low in ladder:
        if not todo.any():
            break
        lower = low + (c * np.maximum(dlen, 0.0) * v / Ts if cfg.simulation.damping_rate == "geometric" else 0.0)
        lower = np.broadcast_to(lower, (R, P, n))
        dist = tension_distribution(mech, np.repeat(believed, P, 0)[todo.ravel()], poses[todo], lower=lower[todo])
        ok = np.zeros((R, P), dtype=bool)
        ok[todo] = dist.feasible
        limit[ok], floor[ok] = v, low
        todo &= ~ok
    return limit, floor


def velocity_profile(arc: np.ndarray, limit: np.ndarray, accel: float) -> np.ndarray:
    """(P,) speeds at arc positions (P,) under per-point limits (P,) and an acceleration limit, from rest to rest."""
    v = np.minimum(limit, np.inf)
    v[0] = 0.0
    for j in range(1, len(arc)):
        v[j] = min(v[j], np.sqrt(v[j - 1] ** 2 + 2 * accel * (arc[j] - arc[j - 1])))
    v[-1] = 0.0
    for j in range(len(arc) - 2, -1, -1):
        v[j] = min(v[j], np.sqrt(v[j + 1] ** 2 + 2 * accel * (arc[j + 1] - arc[j])))
    return v


def plan_to_goals(cfg: Config, believed: np.ndarray, goals: np.ndarray, steps: int | None = None) -> Plan:
    """Plan R robots from Pos0 to goal poses (R, 6) (or positions (R, 3), orientation of Pos0) under believed
    anchors (R, n, 3) or (1, n, 3); ``steps`` control steps (default environment.max_steps). The planned tensions
    keep planner.tension_margin more from both limits than mechanism.pretension_margin."""
    plan = cfg.identification.planner
    if plan.tension_margin:
        cfg = make_config(cfg, overrides={"mechanism.pretension_margin": cfg.mechanism.pretension_margin + plan.tension_margin})
    mech, Ts = cfg.mechanism, cfg.environment.control_period
    pose0 = np.asarray(mech.initial_pose, dtype=float)
    goals = goal_poses(cfg, goals)
    R = len(goals)
    n = mech.num_cables
    believed = np.broadcast_to(np.asarray(believed, dtype=float), (R, n, 3))
    T = cfg.environment.max_steps if steps is None else steps
    grid = np.linspace(0.0, 1.0, PATH_POINTS)
    L = rope_lengths(mech, np.repeat(believed, PATH_POINTS, 0),
                     _path_poses(pose0, goals, np.broadcast_to(grid, (R, PATH_POINTS))).reshape(-1, 6))
    L = L.reshape(R, PATH_POINTS, n)
    arc = np.concatenate([np.zeros((R, 1)), np.cumsum(np.abs(np.diff(L, axis=1)).max(axis=2), axis=1)], axis=1)
    limit, floor_at = speed_limits(cfg, believed, goals, grid, arc)
    accel = plan.speed / max(plan.ramp_time / Ts, 1e-9)  # m per step^2
    frac = np.zeros((R, T + 1))
    floor = np.zeros((R, T + 1))
    reach = np.zeros(R)
    for r in range(R):
        blocked = np.flatnonzero(limit[r] <= 0)
        end = PATH_POINTS - 1 if len(blocked) == 0 else blocked[0] - 1  # last point with a distribution
        if end <= 0:
            floor[r] = floor_at[r, 0]
            continue
        reach[r] = grid[end]
        fine = np.linspace(0.0, grid[end], PROFILE_POINTS)  # the profile on a fine grid: smooth in time
        fine_arc = np.interp(fine, grid, arc[r])
        v = velocity_profile(fine_arc, np.interp(fine, grid[: end + 1], limit[r, : end + 1]), accel)
        times = np.r_[0.0, np.cumsum(2 * np.diff(fine_arc) / np.maximum(v[1:] + v[:-1], 1e-12))]
        frac[r] = np.interp(np.arange(T + 1), times, fine)
        floor[r] = np.interp(frac[r], grid[: end + 1], floor_at[r, : end + 1])
    poses = _path_poses(pose0, goals, frac)
    # The plan's floor rises from the pretension's at Pos0 over the ramp (the robot starts pretensioned there).
    ramp = np.minimum(np.arange(T + 1) * Ts / plan.ramp_time, 1.0)
    base = mech.tension_min + mech.pretension_margin
    floor = base + (floor - base) * ramp[None]
    return Plan(poses, rope_commands(cfg, believed, poses, floor, SOLVE_EVERY), reach, goals)


class PlannedController:
    """Plays precomputed rope commands (R, T, n) m as normalized rope steps (the compensator, if on, adds to them),
    each turned into the action the task's environment.action_meaning asks for (:func:`action_for_step`)."""

    def __init__(self, cfg: Config, commands: np.ndarray):
        # The tension and damping terms can add a little to the speed; a step beyond the action bound is clipped.
        self.actions = np.clip(commands / cfg.environment.action_bound, -1.0, 1.0)

    def __call__(self, task: DriveTask, step: int) -> np.ndarray:
        planned = np.broadcast_to(self.actions[:, step], (task.num_envs, self.actions.shape[2]))
        return action_for_step(task.cfg, planned, task.last_action)


def goal_grid(cfg: Config) -> np.ndarray:
    """(G, 3) goal positions on a grid of planner.goal_grid points per axis in Pos0 +- planner.goal_extent, Pos0
    itself left out, m."""
    plan = cfg.identification.planner
    pose0 = np.asarray(cfg.mechanism.initial_pose, dtype=float)
    axes = [np.linspace(-e, e, plan.goal_grid) for e in plan.goal_extent]
    offsets = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    offsets = offsets[np.linalg.norm(offsets, axis=1) > 1e-9]
    return pose0[:3] + offsets


def spread_goals(goals: np.ndarray, count: int, origin: np.ndarray) -> np.ndarray:
    """``count`` of ``goals`` (G, 3) spread out: first the farthest from ``origin``, then each the farthest from
    those already chosen (farthest-point order)."""
    goals = np.asarray(goals, dtype=float)
    chosen = [int(np.argmax(np.linalg.norm(goals - origin, axis=1)))]
    while len(chosen) < min(count, len(goals)):
        gap = np.min(np.linalg.norm(goals[:, None] - goals[chosen][None], axis=-1), axis=1)
        chosen.append(int(np.argmax(gap)))
    return goals[chosen]


def hand_over(cfg: Config, anchors: np.ndarray, beliefs: dict[str, np.ndarray], goals: np.ndarray,
              on_progress=None, record: dict | None = None) -> dict[str, dict]:
    """Drive robots with true ``anchors`` (R, n, 3) to every goal position (G, 3) with the planner under each belief
    (name -> (R, n, 3) or (1, n, 3) anchors), in drive mode for planner.duration. Per belief: valid_fraction (of all
    planned steps), tracking_mm (mean distance of the platform to the planned pose over valid points), planned
    (fraction of drives whose plan reaches the goal), reached (fraction ending valid within planner.reach_tolerance of
    the goal), final_error_mm (median over drives ending valid with a complete plan), workspace_m3 (reached x volume of
    the goal box). ``record``: when given, record[name] = (Plan, Drives) of each belief's R x G drives (robot-major)."""
    from cdpr_ti.apps.drive_quality import drive, drive_config
    from cdpr_ti.config import make_config

    plan_cfg = cfg.identification.planner
    dcfg = drive_config(make_config(cfg, overrides={"environment.episode_duration": plan_cfg.duration}), True)
    R, G = len(anchors), len(goals)
    true = np.repeat(np.asarray(anchors, dtype=float), G, 0)
    goal_rep = np.tile(np.asarray(goals, dtype=float), (R, 1))
    box = float(np.prod(2 * np.asarray(plan_cfg.goal_extent)))
    out = {}
    for j, (name, believed) in enumerate(beliefs.items()):
        believed = np.broadcast_to(np.asarray(believed, dtype=float), anchors.shape)
        plan = plan_to_goals(dcfg, np.repeat(believed, G, 0), goal_rep)
        d = drive(dcfg, PlannedController(dcfg, plan.commands), true)
        if record is not None:
            record[name] = (plan, d)
        steps = d.valid_steps
        T = d.max_steps
        prefix = np.arange(T + 1)[None] <= steps[:, None]
        track = np.linalg.norm(d.positions - plan.poses[..., :3], axis=-1)[prefix]
        ok = steps == T
        final = np.linalg.norm(d.positions[:, -1] - goal_rep, axis=1)
        full = ok & (plan.reach >= 1.0)
        reached = ok & (final <= plan_cfg.reach_tolerance)
        out[name] = {
            "valid_fraction": float(steps.sum() / (len(steps) * T)),
            "tracking_mm": float(track.mean() * 1e3),
            "planned": float((plan.reach >= 1.0).mean()),
            "reached": float(reached.mean()),
            "final_error_mm": float(np.median(final[full]) * 1e3) if full.any() else float("nan"),
            "workspace_m3": float(reached.mean() * box),
        }
        if on_progress:
            on_progress(j + 1, len(beliefs))
    return out
