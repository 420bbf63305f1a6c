"""A trained driver, usable without the training code: ``Agent.load(run_dir).act(observations)``."""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import numpy as np
import torch

from cdpr_ti.agent.ddpg import Actor, Policy, RunningNorm
from cdpr_ti.atomic import atomic_torch_save, atomic_write, atomic_write_bytes
from cdpr_ti.config import Config, to_toml
from cdpr_ti.envs.observation import observation_layout
from cdpr_ti.run_dir import (BEST_POLICY_FILE, CONFIG_FILE, POLICY_FILE, RunFileError, load_policy_blob,  # noqa: F401
                             policy_blob, policy_file, read_config)

ONNX_INPUT, ONNX_OUTPUT = "observations", "actions"


class Agent:
    """Observations (B, obs_dim) or (obs_dim,) float -> normalized rope commands in [-1, 1], same shape family.

    The observation layout is :mod:`cdpr_ti.envs.observation`'s for ``self.config``.
    """

    def __init__(self, policy: Policy, config: Config):
        self.policy = policy.eval()
        self.config = config

    @property
    def obs_dim(self) -> int:
        return self.policy.norm.mean.numel()

    @property
    def act_dim(self) -> int:
        return self.policy.actor.net[-1].out_features

    @classmethod
    def load(cls, run_dir: str | Path, which: str = "last") -> "Agent":
        """The latest policy of a run (``which="last"``) or the best-scoring one (``"best"``).

        Raises FileNotFoundError (no such file), ``RunFileError`` (a file that does not load; names it) or
        ``ConfigError`` (config.toml's fields)."""
        run_dir = Path(run_dir)
        path = run_dir / policy_file(which)
        if not path.is_file():
            raise FileNotFoundError(f"no trained policy at {path} (is {run_dir} a cdpr-ti run directory?)")
        cfg = read_config(run_dir)
        blob = load_policy_blob(path)
        try:
            policy = Policy(RunningNorm(blob["obs_dim"]), Actor(blob["obs_dim"], blob["act_dim"], blob["hidden"]))
            policy.load_state_dict(blob["state"])
        except (RuntimeError, TypeError, ValueError, KeyError) as e:
            raise RunFileError(path, f"the weights do not fit their recorded sizes ({str(e).splitlines()[0]})") from None
        return cls(policy, cfg)

    @staticmethod
    def save_policy(policy: Policy, obs_dim: int, act_dim: int, hidden: list[int], path: Path) -> None:
        atomic_torch_save(policy_blob(policy, obs_dim, act_dim, hidden), path)

    @torch.no_grad()
    def act(self, observations) -> np.ndarray:
        obs = torch.as_tensor(np.asarray(observations, dtype=np.float32))
        single = obs.ndim == 1
        out = self.policy(obs[None] if single else obs).numpy()
        return out[0] if single else out

    def export_torchscript(self, path: str | Path) -> Path:
        """A TorchScript file loadable from C++/C# (libtorch) with no Python: forward(obs (B, obs_dim)) -> (B, act_dim)."""
        scripted = torch.jit.script(self.policy)
        return atomic_write(path, lambda f: torch.jit.save(scripted, f))

    def export_onnx(self, path: str | Path) -> Path:
        """An ONNX file for ONNX Runtime (C#: Microsoft.ML.OnnxRuntime) or any ONNX runtime, no Python needed.

        Input ``"observations"`` (batch, obs_dim) float32, any batch size; output ``"actions"`` (batch, act_dim)
        in [-1, 1]. The observation normalizer is inside the graph: feed raw observations as the environment makes
        them. The model's metadata_props hold obs_dim, act_dim, the observation layout, action_bound (m per step
        for an action of 1), the target and the run's whole configuration as TOML. Needs ``onnx`` and ``onnxscript``
        (``pip install "cdpr-ti[export]"``).
        """
        try:
            import onnx
            import onnxscript  # noqa: F401  (the exporter's translation library; torch imports it lazily)
        except ImportError as e:
            raise ImportError(f"ONNX export needs the onnx and onnxscript packages (pip install \"cdpr-ti[export]\"): {e}") from e
        path = Path(path)
        param = next(self.policy.parameters())
        example = torch.zeros(2, self.obs_dim, dtype=torch.float32, device=param.device)  # 2: export specializes size 1
        # The torch.export-based exporter (dynamo=True): the default and the recommended one since torch 2.9. The
        # TorchScript-based one (dynamo=False, dynamic_axes) gives the same graph here but warns that it will be
        # removed, like torch.jit itself. The batch axis is made dynamic with dynamic_shapes, this exporter's way.
        # Its log about torchvision ops and torch-internal deprecation warnings are noise for this model: muted.
        registration_log = logging.getLogger("torch.onnx._internal.exporter._registration")
        level = registration_log.level
        registration_log.setLevel(logging.ERROR)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FutureWarning)
                warnings.simplefilter("ignore", DeprecationWarning)
                program = torch.onnx.export(
                    self.policy.eval(), (example,), dynamo=True, input_names=[ONNX_INPUT], output_names=[ONNX_OUTPUT],
                    dynamic_shapes=({0: torch.export.Dim("batch")},), verbose=False,
                )
        finally:
            registration_log.setLevel(level)
        model = program.model_proto
        model.doc_string = (f"cdpr-ti driver: {ONNX_INPUT} (batch, {self.obs_dim}) float32 -> {ONNX_OUTPUT} "
                            f"(batch, {self.act_dim}) in [-1, 1], one normalized command per rope")
        onnx.helper.set_model_props(model, onnx_metadata(self.config, self.obs_dim, self.act_dim))
        return atomic_write_bytes(path, model.SerializeToString())


def onnx_metadata(cfg: Config, obs_dim: int, act_dim: int) -> dict[str, str]:
    """The metadata_props of an exported ONNX driver (read in C# from InferenceSession.ModelMetadata.CustomMetadataMap)."""
    size, layout = observation_layout(cfg)
    meta = {"cdpr_ti.obs_dim": str(obs_dim), "cdpr_ti.act_dim": str(act_dim),
            "cdpr_ti.action_bound": f"{cfg.environment.action_bound:g}",
            "cdpr_ti.target": ",".join(f"{v:g}" for v in cfg.environment.target),
            "cdpr_ti.action_meaning": cfg.environment.action_meaning,
            "cdpr_ti.winch_acceleration": ("none" if cfg.environment.winch_acceleration is None
                                           else f"{cfg.environment.winch_acceleration:g}"),
            "cdpr_ti.config": to_toml(cfg)}
    if size == obs_dim:  # a policy that does not fit its config.toml gets no layout rather than a wrong one
        meta["cdpr_ti.observation"] = layout
    return meta
