"""Drive-quality metrics on hand-made drives with known answers."""

import numpy as np
import pytest

from cdpr_ti.apps.drive_quality import Drives, quality


def drives_of(positions, valid_steps):
    """Drives with these positions (R, T + 1, 3) whose first violation comes after ``valid_steps`` valid points."""
    R, T1 = positions.shape[:2]
    poses = np.zeros((R, T1, 6))
    poses[..., :3] = positions
    valid = np.arange(T1)[None, :] <= np.asarray(valid_steps)[:, None]
    return Drives(poses, np.full((R, T1, 8), 20.0), np.zeros((R, T1, 8)), valid, np.zeros((R, 8, 3)))


def straight(direction, speed, valid, steps=200):
    pos = np.zeros((steps + 1, 3))
    pos[:, 2] = 0.75
    pos[1 : valid + 1] += np.outer(np.arange(1, valid + 1), np.asarray(direction) * speed)
    pos[valid + 1 :] = pos[valid]
    return pos


def test_a_drive_that_violates_at_step_120_counts_120_points():
    drives = drives_of(np.stack([straight([1, 0, 0], 0.004, 120), straight([1, 0, 0], 0.004, 200)]), [120, 200])
    q = quality(drives, (0.8, 0.0, 0.75))
    assert q["valid_fraction"] == pytest.approx(320 / 400)
    assert q["short_drives"] == 1
    assert q["directionality"] == pytest.approx(1.0)
    assert q["progress"] == pytest.approx((0.48 + 0.8) / 2)


def test_directionality_and_progress_of_sideways_and_backward_drives():
    drives = drives_of(np.stack([straight([0, 1, 0], 0.002, 200), straight([-1, 0, 0], 0.002, 200)]), [200, 200])
    q = quality(drives, (0.8, 0.0, 0.75))
    assert q["directionality"] == pytest.approx((0.0 - 1.0) / 2)
    assert q["progress"] == pytest.approx((0.0 - 0.4) / 2)
    assert q["valid_fraction"] == 1.0 and q["short_drives"] == 0


def test_a_drive_that_does_not_move_scores_zero_direction():
    drives = drives_of(np.stack([straight([1, 0, 0], 0.0, 200)]), [200])
    q = quality(drives, (0.4, -0.4, 0.75))
    assert q["directionality"] == 0.0 and q["progress"] == 0.0


@pytest.mark.parametrize("meaning", ["rope_step", "rope_acceleration"])
def test_the_still_controller_brings_the_winches_to_rest_as_fast_as_they_may(meaning):
    from cdpr_ti.apps.drive_quality import still_controller
    from cdpr_ti.config import load_config
    from cdpr_ti.envs.task import DriveTask

    accel, ts, bound = 0.3, 0.025, 0.003
    cfg = load_config(overrides={"compensator.mode": "off", "environment.winch_acceleration": accel,
                                 "environment.action_meaning": meaning})
    task = DriveTask(cfg, 2)
    task.reset(seed=0)
    for _ in range(5):  # wind the winches up: 5 steps at the most they may accelerate
        task.step(np.ones((2, 8)))
    most = accel * ts**2 / bound  # normalized change of the rope step per step
    np.testing.assert_allclose(task.last_action, 5 * most)
    speeds = []
    for k in range(8):
        task.step(still_controller(task, k))
        speeds.append(task.last_action[0, 0])
    np.testing.assert_allclose(speeds[:5], [4 * most, 3 * most, 2 * most, most, 0.0], atol=1e-12)
    np.testing.assert_allclose(speeds[5:], 0.0)


def test_max_tilt_is_the_largest_alpha_or_beta_over_valid_points_only():
    drives = drives_of(np.stack([straight([1, 0, 0], 0.002, 120), straight([1, 0, 0], 0.002, 200)]), [120, 200])
    drives.poses[0, :121, 4] = np.linspace(0.0, 0.2, 121)  # beta up to 0.2 rad at its last valid point (120) ...
    drives.poses[0, 121:, 4] = 0.9  # ... and far over it once invalid: not counted
    drives.poses[1, 50, 3] = -0.25  # alpha's magnitude counts
    assert quality(drives, (0.8, 0.0, 0.75))["max_tilt"] == pytest.approx(0.25)
    drives.poses[0, 120, 4] = -0.3
    assert quality(drives, (0.8, 0.0, 0.75))["max_tilt"] == pytest.approx(0.3)
