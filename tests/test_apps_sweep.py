"""``cdpr-ti sweep``: the plan, the sweep file's errors, the summary, and (slow) the same 8 trainings on the local
and the Ray backends and after SIGKILLs of the sweep and of one worker, resumed."""

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cdpr_ti.apps.sweep import (
    PLAN_FILE,
    RESULTS_CSV,
    RESULTS_JSON,
    SUMMARY_JSON,
    SUMMARY_PNG,
    TrialPlan,
    plan,
    run_sweep,
    summarize,
    trial_config,
)
from cdpr_ti.apps.sweep_backends import LocalBackend, thread_environment
from cdpr_ti.config import ConfigError, load_config
from cdpr_ti.config.sweep import SweepFile, load_sweep
from cli.main import app

TARGETS = "[[0.8, 0.0, 0.75], [0.0, 0.8, 0.75]]"
# 8 tiny trainings: 2 targets x 4 seeds, 400 transitions of 4 robots, 0.5 s episodes, checkpoint at the end only.
TINY_SWEEP = f"""
[base]
preset = "paper"
[base.training]
num_envs = 4
total_steps = 400
eval_every = 400
checkpoint_every = 400
eval_robots = 5
[base.environment]
episode_duration = 0.5
[base.agent]
hidden = [32, 32]
learning_starts = 200
batch_size = 32

[[axes]]
field = "environment.target"
values = {TARGETS}
[[axes]]
field = "training.seed"
values = [0, 1, 2, 3]

[trial]
run = "train"
"""


def write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def said(result) -> str:
    """What a CLI run wrote to stderr, with the console's line wrapping undone."""
    return " ".join(result.stderr.split())


def sweep_of(text: str) -> SweepFile:
    import tomllib

    return SweepFile.model_validate(tomllib.loads(text))


# -- the plan and the sweep file ------------------------------------------------------------------


def test_grid_zip_and_random_axes_make_the_product_in_order():
    sweep = sweep_of("""
[[axes]]
field = "training.seed"
values = [0, 1]
[[axes]]
kind = "zip"
group = "lr"
field = "agent.actor_lr"
values = [1e-4, 2e-4, 3e-4]
[[axes]]
kind = "random"
field = "agent.tau"
low = 1e-3
high = 1e-1
log = true
[[axes]]
kind = "zip"
group = "lr"
field = "agent.critic_lr"
values = [1e-3, 2e-3, 3e-3]
[[axes]]
kind = "random"
field = "training.num_envs"
values = [8, 16, 32]
[random]
samples = 2
seed = 7
""")
    trials = plan(sweep)
    assert len(trials) == 2 * 3 * 2 and [t.name for t in trials[:2]] == ["t0000", "t0001"]
    # The first axis varies slowest; the zip group moves together; the random draws are one dimension.
    assert [t.fields["training.seed"] for t in trials] == [0] * 6 + [1] * 6
    assert [(t.fields["agent.actor_lr"], t.fields["agent.critic_lr"]) for t in trials[:6]] == [
        (1e-4, 1e-3), (1e-4, 1e-3), (2e-4, 2e-3), (2e-4, 2e-3), (3e-4, 3e-3), (3e-4, 3e-3)]
    draws = [(t.fields["agent.tau"], t.fields["training.num_envs"]) for t in trials[:2]]
    assert draws[0] != draws[1] and [(t.fields["agent.tau"], t.fields["training.num_envs"]) for t in trials[2:4]] == draws
    # The same draws as numpy's generator gives in that order: per sample, the axes in file order.
    rng = np.random.default_rng(7)
    expected = []
    for _ in range(2):
        tau = math.exp(rng.uniform(math.log(1e-3), math.log(1e-1)))
        expected.append((tau, [8, 16, 32][int(rng.integers(3))]))
    assert draws == expected
    assert plan(sweep) == trials  # reproducible


def test_a_sweep_without_axes_is_one_trial():
    assert plan(SweepFile()) == [TrialPlan(0, "t0000", {})]


