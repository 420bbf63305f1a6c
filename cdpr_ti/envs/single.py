"""A single-robot ``gymnasium.Env`` over the same task (a batch of one)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Mapping

import gymnasium as gym
import numpy as np

from cdpr_ti.config import Config, make_config
from cdpr_ti.envs.task import DriveTask


class CDPREnv(gym.Env):
    """One randomized CDPR driven toward ``environment.target``; see :class:`CDPRVectorEnv` for the spaces."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        config: Config | str | Path | None = None,
        preset: str | None = None,
        overrides: Mapping[str, Any] | Iterable[str] | None = None,
        anchors: np.ndarray | None = None,
    ):
        self.cfg = make_config(config, preset, overrides)
        self.task = DriveTask(self.cfg, 1, anchors=None if anchors is None else np.asarray(anchors)[None])
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.task.obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.task.n,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        anchors = (options or {}).get("anchors")
        self.task.reset(seed=seed, anchors=None if anchors is None else np.asarray(anchors)[None])
        return self.task.observation()[0], {}

    def step(self, action):
        reward, terminated, truncated, info = self.task.step(np.asarray(action)[None])
        info = {key: value[0] for key, value in info.items()}
        return self.task.observation()[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), info
