"""The Rerun recording read back from disk: entity tree, steps per robot, tensions equal to the simulated ones,
embedded blueprint; and the PNG summary."""

import numpy as np
import pytest
from rerun.chunk import RrdReader

from cdpr_ti.adapters.png_summary import write_png
from cdpr_ti.adapters.rerun_recording import robot_path, rope_colors, set_path, write_recording


@pytest.fixture(scope="module")
def recording(small_evaluation, tmp_path_factory):
    path = write_recording(small_evaluation, tmp_path_factory.mktemp("rrd") / "eval.rrd")
    reader = RrdReader(path)
    chunks = reader.store().stream().to_chunks()
    by_entity: dict[str, list] = {}
    for c in chunks:
        by_entity.setdefault(c.entity_path, []).append(c)
    return path, reader, by_entity


def temporal(by_entity, entity):
    return [c for c in by_entity.get(entity, []) if not c.is_static]


def test_recording_is_complete_and_atomic(recording):
    path, reader, _ = recording
    assert path.is_file() and not list(path.parent.glob("*.tmp"))
    assert [b.application_id for b in reader.blueprints()] == ["cdpr_ti"]  # the layout travels inside the file
    assert len(reader.recordings()) == 1


def test_entity_tree_has_a_subtree_per_robot_and_driver(small_evaluation, recording):
    _, _, by_entity = recording
    for entity in ("/frame", "/frame/nominal_anchors", "/frame/anchor_cubes", "/targets"):
        assert entity in by_entity
    for s in small_evaluation.sets:
        traj = by_entity[f"/trajectories/{set_path(s)}"]
        strips = traj[0].to_record_batch().column("LineStrips3D:strips")[0]
        assert len(strips) == 3  # one strip per robot, all robots
        for r in range(2):  # evaluation.recorded_robots = 2
            base = robot_path(s, r)
            for child in ("tension", "position", "orientation", "ropes", "platform"):
                assert temporal(by_entity, f"{base}/{child}"), f"{base}/{child}"
            for child in ("anchors", "trajectory", "platform/plate", "platform/rod", "tension/limits"):
                assert f"{base}/{child}" in by_entity
        assert f"{robot_path(s, 2)}/tension" not in by_entity


def test_logged_tensions_and_steps_equal_the_simulated_ones(small_evaluation, recording):
    _, _, by_entity = recording
    for s in small_evaluation.sets:
        for r in range(2):
            chunks = temporal(by_entity, f"{robot_path(s, r)}/tension")
            rows = sum(c.num_rows for c in chunks)
            assert rows == s.drives.max_steps + 1
            logged, steps = [], []
            for c in chunks:
                rb = c.to_record_batch()
                logged += rb.column("Scalars:scalars").to_pylist()
                steps += rb.column("step").to_pylist()
            order = np.argsort(steps)
            assert np.array_equal(np.asarray(steps)[order], np.arange(s.drives.max_steps + 1))
            assert np.allclose(np.asarray(logged)[order], s.drives.tensions[r])


def test_rope_colours_tell_slack_in_range_and_over_apart():
    c = rope_colors(np.array([5.0, 10.0, 80.0, 150.0, 151.0]), 10.0, 150.0)
    slack, ok, over = c[0].tolist(), c[1].tolist(), c[4].tolist()
    assert len({tuple(slack), tuple(ok), tuple(over)}) == 3
    assert c[2].tolist() == ok and c[3].tolist() == ok


def test_png_summary_is_a_picture(small_evaluation, tmp_path):
    import matplotlib.image

    path = write_png(small_evaluation, tmp_path / "summary.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    h, w = matplotlib.image.imread(path).shape[:2]
    assert h > 500 and w > 500


def test_png_draws_a_planar_robot_in_its_plane(small_evaluation):
    from cdpr_ti.adapters.png_summary import view_axes
    from cdpr_ti.config import load_config

    assert view_axes(small_evaluation) == ((0, 1), "from above")
    planar = type(small_evaluation)(**{**vars(small_evaluation), "config": load_config(preset="planar4")})
    assert view_axes(planar) == ((0, 2), "in the x-z plane")