@pytest.mark.parametrize("text, where, words", [
    ('[[axes]]\nfield = "training.seed"\nvalues = [0]\nbogus = 1', "axes.0.bogus", "allowed here: field, kind"),
    ('[[axes]]\nkind = "random"\nfield = "agent.tau"', "axes.0", "needs values"),
    ('[[axes]]\nkind = "random"\nfield = "agent.tau"\nlow = 0\nhigh = 1\nlog = true', "axes.0", "low > 0"),
    ('[[axes]]\nkind = "zip"\nfield = "a.b"\nvalues = [1, 2]\n[[axes]]\nkind = "zip"\nfield = "c.d"\nvalues = [1]',
     "sweep", "equal numbers"),
    ('[[axes]]\nfield = "a.b"\nvalues = [1]\n[[axes]]\nfield = "a.b"\nvalues = [2]', "sweep", "more than once"),
    ('[trial]\nrun = "evaluate"', "trial", "trial.agent"),
    ('[trial]\nrun = "fly"', "trial.run", "'train', 'evaluate' or 'train_evaluate'"),
    ("[trial\n", "SWEEP", "not valid TOML"),
])
def test_bad_sweep_files_name_the_field(tmp_path, text, where, words):
    with pytest.raises(ConfigError) as e:
        load_sweep(write(tmp_path, text))
    assert any(p == where and words in m for p, m in e.value.problems), e.value.problems


def test_cli_rejects_bad_input_with_exit_2(tmp_path):
    runner = CliRunner()
    bad_field = write(tmp_path, '[base.overrides]\n"training.num_envs" = 0\n')
    cases = [
        (["sweep", str(tmp_path / "missing.toml")], "no such file"),
        (["sweep", str(write(tmp_path, '[[axes]]\nfield = "training.seed"\nvalue = [1]', "b.toml"))], "axes.0.value"),
        (["sweep", str(bad_field), "-o", str(tmp_path / "o")], "training.num_envs"),
        (["sweep", str(bad_field), "--backend", "slurm"], "--backend"),
        (["sweep", str(bad_field), "--workers", "0"], "--workers"),
        (["sweep", str(bad_field), "--address", "auto"], "--address"),
    ]
    for args, words in cases:
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        assert words in said(result) and "Traceback" not in result.output, (args, result.stderr)
    assert not (tmp_path / "o" / PLAN_FILE).exists()  # nothing planned from an invalid configuration


def test_a_trial_names_its_fields_when_its_configuration_is_invalid(tmp_path):
    sweep = sweep_of('[[axes]]\nfield = "training.num_envs"\nvalues = [4, -1]')
    trial_config(sweep, plan(sweep)[0])
    with pytest.raises(ConfigError) as e:
        trial_config(sweep, plan(sweep)[1])
    (path, msg), = e.value.problems
    assert path == "trial t0001 (training.num_envs = -1): training.num_envs" and "greater than or equal to 1" in msg


def test_base_sections_overrides_and_robot_moves():
    sweep = sweep_of("""
[base]
preset = "alt8"
[base.training]
num_envs = 4
[base.overrides]
"training.num_envs" = 6
"environment.target" = [0.3, 0.1, 0.75]
[[axes]]
field = "robot.rotate_deg"
values = [30.0]
[[axes]]
field = "robot.offset"
values = [[0.05, -0.05, 0.02]]
""")
    cfg = trial_config(sweep, plan(sweep)[0])
    nominal = np.asarray(load_config(preset="alt8").mechanism.anchors)
    assert cfg.training.num_envs == 6 and cfg.environment.target == [0.3, 0.1, 0.75]
    # A turn by 30 deg about z: x' = x cos - y sin, y' = x sin + y cos; then every anchor moves by the offset.
    c, s = math.sqrt(3) / 2, 0.5
    x, y, z = nominal.T
    turned = np.stack([c * x - s * y, s * x + c * y, z], axis=1) + [0.05, -0.05, 0.02]
    assert np.allclose(cfg.mechanism.anchors, turned)


