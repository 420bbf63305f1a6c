"""What a controller measures: the true pose and tensions, each delayed by whole control steps and with noise.

A camera and a DAQ are late by different amounts, so the pose and the tensions have their own delay (0 to
``MAX_DELAY`` control steps) per robot; on top comes white Gaussian noise (position m, Euler angles rad,
tensions N) drawn afresh at every measurement. Settings are per robot: fixed (``environment.sensors``) or drawn
at each episode within ``randomization.sensors``. Arrays are numpy, first axis = robot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpr_ti.config import Config

MAX_DELAY = 8  # control steps kept (the configuration's bound)


@dataclass
class SensorSettings:
    """Per-robot sensor settings, (N,) arrays: noise std of the position (m), of the Euler angles (rad) and of the
    tensions (N); delays of the pose and of the tensions (control steps, 0 = current)."""

    position_std: np.ndarray
    angle_std: np.ndarray
    tension_std: np.ndarray
    pose_delay: np.ndarray
    tension_delay: np.ndarray

    @classmethod
    def uniform(cls, count: int, pose_noise_mm: float = 0.0, pose_noise_deg: float = 0.0, tension_noise: float = 0.0,
                pose_delay: int = 0, tension_delay: int = 0) -> "SensorSettings":
        """``count`` robots with the same settings (noise in mm, deg, N as in the configuration)."""
        full = lambda v, dtype=float: np.full(count, v, dtype=dtype)  # noqa: E731
        return cls(full(pose_noise_mm * 1e-3), full(np.deg2rad(pose_noise_deg)), full(tension_noise),
                   full(pose_delay, np.int64), full(tension_delay, np.int64))

    @classmethod
    def configured(cls, cfg: Config, count: int) -> "SensorSettings":
        """``environment.sensors`` for ``count`` robots."""
        return cls.uniform(count, **cfg.environment.sensors.model_dump())

    @classmethod
    def concatenate(cls, parts: list["SensorSettings"]) -> "SensorSettings":
        return cls(*(np.concatenate([getattr(p, name) for p in parts]) for name in cls.__dataclass_fields__))

    @property
    def exact(self) -> bool:
        """True if every robot measures the current true state without noise."""
        return not any(np.any(getattr(self, name)) for name in self.__dataclass_fields__)


def draw_sensor_settings(cfg: Config, rng: np.random.Generator, count: int) -> SensorSettings:
    """``count`` robots' settings: each field drawn in its ``randomization.sensors`` interval, else as configured."""
    fixed, ranges = cfg.environment.sensors, cfg.randomization.sensors

    def draw(name: str, scale: float = 1.0):
        interval = getattr(ranges, name)
        if interval is None:
            return np.full(count, getattr(fixed, name) * scale)
        return rng.uniform(interval[0], interval[1], count) * scale

    def draw_steps(name: str):
        interval = getattr(ranges, name)
        if interval is None:
            return np.full(count, getattr(fixed, name), dtype=np.int64)
        return rng.integers(interval[0], interval[1] + 1, count)

    return SensorSettings(draw("pose_noise_mm", 1e-3), np.deg2rad(draw("pose_noise_deg")), draw("tension_noise"),
                          draw_steps("pose_delay"), draw_steps("tension_delay"))


class Sensors:
    """Delayed, noisy measurements of ``num`` robots with ``n`` ropes.

    :meth:`reset` fills a robot's history with its reset state (a delayed sensor at the start reads the rest pose);
    :meth:`record` appends the true state after a step; :meth:`pose` and :meth:`tension` read the measurements.
    """

    def __init__(self, num: int, n: int, settings: SensorSettings, rng: np.random.Generator):
        self.num, self.n = num, n
        self.settings = settings
        self.rng = rng
        # Ring buffers of the true states: slot ``head`` holds the newest, ``head - j`` (mod) the one j steps older.
        self._poses = np.zeros((num, MAX_DELAY + 1, 6))
        self._tensions = np.zeros((num, MAX_DELAY + 1, n))
        self._head = 0
        self._rows = np.arange(num)

    def configure(self, settings: SensorSettings, mask: np.ndarray | None = None) -> None:
        """New settings for the robots in ``mask`` (all if None; ``settings`` has one row per selected robot)."""
        idx = np.arange(self.num) if mask is None else np.flatnonzero(mask)
        for name in SensorSettings.__dataclass_fields__:
            values = np.asarray(getattr(settings, name))
            if len(values) != len(idx):
                raise ValueError(f"sensor settings {name} has {len(values)} rows, the selection has {len(idx)}")
            if name.endswith("delay") and ((values < 0) | (values > MAX_DELAY)).any():
                raise ValueError(f"sensor {name} must be 0..{MAX_DELAY} control steps, got {values.min()}..{values.max()}")
            getattr(self.settings, name)[idx] = values

    def reset(self, pose: np.ndarray, tension: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Fill the history of the robots in ``mask`` (all if None) with their row of pose (N, 6), tension (N, n)."""
        mask = slice(None) if mask is None else np.asarray(mask, dtype=bool)
        self._poses[mask] = np.asarray(pose)[mask][:, None]
        self._tensions[mask] = np.asarray(tension)[mask][:, None]

    def record(self, pose: np.ndarray, tension: np.ndarray) -> None:
        """Append the true pose (N, 6) m/rad and tensions (N, n) N after a control step."""
        self._head = (self._head + 1) % (MAX_DELAY + 1)
        self._poses[:, self._head], self._tensions[:, self._head] = pose, tension

    def pose(self) -> np.ndarray:
        """(N, 6) measured pose: the pose ``pose_delay`` steps ago plus noise (position m, angles rad)."""
        s = self.settings
        pose = self._poses[self._rows, (self._head - s.pose_delay) % (MAX_DELAY + 1)]
        if s.position_std.any() or s.angle_std.any():
            std = np.concatenate([np.repeat(s.position_std[:, None], 3, 1), np.repeat(s.angle_std[:, None], 3, 1)], 1)
            pose += std * self.rng.standard_normal(pose.shape)
        return pose

    def tension(self) -> np.ndarray:
        """(N, n) measured tensions: those ``tension_delay`` steps ago plus noise, N."""
        s = self.settings
        tension = self._tensions[self._rows, (self._head - s.tension_delay) % (MAX_DELAY + 1)]
        if s.tension_std.any():
            tension += s.tension_std[:, None] * self.rng.standard_normal(tension.shape)
        return tension
