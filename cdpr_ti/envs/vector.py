"""A natively batched ``gymnasium.vector.VectorEnv``: all robots step in one kernel launch."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Mapping

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from cdpr_ti.config import Config, make_config
from cdpr_ti.envs.task import DriveTask


class CDPRVectorEnv(VectorEnv):
    """``num_envs`` randomized CDPRs driven toward ``environment.target``.

    Autoreset: ``autoreset_mode="next_step"`` (gymnasium's default: the step after an episode ends
    returns that robot's reset observation with reward 0 and its action ignored) or ``"same_step"``
    (the robot is reset within the step that ends its episode; the last observation of the episode is
    in ``info["final_obs"]``, valid where ``info["_final_obs"]``).
    Observations (num_envs, obs_dim) float32, actions (num_envs, n_cables) in [-1, 1].
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        config: Config | str | Path | None = None,
        preset: str | None = None,
        overrides: Mapping[str, Any] | Iterable[str] | None = None,
        anchors: np.ndarray | None = None,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
    ):
        self.cfg = make_config(config, preset, overrides)
        modes = {"next_step": AutoresetMode.NEXT_STEP, "same_step": AutoresetMode.SAME_STEP}
        mode = modes.get(autoreset_mode, autoreset_mode) if isinstance(autoreset_mode, str) else autoreset_mode
        if mode not in modes.values():
            raise ValueError(f"autoreset_mode must be 'next_step' or 'same_step', got {autoreset_mode!r}")
        self.autoreset_mode = mode
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        self.task = DriveTask(self.cfg, num_envs, anchors=anchors)
        self.num_envs = num_envs
        n = self.task.n
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (self.task.obs_dim,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (n,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._needs_reset = np.zeros(num_envs, dtype=bool)

    @property
    def sim(self):
        return self.task.sim

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset all robots. ``options={"anchors": (N, n, 3)}`` installs given anchors."""
        super().reset(seed=seed)
        if seed is not None:
            self.action_space.seed(seed)
        anchors = (options or {}).get("anchors")
        self.task.reset(seed=seed, anchors=anchors)
        self._needs_reset[:] = False
        return self.task.observation(), {}

    def step(self, actions):
        pending = self._needs_reset.copy()
        reward, terminated, truncated, info = self.task.step(actions, frozen=pending)
        done = terminated | truncated
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            if pending.any():
                self.task.reset(pending)
                reward[pending], terminated[pending], truncated[pending] = 0.0, False, False
            self._needs_reset = done & ~pending
            return self.task.observation(), reward, terminated, truncated, info
        final_obs = self.task.observation()
        if done.any():
            self.task.reset(done)
        info = {**info, "final_obs": final_obs, "_final_obs": done}
        return self.task.observation(), reward, terminated, truncated, info