def test_summary_means_spreads_worst_and_best():
    def row(name, target, seed, valid, short, status="done"):
        return {"trial": name, "fields": {"environment.target": target, "training.seed": seed}, "status": status,
                "metrics": {"train.valid_fraction": valid, "train.short_drives": short} if status == "done" else {},
                "run_dir": f"trials/{name}"}

    rows = [row("a", [1, 0, 0], 0, 0.2, 3), row("b", [1, 0, 0], 1, 0.4, 1), row("c", [1, 0, 0], 2, 0.9, 2),
            row("d", [0, 1, 0], 0, 0.5, 0), row("e", [0, 1, 0], 1, None, None, status="failed")]
    s = summarize(rows, ["train.valid_fraction", "train.short_drives"])
    assert (s["trials"], s["done"], s["failed"]) == (5, 4, 1)
    first, second = s["settings"]
    assert first["fields"] == {"environment.target": [1, 0, 0]} and (first["trials"], first["failed"]) == (3, 0)
    v = first["metrics"]["train.valid_fraction"]
    assert v["mean"] == pytest.approx(0.5) and v["std"] == pytest.approx(math.sqrt((0.09 + 0.01 + 0.16) / 3))
    assert (v["worst"], v["best"], v["n"]) == (0.2, 0.9, 3)
    short = first["metrics"]["train.short_drives"]
    assert (short["worst"], short["best"]) == (3, 1)  # fewer short drives is better
    assert (second["trials"], second["failed"]) == (1, 1)
    assert s["best"]["train.valid_fraction"]["trial"] == "c" and s["best"]["train.short_drives"]["trial"] == "d"
    assert s["best"]["train.valid_fraction"]["run_dir"] == "trials/c"


@pytest.mark.parametrize("swept", [["training.seed"], ["environment.target", "training.seed"],
                                    ["environment.target", "agent.tau", "training.seed"],
                                    ["environment.target", "agent.tau", "agent.gamma"]])
