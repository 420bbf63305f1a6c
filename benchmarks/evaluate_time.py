"""Time to evaluate 100 robots x 4 agents and to write their Rerun recording, with ratios against in-process baselines.

    python benchmarks/evaluate_time.py [RUN_DIR ...] [--robots 100]

Without run directories, four untrained policies of the default network size stand in (a policy's cost does
not depend on its weights). Goal: evaluation + recording under 10 s on the 2-core machine. Ratios printed:
- the evaluation against bare simulation of the same robots and steps (the cost of observations and policies);
- the column-wise recording (send_columns, what cdpr-ti writes) against logging the same data frame by frame
  with ``rr.log`` (timed on the first robots of one agent and scaled up).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import rerun as rr
from rich.console import Console
from rich.table import Table

from cdpr_ti.agent import Agent
from cdpr_ti.agent.ddpg import Actor, Policy, RunningNorm
from cdpr_ti.adapters.rerun_recording import robot_path, rope_colors, write_recording
from cdpr_ti.apps.drive_quality import drive_config, evaluation_anchors
from cdpr_ti.apps.evaluate import evaluate
from cdpr_ti.apps.train import PAPER_TARGETS
from cdpr_ti.config import load_config, make_config
from cdpr_ti.envs.task import DriveTask
from cdpr_ti.envs.robots import make_sim
from cdpr_ti.sim.geometry import euler_to_matrix


def stand_in_agents(cfg) -> list[tuple[str, Agent]]:
    obs_dim = DriveTask(cfg, 1).obs_dim
    agents = []
    for target in PAPER_TARGETS:
        policy = Policy(RunningNorm(obs_dim), Actor(obs_dim, cfg.mechanism.num_cables, cfg.agent.hidden))
        agents.append((f"target_{target}", Agent(policy, make_config(cfg, overrides={"environment.target": list(target)}))))
    return agents


def per_frame_log(evaluation, robots: int, path: Path) -> float:
    """Seconds to log the first ``robots`` robots of the first agent frame by frame (the same entities and data)."""
    s, mech = evaluation.sets[0], evaluation.config.mechanism
    d = s.drives
    rot = euler_to_matrix(d.poses[..., 3:])
    points = d.positions[:, :, None, :] + np.einsum("rtij,cj->rtci", rot, np.asarray(mech.attachments))
    colors = rope_colors(d.tensions, mech.tension_min, mech.tension_max)
    rec = rr.RecordingStream("cdpr_ti_bench")
    rec.save(path)
    start = time.perf_counter()
    for r in range(robots):
        base = robot_path(s, r)
        for t in range(d.poses.shape[1]):
            rec.set_time("step", sequence=t)
            rec.set_time("time", duration=t * evaluation.config.environment.control_period)
            rec.log(f"{base}/tension", rr.Scalars(d.tensions[r, t]))
            rec.log(f"{base}/position", rr.Scalars(d.poses[r, t, :3]))
            rec.log(f"{base}/orientation", rr.Scalars(d.poses[r, t, 3:]))
            rec.log(f"{base}/ropes", rr.LineStrips3D(np.stack([d.anchors[r], points[r, t]], axis=1), colors=colors[r, t]))
            rec.log(f"{base}/platform", rr.Transform3D(translation=d.positions[r, t], mat3x3=rot[r, t]))
    rec.flush()
    rec.disconnect()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="*", type=Path)
    parser.add_argument("--robots", type=int, default=100)
    parser.add_argument("--frame-robots", type=int, default=10, help="robots timed with per-frame logging")
    args = parser.parse_args()
    agents = [(run.name, Agent.load(run, which="best")) for run in args.runs]
    base = agents[0][1].config if agents else load_config()
    cfg = make_config(base, overrides={"evaluation.robots": args.robots, "evaluation.compare_compensator": False,
                                       "evaluation.baselines": False, "evaluation.recorded_robots": args.robots})
    agents = agents or stand_in_agents(cfg)
    evaluate(make_config(cfg, overrides={"evaluation.robots": 2}), agents[:1])  # warm-up: kernel compile, caches

    start = time.perf_counter()
    result = evaluate(cfg, agents)
    t_eval = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        path = write_recording(result, Path(tmp) / "bench.rrd")
        t_rrd = time.perf_counter() - start
        size = path.stat().st_size
        t_frames = per_frame_log(result, args.frame_robots, Path(tmp) / "frames.rrd")
    dcfg = drive_config(cfg)
    sim = make_sim(dcfg, args.robots, anchors=evaluation_anchors(dcfg, args.robots, cfg.evaluation.seed))
    zero = np.zeros((args.robots, cfg.mechanism.num_cables))
    start = time.perf_counter()
    for _ in range(len(agents) * dcfg.environment.max_steps):
        sim.step(zero)
    t_sim = time.perf_counter() - start

    frames_scaled = t_frames * args.robots * len(agents) / args.frame_robots
    table = Table(title=f"{args.robots} robots x {len(agents)} agents x {dcfg.environment.max_steps} steps")
    for col in ("what", "seconds", "ratio"):
        table.add_column(col, justify="right")
    table.add_row("evaluate (drive + metrics)", f"{t_eval:.2f}", f"{t_eval / t_sim:.1f}x bare simulation ({t_sim:.2f} s)")
    table.add_row(f"write recording ({size / 1e6:.0f} MB)", f"{t_rrd:.2f}",
                  f"{frames_scaled / t_rrd:.0f}x faster than per-frame rr.log ({frames_scaled:.1f} s, scaled from {args.frame_robots} robots)")
    table.add_row("evaluate + recording", f"{t_eval + t_rrd:.2f}", f"goal < 10 s: {'met' if t_eval + t_rrd < 10 else 'NOT met'}")
    Console().print(table)


if __name__ == "__main__":
    main()
