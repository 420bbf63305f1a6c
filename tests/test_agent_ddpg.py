"""The DDPG parts, each against arithmetic done by hand."""

import numpy as np
import pytest
import torch

from cdpr_ti.agent.ddpg import DDPG, ExplorationNoise, ReplayBuffer, RunningNorm, soft_update, td_target
from cdpr_ti.agent.policy import Agent
from cdpr_ti.config import load_config


def test_soft_update_is_a_convex_combination():
    target, source = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = [p.detach().clone() for p in target.parameters()]
    soft_update(target, source, 0.1)
    for t, b, s in zip(target.parameters(), before, source.parameters()):
        torch.testing.assert_close(t, 0.1 * s + 0.9 * b)


def test_td_target_bootstraps_on_truncation_not_on_termination():
    reward = torch.tensor([1.0, 1.0, 1.0])
    next_q = torch.tensor([10.0, 10.0, 10.0])
    terminated = torch.tensor([0.0, 1.0, 0.0])  # third: truncated (time limit) -> still bootstrapped
    torch.testing.assert_close(td_target(reward, next_q, terminated, 1.0), torch.tensor([11.0, 1.0, 11.0]))
    torch.testing.assert_close(td_target(reward, next_q, terminated, 0.5), torch.tensor([6.0, 1.0, 6.0]))


def test_replay_buffer_wraps_around_and_samples_stored_rows():
    buf = ReplayBuffer(5, obs_dim=2, act_dim=1, device=torch.device("cpu"))
    for start in (0, 3):  # 3 + 3 transitions into 5 slots
        rows = torch.arange(start, start + 3, dtype=torch.float32)
        buf.add(rows[:, None].repeat(1, 2), rows[:, None], rows, rows[:, None].repeat(1, 2) + 100, rows * 0)
    assert buf.size == 5 and buf.pos == 1
    assert buf.obs[:, 0].tolist() == [5.0, 1.0, 2.0, 3.0, 4.0]  # row 0 overwritten by transition 5
    obs, act, rew, nxt, term = buf.sample(64, torch.Generator().manual_seed(0))
    assert set(rew.tolist()) <= {1.0, 2.0, 3.0, 4.0, 5.0}
    torch.testing.assert_close(obs[:, 0], rew)
    torch.testing.assert_close(nxt[:, 0], rew + 100)
    restored = ReplayBuffer(5, 2, 1, torch.device("cpu"))
    restored.load_state_dict(buf.state_dict())
    torch.testing.assert_close(restored.obs, buf.obs)
    assert (restored.pos, restored.size) == (1, 5)


def test_noise_decays_per_step_and_ou_reverts():
    gen = torch.Generator().manual_seed(0)
    gauss = ExplorationNoise("gaussian", 4, 3, std=0.3, decay=0.1, min_std=0.2, theta=0.15, generator=gen)
    gauss.sample()
    assert gauss.std == pytest.approx(0.27)
    for _ in range(10):
        gauss.sample()
    assert gauss.std == 0.2  # floor
    ou = ExplorationNoise("ou", 2000, 1, std=0.3, decay=0.0, min_std=0.0, theta=0.15, generator=gen)
    samples = torch.stack([ou.sample() for _ in range(300)])
    # Stationary OU x' = (1 - theta) x + std eps: variance std^2 / (1 - (1 - theta)^2), lag-1 correlation 1 - theta.
    var = 0.3**2 / (1 - 0.85**2)
    assert samples[100:].var().item() == pytest.approx(var, rel=0.05)
    corr = torch.corrcoef(torch.stack([samples[100:-1].flatten(), samples[101:].flatten()]))[0, 1]
    assert corr.item() == pytest.approx(0.85, abs=0.02)
    ou.reset(torch.tensor([True] + [False] * 1999))
    assert ou.state[0].abs().sum() == 0 and ou.state[1:].abs().sum() > 0


def test_running_norm_matches_numpy_statistics():
    rng = np.random.default_rng(0)
    data = rng.normal([1.0, -2.0], [3.0, 0.5], (1000, 2)).astype(np.float32)
    norm = RunningNorm(2)
    for chunk in np.array_split(data, 7):
        norm.update(torch.as_tensor(chunk))
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(norm.var.numpy(), data.var(0), rtol=1e-4)
    z = norm(torch.as_tensor(data)).numpy()
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-4)


def test_critic_learns_a_known_value_and_actor_climbs_it():
    """One-step problem r = -(a - 0.5)^2 (terminal): Q -> r and the actor's action -> 0.5."""
    cfg = load_config(overrides={"agent.hidden": [32, 32], "agent.actor_lr": 3e-3, "agent.critic_lr": 3e-3})
    torch.manual_seed(0)
    agent = DDPG(1, 1, cfg.agent, torch.device("cpu"))
    gen = torch.Generator().manual_seed(1)
    for _ in range(1500):
        obs = torch.zeros(64, 1)
        act = torch.rand(64, 1, generator=gen) * 2 - 1
        rew = -((act[:, 0] - 0.5) ** 2)
        agent.update(obs, act, rew, obs, torch.ones(64))
    assert agent.act(torch.zeros(1, 1)).item() == pytest.approx(0.5, abs=0.1)


def test_save_load_round_trip_gives_identical_actions(tmp_path):
    cfg = load_config(overrides={"agent.hidden": [16]})
    agent = DDPG(14, 8, cfg.agent, torch.device("cpu"))
    agent.norm.update(torch.randn(100, 14))
    (tmp_path / "config.toml").write_text(__import__("cdpr_ti.config", fromlist=["to_toml"]).to_toml(cfg))
    Agent.save_policy(agent.policy(), 14, 8, cfg.agent.hidden, tmp_path / "policy.pt")
    loaded = Agent.load(tmp_path)
    obs = np.random.default_rng(0).normal(size=(5, 14)).astype(np.float32)
    expected = agent.act(torch.as_tensor(obs)).numpy()
    np.testing.assert_array_equal(loaded.act(obs), expected)
    np.testing.assert_allclose(loaded.act(obs[0]), expected[0], atol=1e-6)  # batch of 1: another matmul path
    scripted = torch.jit.load(str(loaded.export_torchscript(tmp_path / "policy.ts")))
    np.testing.assert_allclose(scripted(torch.as_tensor(obs)).detach().numpy(), expected, atol=1e-6)


def test_loading_a_missing_run_names_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="policy.pt"):
        Agent.load(tmp_path)
