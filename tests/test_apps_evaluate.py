"""`cdpr-ti evaluate`: metrics on hand-made drives with known answers, the model-based baselines against the
static equilibrium they command, the Section 5 rotation against the rotated physics, and the trajectory file."""

import math

import numpy as np
import pytest

from conftest import fixed_policy

from cdpr_ti.apps.baselines import ModelBasedController, trapezoid
from cdpr_ti.apps.drive_quality import Drives, drive, drive_config, evaluation_anchors, policy_controller
from cdpr_ti.apps.evaluate import coverage, drive_metrics, load_trajectories, save_json, save_trajectories
from cdpr_ti.config import load_config, make_config
from cdpr_ti.envs.task import DriveTask
from cdpr_ti.sim.geometry import rotation_z, tension_distribution

CFG = load_config(preset="paper")
MECH = CFG.mechanism


def hand_made(direction, speed, valid_steps, steps=200, tension=20.0):
    """Drives moving in a straight line at ``speed`` m/step with 20 N in every rope, valid for ``valid_steps``."""
    R = len(valid_steps)
    poses = np.zeros((R, steps + 1, 6))
    poses[..., :3] = MECH.initial_pose[:3]
    t = np.arange(steps + 1)[:, None]
    for r in range(R):
        poses[r, :, :3] += t * np.asarray(direction[r], dtype=float) * speed
    tensions = np.full((R, steps + 1, MECH.num_cables), tension)
    ropes = np.cumsum(np.full((R, steps + 1, MECH.num_cables), 0.001), axis=1) - 0.001
    valid = np.ones((R, steps + 1), dtype=bool)
    for r, k in enumerate(valid_steps):
        valid[r, k + 1:] = False
    return Drives(poses, tensions, ropes, valid, np.repeat(np.asarray(MECH.anchors)[None], R, 0))


def test_valid_steps_count_the_points_before_the_first_violation_even_if_later_points_are_valid_again():
    d = hand_made([[1, 0, 0]], 0.001, [200])
    d.valid[0, 121] = False  # step 120 (0-based) violates; points after it are fine again
    assert d.valid_steps.tolist() == [120]


def test_metrics_of_a_drive_that_violates_at_step_120():
    d = hand_made([[1, 0, 0], [1, 0, 0]], 0.002, [120, 200])
    d.tensions[0, 150:, 3] = 5.0  # slack after the violation: counts against in_range, not against valid points
    d.poses[0, 130, 5] = 1.0  # a yaw spike after the violation is not part of the data
    m = drive_metrics(d, (0.8, 0.0, 0.75), MECH)
    assert m["valid_fraction"] == pytest.approx(320 / 400)
    assert m["short_drives"] == 1
    assert m["progress"] == pytest.approx((0.24 + 0.4) / 2)
    assert m["in_range"] == pytest.approx(1 - 51 / 400)
    assert m["tension_min"] == 5.0 and m["tension_max"] == 20.0
    assert m["gamma_max"] == 0.0
    assert m["rope_speed"] == pytest.approx(0.001)
    assert m["heading_deg"] == pytest.approx(0.0)


def test_each_early_end_is_put_down_to_the_constraint_its_first_violating_point_breaks():
    d = hand_made([[1, 0, 0]] * 5, 0.001, [50, 80, 120, 200, 150])
    d.tensions[0, 51, 2] = MECH.tension_min - 0.1  # slack at its first invalid point
    d.tensions[1, 81, 7] = MECH.tension_max + 0.1
    d.tensions[1, 81, 0] = MECH.tension_min - 0.1  # ... and slack at once: both count
    d.poses[2, 121, 4] = 0.31  # beta past a tilt limit of 0.3 rad (not past mechanism.pose_bounds)
    d.tensions[3, 100, 1] = 0.0  # a drive that never violates counts under none, whatever it shows
    # robot 4: invalid at point 151 with nothing out of range in the data: a simulator failure
    tilt = np.array(MECH.pose_bounds, dtype=float)
    tilt[3:5] = 0.3
    m = drive_metrics(d, (0.8, 0.0, 0.75), MECH, pose_bounds=tilt)
    assert [m[f"ends_{c}"] for c in ("below_min", "above_max", "outside_pose", "other")] == [2, 1, 1, 1]
    m = drive_metrics(d, (0.8, 0.0, 0.75), MECH)  # the mechanism's bounds: the tilt of 0.31 rad is inside them
    assert [m[f"ends_{c}"] for c in ("below_min", "above_max", "outside_pose", "other")] == [2, 1, 0, 2]