def test_png_plots_each_swept_field_or_a_heat_map(tmp_path, swept):
    from PIL import Image

    from cdpr_ti.apps.sweep import write_png

    rows = [{"trial": f"t{i}", "status": "done" if i != 3 else "failed",
             "fields": {"environment.target": [0.8 * (i % 2), 0.0, 0.75], "agent.tau": [1e-3, 5e-3][i // 4 % 2],
                        "agent.gamma": [0.9, 0.99][i // 2 % 2],
                        "training.seed": i}, "metrics": {"eval.valid_fraction": i / 10} if i != 3 else {}}
            for i in range(8)]
    for r in rows:
        r["fields"] = {k: v for k, v in r["fields"].items() if k in swept}
    path = write_png(rows, swept, ["eval.valid_fraction"], tmp_path / "s.png")
    width, height = Image.open(path).size
    # One panel per swept field besides the seed, or one heat map for two such fields.
    others = len([f for f in swept if f != "training.seed"])
    panels = 1 if others <= 2 else others
    assert width == pytest.approx(4.2 * panels * 110, abs=2) and height == pytest.approx(3.0 * 110, abs=2)


def test_evaluation_groups_become_fixed_metric_names():
    from cdpr_ti.apps.sweep import evaluation_metrics

    groups = {"agent": {"members": 1, "valid_fraction": 0.9}, "agent, no compensator": {"valid_fraction": 0.5},
              "agent, robots rotated 30 deg": {"valid_fraction": 0.8}, "nominal model, 0.5 mm/step": {"progress": 0.1},
              "true model, 2 mm/step": {"progress": 0.2}}
    assert evaluation_metrics(groups) == {
        "eval.valid_fraction": 0.9, "eval.no_compensator.valid_fraction": 0.5, "eval.rotated.valid_fraction": 0.8,
        "eval.nominal_0p5mm.progress": 0.1, "eval.true_2mm.progress": 0.2}


def test_workers_get_pinned_thread_variables():
    env = thread_environment(1)
    assert env["OMP_NUM_THREADS"] == env["TI_CPU_MAX_NUM_THREADS"] == "1"


@pytest.mark.slow  # two worker processes start (torch imports): ~10 s, more on a loaded machine
def test_a_failing_trial_is_marked_failed_and_the_sweep_goes_on(tmp_path):
    """Two evaluations of agents that do not exist: each fails in its worker with the reason, the sweep finishes,
    writes both rows and the CLI exits 1."""
    text = """
[trial]
run = "evaluate"
agent = "no_such_run"
[[axes]]
field = "evaluation.robots"
values = [1, 2]
"""
    result = CliRunner().invoke(app, ["sweep", str(write(tmp_path, text)), "-o", str(tmp_path / "s"), "--workers", "1"])
    assert result.exit_code == 1, result.output
    rows = json.loads((tmp_path / "s" / RESULTS_JSON).read_text())
    assert [r["status"] for r in rows] == ["failed", "failed"]
    assert all("FileNotFoundError" in r["error"] and "no_such_run" in r["error"] for r in rows)
    assert "--resume" in said(result)
    # The directory now holds that sweep: without --resume it is refused, and so is a resume with another plan.
    again = CliRunner().invoke(app, ["sweep", str(tmp_path / "sweep.toml"), "-o", str(tmp_path / "s")])
    assert again.exit_code == 2 and "already holds a sweep" in said(again)
    changed = write(tmp_path, text.replace("[1, 2]", "[1, 3]"), "changed.toml")
    again = CliRunner().invoke(app, ["sweep", str(changed), "-o", str(tmp_path / "s"), "--resume"])
    assert again.exit_code == 2 and "--resume" in said(again) and "t0001" in said(again), again.stderr
    changed = write(tmp_path, text.replace('run = "evaluate"', 'run = "evaluate"\npolicy = "last"'), "changed2.toml")
    again = CliRunner().invoke(app, ["sweep", str(changed), "-o", str(tmp_path / "s"), "--resume"])
    assert again.exit_code == 2 and "another [base] or [trial]" in said(again), again.stderr


# -- real trainings (slow) ------------------------------------------------------------------------


def metric_rows(rows: list[dict]) -> list[tuple]:
    return [(r["trial"], r["fields"], r["status"], r["metrics"]) for r in rows]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The 8-trial sweep on the local backend, 2 workers of one thread each, run once for the tests below."""
    folder = tmp_path_factory.mktemp("sweep")
    sweep = load_sweep(write(folder, TINY_SWEEP))
    return sweep, folder, run_sweep(sweep, folder / "local", LocalBackend(workers=2))


def sweep_command(sweep_file: Path, out: Path, *extra: str) -> subprocess.Popen:
    code = "import sys; from cli.main import app; sys.exit(app())"
    return subprocess.Popen([sys.executable, "-c", code, "sweep", str(sweep_file), "-o", str(out), *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def wait_for(out: Path, proc: subprocess.Popen, test, timeout: float = 900.0) -> list[dict]:
    deadline = time.time() + timeout
    while time.time() < deadline:
        assert proc.poll() is None, "the sweep ended before the moment the test waits for"
        try:
            rows = json.loads((out / RESULTS_JSON).read_text())
        except (OSError, ValueError):
            rows = []
        if rows and test(rows):
            return rows
        time.sleep(0.1)
    raise AssertionError("timed out")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie has died already
        return f.read().split()[2] != "Z"


@pytest.mark.slow
def test_local_sweep_writes_results_summary_and_run_directories(reference):
    from cdpr_ti.agent import Agent

    _, _, result = reference
    directory = result.directory
    assert [r["status"] for r in result.rows] == ["done"] * 8
    for name in (PLAN_FILE, RESULTS_JSON, RESULTS_CSV, SUMMARY_JSON, SUMMARY_PNG):
        assert (directory / name).is_file(), name
    assert (directory / SUMMARY_PNG).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with (directory / RESULTS_CSV).open() as f:
        table = list(csv.DictReader(f))
    assert len(table) == 8 and {r["training.seed"] for r in table} == {"0", "1", "2", "3"}
    for row in result.rows:
        run = directory / row["run_dir"]
        # The row reports what the training wrote into its own run directory, which loads as an agent.
        own = json.loads((run / "summary.json").read_text())
        assert row["metrics"]["train.valid_fraction"] == own["valid_fraction"]
        assert row["metrics"]["train_best.valid_fraction"] == own["best"]["valid_fraction"]
        assert 0.0 <= own["valid_fraction"] <= 1.0 and own["steps"] == 400
        assert Agent.load(run, "best").config.environment.target == row["fields"]["environment.target"]
    # The seeds of a target differ (the seed reaches the training), the summary averages over them.
    by_seed = {r["fields"]["training.seed"]: r["metrics"] for r in result.rows[:4]}
    assert len({json.dumps(m, sort_keys=True) for m in by_seed.values()}) > 1
    settings = result.summary["settings"]
    assert [s["trials"] for s in settings] == [4, 4]
    values = [r["metrics"]["train.valid_fraction"] for r in result.rows[:4]]
    assert settings[0]["metrics"]["train.valid_fraction"]["mean"] == pytest.approx(np.mean(values))
    assert settings[0]["metrics"]["train.valid_fraction"]["worst"] == min(values)


@pytest.mark.slow
def test_sigkill_of_the_sweep_then_resume_gives_identical_rows(reference):
    _, folder, clean = reference
    out = folder / "killed"
    proc = sweep_command(folder / "sweep.toml", out, "--workers", "2")
    try:
        rows = wait_for(out, proc, lambda rows: 1 <= sum(r["status"] == "done" for r in rows) <= 6)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    workers = {r["pid"] for r in rows if r.get("pid")}
    deadline = time.time() + 30
    while any(alive(p) for p in workers) and time.time() < deadline:
        time.sleep(0.2)
    assert not any(alive(p) for p in workers), "workers outlived the killed sweep"
    kept = sum(r["status"] == "done" for r in json.loads((out / RESULTS_JSON).read_text()))
    resumed = run_sweep(load_sweep(folder / "sweep.toml"), out, LocalBackend(workers=2), resume=True)
    assert 1 <= kept < 8
    assert metric_rows(resumed.rows) == metric_rows(clean.rows)


@pytest.mark.slow
def test_sigkill_of_one_worker_fails_its_trial_only_and_resume_completes_it(reference):
    _, folder, clean = reference
    out = folder / "worker_killed"
    proc = sweep_command(folder / "sweep.toml", out, "--workers", "2")
    try:
        rows = wait_for(out, proc, lambda rows: any(r["status"] == "done" for r in rows)
                        and any(r["status"] == "running" for r in rows))
        victim = next(r for r in rows if r["status"] == "running")
        os.kill(victim["pid"], signal.SIGKILL)
        assert proc.wait(timeout=900) == 1
    finally:
        if proc.poll() is None:
            proc.kill()
    rows = json.loads((out / RESULTS_JSON).read_text())
    failed = [r for r in rows if r["status"] != "done"]
    assert [r["trial"] for r in failed] == [victim["trial"]] and "SIGKILL" in failed[0]["error"]
    done = {row[0]: row for row in metric_rows(rows) if row[2] == "done"}
    assert [row for row in metric_rows(clean.rows) if row[0] in done] == list(done.values())
    resumed = run_sweep(load_sweep(folder / "sweep.toml"), out, LocalBackend(workers=2), resume=True)
    assert metric_rows(resumed.rows) == metric_rows(clean.rows)


@pytest.mark.slow
def test_ray_backend_gives_the_same_rows_as_the_local_one(reference):
    ray = pytest.importorskip("ray", reason="the Ray backend needs the optional extra: pip install 'ray[default]'")
    from cdpr_ti.apps.sweep_backends import RayBackend

    sweep, folder, clean = reference
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        result = run_sweep(sweep, folder / "ray", RayBackend(workers=2))
    finally:
        ray.shutdown()
    assert metric_rows(result.rows) == metric_rows(clean.rows)


@pytest.mark.slow
def test_resume_continues_an_interrupted_training_from_its_checkpoint(tmp_path):
    """A trial interrupted after its first checkpoint goes on from it with train(..., resume=True): the rows logged
    before the interruption stay, the run reaches its total, the trial says it was resumed."""
    from cdpr_ti.apps.train import train

    text = TINY_SWEEP.replace("checkpoint_every = 400", "checkpoint_every = 200").replace("eval_every = 400", "eval_every = 200")
    text = text.replace("values = [0, 1, 2, 3]", "values = [5]").replace(f"values = {TARGETS}", "values = [[0.8, 0.0, 0.75]]")
    sweep = load_sweep(write(tmp_path, text))
    (trial,) = plan(sweep)
    run = tmp_path / "s" / "trials" / trial.name

    class Interrupted(Exception):
        pass

    def stop_after_checkpoint(progress):
        if progress.steps >= 200:
            raise Interrupted

    with pytest.raises(Interrupted):
        train(trial_config(sweep, trial), run, on_progress=stop_after_checkpoint)
    before = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["steps"] for line in before] == [200]
    result = run_sweep(sweep, tmp_path / "s", LocalBackend(workers=1), resume=True)
    assert result.rows[0]["status"] == "done", result.rows[0]["error"]
    assert json.loads((run / "sweep_result.json").read_text())["resumed"] is True
    after = (run / "metrics.jsonl").read_text().splitlines()
    assert after[:1] == before and [json.loads(line)["steps"] for line in after] == [200, 400]
    assert result.rows[0]["metrics"]["train.valid_fraction"] == json.loads(after[-1])["valid_fraction"]
