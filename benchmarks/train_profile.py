"""Where the wall time of ``cdpr-ti train`` goes: shares of one short training, measured in this process.

    python benchmarks/train_profile.py [--total-steps 60000] [--set KEY=VALUE ...] [--micro]

Runs the real training loop (:func:`cdpr_ti.apps.train.train`) with timers wrapped around its parts and prints
each part's exclusive wall time (a part's time minus the parts called inside it) and its share of the total:
the simulator kernel, the task's host code (poses, constraints, reward, observations), exploration actions, the
replay buffer, the observation normalizer, gradient steps, drive-quality evaluations (with their own kernel and
host time shown apart) and checkpoints; "loop, other" is the remainder. Ratios within one process, so they hold
on any machine only as shares, not as absolute speeds.

``--micro`` then times two savings inside a gradient step against the step without them, same process, same
networks and batch (neither changes the learning maths; DDPG uses both since 0.3): the actor step's backward with
the critic's weights frozen (else their gradients are computed and discarded) and Adam with ``foreach`` / ``fused``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from cdpr_ti import run_dir as rd
from cdpr_ti.agent import ddpg
from cdpr_ti.apps import train as train_app
from cdpr_ti.config import load_config
from cdpr_ti.envs import task as task_module
from cdpr_ti.envs import vector
from cdpr_ti.sim import batch


class Profile:
    """Exclusive wall time per label; a call inside an evaluation is booked as 'evaluation: <label>'."""

    def __init__(self):
        self.exclusive: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.stack: list[list] = []  # [label, start, time of children]

    @contextmanager
    def part(self, label: str):
        if any(frame[0] == "evaluation" for frame in self.stack) and label != "evaluation":
            label = f"evaluation: {label}"
        self.stack.append([label, time.perf_counter(), 0.0])
        try:
            yield
        finally:
            name, start, children = self.stack.pop()
            spent = time.perf_counter() - start
            self.exclusive[name] = self.exclusive.get(name, 0.0) + spent - children
            self.calls[name] = self.calls.get(name, 0) + 1
            if self.stack:
                self.stack[-1][2] += spent

    def wrap(self, owner, attribute: str, label: str) -> None:
        original = getattr(owner, attribute)

        def timed(*args, **kwargs):
            with self.part(label):
                return original(*args, **kwargs)

        setattr(owner, attribute, timed)


def time_calls(fn, repeats: int) -> float:
    """Mean wall time of ``fn()`` over ``repeats`` calls after 3 warm-up calls, s."""
    for _ in range(3):
        fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def micro(cfg, console: Console, repeats: int = 200) -> None:
    """The actor step with and without the critic's weight gradients; Adam variants on the critic's weights."""
    from cdpr_ti.envs.observation import ObservationBuilder

    obs_dim, act_dim = ObservationBuilder(cfg, 1).obs_dim, cfg.mechanism.num_cables
    agent = ddpg.DDPG(obs_dim, act_dim, cfg.agent, torch.device("cpu"), generator=torch.Generator().manual_seed(0))
    obs = torch.randn(cfg.agent.batch_size, obs_dim)

    def actor_step(freeze: bool):
        def run():
            for param in agent.critic.parameters():
                param.requires_grad_(not freeze)
            agent.actor_opt.zero_grad()
            (-agent.critic(obs, agent.actor(obs)).mean()).backward()
            for param in agent.critic.parameters():
                param.requires_grad_(True)
        return run

    action = torch.rand(cfg.agent.batch_size, act_dim) * 2 - 1
    y = torch.randn(cfg.agent.batch_size, 1)

    def critic_step(opt):
        def run():
            opt.zero_grad()
            ((agent.critic(obs, action) - y) ** 2).mean().backward()
            opt.step()
        return run

    params = list(agent.critic.parameters())
    rows = [("actor step backward, critic weight gradients too", time_calls(actor_step(False), repeats)),
            ("actor step backward, critic weights frozen (used)", time_calls(actor_step(True), repeats))]
    for name, kwargs in (("Adam default", {}), ("Adam foreach", {"foreach": True}), ("Adam fused (used)", {"fused": True})):
        try:
            rows.append((f"critic step with {name}", time_calls(critic_step(torch.optim.Adam(params, lr=1e-3, **kwargs)), repeats)))
        except (RuntimeError, TypeError) as e:
            console.print(f"{name}: not available ({e})")
    table = Table(title=f"Inside one gradient step (batch {cfg.agent.batch_size}, hidden {cfg.agent.hidden}), {repeats} calls each")
    for col in ("variant", "ms per call", "vs first of its pair"):
        table.add_column(col, justify="left" if col == "variant" else "right")
    for i, (name, spent) in enumerate(rows):
        base = rows[0][1] if i < 2 else rows[2][1]
        table.add_row(name, f"{spent * 1e3:.2f}", f"{spent / base:.2f}")
    console.print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--total-steps", type=int, default=60_000, help="transitions of the profiled training")
    parser.add_argument("--set", dest="sets", action="append", default=[], help="config override KEY=VALUE")
    parser.add_argument("--micro", action="store_true", help="then time candidate savings inside a gradient step")
    parser.add_argument("--micro-only", action="store_true", help="only the gradient-step timings")
    args = parser.parse_args()
    cfg = load_config(overrides=[*args.sets, f"training.total_steps={args.total_steps}"])
    prof = Profile()
    prof.wrap(batch.BatchSim, "step", "simulation kernel")
    prof.wrap(task_module.DriveTask, "step", "task host code (pose, constraints, reward, observation)")
    prof.wrap(task_module.DriveTask, "reset", "task resets (robot draws, pretension)")
    prof.wrap(vector.CDPRVectorEnv, "step", "vector env wrapper")
    prof.wrap(ddpg.DDPG, "act", "policy forward (acting)")
    prof.wrap(ddpg.ExplorationNoise, "sample", "exploration noise")
    prof.wrap(ddpg.ReplayBuffer, "add", "replay add")
    prof.wrap(ddpg.ReplayBuffer, "sample", "replay sample")
    prof.wrap(ddpg.RunningNorm, "update", "normalizer update")
    prof.wrap(ddpg.DDPG, "update", "gradient steps")
    prof.wrap(train_app, "evaluate_policy", "evaluation")
    prof.wrap(rd, "save_checkpoint", "checkpoint")
    prof.wrap(rd.ReplayStore, "append", "checkpoint: replay rows to disk")
    console = Console(width=140)
    if args.micro_only:
        micro(cfg, console)
        return
    tr = cfg.training
    console.print(f"torch threads {torch.get_num_threads()}; {args.total_steps:,} transitions, {tr.num_envs} robots per "
                  f"step, {cfg.agent.updates_per_step:g} gradient steps per env step, evaluation every {tr.eval_every:,} "
                  f"on {tr.eval_robots} robots")
    with tempfile.TemporaryDirectory(prefix="cdpr_train_profile_") as tmp:
        start = time.perf_counter()
        with prof.part("loop, other"):
            train_app.train(cfg, Path(tmp) / "run")
        total = time.perf_counter() - start
    table = Table(title=f"Training wall time by part ({total:.1f} s, {args.total_steps / total:,.0f} transitions/s)")
    for col in ("part", "calls", "s", "share", "ms per call"):
        table.add_column(col, justify="left" if col == "part" else "right")
    for label, spent in sorted(prof.exclusive.items(), key=lambda kv: -kv[1]):
        calls = prof.calls[label]
        table.add_row(label, f"{calls:,}", f"{spent:.1f}", f"{spent / total:.1%}", f"{1e3 * spent / calls:.2f}")
    console.print(table)
    if args.micro:
        micro(cfg, console)


if __name__ == "__main__":
    main()
