"""The fastest quasi-static drive: the speed limit against a second implementation (bisection on the exact
tension-distribution solver, rope rates from the structure matrix instead of finite differences), the elongation
law's winch-only limit, the arrival times against the analytic constant-acceleration drive, and the simulator
driving the path at its limits."""

import numpy as np
import pytest

from cdpr_ti.apps.drive_quality import drive_config, evaluation_anchors
from cdpr_ti.apps.envelope import (TiltPath, drive_poses, margin_drive, path_arrival_times, path_speed_limits,
                                   progress_within, tilt_paths)
from cdpr_ti.config import load_config, make_config
from cdpr_ti.sim.geometry import euler_to_matrix, structure_matrix, tension_distribution

# No pretension margin, so that tension_distribution's bounds are exactly [F_min, F_max].
CFG = load_config(preset="paper", overrides={"mechanism.pretension_margin": 0.0})
TARGET = (0.8, 0.0, 0.75)


def _feasible(cfg, anchors, pose, line, speed) -> bool:
    """Second implementation: tensions exist at ``speed`` m/s along ``line`` (3,) at a held orientation."""
    mech, env = cfg.mechanism, cfg.environment
    rot = euler_to_matrix(pose[3:])[None]
    com_local = np.asarray(mech.center_of_mass)
    W = structure_matrix(anchors[None], np.asarray(mech.attachments) - com_local, pose[None, :3] + rot[0] @ com_local, rot)[0]
    rope_rate = -W[:3].T @ (speed * line)  # dL/dt, m/s, of a translation
    if np.abs(rope_rate).max() > env.action_bound / env.control_period:
        return False
    lower = np.maximum(mech.tension_min, mech.rope_damping * rope_rate)  # f = k e + c dL/dt, e > 0
    return bool(tension_distribution(mech, anchors[None], pose[None], lower=lower[None]).feasible[0])


@pytest.mark.parametrize("tilt", [(0.0, 0.0), (0.2, -0.3)])
def test_speed_limit_is_where_a_tension_distribution_stops_existing(tilt):
    anchors = np.concatenate([np.asarray(CFG.mechanism.anchors)[None], evaluation_anchors(CFG, 2, 5)])
    path = TiltPath(0.0, tilt, sweep=1e-9)  # tilted from the first millimetre on: a pure translation
    arc = np.array([0.1, 0.3, 0.45])
    line = np.asarray(TARGET) - np.asarray(CFG.mechanism.initial_pose[:3])
    line /= np.linalg.norm(line)
    checked = 0
    for a in anchors:
        limits = path_speed_limits(CFG, a, path, TARGET, arc)
        for pose, v in zip(path.poses(CFG, TARGET, arc), limits):
            if v == 0.0:
                assert not _feasible(CFG, a, pose, line, 1e-6)
                continue
            assert _feasible(CFG, a, pose, line, 0.99 * v) and not _feasible(CFG, a, pose, line, 1.01 * v)
            checked += 1
    assert checked >= 6


def test_under_the_elongation_law_only_the_winch_limits():
    cfg = make_config(CFG, overrides={"simulation.damping_rate": "elongation"})
    path = tilt_paths(cfg, 0.3)[0]
    arc = np.array([0.0, 0.2, 0.4])
    a = np.asarray(cfg.mechanism.anchors)
    limits = path_speed_limits(cfg, a, path, TARGET, arc)
    line = np.asarray(TARGET) - np.asarray(cfg.mechanism.initial_pose[:3])
    line /= np.linalg.norm(line)
    for pose, v in zip(path.poses(cfg, TARGET, arc), limits):
        rot = euler_to_matrix(pose[3:])[None]
        W = structure_matrix(a[None], np.asarray(cfg.mechanism.attachments), pose[None, :3], rot)[0]
        fastest_rope = np.abs(W[:3].T @ line).max()  # m of rope per m of path
        assert v == pytest.approx(cfg.environment.action_bound / cfg.environment.control_period / fastest_rope, rel=1e-6)
    assert np.all(limits > path_speed_limits(CFG, a, path, TARGET, arc))  # the dL/dt law brakes


