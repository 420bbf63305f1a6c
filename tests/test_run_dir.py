"""The run directory's files: the atomic writer, the metrics log, the replay store and the loaders' errors."""

import json
import os
import pickle

import numpy as np
import pytest
import torch

from cdpr_ti import run_dir as rd
from cdpr_ti.agent import Agent
from cdpr_ti.apps.train import resumed_config, training_device
from cdpr_ti.atomic import atomic_path, atomic_torch_save, atomic_write, atomic_write_text
from cdpr_ti.config import ConfigError, load_config, to_toml


# -- the atomic writer -------------------------------------------------------------------------------------------

def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "a.txt"
    atomic_write_text(target, "old")

    def half_then_fail(f):
        f.write(b"new but cut")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, half_then_fail)
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "b.rrd") as tmp:  # a library writing by name
        tmp.write_bytes(b"partial")
        raise RuntimeError("library failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]


def test_temporary_names_are_unique_and_files_get_the_usual_permissions(tmp_path):
    target = tmp_path / "x.bin"
    with atomic_path(target) as first, atomic_path(target) as second:  # two writers of one file at once
        assert first != second and first.parent == second.parent == tmp_path
        first.write_bytes(b"1")
        second.write_bytes(b"2")
    assert target.read_bytes() == b"1"  # the later rename wins: a whole file either way
    umask = os.umask(0o022)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.bin"]


# -- metrics.jsonl -------------------------------------------------------------------------------------------------

def test_metrics_ignore_a_torn_last_line_and_name_a_bad_one_before_it(tmp_path):
    log = tmp_path / rd.METRICS_FILE
    assert rd.read_metrics(log) == []
    for steps in (100, 200, 300):
        rd.append_metrics(log, {"steps": steps, "valid_fraction": 0.5})
    whole = log.read_bytes()
    # SIGKILL in the middle of the next row: any prefix of it is ignored.
    nxt = json.dumps({"steps": 400, "valid_fraction": 0.25}).encode()
    for cut in (1, 9, len(nxt)):
        log.write_bytes(whole + nxt[:cut])
        assert [r["steps"] for r in rd.read_metrics(log)] == [100, 200, 300]
    log.write_bytes(whole + nxt[:9])
    assert [r["steps"] for r in rd.keep_metrics_until(log, 200)] == [100, 200]
    assert log.read_text() == whole.decode().split("\n", 2)[0] + "\n" + whole.decode().split("\n", 2)[1] + "\n"
    rd.append_metrics(log, {"steps": 300})
    assert [r["steps"] for r in rd.read_metrics(log)] == [100, 200, 300]
    log.write_text('{"steps": 100}\n{"steps": 2\n{"steps": 300}\n')
    with pytest.raises(rd.RunFileError, match="line 2"):
        rd.read_metrics(log)


# -- the replay store ----------------------------------------------------------------------------------------------

def rows_of(first, stop, width=3):
    """Rows whose values say which transition they are: row g = [g, g + 0.5, g + 0.25]."""
    g = np.arange(first, stop, dtype=np.float32)[:, None]
    return g + np.array([0.0, 0.5, 0.25], dtype=np.float32)[:width]


def test_replay_rows_survive_chunking_a_torn_tail_and_forgetting(tmp_path, monkeypatch):
    monkeypatch.setattr(rd, "CHUNK_ROWS", 4)
    store = rd.ReplayStore(tmp_path, 3)
    store.append(0, rows_of(0, 3))
    store.append(3, rows_of(3, 10))  # fills chunk 0 .. 3, then 4 .. 7 and 8 ..
    assert [start for start, _ in store.chunks()] == [0, 4, 8]
    np.testing.assert_array_equal(store.read(0, 10), rows_of(0, 10))
    np.testing.assert_array_equal(store.read(5, 9), rows_of(5, 9))
    # Rows appended after the last checkpoint (10 rows), one of them torn by a kill: cut off on resume.
    with (tmp_path / rd.REPLAY_DIR / "000000000008.f32").open("ab") as f:
        f.write(rows_of(10, 12).tobytes()[:-5])
    np.testing.assert_array_equal(store.read(6, 10), rows_of(6, 10))
    store.truncate(10)
    store.append(10, rows_of(10, 13))
    np.testing.assert_array_equal(store.read(0, 13), rows_of(0, 13))
    # A ring buffer of 5 rows only needs the last 5: whole chunks before them go.
    store.forget_before(13 - 5)
    assert [start for start, _ in store.chunks()] == [8, 12]
    np.testing.assert_array_equal(store.read(8, 13), rows_of(8, 13))
    # Rows the ring dropped unseen (more than its capacity between checkpoints) leave a gap: a new chunk starts.
    store.append(20, rows_of(20, 22))
    np.testing.assert_array_equal(store.read(20, 22), rows_of(20, 22))
    with pytest.raises(rd.RunFileError, match="row 13 is missing"):
        store.read(12, 22)


def test_a_replay_buffer_round_trips_through_the_store_across_its_wrap(tmp_path):
    from cdpr_ti.agent.ddpg import ReplayBuffer

    buf = ReplayBuffer(5, obs_dim=2, act_dim=1, device=torch.device("cpu"))
    store = rd.ReplayStore(tmp_path, buf.row_floats)
    stored = 0
    for start in (0, 3, 6, 9):  # 12 transitions into 5 slots, "checkpointed" after each batch of 3
        g = torch.arange(start, start + 3, dtype=torch.float32)
        buf.add(g[:, None].repeat(1, 2), g[:, None] / 10, g * 2, g[:, None].repeat(1, 2) + 100, g % 2)
        first = max(stored, buf.added - buf.size)
        store.append(first, buf.rows(first, buf.added).numpy())
        stored = buf.added
    back = ReplayBuffer(5, 2, 1, torch.device("cpu"))
    back.restore(torch.from_numpy(store.read(buf.added - buf.size, buf.added)), buf.added)
    assert (back.pos, back.size) == (buf.pos, buf.size) == (2, 5)
    torch.testing.assert_close(back.data, buf.data)
    held = sorted(back.reward.tolist())
    assert held == [14.0, 16.0, 18.0, 20.0, 22.0]  # transitions 7 .. 11 (reward 2 g)
    torch.testing.assert_close(back.next_obs[:, 0], back.obs[:, 0] + 100)


# -- loaders: every unreadable file named ------------------------------------------------------------------------

class NotWeights:
    """Something pickle can store and weights_only refuses to run."""


@pytest.mark.parametrize("content", [b"", b"\x00garbage\xff" * 10, pickle.dumps(NotWeights()), "torch-object"],
                         ids=["empty", "garbage", "pickle", "torch-object"])
def test_every_unreadable_torch_file_is_named(tmp_path, content):
    path = tmp_path / rd.CHECKPOINT_FILE
    if content == "torch-object":
        torch.save({"x": NotWeights()}, path)  # a valid torch file that weights_only=True refuses to unpickle
    else:
        path.write_bytes(content)
    with pytest.raises(rd.RunFileError) as caught:
        rd.load_checkpoint(tmp_path)
    assert caught.value.path == path and ("empty" in caught.value.reason or "not a readable checkpoint" in caught.value.reason)


def test_a_checkpoint_without_its_fields_or_from_format_1_is_refused(tmp_path):
    atomic_torch_save({"agent": {}, "buffer": {}, "steps": 3}, tmp_path / rd.CHECKPOINT_FILE)
    with pytest.raises(rd.RunFileError, match="format 1"):
        rd.load_checkpoint(tmp_path)
    atomic_torch_save({"format": rd.FORMAT_VERSION, "agent": {}, "steps": 3}, tmp_path / rd.CHECKPOINT_FILE)
    with pytest.raises(rd.RunFileError, match="no slow_actor, replay_rows"):
        rd.load_checkpoint(tmp_path)
    with pytest.raises(rd.RunFileError, match="format 1"):
        rd.read_manifest(tmp_path)
    (tmp_path / rd.MANIFEST_FILE).write_text('{"format": 99}')
    with pytest.raises(rd.RunFileError, match="format 99"):
        rd.read_manifest(tmp_path)


@pytest.fixture
def policy_run(tmp_path):
    from cdpr_ti.agent.ddpg import Actor, Policy, RunningNorm

    cfg = load_config(overrides=["agent.hidden=[4]"])
    (tmp_path / rd.CONFIG_FILE).write_text(to_toml(cfg))
    Agent.save_policy(Policy(RunningNorm(5), Actor(5, 8, [4])), 5, 8, [4], tmp_path / rd.POLICY_FILE)
    return tmp_path


@pytest.mark.parametrize("name", [rd.POLICY_FILE, rd.BEST_POLICY_FILE])
def test_an_unreadable_policy_is_named(policy_run, name):
    assert Agent.load(policy_run).obs_dim == 5
    which = "best" if name == rd.BEST_POLICY_FILE else "last"
    for content in (b"", b"PK\x03\x04 not really a zip", torch.tensor([1.0])):
        if isinstance(content, bytes):
            (policy_run / name).write_bytes(content)
        else:
            torch.save(content, policy_run / name)
        with pytest.raises(rd.RunFileError) as caught:
            Agent.load(policy_run, which)
        assert caught.value.path == policy_run / name
    torch.save({"obs_dim": 5, "act_dim": 8, "hidden": [7], "state": {}}, policy_run / name)
    with pytest.raises(rd.RunFileError, match="do not fit"):
        Agent.load(policy_run, which)


def test_a_config_that_is_not_utf8_is_named(policy_run):
    (policy_run / rd.CONFIG_FILE).write_bytes("[agent]\nhidden = [4] # \u00e9\n".encode("latin-1"))
    with pytest.raises(ConfigError, match="not UTF-8") as caught:
        Agent.load(policy_run)
    assert str(policy_run / rd.CONFIG_FILE) in caught.value.problems[0][1]


# -- what a resume may change, and what validation of the fields alone cannot see ---------------------------------

def test_a_resume_extends_total_steps_and_refuses_any_other_change():
    stored = load_config(overrides=["training.total_steps=1000"])
    assert resumed_config(stored, None) is stored
    assert resumed_config(stored, load_config(overrides=["training.total_steps=5000"])).training.total_steps == 5000
    with pytest.raises(ConfigError) as caught:
        resumed_config(stored, load_config(overrides=["training.total_steps=5000", "agent.actor_lr=1e-3", "training.seed=4"]))
    assert [p for p, _ in caught.value.problems] == ["agent.actor_lr", "training.seed"]


def test_the_training_device_follows_the_arch_and_cuda_without_a_gpu_is_refused_by_name():
    assert training_device(load_config(overrides=["training.device=cpu"])) == torch.device("cpu")
    assert training_device(load_config(overrides=["training.device=auto", "simulation.arch=cpu"])) == torch.device("cpu")
    if torch.cuda.is_available():
        for arch in ("auto", "cuda"):  # 'auto' follows the arch, also when the arch is 'auto' itself
            assert training_device(load_config(overrides=[f"simulation.arch={arch}"])).type == "cuda"
        pytest.skip("this machine has CUDA: the refusals below cannot happen here")
    assert training_device(load_config(overrides=["training.device=auto", "simulation.arch=auto"])) == torch.device("cpu")
    for field in ("training.device", "simulation.arch"):
        with pytest.raises(ConfigError) as caught:
            training_device(load_config(overrides=[f"{field}=cuda"]))
        assert caught.value.problems[0][0] == field and "cuda" in caught.value.problems[0][1].lower()