def test_heading_of_drives_toward_plus_y_is_90_degrees():
    d = hand_made([[0, 1, 0], [0, 1, 0]], 0.001, [200, 50])
    assert drive_metrics(d, (0.0, 0.8, 0.75), MECH)["heading_deg"] == pytest.approx(90.0)


def test_coverage_counts_cells_and_spread_over_directions():
    one_way = hand_made([[1, 0, 0]], 0.35 / 200, [200])  # 0 .. 0.35 m along +x: cells [0, 0.1), ..., [0.3, 0.4)
    c = coverage([one_way], MECH, 0.1)
    assert c["cells"] == 4
    assert c["cells_fraction"] == pytest.approx(4 / 256)
    assert c["evenness"] == pytest.approx(0.0)
    two_ways = hand_made([[1, 0, 0], [-1, 0, 0]], 0.3 / 200, [200, 200])
    assert coverage([two_ways], MECH, 0.1)["evenness"] == pytest.approx(math.log(2) / math.log(8))
    eight = hand_made([[math.cos(a), math.sin(a), 0] for a in np.arange(8) * math.pi / 4], 0.3 / 200, [200] * 8)
    assert coverage([eight], MECH, 0.1)["evenness"] == pytest.approx(1.0)


def test_trapezoid_profile_reaches_the_distance_without_exceeding_the_speed():
    for total, speed, ramp in [(0.2, 0.001, 10), (0.003, 0.001, 10), (1.0, 0.005, 1)]:
        d = trapezoid(total, speed, ramp, 300)
        v = np.diff(d)
        assert d[0] == 0 and d[-1] == pytest.approx(total)
        assert (v >= -1e-15).all() and v.max() <= speed + 1e-12
        assert np.abs(np.diff(v)).max() <= speed / ramp + 1e-12  # bounded acceleration


def test_true_model_baseline_reaches_the_static_equilibrium_it_commands():
    """Driving 5 cm toward +x on the nominal robot, then holding: the platform ends at the planned pose with the
    planned tension distribution (an independent static solve at that pose)."""
    cfg = drive_config(make_config(CFG, overrides={"environment.episode_duration": 3.0}), compensator=False)
    anchors = np.asarray(MECH.anchors, dtype=float)[None]
    goal = np.array([0.05, 0.0, 0.75])
    d = drive(cfg, ModelBasedController(cfg, anchors, goal, 0.0005), anchors)
    assert d.valid.all()
    assert np.abs(d.positions[0, -1] - goal).max() < 2e-3
    pose = np.r_[goal, 0.0, 0.0, 0.0][None]
    expected = tension_distribution(MECH, anchors, pose).tension[0]
    assert np.abs(d.tensions[0, -1] - expected).max() < 2.0


def test_baseline_speed_above_the_action_bound_is_an_error_naming_the_field():
    with pytest.raises(ValueError, match="evaluation.baseline_speeds"):
        ModelBasedController(CFG, np.asarray(MECH.anchors)[None], (0.8, 0, 0.75), 0.01)


