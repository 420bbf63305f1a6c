"""Model-based baselines: inverse kinematics along the straight line to the target with a tension distribution.

This is how a user drives a robot whose geometry they believe they know: plan platform poses on the
straight line from Pos0 to the target (orientation held at Pos0's) at a given rope speed, compute at each
pose the rope lengths and a tension distribution from the *believed* anchors (and the known rope stiffness
and damping), and command the unstretched lengths that produce those tensions. The compensator, when on,
adds its reel-in to these commands as it does to an agent's. Believing the nominal anchors is the realistic
case; believing the true anchors is the upper bound that needs the knowledge the RL method avoids.
"""

from __future__ import annotations

import numpy as np

from cdpr_ti.apps.planner import PlannedController, compensator_floor, rope_commands
from cdpr_ti.config import Config
from cdpr_ti.sim.geometry import rope_lengths

PLAN_POINTS = 51  # poses on the straight line where rope lengths are computed (interpolated between)
RAMP_TIME = 0.25  # s to reach (and to leave) the cruise speed: a trapezoidal speed profile along the line


def trapezoid(total: float, speed: float, ramp_steps: float, steps: int) -> np.ndarray:
    """(steps + 1,) distance covered after each step of a trapezoidal profile: accelerate over ``ramp_steps`` to
    ``speed`` per step, cruise, decelerate to stop exactly at ``total`` (a triangle if ``total`` is short)."""
    t = np.arange(steps + 1, dtype=float)
    if total <= 0.0:
        return np.zeros(steps + 1)
    ramp = max(ramp_steps, 1e-9)
    accel = speed / ramp
    if total < speed * ramp:  # never reaches cruise speed: shorter ramps to a lower peak, same acceleration
        ramp = np.sqrt(total / accel)
        speed = accel * ramp
    end = total / speed + ramp  # the profile stops here
    dist = np.where(t < ramp, 0.5 * accel * t**2, speed * (t - 0.5 * ramp))
    dist = np.where(t > end - ramp, total - 0.5 * accel * np.clip(end - t, 0.0, None) ** 2, dist)
    return np.clip(dist, 0.0, total)


def plan_rope_commands(cfg: Config, believed_anchors: np.ndarray, target, speed: float) -> np.ndarray:
    """Per-step rope commands (R, T, n), m reeled in, along the straight line Pos0 -> target under the believed geometry.

    believed_anchors (R, n, 3) m. The platform advances on the rope "arc length" (the largest single-rope length
    change, accumulated along the line) with a trapezoidal profile of cruise ``speed`` m per step, stopping at the
    target or where the believed model has no tension distribution. The unstretched length commanded is
    ``L - (f - c dL/dt) / k``: f the tension distribution at the planned pose; when the rope damping acts on dL/dt
    (simulation.damping_rate 'geometric') the damping force is fed forward, and a lengthening rope, which carries at
    least c dL/dt however little it is stretched, gets its lower tension bound raised by that much. With the
    compensator on, every rope is planned at least ``pretension_margin`` above its set point.
    """
    mech, env = cfg.mechanism, cfg.environment
    believed = np.asarray(believed_anchors, dtype=float)
    R, n = believed.shape[:2]
    T, Ts = env.max_steps, env.control_period
    pose0 = np.asarray(mech.initial_pose, dtype=float)
    line = np.asarray(target, dtype=float) - pose0[:3]

    def poses_at(frac: np.ndarray) -> np.ndarray:  # (M,) fractions of the line -> (M, 6) poses
        out = np.repeat(pose0[None], len(frac), axis=0)
        out[:, :3] += frac[:, None] * line
        return out

    grid = np.linspace(0.0, 1.0, PLAN_POINTS)
    grid_lengths = rope_lengths(mech, np.repeat(believed, PLAN_POINTS, 0), np.tile(poses_at(grid), (R, 1))).reshape(R, PLAN_POINTS, n)
    arc = np.concatenate([np.zeros((R, 1)), np.cumsum(np.abs(np.diff(grid_lengths, axis=1)).max(axis=2), axis=1)], axis=1)
    frac = np.stack([np.interp(trapezoid(arc[r, -1], speed, RAMP_TIME / Ts, T), arc[r], grid) for r in range(R)])  # (R, T+1)

    poses = poses_at(frac.reshape(-1)).reshape(R, T + 1, 6)
    # Plan every rope above the compensator's set point when it runs, so that it only acts on model errors
    # (raised gradually over the speed ramp, from the pretension's floor at Pos0).
    base = mech.tension_min + mech.pretension_margin
    floor = base + (compensator_floor(cfg) - base) * np.minimum(np.arange(T + 1) * Ts / RAMP_TIME, 1.0)
    return rope_commands(cfg, believed, poses, np.broadcast_to(floor, (R, T + 1)))


class ModelBasedController(PlannedController):
    """Drives the straight line to ``target`` at ``speed`` m/step under ``believed_anchors`` (R, n, 3), or (1, n, 3)
    for one belief shared by all robots (e.g. the nominal anchors)."""

    def __init__(self, cfg: Config, believed_anchors: np.ndarray, target, speed: float):
        if speed > cfg.environment.action_bound:
            raise ValueError(
                f"evaluation.baseline_speeds: {speed} m/step exceeds environment.action_bound = {cfg.environment.action_bound} m"
            )
        super().__init__(cfg, plan_rope_commands(cfg, believed_anchors, target, speed))
