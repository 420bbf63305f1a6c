"""The agent's observation: the one place that defines it, for the simulator, the exported policy and the rig.

A frame holds, in this order (robot frame, i.e. the world frame unless the robot is driven turned about z):

- the pose offset from Pos0 divided by Pos_b, on the robot's active axes (6 spatial, 3 planar);
- the rope tensions mapped [F_min, F_max] -> [-1, 1] (n);
- optionally the cumulative rope commands divided by Pos_b[0] (n, ``include_rope_commands``);
- optionally the previous normalized action (n, ``include_actions``);
- optionally the robot's rope model (``rope_model``, in this order where named): the law (+1: damping on the
  elongation rate, -1: on dL/dt), log10(c / 300 N s/m) and log10(k / 1e4 N/m). In simulation each robot's own; on a
  rig the configured ``mechanism.rope_damping``, ``rope_stiffness`` and ``simulation.damping_rate``
  (``cdpr-ti identify --rope-model``).

The observation is ``1 + history`` frames, newest first; after a reset every slot holds the reset frame.
"""

from __future__ import annotations

import numpy as np

from cdpr_ti.config import Config
from cdpr_ti.sim.geometry import active_axes
from cdpr_ti.sim.model import RobotPhysics

AXIS_NAMES = ("x", "y", "z", "alpha", "beta", "gamma")
ROPE_MODEL_QUANTITIES = ("law", "damping", "stiffness")  # the order of the rope-model features in a frame
DAMPING_REFERENCE = 300.0  # N s/m: log10(c / this) is the damping feature
STIFFNESS_REFERENCE = 1e4  # N/m


def rope_model_features(physics: RobotPhysics, quantities: list[str]) -> np.ndarray:
    """(N, len(quantities)) float of the named quantities in :data:`ROPE_MODEL_QUANTITIES` order: the law (+1
    elongation rate, -1 dL/dt), log10(c / 300 N s/m), log10(k / 1e4 N/m)."""
    features = {"law": np.where(physics.total_rate, 1.0, -1.0),
                "damping": np.log10(physics.damping / DAMPING_REFERENCE),
                "stiffness": np.log10(physics.stiffness / STIFFNESS_REFERENCE)}
    return np.stack([features[q] for q in ROPE_MODEL_QUANTITIES if q in quantities], axis=1)


def configured_rope_model(cfg: Config, num: int = 1) -> RobotPhysics:
    """``num`` robots with the configured rope model: what a rig's observation reports."""
    mech = cfg.mechanism
    return RobotPhysics(np.full(num, float(mech.rope_stiffness)), np.full(num, float(mech.rope_damping)),
                        np.ones(num), np.full(num, cfg.simulation.damping_rate == "elongation"))


def observation_layout(cfg: Config) -> tuple[int, str]:
    """(size, description) of the observation vector :class:`ObservationBuilder` builds for ``cfg``."""
    mech, obs = cfg.mechanism, cfg.environment.observation
    axes = [AXIS_NAMES[i] for i in active_axes(mech.dof)]
    n = mech.num_cables
    parts = [f"pose offset from Pos0 / Pos_b on {','.join(axes)} ({len(axes)})",
             f"rope tensions mapped [{mech.tension_min:g}, {mech.tension_max:g}] N -> [-1, 1] ({n})"]
    if obs.include_rope_commands:
        parts.append(f"cumulative rope commands / Pos_b[0] ({n})")
    if obs.include_actions:
        parts.append(f"previous action ({n})")
    if obs.rope_model:
        described = {"law": "law +1 elongation rate / -1 dL/dt", "damping": f"log10(c / {DAMPING_REFERENCE:g} N s/m)",
                     "stiffness": f"log10(k / {STIFFNESS_REFERENCE:g} N/m)"}
        named = [described[q] for q in ROPE_MODEL_QUANTITIES if q in obs.rope_model]
        parts.append(f"rope model: {', '.join(named)} ({len(named)})")
    frames = 1 + obs.history
    frame = ObservationBuilder.frame_size(cfg)
    return frame * frames, f"{frames} frames of {frame}, newest first; a frame: " + "; ".join(parts)


class ObservationBuilder:
    """Observations of ``num`` robots: build a frame from measurements, keep the history, hand out the vector."""

    def __init__(self, cfg: Config, num: int):
        mech, obs = cfg.mechanism, cfg.environment.observation
        self.num = num
        self.axes = list(active_axes(mech.dof))
        self.pose0 = np.asarray(mech.initial_pose, dtype=float)
        self.pose_bounds = np.asarray(mech.pose_bounds, dtype=float)
        self.tension_mid = 0.5 * (mech.tension_max + mech.tension_min)
        self.tension_half = 0.5 * (mech.tension_max - mech.tension_min)
        self.include_rope_commands = obs.include_rope_commands
        self.include_actions = obs.include_actions
        self.rope_model = list(obs.rope_model)
        self.frame_dim = self.frame_size(cfg)
        self.obs_dim = self.frame_dim * (1 + obs.history)
        self.frames = np.zeros((num, 1 + obs.history, self.frame_dim), dtype=np.float32)

    @staticmethod
    def frame_size(cfg: Config) -> int:
        obs = cfg.environment.observation
        extras = obs.include_rope_commands + obs.include_actions
        return len(active_axes(cfg.mechanism.dof)) + cfg.mechanism.num_cables * (1 + extras) + len(obs.rope_model)

    def frame(self, pose: np.ndarray, tension: np.ndarray, rope_command: np.ndarray,
              last_action: np.ndarray, rope_model: RobotPhysics | None = None) -> np.ndarray:
        """(num, frame_dim) float32 from pose (num, 6) m/rad, tension (num, n) N, rope_command (num, n) m reeled in
        since reset, last_action (num, n) normalized and the robots' rope_model (the extras are used only where the
        layout has them)."""
        parts = [((np.asarray(pose) - self.pose0) / self.pose_bounds)[:, self.axes],
                 (np.asarray(tension) - self.tension_mid) / self.tension_half]
        if self.include_rope_commands:
            parts.append(np.asarray(rope_command) / self.pose_bounds[0])
        if self.include_actions:
            parts.append(np.asarray(last_action))
        if self.rope_model:
            if rope_model is None:
                raise ValueError("environment.observation.rope_model: the frame needs the robots' rope model")
            parts.append(rope_model_features(rope_model, self.rope_model))
        return np.concatenate(parts, axis=1).astype(np.float32)

    def reset(self, frame: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Fill the whole history of the robots in ``mask`` (all if None) with their row of ``frame``."""
        mask = slice(None) if mask is None else np.asarray(mask, dtype=bool)
        self.frames[mask] = frame[mask][:, None, :]

    def push(self, frame: np.ndarray) -> None:
        """Make ``frame`` (num, frame_dim) the newest, dropping the oldest."""
        self.frames[:, 1:] = self.frames[:, :-1].copy()
        self.frames[:, 0] = frame

    def observation(self) -> np.ndarray:
        """(num, obs_dim) float32, a copy."""
        return self.frames.reshape(self.num, -1).copy()
