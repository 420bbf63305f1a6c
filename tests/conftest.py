import os
import sys
from pathlib import Path

# Taichi's kernel cache in a throw-away place (read when the first simulator starts); reference_ode importable.
os.environ.setdefault("CDPR_TI_CACHE", os.path.join(os.environ.get("TMPDIR", "/tmp"), "cdpr_ti_test_cache"))
sys.path.insert(0, str(Path(__file__).parent))

import pytest  # noqa: E402
import torch  # noqa: E402

from cdpr_ti.agent.ddpg import Actor, Policy, RunningNorm  # noqa: E402
from cdpr_ti.agent.policy import Agent  # noqa: E402
from cdpr_ti.config import load_config, make_config  # noqa: E402
from cdpr_ti.envs.task import DriveTask  # noqa: E402

PAPER = load_config(preset="paper")


def fixed_policy(obs_dim: int, n: int, seed: int = 3) -> Agent:
    """An untrained but fixed (seeded) policy: a deterministic nonlinear controller for tests."""
    torch.manual_seed(seed)
    return Agent(Policy(RunningNorm(obs_dim), Actor(obs_dim, n, [32])), PAPER)


@pytest.fixture(scope="session")
def small_evaluation():
    """3 robots, 0.5 s: one fixed agent toward +y with every variant, and the baselines at 1 mm/step."""
    from cdpr_ti.apps.evaluate import evaluate

    cfg = make_config(PAPER, overrides={
        "evaluation.robots": 3, "evaluation.baseline_speeds": [0.001], "evaluation.rotate_deg": 30.0,
        "evaluation.recorded_robots": 2, "environment.episode_duration": 0.5,
    })
    agent = fixed_policy(DriveTask(cfg, 1).obs_dim, PAPER.mechanism.num_cables)
    agent.config = make_config(cfg, overrides={"environment.target": [0.0, 0.8, 0.75]})
    return evaluate(cfg, [("agent_y", agent)])
