"""The driving task over a batch of simulated robots: observations, compensator, reward and termination, batched.

No autoreset here: :class:`cdpr_ti.envs.vector.CDPRVectorEnv` and :class:`cdpr_ti.envs.single.CDPREnv`
put the gymnasium conventions on top. Arrays are numpy, first axis = robot.
"""

from __future__ import annotations

import numpy as np

from cdpr_ti.config import Config, make_config
from cdpr_ti.envs.observation import ObservationBuilder
from cdpr_ti.envs.robots import RobotSampler, given_robots, make_sim
from cdpr_ti.envs.sensors import SensorSettings, Sensors, draw_sensor_settings
from cdpr_ti.sim.geometry import active_axes, rotate_pose_z, rotation_z
from cdpr_ti.sim.model import RUNNING, RobotPhysics


def compensator_command(cfg: Config, tension: np.ndarray) -> np.ndarray:
    """Section 3.3: rope reeled in (m) per control step, gain * (F_spec - F) where F < F_spec; with a relief point,
    paid out gain * (F - F_relief) where F > F_relief; each limited to max_step. tension (N, n) N -> (N, n) m."""
    comp = cfg.compensator
    command = np.minimum(comp.gain * np.maximum(comp.set_point - tension, 0.0), comp.max_step)
    if comp.relief_point is not None:
        command = command - np.minimum(comp.gain * np.maximum(tension - comp.relief_point, 0.0), comp.max_step)
    return command


