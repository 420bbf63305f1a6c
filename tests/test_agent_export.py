"""Exported drivers (``Agent.export_onnx``), run in an independent runtime (onnxruntime) against the torch policy."""

import sys

import numpy as np
import onnxruntime as ort
import pytest
import torch

from conftest import PAPER, fixed_policy
from cdpr_ti.envs.observation import observation_layout
from cdpr_ti.config import load_config
from cdpr_ti.envs.task import DriveTask


@pytest.fixture(scope="module")
def agent():
    """A seeded untrained policy of the paper's shape whose normalizer is far from the identity."""
    obs_dim, _ = observation_layout(PAPER)
    agent = fixed_policy(obs_dim, PAPER.mechanism.num_cables)
    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():
        agent.policy.norm.mean.copy_(torch.randn(obs_dim, generator=gen))
        agent.policy.norm.var.copy_(torch.rand(obs_dim, generator=gen) * 4 + 0.01)
        agent.policy.norm.count.fill_(1000.0)
    return agent


@pytest.fixture(scope="module")
def session(agent, tmp_path_factory):
    folder = tmp_path_factory.mktemp("export")
    path = agent.export_onnx(folder / "sub" / "policy.onnx")  # a missing folder is created
    assert path == folder / "sub" / "policy.onnx" and sorted(p.name for p in path.parent.iterdir()) == ["policy.onnx"]
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def test_onnx_graph_has_named_float_input_and_output_with_a_dynamic_batch(agent, session):
    (inp,), (outp,) = session.get_inputs(), session.get_outputs()
    assert (inp.name, inp.type, outp.name, outp.type) == ("observations", "tensor(float)", "actions", "tensor(float)")
    assert isinstance(inp.shape[0], str) and inp.shape[1] == agent.obs_dim == 44
    assert isinstance(outp.shape[0], str) and outp.shape[1] == agent.act_dim == 8


@pytest.mark.parametrize("batch", [1, 37])
def test_onnxruntime_gives_the_torch_actions(agent, session, batch):
    rng = np.random.default_rng(batch)
    obs = rng.normal(0.0, 2.0, (batch, agent.obs_dim)).astype(np.float32)
    obs[:, :3] *= 50  # far outside the running statistics: the normalizer's +-10 clip is in the graph too
    (actions,) = session.run(None, {"observations": obs})
    assert actions.shape == (batch, agent.act_dim) and actions.dtype == np.float32
    np.testing.assert_allclose(actions, agent.act(obs), atol=1e-5, rtol=0)
    assert np.all(np.abs(actions) <= 1.0)
    assert np.abs(actions).max() > 0.05  # not a trivially constant output


def test_onnx_metadata_describes_the_driver(agent, session):
    meta = session.get_modelmeta()
    props = meta.custom_metadata_map
    assert props["cdpr_ti.obs_dim"] == "44" and props["cdpr_ti.act_dim"] == "8"
    assert props["cdpr_ti.action_bound"] == "0.003" and props["cdpr_ti.target"] == "0.8,0,0.75"
    assert props["cdpr_ti.action_meaning"] == "rope_step" and props["cdpr_ti.winch_acceleration"] == "none"
    assert props["cdpr_ti.observation"].startswith("2 frames of 22, newest first")
    assert "[mechanism]" in props["cdpr_ti.config"]
    assert "(batch, 44)" in meta.description


@pytest.mark.parametrize("preset", ["paper", "planar4"])
@pytest.mark.parametrize("extras", [False, True])
def test_observation_layout_counts_what_the_environment_builds(preset, extras):
    overrides = {"environment.observation.history": 2, "environment.observation.include_rope_commands": True,
                 "environment.observation.include_actions": False,
                 "environment.observation.rope_model": ["law"]} if extras else {}
    cfg = load_config(preset=preset, overrides=overrides)
    size, text = observation_layout(cfg)
    assert size == DriveTask(cfg, 1).obs_dim
    assert ("on x,z,beta (3)" in text) == (preset == "planar4")
    assert ("cumulative rope commands" in text) == extras and ("previous action" in text) != extras
    assert ("rope model" in text) == extras


def test_missing_exporter_packages_are_named(agent, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxscript", None)  # as if not installed: importing it raises ImportError
    with pytest.raises(ImportError, match=r"onnxscript.*cdpr-ti\[export\]"):
        agent.export_onnx(tmp_path / "policy.onnx")
    assert not list(tmp_path.iterdir())
