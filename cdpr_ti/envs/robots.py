"""Simulated robots from a configuration: the one place that turns a :class:`Config` into a :class:`BatchSim`."""

from __future__ import annotations

import numpy as np

from cdpr_ti.config import Config
from cdpr_ti.sim.batch import BatchSim


def make_sim(cfg: Config, num_envs: int, anchors: np.ndarray | None = None) -> BatchSim:
    """``num_envs`` robots of ``cfg``: given anchors (num_envs, n, 3) m, or drawn per ``cfg.randomization``."""
    return BatchSim(cfg, num_envs, anchors=anchors)
