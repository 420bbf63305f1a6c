"""The DDPG parts, each against arithmetic done by hand."""

import numpy as np
import pytest
import torch

from cdpr_ti.agent.ddpg import (
    DDPG, ExplorationNoise, ReplayBuffer, RunningNorm, clip_gradients, smoothed_target_action, soft_update, td_target,
)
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
    # The rows still held are transitions 1 .. 5 of the six, in order of arrival (the ring's slots 1 .. 4, then 0).
    rows = buf.rows(1, 6)
    assert rows[:, 0].tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]
    torch.testing.assert_close(rows, buf.data[[1, 2, 3, 4, 0]])
    with pytest.raises(ValueError, match="not held"):
        buf.rows(0, 6)  # transition 0 was overwritten
    restored = ReplayBuffer(5, 2, 1, torch.device("cpu"))
    restored.restore(rows, 6)
    torch.testing.assert_close(restored.data, buf.data)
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


def constant_output(critic, value: float) -> None:
    """Make a critic answer ``value`` for every input: last layer weights 0, bias value."""
    last = critic.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(value)


def test_twin_critic_target_takes_the_smaller_value():
    cfg = load_config(overrides={"agent.hidden": [8], "agent.twin_critics": True, "agent.gamma": 0.5})
    agent = DDPG(3, 2, cfg.agent, torch.device("cpu"))
    constant_output(agent.critic_target, 3.0)
    constant_output(agent.critic2_target, 5.0)
    y = agent.target_value(torch.tensor([1.0, 1.0]), torch.zeros(2, 3), torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(y, torch.tensor([1.0 + 0.5 * 3.0, 1.0]))  # min(3, 5) = 3; terminated: r only
    constant_output(agent.critic2_target, -4.0)
    y = agent.target_value(torch.tensor([1.0]), torch.zeros(1, 3), torch.tensor([0.0]))
    torch.testing.assert_close(y, torch.tensor([1.0 + 0.5 * -4.0]))
    plain = load_config(overrides={"agent.hidden": [8], "agent.gamma": 0.5, "agent.twin_critics": False})
    single = DDPG(3, 2, plain.agent, torch.device("cpu"))
    assert single.critic2 is None
    constant_output(single.critic_target, 3.0)
    torch.testing.assert_close(single.target_value(torch.tensor([1.0]), torch.zeros(1, 3), torch.tensor([0.0])),
                               torch.tensor([2.5]))


def test_target_policy_smoothing_is_clipped_twice():
    gen = torch.Generator().manual_seed(0)
    a = torch.tensor([[0.5, 0.95, -0.9]]).repeat(4000, 1)
    out = smoothed_target_action(a, std=10.0, clip=0.2, generator=gen)  # huge std: almost every draw clips
    lo, hi = out.min(0).values, out.max(0).values
    torch.testing.assert_close(lo, torch.tensor([0.3, 0.75, -1.0]))  # 0.5 - 0.2, 0.95 - 0.2, max(-1.1, -1)
    torch.testing.assert_close(hi, torch.tensor([0.7, 1.0, -0.7]))  # 0.5 + 0.2, min(1.15, 1), -0.9 + 0.2
    small = smoothed_target_action(a, std=0.01, clip=0.5, generator=gen)[:, 0]
    assert small.std().item() == pytest.approx(0.01, rel=0.1) and small.mean().item() == pytest.approx(0.5, abs=1e-3)
    torch.testing.assert_close(smoothed_target_action(a, std=0.0, clip=0.5), a)  # off


def test_delayed_policy_updates_move_actor_and_targets_every_kth_step():
    cfg = load_config(overrides={"agent.hidden": [8], "agent.twin_critics": True, "agent.policy_delay": 3})
    torch.manual_seed(0)
    agent = DDPG(3, 2, cfg.agent, torch.device("cpu"))
    gen = torch.Generator().manual_seed(1)
    batch = (torch.randn(16, 3, generator=gen), torch.rand(16, 2, generator=gen) * 2 - 1, torch.randn(16, generator=gen),
             torch.randn(16, 3, generator=gen), torch.zeros(16))
    snap = lambda m: [p.detach().clone() for p in m.parameters()]  # noqa: E731
    same = lambda m, ps: all(torch.equal(p, q) for p, q in zip(m.parameters(), ps))  # noqa: E731
    for k in (1, 2, 3, 4, 5, 6):
        actor, critic, critic2 = snap(agent.actor), snap(agent.critic), snap(agent.critic2)
        targets = [snap(agent.actor_target), snap(agent.critic_target), snap(agent.critic2_target)]
        out = agent.update(*batch)
        assert not same(agent.critic, critic) and not same(agent.critic2, critic2)  # critics: every update
        moved = k % 3 == 0
        assert same(agent.actor, actor) != moved and ("actor_loss" in out) == moved
        for net, before in zip((agent.actor_target, agent.critic_target, agent.critic2_target), targets):
            assert same(net, before) != moved
    restored = DDPG(3, 2, cfg.agent, torch.device("cpu"))
    restored.load_state_dict(agent.state_dict())
    assert restored.num_updates == 6
    assert same(restored.critic2_target, snap(agent.critic2_target))


def test_gradient_clipping_caps_the_global_norm():
    net = torch.nn.Linear(2, 1)
    net.weight.grad = torch.tensor([[3.0, 0.0]])
    net.bias.grad = torch.tensor([4.0])  # global norm 5
    clip_gradients(net, 1.0)
    torch.testing.assert_close(net.weight.grad, torch.tensor([[0.6, 0.0]]))
    torch.testing.assert_close(net.bias.grad, torch.tensor([0.8]))
    clip_gradients(net, 0.0)  # off
    torch.testing.assert_close(net.bias.grad, torch.tensor([0.8]))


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


def test_checkpoint_of_a_plain_ddpg_agent_is_refused_clearly_by_a_twin_critic_agent():
    plain = DDPG(10, 8, load_config(overrides=["agent.twin_critics=false"]).agent, torch.device("cpu"))
    twin = DDPG(10, 8, load_config().agent, torch.device("cpu"))
    with pytest.raises(ValueError, match="agent.twin_critics"):
        twin.load_state_dict(plain.state_dict())
