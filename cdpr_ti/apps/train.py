"""``cdpr-ti train``: DDPG against the native vector environment, with checkpoints, resume and metrics.

Run directory: config.toml (resolved), policy.pt (latest actor + normalizer, for ``Agent.load``),
best_policy.pt (the best-scoring policy of all evaluations: the latest actor, the averaged target actor or a
slower average of the actor kept for evaluation only),
critic.pt, checkpoint.pt (everything needed to resume), metrics.jsonl (one row per evaluation), summary.json
(final and best drive quality). Every file is written atomically.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from cdpr_ti.agent.ddpg import DDPG, ExplorationNoise, Policy, ReplayBuffer, soft_update
from cdpr_ti.agent.policy import BEST_POLICY_FILE, CONFIG_FILE, POLICY_FILE, Agent, atomic_torch_save
from cdpr_ti.apps.drive_quality import drive, drive_config, evaluation_anchors, policy_controller, quality
from cdpr_ti.atomic import atomic_write_text
from cdpr_ti.config import Config, load_config, make_config, to_toml
from cdpr_ti.envs.vector import CDPRVectorEnv

PAPER_TARGETS = [(0.8, 0.0, 0.75), (0.0, 0.8, 0.75), (0.4, -0.4, 0.75), (-0.4, -0.4, 0.75)]


@dataclass
class Progress:
    """What the progress bar shows."""

    steps: int
    total: int
    episodes: int
    steps_per_second: float
    recent_return: float
    quality: dict | None


def training_config(cfg: Config) -> Config:
    """The environment settings while training: ``training.termination``, compensator per ``training.compensator``,
    fixed nominal anchors or per-episode redraws as ``training.anchors`` says."""
    tr = cfg.training
    return make_config(cfg, overrides={
        "environment.termination": tr.termination,
        "compensator.mode": "always" if tr.compensator else "off",
        "randomization.redraw": "reset" if tr.anchors == "per_episode" else "never",
        "randomization.seed": tr.seed,
    })


def score(q: dict, valid_floor: float = 0.0) -> tuple[bool, float]:
    """Rank of a policy's drive quality (higher is better): policies with at least ``valid_floor`` of their
    points valid come first; within each side, valid fraction times progress toward the target (m)."""
    return q["valid_fraction"] >= valid_floor, q["valid_fraction"] * max(q["progress"], 0.0)


def row_qualities(row: dict) -> dict[str, dict]:
    """The drive quality of each policy a metrics.jsonl row scored, in scoring order: the row itself holds the
    latest actor's, ``averaged`` and ``slow_averaged`` the two averages' (when present)."""
    return {"latest": row, **{name: row[name] for name in ("averaged", "slow_averaged") if name in row}}


def evaluate_policy(cfg: Config, act, robots: int, seed: int) -> dict:
    """Drive quality of ``act`` on ``robots`` unknown robots (seeded set) with drive constraints and compensator."""
    dcfg = drive_config(cfg)
    return quality(drive(dcfg, policy_controller(act), evaluation_anchors(dcfg, robots, seed)), dcfg.environment.target)


def train(cfg: Config | None, run_dir: Path, resume: bool = False, on_progress: Callable[[Progress], None] | None = None) -> dict:
    """Train one agent toward ``cfg.environment.target``; returns the final drive-quality summary.

    With ``resume``, the configuration is read from ``run_dir`` (``cfg`` may be None).
    """
    run_dir = Path(run_dir)
    if resume:
        if not (run_dir / "checkpoint.pt").is_file():
            raise FileNotFoundError(f"--resume: no checkpoint.pt in {run_dir}")
        cfg = load_config(path=run_dir / CONFIG_FILE)
    elif (run_dir / "checkpoint.pt").exists() or (run_dir / "metrics.jsonl").exists():
        raise FileExistsError(f"{run_dir} already holds a run: continue it with --resume {run_dir} or choose another --run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / CONFIG_FILE, to_toml(cfg))
    tr, ag = cfg.training, cfg.agent
    device = torch.device("cuda" if tr.device == "cuda" or (tr.device == "auto" and cfg.simulation.arch == "cuda") else "cpu")
    torch.manual_seed(tr.seed)
    gen = torch.Generator().manual_seed(tr.seed)
    tcfg = training_config(cfg)
    nominal = np.repeat(np.asarray(cfg.mechanism.anchors)[None], tr.num_envs, 0)
    env = CDPRVectorEnv(tr.num_envs, config=tcfg, autoreset_mode="same_step",
                        anchors=nominal if tr.anchors == "fixed" else None)
    obs_dim, act_dim = env.single_observation_space.shape[0], env.single_action_space.shape[0]
    agent = DDPG(obs_dim, act_dim, ag, device, generator=gen)
    buffer = ReplayBuffer(min(ag.buffer_size, tr.total_steps), obs_dim, act_dim, device)
    # A slow Polyak average of the actor, scored at every evaluation beside the latest and target actors; it never
    # enters the updates (the TD target uses the target actor), so it changes nothing in the training itself.
    slow_actor = copy.deepcopy(agent.actor) if tr.slow_average_tau > 0 else None
    noise = ExplorationNoise(ag.noise, tr.num_envs, act_dim, ag.noise_std, ag.noise_decay, ag.noise_min_std, ag.ou_theta, gen)
    steps, episodes, update_credit = 0, 0, 0.0
    returns: list[float] = []
    best = None  # {"steps", "actor", quality...} of best_policy.pt
    wall_before = 0.0  # s of training before this process (from the checkpoint when resuming)
    if resume:
        ckpt = torch.load(run_dir / "checkpoint.pt", map_location=device, weights_only=False)
        agent.load_state_dict(ckpt["agent"])
        if slow_actor is not None:  # checkpoints written before the slow average start it from the target actor
            slow_actor.load_state_dict(ckpt.get("slow_actor") or agent.actor_target.state_dict())
        buffer.load_state_dict(ckpt["buffer"])
        steps, episodes, noise.std, best = ckpt["steps"], ckpt["episodes"], ckpt["noise_std"], ckpt.get("best")
        wall_before = ckpt.get("wall_s", 0.0)  # checkpoints written before it was saved count from the restart
        gen.set_state(ckpt["generator"])
        # Rows logged after the checkpoint belong to work that is redone now.
        log = run_dir / "metrics.jsonl"
        if log.is_file():
            kept = [line for line in log.read_text().splitlines() if line and json.loads(line)["steps"] <= steps]
            atomic_write_text(log, "".join(line + "\n" for line in kept))
    obs_np, _ = env.reset(seed=tr.seed + steps)
    obs = torch.as_tensor(obs_np)
    episode_return = np.zeros(tr.num_envs)
    next_eval = (steps // tr.eval_every + 1) * tr.eval_every
    next_ckpt = (steps // tr.checkpoint_every + 1) * tr.checkpoint_every
    latest_quality = None
    metrics = (run_dir / "metrics.jsonl").open("a")
    start, start_steps = time.perf_counter(), steps

    def wall_s() -> float:
        """Training wall time of the whole run so far, s (the time lost to an interruption not counted)."""
        return wall_before + time.perf_counter() - start

    def save_checkpoint():
        Agent.save_policy(agent.policy(), obs_dim, act_dim, ag.hidden, run_dir / POLICY_FILE)
        atomic_torch_save(agent.critic.state_dict(), run_dir / "critic.pt")
        atomic_torch_save({"agent": agent.state_dict(), "buffer": buffer.state_dict(), "steps": steps,
                           "episodes": episodes, "noise_std": noise.std, "generator": gen.get_state(), "best": best,
                           "wall_s": wall_s(),
                           "slow_actor": slow_actor.state_dict() if slow_actor is not None else None},
                          run_dir / "checkpoint.pt")

    while steps < tr.total_steps:
        if buffer.size < ag.learning_starts:
            action = torch.rand((tr.num_envs, act_dim), generator=gen) * 2 - 1
        else:
            action = (agent.act(obs).cpu() + noise.sample()).clamp(-1.0, 1.0)
        next_np, reward, terminated, truncated, info = env.step(action.numpy())
        done = terminated | truncated
        real_next = np.where(done[:, None], info["final_obs"], next_np)
        buffer.add(obs, action, torch.as_tensor(reward), torch.as_tensor(real_next), torch.as_tensor(terminated))
        if ag.normalize_observations:
            agent.norm.update(obs)
        episode_return += reward
        for i in np.flatnonzero(done):
            returns.append(float(episode_return[i]))
        episodes += int(done.sum())
        episode_return[done] = 0.0
        noise.reset(torch.as_tensor(done))
        obs = torch.as_tensor(next_np)
        steps += tr.num_envs
        if buffer.size >= ag.learning_starts:
            update_credit += ag.updates_per_step
            while update_credit >= 1.0:
                losses = agent.update(*buffer.sample(ag.batch_size, gen))
                if slow_actor is not None and "actor_loss" in losses:
                    soft_update(slow_actor, agent.actor, tr.slow_average_tau)
                update_credit -= 1.0
        if steps >= next_eval or steps >= tr.total_steps:
            # Candidates: the latest actor, the target actor (a Polyak average of recent actors: steadier) and the
            # slow average (steadier still: it averages over ~1 / slow_average_tau actor updates).
            candidates = {"latest": agent.policy(), "averaged": agent.target_policy()}
            if slow_actor is not None:
                candidates["slow_averaged"] = Policy(agent.norm, slow_actor)
            with torch.no_grad():
                scored = {name: evaluate_policy(cfg, lambda o, p=p: p(torch.as_tensor(o, device=device)).cpu().numpy(),
                                                tr.eval_robots, tr.eval_seed) for name, p in candidates.items()}
            latest_quality = scored["latest"]
            row = {"steps": steps, "episodes": episodes, "wall_s": wall_s(),
                   "recent_return": float(np.mean(returns[-100:])) if returns else None, **latest_quality,
                   **{name: q for name, q in scored.items() if name != "latest"}}
            for name, q in scored.items():
                if best is None or score(q, tr.best_valid_floor) > score(best, tr.best_valid_floor):
                    best = {"steps": steps, "actor": name, **q}
                    Agent.save_policy(candidates[name], obs_dim, act_dim, ag.hidden, run_dir / BEST_POLICY_FILE)
            metrics.write(json.dumps(row) + "\n")
            metrics.flush()
            next_eval += tr.eval_every
        if steps >= next_ckpt or steps >= tr.total_steps:
            save_checkpoint()
            next_ckpt += tr.checkpoint_every
        if on_progress:
            rate = (steps - start_steps) / max(time.perf_counter() - start, 1e-9)
            on_progress(Progress(steps, tr.total_steps, episodes, rate,
                                 float(np.mean(returns[-100:])) if returns else float("nan"), latest_quality))
    metrics.close()
    summary = {"steps": steps, "episodes": episodes, "wall_s": wall_s(), **(latest_quality or {}),
               "best": best}
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))
    return summary
