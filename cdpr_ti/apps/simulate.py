"""A batched open-loop rollout: N robots under zero or random rope commands, summarized."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np

from cdpr_ti.config import Config
from cdpr_ti.envs.task import compensator_active, compensator_command, constraint_bounds
from cdpr_ti.envs.robots import RobotSampler, make_sim
from cdpr_ti.sim.model import RUNNING


@dataclass
class RolloutSummary:
    """Statistics over all robots and steps. Tensions in N, positions in m, angles in rad."""

    num_envs: int
    steps: int
    feasible: int
    redraws: int
    tension_min: np.ndarray  # (n,) over robots and steps
    tension_mean: np.ndarray  # (n,)
    tension_max: np.ndarray  # (n,)
    pretension_mean: np.ndarray  # (n,)
    pose_min: np.ndarray  # (6,)
    pose_max: np.ndarray  # (6,)
    valid_fraction: float  # points with every tension in [F_min, F_max] and the pose within constraint_bounds about Pos0
    unstable: int
    seconds: float

    @property
    def steps_per_second(self) -> float:
        return self.num_envs * self.steps / max(self.seconds, 1e-12)


def rollout(
    cfg: Config,
    num_envs: int,
    steps: int,
    commands: Literal["zero", "random"] = "zero",
    amplitude: float = 0.1,
    seed: int = 0,
    on_step: Callable[[int], None] | None = None,
) -> RolloutSummary:
    """Drive ``num_envs`` robots for ``steps`` control steps.

    ``random`` commands are uniform in +-amplitude * action_bound per rope and step; the tension
    compensator is applied as configured (mode 'always', or 'drive' with drive termination).
    """
    sampler = RobotSampler(cfg)
    sim = make_sim(cfg, num_envs, sampler=sampler)
    n = cfg.mechanism.num_cables
    rng = np.random.default_rng(seed)
    mech = cfg.mechanism
    pose0, bounds = np.asarray(mech.initial_pose), constraint_bounds(cfg)
    t_min, t_max = np.full(n, np.inf), np.full(n, -np.inf)
    t_sum = np.zeros(n)
    p_min, p_max = np.full(6, np.inf), np.full(6, -np.inf)
    valid = 0
    compensate = compensator_active(cfg)
    elapsed = 0.0
    running = sim.status == RUNNING
    for k in range(steps):
        if commands == "random":
            delta = rng.uniform(-amplitude, amplitude, (num_envs, n)) * cfg.environment.action_bound
        else:
            delta = np.zeros((num_envs, n))
        tension = sim.tension
        if compensate:
            delta += compensator_command(cfg, tension)
        start = time.perf_counter()
        sim.step(delta)
        elapsed += time.perf_counter() - start
        tension, pose = sim.tension[running], sim.pose[running]
        t_min, t_max = np.minimum(t_min, tension.min(0)), np.maximum(t_max, tension.max(0))
        t_sum += tension.sum(0)
        p_min, p_max = np.minimum(p_min, pose.min(0)), np.maximum(p_max, pose.max(0))
        ok = (tension >= mech.tension_min).all(1) & (tension <= mech.tension_max).all(1)
        ok &= (np.abs(pose - pose0) <= bounds).all(1)
        valid += int(ok.sum())
        if on_step:
            on_step(k + 1)
    count = max(int(running.sum()), 1)
    return RolloutSummary(
        num_envs=num_envs,
        steps=steps,
        feasible=int(sim.feasible.sum()),
        redraws=sampler.redraws,
        tension_min=t_min,
        tension_mean=t_sum / (count * steps),
        tension_max=t_max,
        pretension_mean=sim.pretension[sim.feasible].mean(0) if sim.feasible.any() else np.zeros(n),
        pose_min=p_min,
        pose_max=p_max,
        valid_fraction=valid / (count * steps),
        unstable=int(sim.unstable.sum()),
        seconds=elapsed,
    )
