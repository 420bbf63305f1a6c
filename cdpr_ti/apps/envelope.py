"""The fastest drive the rope physics allows along a path, for a controller that knows the robot exactly.

Quasi-static and with the robot known exactly. The platform follows a path pose(s), s the distance covered
toward the target (m), at speed ds/dt while rope tensions f balance gravity (W f + g = 0, inertia neglected)
inside [floor, F_max]. Each rope changes length at dL_i/dt = (dL_i/ds) ds/dt. The winch follows it at most
``action_bound`` per control step: |dL_i/dt| <= action_bound / Ts. Under the damping on dL/dt
(``simulation.damping_rate = "geometric"``) a taut rope carries f_i = k e_i + c dL_i/dt with e_i > 0, so
f_i >= c dL_i/dt: every rope the platform moves away from brakes it. Under the damping on the elongation rate
the winch can pay out as fast as the rope lengthens and cancel that term, so only the winch speed limits.
:func:`path_speed_limits` is the largest ds/dt for which such tensions exist (a linear programme in f and ds/dt).

Paths (:func:`tilt_paths`): straight lines from Pos0, toward the target or a heading off it, along which the
platform tilts from Pos0's orientation to a held alpha, beta. :func:`path_arrival_times` times the fastest drive
from rest under an acceleration limit, :func:`progress_within` the distance it covers in an episode. The best of
these drives is what a controller that knows the robot exactly reaches on such a path; it is not a bound on
every controller (a drive may curve, turn back and forth, or use inertia). :func:`margin_drive` times such a
drive within the planner's tension margins and :func:`drive_poses` drives it in the simulator with the planner's
rope commands.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from cdpr_ti.apps.drive_quality import Drives, drive
from cdpr_ti.apps.planner import PlannedController, rope_commands, velocity_profile
from cdpr_ti.config import Config, make_config
from cdpr_ti.sim.geometry import active_axes, gravity_wrench, pose_structure, rope_lengths, rotation_z

FINITE_STEP = 1e-6  # m of arc for the central differences of the rope lengths


@dataclass(frozen=True)
class TiltPath:
    """A straight line from Pos0, ``heading`` rad off the direction to the target (about the vertical); alpha and
    beta go linearly from Pos0's to ``tilt`` (rad) over its first ``sweep`` m, then stay."""

    heading: float
    tilt: tuple[float, float]
    sweep: float

    @property
    def name(self) -> str:
        return f"heading {np.degrees(self.heading):+.0f} deg, tilt ({self.tilt[0]:+g}, {self.tilt[1]:+g}) rad"

    def poses(self, cfg: Config, target, arc: np.ndarray) -> np.ndarray:
        """(P, 6) poses, m and rad, at distances ``arc`` (P,) m along the line (target (3,) m)."""
        pose0 = np.asarray(cfg.mechanism.initial_pose, dtype=float)
        line = rotation_z(self.heading) @ (np.asarray(target, dtype=float) - pose0[:3])
        line /= np.linalg.norm(line)
        arc = np.asarray(arc, dtype=float)
        share = np.clip(arc / self.sweep, 0.0, 1.0)[:, None]
        tilt = pose0[3:5] + share * (np.asarray(self.tilt) - pose0[3:5])
        yaw = np.full((len(arc), 1), pose0[5])
        return np.concatenate([pose0[:3] + arc[:, None] * line, tilt, yaw], axis=1)

    def toward_target(self, arc: np.ndarray) -> np.ndarray:
        """(P,) m of progress toward the target at distances ``arc`` (P,) m along the line."""
        return np.asarray(arc, dtype=float) * np.cos(self.heading)


def tilt_paths(cfg: Config, tilt: float, headings=(0.0,), sweep: float = 0.5) -> list[TiltPath]:
    """Lines at each heading (rad) whose alpha, beta end in {-tilt, 0, tilt}^2 after ``sweep`` m; the first is
    the straight line toward the target at Pos0's orientation. A planar robot (x-z plane) keeps heading 0 and
    alpha 0."""
    planar = cfg.mechanism.dof == "planar"
    if planar and any(headings):
        raise ValueError("a planar robot moves in its x-z plane: headings must be 0")
    ends = [(0.0 if planar else a, b) for a in ((0.0,) if planar else (0.0, -tilt, tilt)) for b in (0.0, -tilt, tilt)]
    return [TiltPath(h, e, sweep) for h in sorted(headings, key=abs) for e in ends]


