"""Drive-quality evaluation: drive a seeded set of unknown robots in drive mode and score the drives."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from cdpr_ti.config import Config, make_config
from cdpr_ti.envs.task import DriveTask
from cdpr_ti.sim.batch import draw_anchors
from cdpr_ti.sim.geometry import pretension_for


@dataclass
class Drives:
    """positions (R, T + 1, 3) m of the platform origin (row 0: start); valid_steps (R,): steps before the first
    violated constraint (a drive that violates at step index k counts k valid points)."""

    positions: np.ndarray
    valid_steps: np.ndarray
    max_steps: int


def evaluation_anchors(cfg: Config, count: int, seed: int) -> np.ndarray:
    """(count, n, 3) feasible anchors drawn in the d_rnd cube with their own seed (infeasible draws skipped)."""
    rng = np.random.default_rng(seed)
    found: list[np.ndarray] = []
    while sum(len(f) for f in found) < count:
        drawn = draw_anchors(cfg, rng, count)
        found.append(drawn[pretension_for(cfg.mechanism, drawn).feasible])
    return np.concatenate(found)[:count]


def drive_config(cfg: Config, compensator: bool = True) -> Config:
    """The configuration robots are driven with: drive-mode constraints, compensator as in the paper."""
    return make_config(cfg, overrides={
        "environment.termination": "drive", "compensator.mode": "drive" if compensator else "off",
    })


def drive(cfg: Config, act: Callable[[np.ndarray], np.ndarray], anchors: np.ndarray) -> Drives:
    """Drive every robot with ``act`` (obs (R, obs_dim) -> actions (R, n)) until its first violation or Tf/Ts steps."""
    task = DriveTask(cfg, len(anchors), anchors=anchors)
    task.reset()
    T = task.max_steps
    positions = np.zeros((len(anchors), T + 1, 3))
    positions[:, 0] = task.sim.position
    alive = np.ones(len(anchors), dtype=bool)
    valid = np.zeros(len(anchors), dtype=np.int64)
    for t in range(T):
        _, _, _, info = task.step(act(task.observation()), frozen=~alive)
        alive &= info["valid"]
        valid += alive
        positions[:, t + 1] = np.where(alive[:, None], info["pose"][:, :3], positions[:, t])
        if not alive.any():
            positions[:, t + 2:] = positions[:, t + 1:t + 2]
            break
    return Drives(positions, valid, T)


def quality(drives: Drives, target) -> dict[str, float]:
    """valid_fraction (of planned points), short_drives (< 150 valid points), directionality (mean cosine between
    each drive's displacement and the direction to the target), progress (mean displacement along it, m)."""
    start = drives.positions[:, 0]
    end = drives.positions[np.arange(len(start)), drives.valid_steps]
    direction = np.asarray(target) - start
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    disp = end - start
    length = np.linalg.norm(disp, axis=1)
    cos = np.where(length > 1e-9, (disp * direction).sum(1) / np.maximum(length, 1e-12), 0.0)
    return {
        "valid_fraction": float(drives.valid_steps.sum() / (len(start) * drives.max_steps)),
        "short_drives": int((drives.valid_steps < 150 * drives.max_steps / 200).sum()),
        "directionality": float(cos.mean()),
        "progress": float((disp * direction).sum(1).mean()),
    }