def test_a_pose_the_robot_cannot_hold_has_limit_zero_and_stops_the_drive():
    far = (5.0, 0.0, 0.75)  # the line leaves the frame: somewhere no tensions hold the platform
    path = tilt_paths(CFG, 0.3)[0]
    arc = np.linspace(0.0, 4.0, 41)
    limits = path_speed_limits(CFG, np.asarray(CFG.mechanism.anchors), path, far, arc)
    blocked = np.argmax(limits[1:] == 0.0) + 1
    assert limits[1] > 0 and limits[blocked] == 0.0
    times = path_arrival_times(arc, limits, accel=0.5)
    assert np.isfinite(times[blocked - 1]) and np.all(np.isinf(times[blocked:]))
    assert progress_within(arc, times, 1e6) == pytest.approx(arc[blocked - 1])


def test_arrival_times_are_the_constant_acceleration_drive():
    # Cap 0.1 m/s reached at 0.01 m under 0.5 m/s^2 (a grid point): 0.2 s to get there, then 0.1 m/s; braking
    # to rest at the end of the path (1 m) takes the last 0.01 m, 0.2 s.
    arc = np.linspace(0.0, 1.0, 101)
    times = path_arrival_times(arc, np.full(101, 0.1), accel=0.5)
    assert times[1] == pytest.approx(0.2)
    assert times[50] == pytest.approx(0.2 + 0.49 / 0.1)
    assert times[-1] == pytest.approx(0.2 + 0.98 / 0.1 + 0.2)
    assert progress_within(arc, times, 5.0) == pytest.approx(0.01 + 4.8 * 0.1)


def test_tilt_paths_start_at_pos0_and_hold_their_tilt():
    paths = tilt_paths(CFG, 0.3, headings=np.radians([20.0, 0.0]), sweep=0.25)
    assert len(paths) == 18 and paths[0].heading == 0.0 and paths[0].tilt == (0.0, 0.0)
    for p in paths:
        poses = p.poses(CFG, TARGET, np.array([0.0, 0.125, 0.25, 0.5]))
        np.testing.assert_allclose(poses[0], CFG.mechanism.initial_pose)
        np.testing.assert_allclose(poses[1, 3:5], np.asarray(p.tilt) / 2)
        np.testing.assert_allclose(poses[2:, 3:5], [p.tilt, p.tilt])
        step = poses[3, :3] - poses[2, :3]
        assert np.linalg.norm(step) == pytest.approx(0.25) and step[0] == pytest.approx(0.25 * np.cos(p.heading))
    planar = load_config(preset="planar4")
    assert all(p.tilt[0] == 0.0 for p in tilt_paths(planar, 0.3))
    with pytest.raises(ValueError, match="headings must be 0"):
        tilt_paths(planar, 0.3, headings=(0.1,))


@pytest.mark.parametrize("tilt", [(0.0, 0.0), (0.0, -0.3)])
def test_the_simulator_drives_the_path_at_its_limits(tilt):
    """Rope commands for the drive at 95% of the limits (the planner's distribution with floor + c dL/dt, so the
    limits are taken with stretch = floor) keep every point valid in the simulator and cover the predicted
    distance."""
    cfg = drive_config(load_config(preset="paper"), compensator=False)
    anchors = np.concatenate([np.asarray(cfg.mechanism.anchors)[None], evaluation_anchors(cfg, 2, 999)])
    path = TiltPath(0.0, tilt, sweep=0.25)
    arc, fine = np.linspace(0.0, 0.8, 41), np.linspace(0.0, 0.8, 801)
    poses = np.stack([margin_drive(cfg, a, path, TARGET, arc, fine, accel=0.5, share=0.95)[0] for a in anchors])
    drives = drive_poses(cfg, anchors, poses)
    assert drives.valid.all()
    np.testing.assert_allclose(drives.positions[:, -1], poses[:, -1, :3], atol=3e-3)
    assert np.all(poses[:, -1, 0] > 0.15)  # the check is not a crawl
