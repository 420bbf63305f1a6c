"""The ``cdpr-ti`` command line: config show / validate, --set overrides, simulate, error reporting."""

import re
import tomllib

import pytest
from typer.testing import CliRunner

from cdpr_ti.config import load_config, to_toml
from cli.main import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, list(args), env={"COLUMNS": "400"})  # wide: no message wraps inside a file name


def all_output(result) -> str:
    return result.stdout + result.stderr


def assert_clean_error(result, code=2):
    """A user error: the given exit code, a message, no Python traceback, no escaped exception."""
    text = all_output(result)
    assert result.exit_code == code, text
    assert "Traceback" not in text
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return " ".join(text.split())  # rich wraps long lines: compare on normalized whitespace


# -- config show -----------------------------------------------------------------------------------


def test_config_show_planar4_prints_parseable_toml():
    result = invoke("config", "show", "--preset", "planar4")
    assert result.exit_code == 0, all_output(result)
    data = tomllib.loads(result.stdout)
    assert data["mechanism"]["dof"] == "planar"
    assert len(data["mechanism"]["anchors"]) == 4
    assert data["mechanism"]["mass"] == 2.0
    assert data["environment"]["target"] == [0.5, 0.0, 0.75]


def test_config_show_default_is_paper_and_round_trips(tmp_path):
    result = invoke("config", "show")
    assert result.exit_code == 0, all_output(result)
    path = tmp_path / "shown.toml"
    path.write_text(result.stdout)
    assert load_config(path=path).model_dump() == load_config(preset="paper").model_dump()


def test_config_show_applies_set():
    result = invoke("config", "show", "--set", "simulation.substeps=7", "-s", "environment.target=[0.5, 0.1, 0.7]")
    assert result.exit_code == 0, all_output(result)
    assert re.search(r"^substeps = 7$", result.stdout, re.M)
    data = tomllib.loads(result.stdout)
    assert data["simulation"]["substeps"] == 7
    assert data["environment"]["target"] == [0.5, 0.1, 0.7]


