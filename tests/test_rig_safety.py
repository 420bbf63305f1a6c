"""The rig's safety state machine, its limits, the deadline scheduler and the pose line protocol (no devices)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdpr_ti.config import load_config, make_config
from rig.errors import RigError
from rig.loop import DeadlineScheduler, Overrun
from rig.pose import PoseSample
from rig.safety import Limits, SafetyMonitor, State
from rig.twin_pose import decode_sample, encode_sample

PAPER = load_config(preset="paper")


def limits(**overrides) -> Limits:
    return Limits.from_config(make_config(PAPER, overrides=overrides), 0.025)


def test_limits_default_to_the_drive_constraints_of_the_mechanism():
    lim = limits()
    mech = PAPER.mechanism
    assert (lim.tension_min, lim.tension_max) == (mech.tension_min, mech.tension_max)
    assert np.array_equal(lim.pose_bounds, mech.pose_bounds) and np.array_equal(lim.pose0, mech.initial_pose)
    assert lim.stale_after == pytest.approx(0.05)  # two periods of 25 ms


def test_a_tension_just_outside_the_range_is_a_violation_naming_the_rope():
    lim, pose0 = limits(), np.array(PAPER.mechanism.initial_pose)
    ok = np.full(8, 20.0)
    assert lim.constraint_violation(ok, pose0) is None
    over = ok.copy()
    over[5] = 150.01
    assert "rope 6" in lim.constraint_violation(over, pose0) and "F_max" in lim.constraint_violation(over, pose0)
    under = ok.copy()
    under[0] = 9.99
    assert "F_min" in lim.constraint_violation(under, pose0)
    assert lim.constraint_violation(np.full(8, 150.0), pose0) is None  # the bounds themselves are valid, as in evaluation


def test_pose_bounds_apply_per_axis_around_pos0():
    lim = limits(**{"rig.safety.pose_bounds": [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]})
    pose0, f = np.array(PAPER.mechanism.initial_pose), np.full(8, 20.0)
    for axis, bound in enumerate([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]):
        inside, outside = pose0.copy(), pose0.copy()
        inside[axis] += 0.99 * bound
        outside[axis] -= 1.01 * bound
        assert lim.constraint_violation(f, inside) is None
        assert "outside" in lim.constraint_violation(f, outside)


@pytest.mark.parametrize("rig_bounds", [None, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]])
def test_the_tilt_stays_within_environment_tilt_limit_as_in_evaluation(rig_bounds):
    lim = limits(**{"environment.tilt_limit": 0.25, "rig.safety.pose_bounds": rig_bounds})
    bounds = np.array(PAPER.mechanism.pose_bounds if rig_bounds is None else rig_bounds, dtype=float)
    assert np.array_equal(lim.pose_bounds[[0, 1, 2, 5]], bounds[[0, 1, 2, 5]])
    assert np.array_equal(lim.pose_bounds[3:5], np.minimum(bounds[3:5], 0.25))
    pose0, f = np.array(PAPER.mechanism.initial_pose), np.full(8, 20.0)
    for axis in (3, 4):
        inside, outside = pose0.copy(), pose0.copy()
        inside[axis] += 0.249
        outside[axis] -= 0.251
        assert lim.constraint_violation(f, inside) is None
        assert ("alpha", "beta")[axis - 3] in lim.constraint_violation(f, outside)


def test_staleness_and_tracking():
    lim = limits()
    assert lim.staleness(0.001, 0.049) is None
    assert "pose is stale" in lim.staleness(0.001, 0.051)
    assert "tensions are stale" in lim.staleness(0.051, 0.0)
    assert "no pose" in lim.staleness(0.0, None)
    assert lim.tracking(np.zeros(8), np.full(8, 0.0049)) is None
    assert "rope 3" in lim.tracking(np.zeros(8), np.array([0, 0, 0.006, 0, 0, 0, 0, 0]))


def test_state_machine_walks_the_documented_path_and_refuses_shortcuts(tmp_path):
    m = SafetyMonitor(tmp_path / "fault")
    with pytest.raises(RigError, match="disconnected to driving"):
        m.to(State.DRIVING)
    for s in (State.CONNECTED, State.TARED, State.READY, State.DRIVING, State.HOLDING, State.READY):
        m.to(s)
    assert m.state is State.READY


def test_a_fault_latches_across_monitors_until_an_explicit_reset(tmp_path):
    latch = tmp_path / "fault"
    m = SafetyMonitor(latch)
    m.to(State.CONNECTED)
    m.trip("limit", "tension of rope 1 above F_max", period=7)
    m.trip("device", "a consequence")  # the first reason stays
    assert m.state is State.FAULT and m.fault.reason == "tension of rope 1 above F_max" and not m.may_move
    with pytest.raises(RigError):
        m.to(State.TARED)
    other = SafetyMonitor(latch)  # a later process
    assert other.latched().reason == "tension of rope 1 above F_max" and other.latched().period == 7
    with pytest.raises(RigError, match="latched"):
        other.to(State.CONNECTED)
    other.reset()
    assert not latch.exists()
    other.to(State.CONNECTED)


class FakeClock:
    """A clock that advances only when slept on or when work is simulated."""

    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now

    def sleep(self, dt):
        self.now += dt


def test_scheduler_keeps_absolute_deadlines_without_drift():
    clock = FakeClock()
    s = DeadlineScheduler(0.025, max_overruns=3, clock=clock, sleep=clock.sleep)
    s.start(100.0)
    for k in range(1000):
        index, late = s.wait()
        assert index == k and late == pytest.approx(0.0, abs=1e-9)
        clock.now += 0.007  # work shorter than a period
    assert clock.now == pytest.approx(100.0 + 999 * 0.025 + 0.007)
    assert s.overruns == 0 and s.skipped == 0


def test_scheduler_skips_missed_deadlines_and_faults_after_consecutive_overruns():
    clock = FakeClock()
    s = DeadlineScheduler(0.025, max_overruns=3, clock=clock, sleep=clock.sleep)
    s.start(100.0)
    assert s.wait()[0] == 0
    clock.now += 0.060  # ran past deadlines 1 and 2
    assert s.wait()[0] == 3 and s.skipped == 2 and s.overruns == 1
    clock.now += 0.001
    assert s.wait()[0] == 4 and s.consecutive == 0  # an on-time period resets the run of overruns
    clock.now += 0.030
    assert s.wait()[0] == 6
    clock.now += 0.030
    assert s.wait()[0] == 8
    clock.now += 0.030
    with pytest.raises(Overrun, match="3 periods in a row"):
        s.wait()


def test_pose_line_round_trips_exactly():
    sample = PoseSample(pose=np.array([0.1, -0.2, 0.75, 1e-3, -2e-4, 3.1]), t_capture=12345.678901)
    seq, back = decode_sample(encode_sample(42, sample).rstrip(b"\n"))
    assert seq == 42 and back.t_capture == sample.t_capture and np.array_equal(back.pose, sample.pose)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_pose_parser_never_crashes_on_random_bytes(data):
    parsed = decode_sample(data)
    assert parsed is None or (len(parsed[1].pose) == 6 and np.all(np.isfinite(parsed[1].pose)))
