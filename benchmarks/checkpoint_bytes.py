"""Bytes written to the run directory by the checkpoints of one training run: the format before (cdpr-ti 0c95e3e:
the whole replay buffer, ``obs`` and ``next_obs``, inside every checkpoint.pt) against today's (each transition
appended once to ``replay/``, checkpoint.pt without the buffer).

    python benchmarks/checkpoint_bytes.py [--set KEY=VALUE ...]

Every size is measured, not estimated: the files of a checkpoint are serialized exactly as ``cdpr-ti train``
writes them, for the configuration's networks (after one update, so that Adam's moments exist). The old
checkpoint held every slot of the preallocated buffer from the first checkpoint on (torch.save stores the whole
storage of the slices it was given; checked here): its size is measured at three capacities, checked to be linear
in them, and taken at the run's capacity (min(agent.buffer_size, training.total_steps)) for each checkpoint of the
schedule (every ``training.checkpoint_every`` up to ``training.total_steps``). Now each checkpoint writes its
fixed part and the rows added since the last one: every transition once. Metrics and summary (a few kB) are left out of both.
"""

from __future__ import annotations

import argparse
import copy
import io

import torch
from rich.console import Console
from rich.table import Table

from cdpr_ti import run_dir as rd
from cdpr_ti.agent.ddpg import DDPG, ReplayBuffer
from cdpr_ti.config import load_config
from cdpr_ti.envs.observation import observation_layout


def saved_bytes(obj) -> int:
    """Size of ``torch.save(obj)``, bytes."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getbuffer().nbytes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    cfg = load_config(overrides=parser.parse_args().overrides)
    tr, ag = cfg.training, cfg.agent
    obs_dim, act_dim = observation_layout(cfg)[0], cfg.mechanism.num_cables
    gen = torch.Generator().manual_seed(0)
    agent = DDPG(obs_dim, act_dim, ag, torch.device("cpu"), generator=gen)
    batch = (torch.randn(ag.batch_size, obs_dim), torch.rand(ag.batch_size, act_dim), torch.randn(ag.batch_size),
             torch.randn(ag.batch_size, obs_dim), torch.zeros(ag.batch_size))
    for _ in range(ag.policy_delay):  # Adam's moments of both optimizers exist from here on
        agent.update(*batch)
    policy = rd.policy_blob(agent.policy(), obs_dim, act_dim, ag.hidden)
    quality = {"valid_fraction": 0.5, "short_drives": 3, "directionality": 0.9, "progress": 0.4}
    common = {"agent": agent.state_dict(), "steps": 0, "episodes": 0, "noise_std": 0.2, "generator": gen.get_state(),
              "best": {"steps": 0, "actor": "latest", **quality}, "wall_s": 0.0,
              "slow_actor": copy.deepcopy(agent.actor).state_dict()}
    # Per checkpoint, both formats: policy.pt and critic.pt (best_policy.pt: at most as often, same size as policy.pt).
    beside = saved_bytes(policy) + saved_bytes(agent.critic.state_dict()) + saved_bytes(policy)
    capacity = min(ag.buffer_size, tr.total_steps)
    row_floats = ReplayBuffer(1, obs_dim, act_dim, torch.device("cpu")).row_floats

    def old_checkpoint(slots: int, rows: int) -> int:
        """checkpoint.pt as 0c95e3e wrote it, for a buffer of ``slots`` holding ``rows``: five tensors, each saved
        as the slice [:rows] of its preallocated (slots, ...) tensor. torch.save stores a slice's whole storage."""
        columns = {"obs": (slots, obs_dim), "next_obs": (slots, obs_dim), "action": (slots, act_dim),
                   "reward": (slots,), "terminated": (slots,)}
        state = {"pos": rows % slots, "size": rows, **{k: torch.zeros(shape)[:rows].cpu() for k, shape in columns.items()}}
        return saved_bytes({**common, "buffer": state})

    probes = [1000, 2000, 4000]
    sizes = [old_checkpoint(n, n) for n in probes]
    per_slot = (sizes[1] - sizes[0]) / (probes[1] - probes[0])
    fixed_old = sizes[0] - per_slot * probes[0]
    linear_error = abs(fixed_old + per_slot * probes[2] - sizes[2])
    assert old_checkpoint(probes[2], 1) == sizes[2], "a one-row old checkpoint was expected to hold every slot"
    new_checkpoint = saved_bytes({**common, "format": rd.FORMAT_VERSION, "replay_rows": 0, "replay_capacity": capacity,
                                  "noise_state": torch.zeros(tr.num_envs, act_dim), "best_policy": policy,
                                  "latest_quality": quality})
    row_bytes = 4 * row_floats
    schedule = list(range(tr.checkpoint_every, tr.total_steps, tr.checkpoint_every)) + [tr.total_steps]
    old_checkpoint_bytes = fixed_old + per_slot * capacity  # from the first checkpoint on: every slot, filled or not
    old_total = len(schedule) * (old_checkpoint_bytes + beside)
    new_total = len(schedule) * (new_checkpoint + beside) + row_bytes * tr.total_steps

    console = Console(width=150)
    console.print(f"{tr.total_steps:,} transitions, a checkpoint every {tr.checkpoint_every:,} ({len(schedule)} checkpoints), "
                  f"replay capacity {capacity:,} rows of {obs_dim} + {act_dim} + 1 + {obs_dim} + 1 floats ({row_bytes} B), "
                  f"networks {ag.hidden}")
    table = Table(title="Bytes written to the run directory by the checkpoints of one run")
    for col in ("format", "checkpoint.pt (MB)", "per checkpoint besides (MB)", "replay rows (MB)", "whole run (GB)"):
        table.add_column(col, justify="right")
    mb = 1e-6
    table.add_row("before (0c95e3e)", f"{old_checkpoint_bytes * mb:.1f} ({per_slot:.1f} B x {capacity:,} slots)",
                  f"{beside * mb:.2f}", "inside each checkpoint.pt", f"{old_total * 1e-9:.2f}")
    table.add_row("now", f"{new_checkpoint * mb:.2f}", f"{beside * mb:.2f}", f"{row_bytes * tr.total_steps * mb:.0f} (each once)",
                  f"{new_total * 1e-9:.2f}")
    console.print(table)
    console.print(f"ratio before / now: [bold]{old_total / new_total:.1f}x[/] fewer bytes written "
                  f"(old checkpoint linear in its rows to {linear_error:.0f} B at {probes[2]} rows)")


if __name__ == "__main__":
    main()