def applied_action(cfg: Config, action: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """The normalized rope step (x action_bound: m this step) the winches carry out after the ``previous`` one.

    ``action`` is clipped to [-1, 1]. environment.action_meaning 'rope_step': the action itself, with
    ``environment.winch_acceleration`` moved from ``previous`` by at most winch_acceleration * Ts^2 / action_bound;
    'rope_acceleration': ``previous`` plus the action times that most, held within [-1, 1]. (N, n) -> (N, n)."""
    action = np.clip(action, -1.0, 1.0)
    env = cfg.environment
    if env.winch_acceleration is None:
        return action
    most = env.winch_acceleration * env.control_period**2 / env.action_bound
    if env.action_meaning == "rope_acceleration":
        return np.clip(previous + action * most, -1.0, 1.0)
    return previous + np.clip(action - previous, -most, most)


def action_for_step(cfg: Config, step: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """The action that makes :func:`applied_action` carry out the normalized rope ``step`` after the ``previous``
    one, as closely as the winch acceleration allows: how a planned rope path is driven whatever
    environment.action_meaning says. (N, n) -> (N, n)."""
    env = cfg.environment
    if env.winch_acceleration is None or env.action_meaning == "rope_step":
        return np.clip(step, -1.0, 1.0)
    most = env.winch_acceleration * env.control_period**2 / env.action_bound
    return np.clip((np.clip(step, -1.0, 1.0) - previous) / most, -1.0, 1.0)


def constraint_bounds(cfg: Config, pose_bounds=None) -> np.ndarray:
    """The pose constraint, (6,) m and rad about Pos0: mechanism.pose_bounds (or ``pose_bounds`` (6,) where given)
    with |alpha| and |beta| within environment.tilt_limit where set."""
    bounds = np.array(cfg.mechanism.pose_bounds if pose_bounds is None else pose_bounds, dtype=float)
    if cfg.environment.tilt_limit is not None:
        bounds[3:5] = np.minimum(bounds[3:5], cfg.environment.tilt_limit)
    return bounds


def constraint_violations(mechanism, bounds: np.ndarray, tension: np.ndarray, pose: np.ndarray):
    """Which of N points break each drive constraint: (below F_min, above F_max, pose outside Pos0 +- ``bounds``
    (6,) on the robot's axes), each (N,) bool. tension (N, n) N, pose (N, 6) m and rad, in the robot's frame."""
    under = (tension < mechanism.tension_min).any(axis=1)
    over = (tension > mechanism.tension_max).any(axis=1)
    off = np.abs(pose - np.asarray(mechanism.initial_pose)) > bounds
    return under, over, off[:, list(active_axes(mechanism.dof))].any(axis=1)


def compensator_active(cfg: Config) -> bool:
    mode = cfg.compensator.mode
    return mode == "always" or (mode == "drive" and cfg.environment.termination == "drive")


def paper_reward(cfg: Config, position: np.ndarray, tension: np.ndarray) -> np.ndarray:
    """Eq. 6 as printed, per robot. position (N, 3) m, tension (N, n) N."""
    p = cfg.reward.paper
    target = np.asarray(cfg.environment.target)
    dist = np.linalg.norm(position - target, axis=1)
    err = np.abs(position - target)
    return (
        p.k1 / (dist + p.delta)
        - (np.exp(p.k2 * err[:, 0]) + np.exp(p.k3 * err[:, 1]) + np.exp(p.k4 * err[:, 2]))
        - p.k5 * np.exp(-np.linalg.norm(tension - p.tension_target, axis=1))
    )


def shaped_reward(cfg: Config, dist_before, dist_after, dist_initial, euler, tension, terminated,
                  action=None, previous_action=None) -> np.ndarray:
    """The default reward (see :class:`cdpr_ti.config.schema.ShapedReward`), per robot."""
    s, mech = cfg.reward.shaped, cfg.mechanism
    high = s.band_margin if s.band_margin_high is None else s.band_margin_high
    lo, hi = mech.tension_min + s.band_margin, mech.tension_max - high
    band = (np.maximum(lo - tension, 0.0) + np.maximum(tension - hi, 0.0)).mean(axis=1) / s.band_scale
    reward = (
        s.progress * (dist_before - dist_after) / cfg.environment.action_bound
        - s.distance * dist_after / np.maximum(dist_initial, 1e-9)
        - s.tension * band
        - s.orientation * (euler**2).sum(axis=1)
        - s.tilt_excess * np.maximum(np.abs(euler[:, :2]).max(axis=1) - s.tilt_free, 0.0) ** 2
        + s.alive * ~np.asarray(terminated, dtype=bool)
        - s.termination * terminated
    )
    if s.smoothness and action is not None:
        reward = reward - s.smoothness * ((action - previous_action) ** 2).mean(axis=1)
    return reward


def rotated_robot_config(cfg: Config, angle: float) -> Config:
    """The configured robot turned as a whole by ``angle`` rad about the world z axis: nominal anchors and Pos0."""
    anchors = np.asarray(cfg.mechanism.anchors, dtype=float) @ rotation_z(angle).T
    pose0 = rotate_pose_z(np.asarray(cfg.mechanism.initial_pose, dtype=float), angle)
    return make_config(cfg, overrides={"mechanism.anchors": anchors.tolist(), "mechanism.initial_pose": pose0.tolist()})


class DriveTask:
    """N robots driven toward ``environment.target``; observations as :mod:`cdpr_ti.envs.observation` defines them.

    ``frame_yaw`` (rad, Section 5): the robots are the configured ones turned by this angle about the world z
    axis (given ``anchors`` are world anchors of such robots). Observations, constraints and reward see poses
    in the robot's own (unturned) frame, so an agent trained on the configured robot drives the turned one.

    Per-robot ``physics`` (with given anchors; None: nominal) and ``sensors`` (None: ``environment.sensors``, or
    drawn per ``randomization.sensors`` where the robots are drawn). Drawn robots get new physics and sensor
    settings whenever their anchors are redrawn. The observation and the compensator see the sensors' delayed,
    noisy measurements (:mod:`cdpr_ti.envs.sensors`); constraints and reward use the true state.
    ``told_rope_model`` (num_envs robots): the rope model the observation reports (``observation.rope_model``) in
    place of each robot's own, as a rig reports its configured one.
    """

    def __init__(self, cfg: Config, num_envs: int, anchors: np.ndarray | None = None, frame_yaw: float = 0.0,
                 physics: RobotPhysics | None = None, sensors: SensorSettings | None = None,
                 told_rope_model: RobotPhysics | None = None):
        self.cfg = cfg
        self.num_envs = num_envs
        self.frame_yaw = float(frame_yaw)
        self.robot_cfg = rotated_robot_config(cfg, frame_yaw) if frame_yaw else cfg
        self.sampler = RobotSampler(self.robot_cfg)
        self.sim = make_sim(self.robot_cfg, num_envs, anchors=anchors, sampler=self.sampler, physics=physics)
        self.given_anchors = anchors is not None
        self.randomize_sensors = not self.given_anchors and cfg.randomization.sensors.active
        if sensors is None:
            sensors = (draw_sensor_settings(cfg, self.sampler.rng, num_envs) if self.randomize_sensors
                       else SensorSettings.configured(cfg, num_envs))
        self.sensors = Sensors(num_envs, cfg.mechanism.num_cables, sensors,
                               np.random.default_rng([cfg.randomization.seed, 1]))
        mech, env = cfg.mechanism, cfg.environment
        self.n = mech.num_cables
        self.pose0 = np.asarray(mech.initial_pose, dtype=float)
        self.bounds = constraint_bounds(cfg)
        self.target = np.asarray(env.target, dtype=float)
        self.max_steps = env.max_steps
        self.observations = ObservationBuilder(cfg, num_envs)
        self.obs_dim = self.observations.obs_dim
        self.last_action = np.zeros((num_envs, self.n))
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.dist = np.zeros(num_envs)
        self.dist_initial = np.linalg.norm(self.pose0[:3] - self.target)
        self.compensate = compensator_active(cfg)
        self.measured_pose = np.zeros((num_envs, 6))  # what the controller saw last: robot frame, m and rad
        self.measured_tension = np.zeros((num_envs, self.n))  # N
        self.told_rope_model = told_rope_model

    # -- observation ------------------------------------------------------------------------------
    def pose(self) -> np.ndarray:
        """(N, 6) platform poses in the robot's frame (the world frame unless ``frame_yaw`` is set), m and rad."""
        pose = self.sim.pose
        return rotate_pose_z(pose, -self.frame_yaw) if self.frame_yaw else pose

    def frame(self, pose: np.ndarray, tension: np.ndarray | None = None) -> np.ndarray:
        """(N, frame_dim) observation frame of measured pose (N, 6) and tensions (N, n) (None: the true ones), see
        :mod:`cdpr_ti.envs.observation`."""
        tension = self.sim.tension if tension is None else tension
        rope_model = self.sim.physics if self.told_rope_model is None else self.told_rope_model
        return self.observations.frame(pose, tension, self.sim.rope_command, self.last_action, rope_model)

    def _measure(self, mask: np.ndarray | None = None) -> np.ndarray:
        """Take the sensors' measurements for the robots in ``mask`` (all if None); returns the (N, frame_dim) frame."""
        pose, tension = self.sensors.pose(), self.sensors.tension()
        rows = slice(None) if mask is None else mask
        self.measured_pose[rows], self.measured_tension[rows] = pose[rows], tension[rows]
        return self.frame(self.measured_pose, self.measured_tension)

    def observation(self) -> np.ndarray:
        return self.observations.observation()

    # -- episode ----------------------------------------------------------------------------------
    def reset(self, mask: np.ndarray | None = None, seed: int | None = None, anchors: np.ndarray | None = None) -> None:
        """Reset robots in ``mask`` (all if None): new anchors if given or configured, then Pos0 at rest."""
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if seed is not None:
            self.sampler.reseed(seed)
            self.sensors.rng = np.random.default_rng([seed, 1])
        if anchors is not None:
            robots = given_robots(self.robot_cfg, anchors, self.sim.physics.select(mask))
            self.sim.set_robots(*robots[:3], mask, physics=robots.physics)
        elif not self.given_anchors and (self.cfg.randomization.redraw == "reset" or seed is not None):
            count = int(np.count_nonzero(mask))
            robots = self.sampler.draw(count)
            self.sim.set_robots(*robots[:3], mask, physics=robots.physics)
            if self.randomize_sensors:
                self.sensors.configure(draw_sensor_settings(self.cfg, self.sampler.rng, count), mask)
        self.sim.reset(mask)
        self.steps[mask] = 0
        self.last_action[mask] = 0.0
        pose = self.pose()
        self.dist[mask] = np.linalg.norm(pose[mask, :3] - self.target, axis=1)
        self.sensors.reset(pose, self.sim.tension, mask)
        self.observations.reset(self._measure(mask), mask)

    def step(self, action: np.ndarray, frozen: np.ndarray | None = None):
        """One control step. action (N, n) in [-1, 1] (as :func:`applied_action` carries it out); robots in
        ``frozen`` get no command.

        Returns reward (N,), terminated (N,), truncated (N,) and an info dict of (N, ...) arrays.
        """
        action = applied_action(self.cfg, np.asarray(action, dtype=float).reshape(self.num_envs, self.n),
                                self.last_action)
        delta = action * self.cfg.environment.action_bound
        if self.compensate:
            delta = delta + compensator_command(self.cfg, self.measured_tension)
        if frozen is not None:
            delta[frozen] = 0.0
        self.sim.step(delta)
        previous_action, self.last_action = self.last_action, action
        self.steps += 1
        pose, tension, status = self.pose(), self.sim.tension, self.sim.status
        under, over, outside = constraint_violations(self.cfg.mechanism, self.bounds, tension, pose)
        failed = status != RUNNING
        if self.cfg.environment.termination == "drive":
            terminated = over | under | outside | failed
        else:
            terminated = over | failed
        truncated = (self.steps >= self.max_steps) & ~terminated
        dist = np.linalg.norm(pose[:, :3] - self.target, axis=1)
        if self.cfg.reward.kind == "paper":
            reward = paper_reward(self.cfg, pose[:, :3], tension)
        else:
            reward = shaped_reward(self.cfg, self.dist, dist, self.dist_initial, pose[:, 3:], tension, terminated,
                                   action, previous_action)
        self.dist = dist
        self.sensors.record(pose, tension)
        self.observations.push(self._measure())
        info = {
            "pose": pose,
            "tension": tension,
            "rope_command": self.sim.rope_command,
            "delta": delta,
            "status": status,
            "valid": ~(over | under | outside | failed),
        }
        return reward.astype(np.float64), terminated, truncated, info
