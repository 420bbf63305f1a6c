"""The agent's observation: the one place that defines it, for the simulator, the exported policy and the rig.

A frame holds, in this order (robot frame, i.e. the world frame unless the robot is driven turned about z):

- the pose offset from Pos0 divided by Pos_b, on the robot's active axes (6 spatial, 3 planar);
- the rope tensions mapped [F_min, F_max] -> [-1, 1] (n);
- optionally the cumulative rope commands divided by Pos_b[0] (n, ``include_rope_commands``);
- optionally the previous normalized action (n, ``include_actions``).

The observation is ``1 + history`` frames, newest first; after a reset every slot holds the reset frame.
"""

from __future__ import annotations

import numpy as np

from cdpr_ti.config import Config
from cdpr_ti.sim.geometry import active_axes

AXIS_NAMES = ("x", "y", "z", "alpha", "beta", "gamma")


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
        self.frame_dim = self.frame_size(cfg)
        self.obs_dim = self.frame_dim * (1 + obs.history)
        self.frames = np.zeros((num, 1 + obs.history, self.frame_dim), dtype=np.float32)

    @staticmethod
    def frame_size(cfg: Config) -> int:
        obs = cfg.environment.observation
        extras = obs.include_rope_commands + obs.include_actions
        return len(active_axes(cfg.mechanism.dof)) + cfg.mechanism.num_cables * (1 + extras)

    def frame(self, pose: np.ndarray, tension: np.ndarray, rope_command: np.ndarray,
              last_action: np.ndarray) -> np.ndarray:
        """(num, frame_dim) float32 from pose (num, 6) m/rad, tension (num, n) N, rope_command (num, n) m reeled in
        since reset and last_action (num, n) normalized (the extras are used only where the layout has them)."""
        parts = [((np.asarray(pose) - self.pose0) / self.pose_bounds)[:, self.axes],
                 (np.asarray(tension) - self.tension_mid) / self.tension_half]
        if self.include_rope_commands:
            parts.append(np.asarray(rope_command) / self.pose_bounds[0])
        if self.include_actions:
            parts.append(np.asarray(last_action))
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
