"""DDPG in plain torch, in the manner of a CleanRL single-file agent (read it top to bottom).

Pieces: an observation normalizer shared by all networks, actor and critic MLPs with target copies
updated softly (tau), a replay buffer preallocated as tensors, per-robot exploration noise
(Ornstein-Uhlenbeck or Gaussian) whose std decays as std *= (1 - decay) per step, and the update:

    y = r + gamma * (1 - terminated) * Q'(s', mu'(s'))      # bootstrap on truncation, never on termination
    critic: minimize (Q(s, a) - y)^2;  actor: maximize Q(s, mu(s));  targets: theta' <- tau theta + (1 - tau) theta'

TD3's three changes are settings of the same update (Fujimoto et al. 2018), each off in plain DDPG:
    twin_critics:       two critics; y uses min(Q1', Q2'); the actor climbs Q1
    target_noise:       a' = clip(mu'(s') + clip(N(0, target_noise), +-target_noise_clip), -1, 1)
    policy_delay:       actor and target networks are updated every policy_delay-th critic update
and grad_clip (max global gradient norm of each network, 0: off) guards both optimizers.

Shapes: observations (B, obs_dim) float32, actions (B, act_dim) in [-1, 1].
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class RunningNorm(nn.Module):
    """Running mean / variance of observations (parallel Welford); normalize(x) = clip((x - mean) / std, +-10)."""

    def __init__(self, dim: int, eps: float = 1e-8):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.tensor(0.0))
        self.eps = eps

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.to(self.mean)
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        total = self.count + n
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean += delta * n / total
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / torch.sqrt(self.var + self.eps)).clamp(-10.0, 10.0)


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """mu(s): normalized observation -> action in [-1, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]):
        super().__init__()
        self.net = mlp([obs_dim, *hidden, act_dim])

    def forward(self, obs_n: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs_n))