def path_speed_limits(cfg: Config, anchors: np.ndarray, path: TiltPath, target, arc: np.ndarray,
                      floor: float | None = None, stretch: float = 0.0) -> np.ndarray:
    """(P,) largest ds/dt, m/s, at each distance ``arc`` (P,) m along ``path`` of the robot with ``anchors`` (n, 3)
    m for which tensions in [floor (default F_min), F_max] exist; 0 where the platform cannot even be held.
    ``stretch`` N: under the dL/dt law keep k e >= stretch (f >= stretch + c dL/dt; 0: the rope just taut)."""
    mech, env = cfg.mechanism, cfg.environment
    floor = mech.tension_min if floor is None else floor
    anchors = np.asarray(anchors, dtype=float)
    poses = path.poses(cfg, target, arc)
    count = len(poses)
    many = np.broadcast_to(anchors, (count,) + anchors.shape)
    ahead, behind = arc + FINITE_STEP, np.maximum(arc - FINITE_STEP, 0.0)
    rates = (rope_lengths(mech, many, path.poses(cfg, target, ahead))
             - rope_lengths(mech, many, path.poses(cfg, target, behind))) / (ahead - behind)[:, None]  # dL/ds (P, n)
    W = pose_structure(mech, many, poses)  # (P, d, n)
    weight = -gravity_wrench(mech.mass, mech.gravity, 1)[0, list(active_axes(mech.dof))]
    n = anchors.shape[0]
    winch = env.action_bound / env.control_period
    limits = np.zeros(count)
    for p in range(count):
        # Unknowns (f (n), ds/dt): maximize ds/dt.
        a_ub = [np.concatenate([np.zeros((n, n)), np.abs(rates[p])[:, None]], axis=1)]  # |dL/ds| ds/dt <= winch
        b_ub = [np.full(n, winch)]
        if cfg.simulation.damping_rate == "geometric":  # c dL/ds ds/dt - f <= -stretch
            a_ub.append(np.concatenate([-np.eye(n), mech.rope_damping * rates[p][:, None]], axis=1))
            b_ub.append(np.full(n, -stretch))
        res = linprog(np.concatenate([np.zeros(n), [-1.0]]), A_ub=np.concatenate(a_ub), b_ub=np.concatenate(b_ub),
                      A_eq=np.concatenate([W[p], np.zeros((len(weight), 1))], axis=1), b_eq=weight,
                      bounds=[(floor, mech.tension_max)] * n + [(0.0, None)], method="highs")
        limits[p] = -res.fun if res.status == 0 else 0.0
    return limits


def path_arrival_times(arc: np.ndarray, limits: np.ndarray, accel: float, refine: int = 20) -> np.ndarray:
    """(P,) s at which the fastest drive from rest reaches each distance ``arc`` (P,) m: at most the speed limits
    (P,) m/s (linear between points), accelerating and braking at most ``accel`` m/s^2 (to rest at the path's
    end), timed on ``refine`` sub-points per segment; inf from the first point other than the start where the
    limit is 0 (the drive stops before it)."""
    arc, limits = np.asarray(arc, dtype=float), np.asarray(limits, dtype=float)
    fine = np.concatenate([np.linspace(a, b, refine, endpoint=False) for a, b in zip(arc[:-1], arc[1:])] + [arc[-1:]])
    v = velocity_profile(fine, np.interp(fine, arc, limits), accel)
    mean = 0.5 * (v[1:] + v[:-1])
    times = np.concatenate([[0.0], np.cumsum(np.where(mean > 0, np.diff(fine) / np.maximum(mean, 1e-300), np.inf))])
    times = times[::refine]
    times[1:][np.cumsum(limits[1:] <= 0.0) > 0] = np.inf
    return times


def progress_within(arc: np.ndarray, times: np.ndarray, duration: float) -> float:
    """m of ``arc`` (P,) m covered within ``duration`` s by a drive with arrival ``times`` (P,) s."""
    reached = np.isfinite(times)
    return float(np.interp(duration, times[reached], arc[reached]))


def margin_floor(cfg: Config, floor: float | None = None) -> float:
    """The planner's lowest tension, N: F_min + mechanism.pretension_margin, or ``floor`` where that is higher."""
    base = cfg.mechanism.tension_min + cfg.mechanism.pretension_margin
    return base if floor is None else max(floor, base)


def margin_drive(cfg: Config, anchors: np.ndarray, path: TiltPath, target, arc: np.ndarray, fine: np.ndarray,
                 accel: float, share: float = 0.95, floor: float | None = None) -> tuple[np.ndarray, float]:
    """The fastest drive from rest along ``path`` toward ``target`` (3,) m for the robot with ``anchors`` (n, 3) m,
    within the planner's margins (f >= :func:`margin_floor` + c dL/dt, f <= F_max - pretension_margin) at
    ``share`` of its speed limits, accelerating at most ``accel`` m/s^2. The limits are taken at ``arc`` (P,) m
    and the timing on the finer ``fine`` (Q,) m, so that the rope commands come out smooth.

    Returns its poses (max_steps + 1, 6) on the control clock and the distance covered along the path, m."""
    env = cfg.environment
    floor = margin_floor(cfg, floor)
    margins = make_config(cfg, overrides={"mechanism.tension_max": cfg.mechanism.tension_max - cfg.mechanism.pretension_margin})
    limits = share * path_speed_limits(margins, anchors, path, target, arc, floor=floor, stretch=floor)
    times = path_arrival_times(fine, np.interp(fine, arc, limits), accel)
    clock = np.arange(env.max_steps + 1) * env.control_period
    return path.poses(cfg, target, np.interp(clock, times, fine)), progress_within(fine, times, clock[-1])


def drive_poses(cfg: Config, anchors: np.ndarray, poses: np.ndarray, floor: float | None = None) -> Drives:
    """Drive robots with ``anchors`` (R, n, 3) m through ``poses`` (R, max_steps + 1, 6) in the simulator as
    configured (pass :func:`cdpr_ti.apps.drive_quality.drive_config`'s), with the planner's rope commands for
    tensions above :func:`margin_floor` (N)."""
    commands = rope_commands(cfg, anchors, poses, np.full(poses.shape[:2], margin_floor(cfg, floor)), every=1)
    return drive(cfg, PlannedController(cfg, commands), anchors)
