"""Training end to end: run directory, atomic checkpoints, SIGKILL + resume, and a real (small) improvement."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cdpr_ti import load_config
from cdpr_ti.agent import Agent
import cdpr_ti.apps.train as train_module
from cdpr_ti.apps.train import evaluate_policy, row_qualities, score, train
from cli.main import app

TINY = [
    "training.total_steps=6400", "training.num_envs=32", "training.checkpoint_every=1600", "training.eval_every=3200",
    "training.eval_robots=8", "agent.learning_starts=1000", "agent.hidden=[32, 32]", "agent.batch_size=64",
]


def test_training_survives_sigkill_and_resumes(tmp_path, monkeypatch):
    run = tmp_path / "run"
    code = (
        "from cdpr_ti import load_config; from cdpr_ti.apps.train import train; "
        f"train(load_config(overrides={TINY + ['training.total_steps=2000000']!r}), {str(run)!r})"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.time() + 240
        while not (run / "checkpoint.pt").exists():
            assert proc.poll() is None, "training died before its first checkpoint"
            assert time.time() < deadline, "no checkpoint within 240 s"
            time.sleep(0.2)
        time.sleep(1.0)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    saved = torch.load(run / "checkpoint.pt", weights_only=False)
    assert saved["steps"] >= 1600 and saved["steps"] % 32 == 0
    # The slow average is saved for the resume, and it is its own network (neither the actor nor its target).
    slow, agent_state = saved["slow_actor"], saved["agent"]
    for other in (agent_state["actor"], agent_state["actor_target"]):
        assert set(slow) == set(other) and any(not torch.equal(slow[k], other[k]) for k in slow)
    Agent.load(run)  # the policy written next to the checkpoint loads
    # Resume with a smaller total so that the test ends: the run's own config is used, total overridden in it.
    cfg_text = (run / "config.toml").read_text().replace("total_steps = 2000000", f"total_steps = {saved['steps'] + 3200}")
    (run / "config.toml").write_text(cfg_text)
    with (run / "metrics.jsonl").open("a") as log:  # as if killed between an evaluation and its checkpoint
        log.write(json.dumps({"steps": saved["steps"] + 32, "valid_fraction": 0.0}) + "\n")
    # The resumed run moves on from the saved slow average: catch it at its first update after the restart.
    first_moved = []
    real_soft_update = train_module.soft_update
    def spy(target, source, tau):
        if not first_moved:
            first_moved.append({k: v.clone() for k, v in target.state_dict().items()})
        real_soft_update(target, source, tau)
    monkeypatch.setattr(train_module, "soft_update", spy)
    summary = train(None, run, resume=True)
    assert summary["steps"] == saved["steps"] + 3200
    assert all(torch.equal(first_moved[0][k], slow[k]) for k in slow)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["steps"] == summary["steps"]
    assert all(a["steps"] < b["steps"] for a, b in zip(rows, rows[1:]))
    # Wall time counts the whole run: the rows after the restart go on from the checkpoint's training time.
    assert saved["wall_s"] > 0
    resumed = [r for r in rows if r["steps"] > saved["steps"]]
    assert resumed and all(r["wall_s"] > saved["wall_s"] for r in resumed) and summary["wall_s"] > saved["wall_s"]
    assert all(a["wall_s"] < b["wall_s"] for a, b in zip(rows, rows[1:]))
    # The best policy is the best over the whole run, the evaluations before the kill included.
    floor = load_config(path=run / "config.toml").training.best_valid_floor
    best_score = max(score(q, floor) for r in rows for q in row_qualities(r).values())
    assert score(summary["best"], floor) == pytest.approx(best_score)
    for name in ("config.toml", "policy.pt", "critic.pt", "checkpoint.pt", "metrics.jsonl", "summary.json"):
        assert (run / name).is_file(), name


def test_train_command_writes_a_run_and_reports(tmp_path):
    args = ["train", "--target", "0.4,-0.4,0.75", "-o", str(tmp_path / "r")]
    for item in TINY:
        args += ["--set", item]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "Drive quality" in result.stdout
    cfg = load_config(path=tmp_path / "r" / "config.toml")
    assert cfg.environment.target == [0.4, -0.4, 0.75]
    agent = Agent.load(tmp_path / "r")
    assert agent.act(np.zeros(agent.policy.norm.mean.shape[0])).shape == (8,)


@pytest.mark.parametrize(
    "args, field",
    [(["--target", "1,2"], "--target"), (["--resume", "/nonexistent/run"], "--resume"), (["--targets", "all"], "--targets")],
)
def test_train_command_rejects_bad_input_clearly(args, field):
    result = CliRunner().invoke(app, ["train", *args])
    assert result.exit_code == 2
    assert field in result.stderr and "Traceback" not in result.output + result.stderr


def test_train_refuses_to_overwrite_a_run(tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "metrics.jsonl").write_text("")
    result = CliRunner().invoke(app, ["train", "-o", str(tmp_path / "r")])
    assert result.exit_code == 2
    assert "--run-dir" in result.stderr and "--resume" in result.stderr


def test_a_small_training_beats_the_untrained_agent(tmp_path):
    """120k transitions (about a minute here) on the default settings, scored on 50 unseen robots."""
    cfg = load_config(overrides=["training.total_steps=120000", "training.eval_every=120000", "training.eval_robots=50"])
    summary = train(cfg, tmp_path / "run")
    untrained = Agent.load(tmp_path / "run")
    torch.manual_seed(0)
    for p in untrained.policy.actor.parameters():
        torch.nn.init.normal_(p, std=0.05)
    before = evaluate_policy(cfg, untrained.act, 50, cfg.training.eval_seed)
    assert summary["directionality"] > 0.6 > before["directionality"] + 0.2
    assert summary["progress"] > before["progress"] + 0.02
    # An agent that barely moves keeps its ropes in range with the compensator's help (about half the points
    # here); the trained one must move toward the target without losing that.
    assert summary["valid_fraction"] > 0.3


def test_best_policy_is_kept_with_its_score(tmp_path):
    assert score({"valid_fraction": 0.5, "progress": 0.4}) == (True, pytest.approx(0.2))
    assert score({"valid_fraction": 0.9, "progress": -0.1}) == (True, 0.0)
    # With a floor of 98% valid points, a policy above it beats one below it that moves farther.
    safe, fast = {"valid_fraction": 0.985, "progress": 0.40}, {"valid_fraction": 0.97, "progress": 0.50}
    assert score(safe, 0.98) > score(fast, 0.98) and score(safe) < score(fast)
    cfg = load_config(overrides=[*TINY, "training.best_valid_floor=0.6"])
    summary = train(cfg, tmp_path / "run")
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    # Each evaluation scores the latest actor, the averaged (target) actor and the slow average, in that order;
    # the first best of all is kept.
    candidates = [(score(q, 0.6), r["steps"], name) for r in rows for name, q in row_qualities(r).items()]
    best_score, best_steps, best_actor = max(candidates, key=lambda c: c[0])
    assert (summary["best"]["steps"], summary["best"]["actor"]) == (best_steps, best_actor)
    assert score(summary["best"], 0.6) == pytest.approx(best_score)
    # best_policy.pt drives exactly as well as its row says: re-evaluate it on the same robots.
    best = Agent.load(tmp_path / "run", which="best")
    again = evaluate_policy(cfg, best.act, cfg.training.eval_robots, cfg.training.eval_seed)
    assert score(again, 0.6) == pytest.approx(best_score, abs=1e-9)


def test_training_is_deterministic_and_the_slow_average_follows_its_rate(tmp_path, monkeypatch):
    """Same seed and config: identical rows. The slow average is moved once per actor update at its rate and
    never feeds the updates, so its rate changes nothing else; at rate 1 it is a copy of the latest actor, so
    it scores exactly as the latest one; at 0 it is absent."""
    def rows(name, *overrides):
        train(load_config(overrides=[*TINY, *overrides]), tmp_path / name)
        return [{k: v for k, v in json.loads(line).items() if k != "wall_s"}
                for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]

    rates = []
    real_soft_update = train_module.soft_update
    monkeypatch.setattr(train_module, "soft_update", lambda t, s, tau: (rates.append(tau), real_soft_update(t, s, tau)))
    first = rows("a")
    monkeypatch.undo()
    updates = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)["agent"]["num_updates"]
    policy_delay = load_config(overrides=TINY).agent.policy_delay
    assert rates == [load_config(overrides=TINY).training.slow_average_tau] * (updates // policy_delay)
    assert rows("b") == first
    copy_rows = rows("c", "training.slow_average_tau=1.0")
    strip = lambda rs: [{k: v for k, v in r.items() if k != "slow_averaged"} for r in rs]
    assert strip(copy_rows) == strip(first)
    assert all(r["slow_averaged"] == {k: r[k] for k in r["slow_averaged"]} for r in copy_rows)
    assert any(r["slow_averaged"] != c["slow_averaged"] for r, c in zip(first, copy_rows))
    assert rows("d", "training.slow_average_tau=0") == strip(first)