class Critic(nn.Module):
    """Q(s, a): normalized observation and action -> value (B,)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]):
        super().__init__()
        self.net = mlp([obs_dim + act_dim, *hidden, 1])

    def forward(self, obs_n: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs_n, action], dim=-1)).squeeze(-1)


class Policy(nn.Module):
    """What a controller needs: raw observation (B, obs_dim) -> action (B, act_dim). Scriptable."""

    def __init__(self, norm: RunningNorm, actor: Actor):
        super().__init__()
        self.norm, self.actor = norm, actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(self.norm(obs))


class ReplayBuffer:
    """Ring buffer of transitions preallocated on ``device``; capacity in transitions.

    One float32 row per transition, ``obs | action | reward | next_obs | terminated`` (``row_floats`` values;
    ``obs``, ``action`` ... are column views of it). Transition ``g`` of the run (``added`` so far) sits in
    slot ``g % capacity``; the rows of transitions ``g0 .. g1 - 1`` still held are ``rows(g0, g1)``, which is what
    a checkpoint stores (each transition once) and ``restore`` puts back.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: torch.device):
        self.capacity, self.device = capacity, device
        self.row_floats = 2 * obs_dim + act_dim + 2
        self.data = torch.zeros((capacity, self.row_floats), dtype=torch.float32, device=device)
        a, r = obs_dim, obs_dim + act_dim
        self.obs, self.action, self.reward = self.data[:, :a], self.data[:, a:r], self.data[:, r]
        self.next_obs, self.terminated = self.data[:, r + 1:r + 1 + obs_dim], self.data[:, -1]
        self.added = 0

    @property
    def pos(self) -> int:
        """The slot the next transition goes to."""
        return self.added % self.capacity

    @property
    def size(self) -> int:
        """Transitions held."""
        return min(self.added, self.capacity)

    def add(self, obs, action, reward, next_obs, terminated) -> None:
        """Append a batch of B transitions (B <= capacity), wrapping around."""
        b = obs.shape[0]
        idx = (torch.arange(b, device=self.device) + self.pos) % self.capacity
        self.obs[idx] = obs.to(self.device, torch.float32)
        self.action[idx] = action.to(self.device, torch.float32)
        self.reward[idx] = reward.to(self.device, torch.float32)
        self.next_obs[idx] = next_obs.to(self.device, torch.float32)
        self.terminated[idx] = terminated.to(self.device, torch.float32)
        self.added += b

    def sample(self, batch_size: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
        idx = torch.randint(0, self.size, (batch_size,), generator=generator, device="cpu").to(self.device)
        return self.obs[idx], self.action[idx], self.reward[idx], self.next_obs[idx], self.terminated[idx]

    def _slots(self, first: int, stop: int) -> torch.Tensor:
        if not self.added - self.size <= first <= stop <= self.added:
            raise ValueError(f"transitions {first}..{stop - 1} are not held (held: {self.added - self.size}..{self.added - 1})")
        return torch.arange(first, stop, device=self.device) % self.capacity

    def rows(self, first: int, stop: int) -> torch.Tensor:
        """Transitions ``first .. stop - 1`` of the run as CPU rows (stop - first, row_floats)."""
        return self.data[self._slots(first, stop)].cpu()

    def restore(self, rows: torch.Tensor, added: int) -> None:
        """Refill from the last ``len(rows)`` transitions of a run that had added ``added`` (<= capacity rows)."""
        self.added = added
        self.data[self._slots(added - rows.shape[0], added)] = rows.to(self.device, torch.float32)


class ExplorationNoise:
    """Per-robot noise (N, act_dim): Gaussian, or Ornstein-Uhlenbeck x += -theta x + std * eps (mean 0).

    The std decays as std *= (1 - decay) per step, down to ``min_std``.
    """

    def __init__(self, kind: str, num_envs: int, act_dim: int, std: float, decay: float, min_std: float,
                 theta: float, generator: torch.Generator):
        self.kind, self.std, self.decay, self.min_std, self.theta = kind, std, decay, min_std, theta
        self.gen = generator
        self.state = torch.zeros((num_envs, act_dim))

    def sample(self) -> torch.Tensor:
        eps = torch.randn(self.state.shape, generator=self.gen)
        if self.kind == "ou":
            self.state += -self.theta * self.state + self.std * eps
            out = self.state.clone()
        else:
            out = self.std * eps
        self.std = max(self.min_std, self.std * (1.0 - self.decay))
        return out

    def reset(self, mask: torch.Tensor) -> None:
        self.state[mask] = 0.0


def smoothed_target_action(next_action: torch.Tensor, std: float, clip: float, generator: torch.Generator | None = None):
    """TD3 target policy smoothing: mu'(s') + clip(N(0, std), +-clip), then clipped to the action range [-1, 1]."""
    if std <= 0:
        return next_action
    eps = torch.randn(next_action.shape, generator=generator, device="cpu").to(next_action)
    return (next_action + (eps * std).clamp(-clip, clip)).clamp(-1.0, 1.0)


def td_target(reward, next_q, terminated, gamma: float) -> torch.Tensor:
    """r + gamma (1 - terminated) Q'(s', mu'(s')): truncated transitions carry their real next observation and
    are bootstrapped; terminated ones are not."""
    return reward + gamma * (1.0 - terminated) * next_q


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """theta' <- tau theta + (1 - tau) theta'."""
    for t, s in zip(target.parameters(), source.parameters()):
        t.lerp_(s, tau)


def clip_gradients(module: nn.Module, max_norm: float) -> None:
    if max_norm > 0:
        nn.utils.clip_grad_norm_(module.parameters(), max_norm)


class DDPG:
    """Actor, critic (or twin critics), their targets and optimizers, sharing one observation normalizer."""

    def __init__(self, obs_dim: int, act_dim: int, agent_cfg, device: torch.device, generator: torch.Generator | None = None):
        self.cfg, self.device = agent_cfg, device
        self.gen = generator  # draws the target policy smoothing noise
        self.norm = RunningNorm(obs_dim).to(device)
        self.actor = Actor(obs_dim, act_dim, agent_cfg.hidden).to(device)
        self.critic = Critic(obs_dim, act_dim, agent_cfg.hidden).to(device)
        # The second critic of TD3 (None in plain DDPG); it only ever enters through min(Q1', Q2') in the target.
        self.critic2 = Critic(obs_dim, act_dim, agent_cfg.hidden).to(device) if agent_cfg.twin_critics else None
        self.actor_target = copy.deepcopy(self.actor)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic2_target = copy.deepcopy(self.critic2)
        # fused: one kernel per Adam step instead of several per weight (0.71x of the default's time on CPU).
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=agent_cfg.actor_lr, fused=True)
        critic_params = list(self.critic.parameters()) + (list(self.critic2.parameters()) if self.critic2 else [])
        self.critic_opt = torch.optim.Adam(critic_params, lr=agent_cfg.critic_lr, fused=True)
        self.num_updates = 0

    def policy(self) -> Policy:
        return Policy(self.norm, self.actor)

    def target_policy(self) -> Policy:
        """The target actor (a Polyak average of past actors) as a policy."""
        return Policy(self.norm, self.actor_target)

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(self.norm(obs.to(self.device, torch.float32)))

    @torch.no_grad()
    def target_value(self, reward, next_obs_n, terminated) -> torch.Tensor:
        """y = r + gamma (1 - terminated) Q'(s', a'), with a' smoothed and Q' = min(Q1', Q2') when configured."""
        next_action = self.actor_target(next_obs_n)
        next_action = smoothed_target_action(next_action, self.cfg.target_noise, self.cfg.target_noise_clip, self.gen)
        next_q = self.critic_target(next_obs_n, next_action)
        if self.critic2 is not None:
            next_q = torch.minimum(next_q, self.critic2_target(next_obs_n, next_action))
        return td_target(reward, next_q, terminated, self.cfg.gamma)

    def update(self, obs, action, reward, next_obs, terminated) -> dict[str, float]:
        obs_n, next_n = self.norm(obs), self.norm(next_obs)
        y = self.target_value(reward, next_n, terminated)
        critic_loss = ((self.critic(obs_n, action) - y) ** 2).mean()
        if self.critic2 is not None:
            critic_loss = critic_loss + ((self.critic2(obs_n, action) - y) ** 2).mean()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        clip_gradients(self.critic, self.cfg.grad_clip)
        if self.critic2 is not None:
            clip_gradients(self.critic2, self.cfg.grad_clip)
        self.critic_opt.step()
        self.num_updates += 1
        out = {"critic_loss": critic_loss.item()}
        if self.num_updates % self.cfg.policy_delay == 0:  # delayed policy and target updates (1: every step)
            # The critic's weights are frozen for the actor step: their gradients would only be discarded.
            self.critic.requires_grad_(False)
            actor_loss = -self.critic(obs_n, self.actor(obs_n)).mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.critic.requires_grad_(True)
            clip_gradients(self.actor, self.cfg.grad_clip)
            self.actor_opt.step()
            soft_update(self.actor_target, self.actor, self.cfg.tau)
            soft_update(self.critic_target, self.critic, self.cfg.tau)
            if self.critic2 is not None:
                soft_update(self.critic2_target, self.critic2, self.cfg.tau)
            out["actor_loss"] = actor_loss.item()
        return out

    def _parts(self) -> tuple[str, ...]:
        twin = ("critic2", "critic2_target") if self.critic2 is not None else ()
        return ("norm", "actor", "critic", "actor_target", "critic_target", *twin, "actor_opt", "critic_opt")

    def state_dict(self) -> dict:
        return {**{key: getattr(self, key).state_dict() for key in self._parts()}, "num_updates": self.num_updates}

    def load_state_dict(self, state: dict) -> None:
        missing = [key for key in self._parts() if key not in state]
        if missing:
            raise ValueError(f"the checkpoint has no {', '.join(missing)}: it was written with other agent settings "
                             "(e.g. agent.twin_critics = false before TD3 became the default); set them in the run's config.toml")
        for key in self._parts():
            getattr(self, key).load_state_dict(state[key])
        self.num_updates = state.get("num_updates", 0)
