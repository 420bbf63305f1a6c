"""A trained driver, usable without the training code: ``Agent.load(run_dir).act(observations)``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cdpr_ti.agent.ddpg import Actor, Policy, RunningNorm
from cdpr_ti.atomic import temporary_beside
from cdpr_ti.config import Config, load_config

POLICY_FILE = "policy.pt"
BEST_POLICY_FILE = "best_policy.pt"
CONFIG_FILE = "config.toml"


class Agent:
    """Observations (B, obs_dim) or (obs_dim,) float -> normalized rope commands in [-1, 1], same shape family.

    The observation layout is the environment's (``cdpr_ti.envs``) for ``self.config``.
    """

    def __init__(self, policy: Policy, config: Config):
        self.policy = policy.eval()
        self.config = config

    @classmethod
    def load(cls, run_dir: str | Path, which: str = "last") -> "Agent":
        """The latest policy of a run (``which="last"``) or the best-scoring one (``"best"``)."""
        run_dir = Path(run_dir)
        path = run_dir / (BEST_POLICY_FILE if which == "best" else POLICY_FILE)
        if not path.is_file():
            raise FileNotFoundError(f"no trained policy at {path} (is {run_dir} a cdpr-ti run directory?)")
        cfg = load_config(path=run_dir / CONFIG_FILE)
        blob = torch.load(path, map_location="cpu", weights_only=True)
        norm = RunningNorm(blob["obs_dim"])
        actor = Actor(blob["obs_dim"], blob["act_dim"], blob["hidden"])
        policy = Policy(norm, actor)
        policy.load_state_dict(blob["state"])
        return cls(policy, cfg)

    @staticmethod
    def save_policy(policy: Policy, obs_dim: int, act_dim: int, hidden: list[int], path: Path) -> None:
        blob = {"obs_dim": obs_dim, "act_dim": act_dim, "hidden": list(hidden),
                "state": {k: v.detach().cpu() for k, v in policy.state_dict().items()}}
        atomic_torch_save(blob, path)

    @torch.no_grad()
    def act(self, observations) -> np.ndarray:
        obs = torch.as_tensor(np.asarray(observations, dtype=np.float32))
        single = obs.ndim == 1
        out = self.policy(obs[None] if single else obs).numpy()
        return out[0] if single else out

    def export_torchscript(self, path: str | Path) -> Path:
        """A TorchScript file loadable from C++/C# (libtorch) with no Python: forward(obs (B, obs_dim)) -> (B, act_dim)."""
        path = Path(path)
        scripted = torch.jit.script(self.policy)
        tmp = temporary_beside(path)
        scripted.save(str(tmp))
        tmp.replace(path)
        return path


def atomic_torch_save(obj, path: Path) -> None:
    """torch.save to a temporary file in the same folder, then rename over ``path`` (never a half-written file)."""
    path = Path(path)
    tmp = temporary_beside(path)
    torch.save(obj, tmp)
    tmp.replace(path)
