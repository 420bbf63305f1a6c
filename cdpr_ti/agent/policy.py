"""A trained driver, usable without the training code: ``Agent.load(run_dir).act(observations)``."""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import numpy as np
import torch

from cdpr_ti.agent.ddpg import Actor, Policy, RunningNorm
from cdpr_ti.atomic import atomic_write_bytes, temporary_beside
from cdpr_ti.config import Config, load_config, to_toml
from cdpr_ti.sim.geometry import active_axes

POLICY_FILE = "policy.pt"
BEST_POLICY_FILE = "best_policy.pt"
CONFIG_FILE = "config.toml"
ONNX_INPUT, ONNX_OUTPUT = "observations", "actions"
AXIS_NAMES = ("x", "y", "z", "alpha", "beta", "gamma")


class Agent:
    """Observations (B, obs_dim) or (obs_dim,) float -> normalized rope commands in [-1, 1], same shape family.

    The observation layout is the environment's (``cdpr_ti.envs``) for ``self.config``.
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
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = temporary_beside(path)
        try:
            scripted.save(str(tmp))
            tmp.replace(path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return path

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


def observation_layout(cfg: Config) -> tuple[int, str]:
    """(size, description) of the observation vector that ``cdpr_ti.envs.task.DriveTask`` builds for ``cfg``."""
    mech, obs = cfg.mechanism, cfg.environment.observation
    axes = [AXIS_NAMES[i] for i in active_axes(mech.dof)]
    n = mech.num_cables
    parts = [f"pose offset from Pos0 / Pos_b on {','.join(axes)} ({len(axes)})",
             f"rope tensions mapped [{mech.tension_min:g}, {mech.tension_max:g}] N -> [-1, 1] ({n})"]
    if obs.include_rope_commands:
        parts.append(f"cumulative rope commands / Pos_b[0] ({n})")
    if obs.include_actions:
        parts.append(f"previous action ({n})")
    frame = len(axes) + n * (1 + obs.include_rope_commands + obs.include_actions)
    frames = 1 + obs.history
    return frame * frames, f"{frames} frames of {frame}, newest first; a frame: " + "; ".join(parts)


def onnx_metadata(cfg: Config, obs_dim: int, act_dim: int) -> dict[str, str]:
    """The metadata_props of an exported ONNX driver (read in C# from InferenceSession.ModelMetadata.CustomMetadataMap)."""
    size, layout = observation_layout(cfg)
    meta = {"cdpr_ti.obs_dim": str(obs_dim), "cdpr_ti.act_dim": str(act_dim),
            "cdpr_ti.action_bound": f"{cfg.environment.action_bound:g}",
            "cdpr_ti.target": ",".join(f"{v:g}" for v in cfg.environment.target),
            "cdpr_ti.config": to_toml(cfg)}
    if size == obs_dim:  # a policy that does not fit its config.toml gets no layout rather than a wrong one
        meta["cdpr_ti.observation"] = layout
    return meta


def atomic_torch_save(obj, path: Path) -> None:
    """torch.save to a temporary file in the same folder, then rename over ``path`` (never a half-written file)."""
    path = Path(path)
    tmp = temporary_beside(path)
    torch.save(obj, tmp)
    tmp.replace(path)