def test_config_show_reads_a_file_with_its_preset(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text('preset = "alt8"\n[mechanism]\nmass = 4.5\n')
    result = invoke("config", "show", "--config", str(path), "--set", "simulation.substeps=3")
    assert result.exit_code == 0, all_output(result)
    data = tomllib.loads(result.stdout)
    assert data["mechanism"]["mass"] == 4.5
    assert data["mechanism"]["anchors"] == load_config(preset="alt8").mechanism.anchors
    assert data["simulation"]["substeps"] == 3


def test_set_with_unknown_field_exits_2_naming_it():
    result = invoke("config", "show", "--set", "simulation.substep=7")
    text = assert_clean_error(result)
    assert "simulation.substep:" in text
    assert "unknown key" in text
    assert "substeps" in text  # the allowed keys are listed
    assert "[mechanism]" not in result.stdout  # nothing printed as if it had worked


def test_set_with_out_of_range_value_exits_2():
    result = invoke("config", "show", "--set", "simulation.substeps=0")
    text = assert_clean_error(result)
    assert "simulation.substeps" in text and "'auto' or an integer from 1 to 10000" in text


def test_unknown_preset_exits_2():
    text = assert_clean_error(invoke("config", "show", "--preset", "nosuch"))
    assert "nosuch" in text and "planar4" in text


# -- config validate -------------------------------------------------------------------------------


def test_config_validate_good_file(tmp_path):
    path = tmp_path / "good.toml"
    path.write_text(to_toml(load_config(preset="alt8")))
    result = invoke("config", "validate", str(path))
    assert result.exit_code == 0, all_output(result)
    text = " ".join(result.stdout.split())
    assert "ok" in text
    assert "8 ropes" in text and "spatial" in text


def test_config_validate_planar_file_reports_its_shape(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('preset = "planar4"\n')
    result = invoke("config", "validate", str(path))
    assert result.exit_code == 0, all_output(result)
    text = " ".join(result.stdout.split())
    assert "4 ropes, planar" in text


def test_config_validate_bad_file_names_every_field(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(
        "[mechanism]\nmas = 6.0\ntension_min = -1.0\n"
        "[simulation]\nsubsteps = 0\nintegrator = \"rk4\"\n"
        "[environment.observation]\nhistory = 100\n"
    )
    result = invoke("config", "validate", str(path))
    text = assert_clean_error(result)
    for field in (
        "mechanism.mas",
        "mechanism.tension_min",
        "simulation.substeps",
        "simulation.integrator",
        "environment.observation.history",
    ):
        assert field in text, field
    assert "ok:" not in text


def test_config_validate_infeasible_geometry(tmp_path):
    path = tmp_path / "weak.toml"
    path.write_text("[mechanism]\ntension_max = 30.0\n")
    text = assert_clean_error(invoke("config", "validate", str(path)))
    assert "no rope tensions in [15, 25] N" in text


def test_config_validate_missing_file(tmp_path):
    missing = tmp_path / "missing.toml"
    text = assert_clean_error(invoke("config", "validate", str(missing)))
    assert "no such file" in text
    assert "missing.toml" in text


def test_config_show_missing_file(tmp_path):
    text = assert_clean_error(invoke("config", "show", "--config", str(tmp_path / "nope.toml")))
    assert "no such file" in text and "nope.toml" in text


def test_config_validate_invalid_toml(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[simulation\nsubsteps = 2\n")
    text = assert_clean_error(invoke("config", "validate", str(path)))
    assert "not valid TOML" in text


@pytest.mark.parametrize("name", ["[/]odd.toml", "[red]odd.toml"])
def test_config_validate_missing_file_with_brackets_in_name(tmp_path, name):
    missing = tmp_path / name
    text = assert_clean_error(invoke("config", "validate", str(missing)))
    assert name in text


# -- simulate --------------------------------------------------------------------------------------


def _rope_rows(stdout: str) -> dict[int, list[float]]:
    rows = {}
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("│").split("│")]
        if len(cells) == 5 and cells[0].isdigit():
            rows[int(cells[0])] = [float(c) for c in cells[1:]]
    return rows


def test_simulate_zero_commands_prints_tension_table():
    result = invoke("simulate", "-n", "8", "--steps", "5", "--commands", "zero")
    assert result.exit_code == 0, all_output(result)
    out = result.stdout
    assert "Rope tensions (N)" in out
    assert "Platform pose range" in out
    flat = " ".join(out.split())
    assert "8 robots (8 with a feasible pretension" in flat
    assert "5 steps of 25 ms" in flat
    rows = _rope_rows(out)
    assert sorted(rows) == list(range(1, 9))
    for rope, (pretension, lo, mean, hi) in rows.items():
        # Pretensions are kept in [F_min + margin, F_max - margin] = [15, 145] N.
        assert 15.0 - 0.01 <= lo <= mean <= hi <= 145.0 + 0.01, rope
        # Zero commands from the equilibrium at Pos0: every rope keeps its pretension.
        assert mean == pytest.approx(pretension, abs=0.015), rope
    # ... and the platform does not move.
    assert re.search(r"z \(m\) │ 0\.750 │\s+0\.7500 │ 0\.7500 │", out)
    assert "100.0%" in flat and "unstable robots: 0" in flat


def test_simulate_bogus_commands_is_rejected():
    text = assert_clean_error(invoke("simulate", "-n", "2", "--steps", "1", "--commands", "bogus"))
    assert "--commands" in text and "bogus" in text and "zero" in text and "random" in text


def test_simulate_bad_set_is_rejected_before_running():
    text = assert_clean_error(invoke("simulate", "-n", "2", "--steps", "1", "--set", "simulation.integrater=x"))
    assert "simulation.integrater" in text
    assert "Rope tensions" not in text


def test_simulate_missing_config_file(tmp_path):
    text = assert_clean_error(invoke("simulate", "-n", "2", "--steps", "1", "--config", str(tmp_path / "gone.toml")))
    assert "no such file" in text and "gone.toml" in text


# -- evaluate --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from cdpr_ti.apps.train import train

    run = tmp_path_factory.mktemp("runs") / "target_y"
    cfg = load_config(overrides=[
        "training.total_steps=2048", "training.num_envs=32", "training.eval_every=2048", "training.eval_robots=4",
        "agent.learning_starts=512", "agent.hidden=[16, 16]", "agent.batch_size=32", "environment.target=[0.0, 0.8, 0.75]",
        "environment.episode_duration=0.5",
    ])
    train(cfg, run)
    return run


def test_evaluate_prints_the_tables_and_writes_every_file(tiny_run, tmp_path):
    import json

    args = ["evaluate", str(tiny_run), "--robots", "3", "--rotate", "-45", "--set", "evaluation.baseline_speeds=[0.001]",
            "--json", str(tmp_path / "e.json"), "--rrd", str(tmp_path / "e.rrd"), "--png", str(tmp_path / "e.png")]
    result = runner.invoke(app, args, env={"COLUMNS": "200"})  # wide enough that no table cell wraps
    assert result.exit_code == 0, all_output(result)
    text = " ".join(result.stdout.split())
    for phrase in ("Drive quality", "Tensions", "Workspace coverage", "agent, no compensator", "agent, robots rotated -45 deg",
                   "nominal model, 1 mm/step", "true model, 1 mm/step", "target_y"):
        assert phrase in text, phrase
    data = json.loads((tmp_path / "e.json").read_text())
    assert data["robots"] == 3 and data["steps"] == 20
    for name in ("e.rrd", "e.npz", "e.png"):
        assert (tmp_path / name).stat().st_size > 0, name


def test_evaluate_warns_when_the_compensator_differs_from_the_agents_training(tiny_run):
    base = ["evaluate", str(tiny_run), "--robots", "2", "--no-baselines", "--no-rrd"]
    same = runner.invoke(app, base, env={"COLUMNS": "200"})
    assert same.exit_code == 0, all_output(same)
    assert "warning" not in all_output(same)
    other = runner.invoke(app, [*base, "--set", "compensator.gain=3e-5"], env={"COLUMNS": "200"})
    assert other.exit_code == 0, all_output(other)
    text = " ".join(all_output(other).split())
    assert "warning" in text and "compensator.gain: trained 0.0001, driven 3e-05" in text


def test_evaluate_without_runs_drives_the_baselines(tmp_path):
    result = invoke("evaluate", "--robots", "2", "--set", "environment.episode_duration=0.25", "--no-rrd",
                    "--trajectories", str(tmp_path / "t.npz"))
    assert result.exit_code == 0, all_output(result)
    assert "true model, 0.5 mm/step" in " ".join(result.stdout.split())
    assert (tmp_path / "t.npz").is_file()


@pytest.mark.parametrize(
    "args, field",
    [
        (["/nonexistent/run"], "RUN_DIR"),
        (["--robots", "0"], "evaluation.robots"),
        (["--which", "first"], "evaluation.policy"),
        (["--set", "evaluation.baseline_speeds=[0.01]"], "evaluation.baseline_speeds"),
        (["--set", "evaluation.seeds=3"], "evaluation.seeds"),
    ],
)
def test_evaluate_rejects_bad_input_naming_the_field(args, field):
    text = assert_clean_error(invoke("evaluate", *args, "--no-rrd", "--set", "environment.episode_duration=0.25"))
    assert field in text


def test_evaluate_reports_a_run_without_a_policy(tmp_path):
    (tmp_path / "config.toml").write_text(to_toml(load_config()))
    text = assert_clean_error(invoke("evaluate", str(tmp_path), "--no-rrd"))
    assert "no trained policy" in text


def test_evaluate_with_nothing_to_drive_or_conflicting_outputs_is_refused(tmp_path):
    assert "nothing to drive" in assert_clean_error(invoke("evaluate", "--no-baselines", "--no-rrd"))
    assert "--rrd" in assert_clean_error(invoke("evaluate", "--rrd", str(tmp_path / "x.rrd"), "--no-rrd"))
    text = assert_clean_error(invoke("evaluate", "--json", str(tmp_path), "--no-rrd"))
    assert "--json" in text and not list(tmp_path.glob("*.tmp"))


def test_evaluate_names_a_broken_run_config(tiny_run, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(tiny_run, broken)
    (broken / "config.toml").write_text((broken / "config.toml").read_text().replace("[simulation]", "[simulation]\nsubstep = 3"))
    text = assert_clean_error(invoke("evaluate", str(tiny_run), str(broken), "--no-rrd", "--no-baselines"))
    assert "simulation.substep" in text


# -- export ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fixed_run(tmp_path_factory):
    """A run directory without training: config.toml and a seeded policy saved as both 'last' and 'best'."""
    from conftest import fixed_policy
    from cdpr_ti.agent.policy import Agent

    run = tmp_path_factory.mktemp("runs") / "fixed"
    run.mkdir()
    cfg = load_config()
    (run / "config.toml").write_text(to_toml(cfg))
    for seed, name in ((3, "policy.pt"), (4, "best_policy.pt")):
        agent = fixed_policy(44, 8, seed=seed)
        Agent.save_policy(agent.policy, 44, 8, [32], run / name)
    return run


def test_export_writes_onnx_of_the_best_policy_beside_the_run(fixed_run):
    import numpy as np
    import onnxruntime as ort

    from cdpr_ti.agent.policy import Agent

    result = runner.invoke(app, ["export", str(fixed_run)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, all_output(result)
    text = " ".join(result.stdout.split())
    path = fixed_run / "best_policy.onnx"
    assert f"wrote {path}" in text and "observations (batch, 44) float32" in text
    assert "actions (batch, 8) float32 in [-1, 1]" in text
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    obs = np.random.default_rng(0).normal(size=(3, 44)).astype(np.float32)
    np.testing.assert_allclose(session.run(["actions"], {"observations": obs})[0], Agent.load(fixed_run, "best").act(obs), atol=1e-5)
    assert not list(fixed_run.glob("*.tmp"))


def test_export_torchscript_of_the_last_policy_to_a_new_folder(fixed_run, tmp_path):
    import torch

    from cdpr_ti.agent.policy import Agent

    target = tmp_path / "deploy" / "driver.ts"
    result = invoke("export", str(fixed_run), "--policy", "last", "--format", "torchscript", "-o", str(target))
    assert result.exit_code == 0, all_output(result)
    assert "driver.ts" in result.stdout and "(batch, 44)" in " ".join(result.stdout.split())
    obs = torch.randn(2, 44)
    torch.testing.assert_close(torch.jit.load(str(target))(obs), torch.as_tensor(Agent.load(fixed_run, "last").act(obs.numpy())))


def test_export_of_a_trained_run(tiny_run, tmp_path):
    result = invoke("export", str(tiny_run), "-o", str(tmp_path / "p.onnx"))
    assert result.exit_code == 0, all_output(result)
    assert (tmp_path / "p.onnx").stat().st_size > 0


@pytest.mark.parametrize(
    "args, message",
    [
        (["{missing}"], "no such folder"),
        (["{empty}"], "not a cdpr-ti run directory"),
        (["{no_policy}"], "no trained policy"),
        (["{last_only}"], "no trained policy"),
        (["{last_only}"], "--policy last exports the latest one"),
        (["{run}", "--format", "tflite"], "--format"),
        (["{run}", "--policy", "first"], "--policy"),
        (["{run}", "-o", "{empty}"], "cannot write a file"),
    ],
)
def test_export_reports_bad_input_clearly(fixed_run, tmp_path, args, message):
    (tmp_path / "empty").mkdir()
    (tmp_path / "no_policy").mkdir()
    (tmp_path / "no_policy" / "config.toml").write_text(to_toml(load_config()))
    last_only = tmp_path / "last_only"  # a run stopped before its first evaluation has no best policy yet
    last_only.mkdir()
    for name in ("config.toml", "policy.pt"):
        (last_only / name).write_bytes((fixed_run / name).read_bytes())
    names = {"missing": tmp_path / "missing", "empty": tmp_path / "empty", "no_policy": tmp_path / "no_policy",
             "last_only": last_only, "run": fixed_run}
    text = assert_clean_error(invoke("export", *[a.format(**names) for a in args]))
    assert message in text
    assert not list(fixed_run.glob("*.onnx.tmp"))


# -- files that do not load, devices that are not there ---------------------------------------------------------


NOT_UTF8 = "[simulation]\nsubsteps = 2 # caf\u00e9\n".encode("latin-1")
GARBAGE = {"empty": b"", "garbage": b"\x89PNG\r\n\x1a\n not a torch file at all" * 4}


def test_a_config_file_that_is_not_utf8_is_named(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(NOT_UTF8)
    for command in (["config", "show", "-c", str(path)], ["train", "-c", str(path)], ["evaluate", "-c", str(path)]):
        text = assert_clean_error(invoke(*command))
        assert f"{path}" in text and "not UTF-8" in text


def test_a_run_config_that_is_not_utf8_is_named(fixed_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(fixed_run, run)
    (run / "config.toml").write_bytes(NOT_UTF8)
    for command in (["evaluate", str(run), "--no-rrd"], ["export", str(run)], ["train", "--resume", str(run)]):
        text = assert_clean_error(invoke(*command))
        assert f"{run / 'config.toml'}" in text and "not UTF-8" in text


@pytest.mark.parametrize("kind", list(GARBAGE))
@pytest.mark.parametrize("name", ["best_policy.pt", "policy.pt"])
def test_an_unreadable_policy_file_is_named_by_evaluate_and_export(fixed_run, tmp_path, kind, name):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(fixed_run, run)
    (run / name).write_bytes(GARBAGE[kind])
    which = "best" if name == "best_policy.pt" else "last"
    for command in (["evaluate", str(run), "--which", which, "--no-rrd", "--no-baselines"],
                    ["export", str(run), "--policy", which]):
        text = assert_clean_error(invoke(*command))
        assert f"{run / name}" in text and ("empty" in text or "not a readable policy" in text)


@pytest.mark.parametrize("kind", list(GARBAGE))
def test_an_unreadable_checkpoint_is_named_on_resume(fixed_run, tmp_path, kind):
    import shutil

    from cdpr_ti.run_dir import write_manifest

    run = tmp_path / "run"
    shutil.copytree(fixed_run, run)
    write_manifest(run, 98)
    (run / "checkpoint.pt").write_bytes(GARBAGE[kind])
    text = assert_clean_error(invoke("train", "--resume", str(run)))
    assert f"{run / 'checkpoint.pt'}" in text


@pytest.mark.parametrize("field", ["simulation.arch", "training.device"])
def test_cuda_without_a_gpu_is_refused_by_name(field, tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    text = assert_clean_error(invoke("train", "--set", f"{field}=cuda", "-o", str(tmp_path / "r")))
    assert field in text and "cuda" in text.lower()
    assert not (tmp_path / "r").exists()  # refused before anything was written
    if field == "simulation.arch":
        text = assert_clean_error(invoke("evaluate", "--set", f"{field}=cuda", "--no-rrd"))
        assert field in text


def test_a_target_at_pos0_is_refused(tmp_path):
    pos0 = load_config().mechanism.initial_pose[:3]
    text = assert_clean_error(invoke("train", "--target", ",".join(map(str, pos0)), "-o", str(tmp_path / "r")))
    assert "environment.target" in text and "Pos0" in text


@pytest.mark.parametrize("extra, named", [
    (["--preset", "alt8"], "--preset"), (["--target", "0.4,0,0.75"], "--target"), (["--targets", "paper"], "--targets"),
    (["-o", "elsewhere"], "--run-dir"), (["--set", "agent.actor_lr=1e-3"], "--set agent.actor_lr=1e-3"),
])
def test_resume_refuses_every_option_but_extending_total_steps(fixed_run, extra, named):
    text = assert_clean_error(invoke("train", "--resume", str(fixed_run), *extra))
    assert named in text and "--resume" in text