def test_rotated_robots_driven_through_the_rotated_frame_give_the_rotated_trajectories():
    """Section 5: physics is invariant under a rotation about z (gravity is along z), so an agent that sees poses
    in the robot's frame must produce exactly the rotated trajectories of the unrotated robots."""
    cfg = drive_config(make_config(CFG, overrides={"environment.episode_duration": 1.0}))
    anchors = evaluation_anchors(cfg, 6, seed=5)
    agent = fixed_policy(DriveTask(cfg, 1).obs_dim, MECH.num_cables)
    plain = drive(cfg, policy_controller(agent.act), anchors)
    yaw = math.radians(-45.0)
    turned = drive(cfg, policy_controller(agent.act), anchors @ rotation_z(yaw).T, frame_yaw=yaw)
    assert np.abs(turned.positions - plain.positions @ rotation_z(yaw).T).max() < 1e-6
    assert np.abs(turned.tensions - plain.tensions).max() < 1e-4
    assert (turned.valid == plain.valid).all()
    gamma = (plain.poses[..., 5] + yaw + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(turned.poses[..., 5] - gamma).max() < 1e-6


def test_evaluate_drives_every_group_on_the_same_robots(small_evaluation):
    ev = small_evaluation
    assert list(ev.groups) == ["agent", "agent, no compensator", "agent, robots rotated 30 deg",
                               "nominal model, 1 mm/step", "true model, 1 mm/step"]
    first = ev.sets[0].drives.anchors
    for s in ev.sets:
        expected = first @ rotation_z(math.radians(30.0)).T if "rotated" in s.group else first
        assert np.allclose(s.drives.anchors, expected)
        assert s.drives.poses.shape == (3, 21, 6)
    rotated = next(s for s in ev.sets if "rotated" in s.group)
    assert np.allclose(rotated.target, [0.8 * -math.sin(math.radians(30)), 0.8 * math.cos(math.radians(30)), 0.75])
    assert ev.groups["agent"]["valid_fraction"] == pytest.approx(ev.sets[0].metrics["valid_fraction"])
    # The rotated robots drive the same drives turned by 30 deg: metrics taken in the robot's frame agree, the
    # heading (world frame) turns.
    plain, turned = ev.groups["agent"], ev.groups["agent, robots rotated 30 deg"]
    for key in ("valid_fraction", "progress", "gamma_min", "gamma_max", "alpha_max", "cells", "evenness"):
        assert turned[key] == pytest.approx(plain[key], abs=1e-6), key
    turn = rotated.metrics["heading_deg"] - ev.sets[0].metrics["heading_deg"]
    assert (turn - 30.0 + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-3)


def test_trajectory_file_and_json_round_trip(small_evaluation, tmp_path):
    import json

    save_trajectories(small_evaluation, tmp_path / "t.npz")
    cfg, sets = load_trajectories(tmp_path / "t.npz")
    assert cfg.evaluation.robots == 3
    assert [m["group"] for m, _ in sets] == [s.group for s in small_evaluation.sets]
    for (meta, d), s in zip(sets, small_evaluation.sets):
        assert np.allclose(d.poses, s.drives.poses, atol=1e-6) and np.allclose(d.tensions, s.drives.tensions, rtol=1e-6)
        assert (d.valid == s.drives.valid).all() and (d.valid_steps == s.drives.valid_steps).all()
        assert np.array_equal(d.anchors, s.drives.anchors)
    save_json(small_evaluation, tmp_path / "e.json")
    data = json.loads((tmp_path / "e.json").read_text())
    assert data["robots"] == 3 and len(data["sets"]) == len(small_evaluation.sets)
    assert data["groups"]["agent"]["cells"] >= 1
    assert not list(tmp_path.glob("*.tmp"))


def test_rotated_robots_without_the_transform_are_driven_in_the_world_frame():
    """evaluation.rotate_without_transform: the same turned robots, the agent seeing world coordinates and heading
    for its own target: the drives of the turned anchors with no frame given (independent drive() call)."""
    from cdpr_ti.apps.evaluate import evaluate

    cfg = make_config(CFG, overrides={"evaluation.robots": 3, "evaluation.rotate_deg": 90.0,
                                      "evaluation.rotate_without_transform": True, "evaluation.baselines": False,
                                      "evaluation.compare_compensator": False, "environment.episode_duration": 0.5})
    agent = fixed_policy(DriveTask(cfg, 1).obs_dim, MECH.num_cables)
    agent.config = make_config(cfg, overrides={"environment.target": [0.0, 0.8, 0.75]})
    ev = evaluate(cfg, [("agent_y", agent)])
    assert list(ev.groups) == ["agent", "agent, robots rotated 90 deg", "agent, robots rotated 90 deg, no transform"]
    raw = ev.sets[2]
    np.testing.assert_allclose(raw.target, [0.0, 0.8, 0.75])  # its own target, not the turned one
    turned_anchors = ev.sets[0].drives.anchors @ rotation_z(math.radians(90.0)).T
    reference = drive(drive_config(agent.config), policy_controller(agent.act), turned_anchors)
    np.testing.assert_allclose(raw.drives.poses, reference.poses, atol=1e-9)
    assert not np.allclose(raw.drives.poses, ev.sets[1].drives.poses)  # the transform changes what the agent does
