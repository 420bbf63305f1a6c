"""Gymnasium environments: spaces, episode ends, autoreset, termination modes, observations,
the compensator, rewards, anchor redraws and seeding.

Every distinct simulator costs a Taichi kernel compilation (~1.5 s), so the environments are
module-scoped and each test starts with an explicit reset.
"""

import math
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import cdpr_ti.envs  # noqa: F401  (registers cdpr_ti/CDPR-v0)
from cdpr_ti.config import load_config
from cdpr_ti.envs import ENV_ID, CDPREnv, CDPRVectorEnv
from cdpr_ti.envs.task import paper_reward

N = 8
# The paper's observation (pose + tensions, no history): these tests spell out that layout.
PLAIN = {"environment.observation.history": 0, "environment.observation.include_actions": False}
SHORT = {**PLAIN, "environment.episode_duration": 0.1}  # 0.1 s / 25 ms = 4 control steps
MAX_STEPS = 4
PAPER = load_config(preset="paper", overrides=PLAIN)
POSE0 = np.array([0.0, 0.0, 0.75, 0.0, 0.0, 0.0])
TARGET = np.array([0.8, 0.0, 0.75])
F_MIN, F_MAX = 10.0, 150.0
BOUND = 0.003  # m of rope per unit action


def expected_frame(pose, tension, pose_bounds, extras=()):
    """Observation frame computed here from the README layout: pose offset / Pos_b, tensions [F_min, F_max] -> [-1, 1]."""
    rel = (np.asarray(pose) - POSE0) / np.asarray(pose_bounds)
    ten = (np.asarray(tension) - 0.5 * (F_MAX + F_MIN)) / (0.5 * (F_MAX - F_MIN))
    return np.concatenate([rel, ten, *extras], axis=-1)


def zeros():
    return np.zeros((N, 8), dtype=np.float32)


@pytest.fixture(scope="module")
def vec():
    """Train-mode paper robots, 4-step episodes, next-step autoreset, built through gymnasium.make_vec."""
    envs = gymnasium.make_vec(ENV_ID, num_envs=N, vectorization_mode="vector_entry_point", overrides=SHORT)
    yield envs
    envs.close()


@pytest.fixture(scope="module")
def same_step():
    envs = CDPRVectorEnv(N, preset="paper", overrides=SHORT, autoreset_mode=AutoresetMode.SAME_STEP)
    yield envs
    envs.close()


@pytest.fixture(scope="module")
def drive():
    """Drive termination on three nominal (symmetric) paper robots with a tight bound on gamma."""
    cfg = load_config(
        overrides={
            **PLAIN,
            **SHORT,
            "environment.termination": "drive",
            "mechanism.pose_bounds": [0.8, 0.8, 0.8, 1.0, 1.0, 2.0e-3],
        }
    )
    anchors = np.repeat(np.asarray(cfg.mechanism.anchors)[None], 3, axis=0)
    envs = CDPRVectorEnv(3, config=cfg, anchors=anchors)
    yield envs
    envs.close()


@pytest.fixture(scope="module")
def history():
    """History of 2 frames with actions; compensator off (set point high); anchors redrawn on reset."""
    envs = CDPRVectorEnv(
        N,
        preset="paper",
        overrides={
            **PLAIN,
            **SHORT,
            "environment.observation.history": 2,
            "environment.observation.include_actions": True,
            "compensator.mode": "off",
            "compensator.set_point": 100.0,
            "compensator.gain": 1.0e-5,
            "randomization.redraw": "reset",
        },
    )
    yield envs
    envs.close()


@pytest.fixture(scope="module")
def compensated():
    """Compensator always on with a set point above most pretensions; the paper's Eq. 6 reward."""
    envs = CDPRVectorEnv(
        N,
        preset="paper",
        overrides={
            **PLAIN,
            **SHORT,
            "compensator.mode": "always",
            "compensator.set_point": 100.0,
            "compensator.gain": 1.0e-5,
            "reward.kind": "paper",
        },
    )
    yield envs
    envs.close()


# -- gymnasium API ---------------------------------------------------------------------------------


def test_check_env_passes_on_single_env():
    env = CDPREnv(preset="paper", overrides=PLAIN)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")
        warnings.filterwarnings("ignore", message=".*render.*")
        check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (14,)  # 6 pose + 8 tensions
    assert env.action_space.shape == (8,)


def test_gymnasium_make_single_env_runs_and_truncates():
    env = gymnasium.make(ENV_ID, overrides=SHORT)
    assert env.spec.id == ENV_ID
    assert isinstance(env.unwrapped, CDPREnv)
    obs, info = env.reset(seed=3)
    assert obs.shape == (14,) and obs.dtype == np.float32
    # At rest at Pos0 the pose part of the observation is zero.
    np.testing.assert_allclose(obs[:6], 0.0, atol=1e-9)
    # The tension part is the pretension of the drawn robot, scaled.
    pre = env.unwrapped.task.sim.pretension[0]
    np.testing.assert_allclose(obs[6:], (pre - 80.0) / 70.0, rtol=1e-6)
    flags = []
    for _ in range(MAX_STEPS):
        obs, reward, terminated, truncated, info = env.step(np.zeros(8, dtype=np.float32))
        assert isinstance(reward, float)
        flags.append((terminated, truncated))
    assert flags == [(False, False)] * (MAX_STEPS - 1) + [(False, True)]
    assert info["tension"].shape == (8,)
    env.close()


def test_make_vec_builds_the_native_vector_env(vec):
    assert isinstance(vec.unwrapped, CDPRVectorEnv)
    assert vec.num_envs == N
    assert vec.unwrapped.task.max_steps == MAX_STEPS


def test_vector_spaces_and_dtypes(vec):
    obs, info = vec.reset(seed=0)
    assert vec.single_observation_space.shape == (14,)
    assert vec.observation_space.shape == (N, 14)
    assert vec.action_space.shape == (N, 8)
    assert vec.single_action_space.shape == (8,)
    np.testing.assert_array_equal(vec.action_space.low, -1.0)
    np.testing.assert_array_equal(vec.action_space.high, 1.0)
    assert obs.shape == (N, 14) and obs.dtype == np.float32
    assert vec.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = vec.step(vec.action_space.sample() * 0.1)
    assert obs.shape == (N, 14) and obs.dtype == np.float32
    assert reward.shape == (N,) and reward.dtype == np.float64
    assert terminated.shape == (N,) and terminated.dtype == np.bool_
    assert truncated.shape == (N,) and truncated.dtype == np.bool_
    assert info["tension"].shape == (N, 8)
    assert info["pose"].shape == (N, 6)
    # The observation is the frame computed from the reported pose and tensions.
    np.testing.assert_allclose(obs, expected_frame(info["pose"], info["tension"], PAPER.mechanism.pose_bounds), atol=1e-6)


def test_reset_observation_is_pos0_and_pretension(vec):
    obs, _ = vec.reset(seed=1)
    sim = vec.unwrapped.sim
    assert sim.feasible.all()
    np.testing.assert_allclose(obs[:, :6], 0.0, atol=1e-9)
    np.testing.assert_allclose(obs[:, 6:], (sim.pretension - 80.0) / 70.0, rtol=1e-6, atol=1e-7)
    # Pretensions sit inside [F_min + margin, F_max - margin].
    assert (sim.pretension >= 15.0 - 1e-9).all() and (sim.pretension <= 145.0 + 1e-9).all()


def test_shaped_reward_matches_formula(vec):
    vec.reset(seed=2)
    rng = np.random.default_rng(5)
    actions = rng.uniform(-0.3, 0.3, (N, 8)).astype(np.float32)
    _, reward, terminated, _, info = vec.step(actions)
    pose, tension = info["pose"], info["tension"]
    d0 = np.linalg.norm(POSE0[:3] - TARGET)  # 0.8: every robot starts at Pos0
    assert d0 == pytest.approx(0.8)
    d1 = np.linalg.norm(pose[:, :3] - TARGET, axis=1)
    lo, hi = 10.0 + 5.0, 150.0 - 5.0
    band = (np.maximum(lo - tension, 0) + np.maximum(tension - hi, 0)).mean(axis=1) / 10.0
    expected = (2.0 * (d0 - d1) / BOUND - 0.0 * d1 / d0 - 5.0 * band - 0.5 * (pose[:, 3:] ** 2).sum(axis=1) + 1.0 * ~terminated
                - 20.0 * terminated)
    np.testing.assert_allclose(reward, expected, rtol=1e-9, atol=1e-9)


def test_shaped_reward_upper_band_smoothness_and_alive_terms():
    from cdpr_ti.envs.task import shaped_reward

    cfg = load_config(preset="paper", overrides={"reward.shaped.band_margin_high": 40.0, "reward.shaped.smoothness": 3.0,
                                                 "reward.shaped.orientation": 0.0, "reward.shaped.progress": 0.0,
                                                 "reward.shaped.alive": 0.0})
    # Band [10 + 5, 150 - 40] = [15, 110] N: rope 0 is 10 N over, rope 1 5 N under, the rest inside.
    tension = np.array([[120.0, 10.0, 50.0, 50.0, 50.0, 50.0, 50.0, 50.0]])
    action, previous = np.full((1, 8), 0.5), np.zeros((1, 8))
    previous[0, 0] = -0.5  # change of 1.0 on one rope, 0.5 on the other seven
    r = shaped_reward(cfg, np.array([0.8]), np.array([0.8]), 0.8, np.zeros((1, 3)), tension, np.array([False]),
                      action, previous)
    band = (10.0 + 5.0) / 8 / 10.0  # mean violation over 8 ropes / band_scale
    smooth = (1.0 + 7 * 0.25) / 8
    np.testing.assert_allclose(r, [-5.0 * band - 3.0 * smooth], rtol=1e-12)
    alive = load_config(preset="paper", overrides={"reward.shaped.alive": 2.0, "reward.shaped.orientation": 0.0,
                                                   "reward.shaped.progress": 0.0, "reward.shaped.tension": 0.0,
                                                   "reward.shaped.termination": 7.0})
    r = shaped_reward(alive, np.full(2, 0.8), np.full(2, 0.8), 0.8, np.zeros((2, 3)), tension.repeat(2, 0),
                      np.array([False, True]))
    np.testing.assert_allclose(r, [2.0, -7.0])  # bonus only while the episode goes on; the end costs the penalty


def test_the_tilt_excess_costs_only_beyond_tilt_free_on_the_larger_of_alpha_and_beta():
    from cdpr_ti.envs.task import shaped_reward

    cfg = load_config(preset="paper", overrides={"reward.shaped.tilt_excess": 400.0, "reward.shaped.tilt_free": 0.25,
                                                 "reward.shaped.orientation": 0.0, "reward.shaped.progress": 0.0,
                                                 "reward.shaped.tension": 0.0, "reward.shaped.alive": 0.0})
    euler = np.array([[0.2, -0.24, 0.9],   # within: nothing (gamma, the yaw, is not a tilt)
                      [0.3, -0.1, 0.0],    # alpha 0.05 over: 400 * 0.05^2 = 1
                      [0.1, -0.35, 0.0],   # beta 0.1 over: 4
                      [-0.35, 0.3, 0.0]])  # the larger counts once: 4
    r = shaped_reward(cfg, np.full(4, 0.8), np.full(4, 0.8), 0.8, euler, np.full((4, 8), 50.0), np.zeros(4, dtype=bool))
    np.testing.assert_allclose(r, [0.0, -1.0, -4.0, -4.0], atol=1e-12)


# -- episode ends and autoreset --------------------------------------------------------------------


def test_truncation_at_max_steps(vec):
    vec.reset(seed=0)
    for k in range(1, MAX_STEPS + 1):
        _, _, terminated, truncated, _ = vec.step(zeros())
        assert not terminated.any(), k
        assert truncated.all() == (k == MAX_STEPS), k
        assert truncated.any() == (k == MAX_STEPS), k


def test_next_step_autoreset(vec):
    obs0, _ = vec.reset(seed=0)
    for _ in range(MAX_STEPS):
        obs_end, _, _, truncated, _ = vec.step(zeros())
    assert truncated.all()
    assert not np.array_equal(obs_end, obs0)  # the episode did move the robots
    # The step after the end returns the reset observation, reward 0, no flags; its action is ignored.
    obs, reward, terminated, truncated, _ = vec.step(np.ones((N, 8), dtype=np.float32))
    np.testing.assert_array_equal(obs, obs0)
    np.testing.assert_array_equal(reward, 0.0)
    assert not terminated.any() and not truncated.any()
    # A new episode of MAX_STEPS steps starts after the reset step.
    for k in range(1, MAX_STEPS + 1):
        _, _, terminated, truncated, _ = vec.step(zeros())
        assert truncated.all() == (k == MAX_STEPS), k
        assert not terminated.any()


def test_same_step_autoreset(same_step):
    obs0, _ = same_step.reset(seed=0)
    assert same_step.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    for k in range(1, MAX_STEPS + 1):
        obs, reward, terminated, truncated, info = same_step.step(zeros())
        if k < MAX_STEPS:
            assert not info["_final_obs"].any()
            assert not truncated.any()
    assert truncated.all() and not terminated.any()
    assert info["_final_obs"].all()
    # The returned observation is already the reset one ...
    np.testing.assert_array_equal(obs, obs0)
    # ... and final_obs is the last observation of the episode, i.e. the frame at the reported pose.
    final = info["final_obs"]
    assert final.shape == (N, 14)
    assert not np.array_equal(final, obs0)
    np.testing.assert_allclose(final, expected_frame(info["pose"], info["tension"], PAPER.mechanism.pose_bounds), atol=1e-6)
    # The reward of the last step is a real reward (not zeroed).
    assert (reward != 0).all()
    # The next step starts a fresh episode (no zero-reward reset step).
    _, reward, _, truncated, info = same_step.step(zeros())
    assert not truncated.any() and not info["_final_obs"].any()
    assert (reward != 0).all()


@pytest.mark.parametrize("name, mode", [("same_step", AutoresetMode.SAME_STEP), ("next_step", AutoresetMode.NEXT_STEP)])
def test_autoreset_mode_accepts_documented_strings(name, mode):
    envs = CDPRVectorEnv(2, preset="paper", overrides=SHORT, autoreset_mode=name)  # no step: no kernel compile
    assert envs.autoreset_mode == mode
    assert envs.metadata["autoreset_mode"] == mode


def test_autoreset_mode_disabled_is_rejected():
    with pytest.raises(ValueError, match="autoreset_mode"):
        CDPRVectorEnv(2, preset="paper", autoreset_mode=AutoresetMode.DISABLED)


# -- termination modes -----------------------------------------------------------------------------


def test_train_mode_terminates_on_overtension(vec):
    vec.reset(seed=0)
    ever = np.zeros(N, dtype=bool)
    for _ in range(MAX_STEPS - 1):
        _, _, terminated, truncated, info = vec.step(np.ones((N, 8), dtype=np.float32))
        over = info["tension"].max(axis=1) > F_MAX
        running = ~ever
        # Terminated exactly where a tension exceeds F_max, never also truncated.
        np.testing.assert_array_equal(terminated[running], over[running])
        assert not truncated[running].any()
        ever |= terminated
    assert ever.any()
    assert (info["tension"].max() > F_MAX)


def test_slack_ropes_do_not_terminate_in_train_mode(vec):
    vec.reset(seed=0)
    # One step of paying out every rope slackens ropes in every robot; train mode does not end on that.
    _, _, terminated, truncated, info = vec.step(-np.ones((N, 8), dtype=np.float32))
    slack = info["tension"].min(axis=1) < F_MIN
    assert slack.all()
    assert not terminated.any() and not truncated.any()
    assert not info["valid"].any()  # ... although no robot is in the valid region any more
    # Later steps end an episode only on over-tension (a slack robot can swing and snap a rope).
    running = np.ones(N, dtype=bool)
    for _ in range(MAX_STEPS - 2):
        _, _, terminated, _, info = vec.step(-np.ones((N, 8), dtype=np.float32))
        over = (info["tension"].max(axis=1) > F_MAX) | (info["status"] != 0)
        np.testing.assert_array_equal(terminated[running], over[running])
        running &= ~terminated


def test_drive_mode_terminates_on_slack_and_pose_bounds(drive):
    drive.reset(seed=0)
    actions = np.zeros((3, 8), dtype=np.float32)
    actions[0] = -1.0  # robot 0: pay out every rope -> slack, no rotation (symmetric robot)
    actions[1, [4, 6]], actions[1, [5, 7]] = 0.3, -0.3  # robot 1: twist the plate about z
    # robot 2: no command
    _, _, terminated, truncated, info = drive.step(actions)
    tension, pose = info["tension"], info["pose"]
    # Robot 0: a tension below F_min while the pose is inside the bounds.
    assert tension[0].min() < F_MIN
    assert abs(pose[0, 5]) < 2.0e-3 and np.abs(pose[0, :3] - POSE0[:3]).max() < 0.8
    # Robot 1: gamma outside +-2e-3 rad while every tension is inside [F_min, F_max].
    assert abs(pose[1, 5]) > 2.0e-3
    assert tension[1].min() > F_MIN and tension[1].max() < F_MAX
    # Robot 2 stays valid.
    assert abs(pose[2, 5]) < 2.0e-3 and F_MIN < tension[2].min() and tension[2].max() < F_MAX
    np.testing.assert_array_equal(terminated, [True, True, False])
    np.testing.assert_array_equal(info["valid"], [False, False, True])
    assert not truncated.any()


# -- observation history ---------------------------------------------------------------------------


def test_history_with_actions(history):
    task = history.unwrapped.task
    frame_dim = 6 + 8 + 8  # pose, tensions, previous action
    assert task.observations.frame_dim == frame_dim
    assert history.single_observation_space.shape == (3 * frame_dim,)
    obs0, _ = history.reset(seed=0)
    assert obs0.shape == (N, 3 * frame_dim)
    # After a reset every slot holds the reset frame, with a zero previous action.
    f0 = obs0[:, :frame_dim]
    np.testing.assert_array_equal(obs0[:, frame_dim : 2 * frame_dim], f0)
    np.testing.assert_array_equal(obs0[:, 2 * frame_dim :], f0)
    np.testing.assert_array_equal(f0[:, 14:], 0.0)

    rng = np.random.default_rng(0)
    a1 = rng.uniform(-0.2, 0.2, (N, 8)).astype(np.float32)
    obs1, _, _, _, info = history.step(a1)
    bounds = PAPER.mechanism.pose_bounds
    np.testing.assert_allclose(obs1[:, :frame_dim], expected_frame(info["pose"], info["tension"], bounds, [a1]), atol=1e-6)
    np.testing.assert_array_equal(obs1[:, frame_dim : 2 * frame_dim], obs0[:, :frame_dim])
    np.testing.assert_array_equal(obs1[:, 2 * frame_dim :], obs0[:, frame_dim : 2 * frame_dim])

    a2 = rng.uniform(-0.2, 0.2, (N, 8)).astype(np.float32)
    obs2, _, _, _, info = history.step(a2)
    np.testing.assert_allclose(obs2[:, 14:frame_dim], a2, atol=1e-7)
    np.testing.assert_array_equal(obs2[:, frame_dim : 2 * frame_dim], obs1[:, :frame_dim])
    np.testing.assert_array_equal(obs2[:, 2 * frame_dim :], obs1[:, frame_dim : 2 * frame_dim])
    # Oldest slot: the reset frame (zero action), middle slot: the first step's frame with a1.
    np.testing.assert_allclose(obs2[:, frame_dim + 14 : 2 * frame_dim], a1, atol=1e-7)
    np.testing.assert_array_equal(obs2[:, 2 * frame_dim :], obs0[:, :frame_dim])



def test_resetting_some_robots_leaves_the_history_of_the_others(history):
    """An autoreset of robot 0 must not push a duplicate frame into the history of robots still mid-episode."""
    history.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(2):
        history.step(rng.uniform(-0.2, 0.2, (N, 8)).astype(np.float32))
    task = history.unwrapped.task
    before = task.observation()
    mask = np.zeros(N, dtype=bool)
    mask[0] = True
    task.reset(mask)
    after = task.observation()
    np.testing.assert_array_equal(after[1:], before[1:])
    frame_dim = task.observations.frame_dim
    np.testing.assert_array_equal(after[0, frame_dim:2 * frame_dim], after[0, :frame_dim])

def test_winch_acceleration_limits_how_fast_the_applied_action_changes():
    """A bang-bang request: the rope commands follow the request at most a Ts^2 per step per step, the previous-action
    slot of the observation holds the applied action, and a reset starts from rest."""
    from cdpr_ti.envs.task import DriveTask

    accel, ts = 0.2, 0.025  # m/s^2, s
    cfg = load_config(overrides={**PLAIN, "environment.observation.include_actions": True, "compensator.mode": "off",
                                 "environment.winch_acceleration": accel, "environment.episode_duration": 1.0})
    task = DriveTask(cfg, 2)
    task.reset(seed=0)
    most = accel * ts**2  # m of rope per step, per step
    signs = np.array([1, -1, 1, -1, -1, 1, -1, 1])
    rope_step, reeled = np.zeros(8), np.zeros(8)  # m per step and m in all, integrated here by hand
    for k in range(30):
        request = (1.0 if k % 10 < 5 else -1.0) * signs  # +-1 for 5 steps, then the other way for 5
        task.step(np.repeat(request[None], 2, axis=0))
        rope_step = rope_step + np.clip(request * BOUND - rope_step, -most, most)
        reeled += rope_step
        np.testing.assert_allclose(task.sim.rope_command, np.repeat(reeled[None], 2, 0), atol=1e-12)
        np.testing.assert_allclose(task.observation()[:, 14:], np.repeat(rope_step[None], 2, 0) / BOUND, atol=1e-6)
    assert np.abs(rope_step).max() <= 5 * most + 1e-15  # never near the unlimited 3 mm per step
    task.reset()
    assert (task.last_action == 0.0).all()


def test_rope_acceleration_actions_command_the_change_of_the_rope_step():
    from cdpr_ti.envs.task import DriveTask

    accel, ts = 0.2, 0.025
    cfg = load_config(overrides={**PLAIN, "environment.observation.include_actions": True, "compensator.mode": "off",
                                 "environment.winch_acceleration": accel, "environment.action_meaning": "rope_acceleration"})
    task = DriveTask(cfg, 1)
    task.reset(seed=0)
    most = accel * ts**2
    requests = np.array([1.0, 1.0, 0.5, 0.0, -0.25, -1.0])
    expected_steps = np.cumsum(requests) * most  # m per step: the speed integrates the commanded acceleration
    for k, a in enumerate(requests):
        before = task.sim.rope_command.copy()
        task.step(np.full((1, 8), a))
        np.testing.assert_allclose(task.sim.rope_command - before, expected_steps[k], atol=1e-15)
    full = DriveTask(cfg, 1)
    full.reset(seed=0)
    for _ in range(60):  # 1 / (most / action_bound) = 24 steps to full speed, then held there
        full.step(np.ones((1, 8)))
    np.testing.assert_allclose(full.last_action, 1.0)


def test_rope_acceleration_needs_a_winch_acceleration():
    with pytest.raises(ValueError, match="environment.winch_acceleration"):
        load_config(overrides={"environment.action_meaning": "rope_acceleration"})


# -- compensator -----------------------------------------------------------------------------------


def test_compensator_always_reels_in_slack_ropes(compensated):
    compensated.reset(seed=0)
    before = compensated.unwrapped.sim.tension
    assert (before < 100.0).any() and (before >= 15.0).all()
    actions = np.full((N, 8), 0.1, dtype=np.float32)
    _, _, _, _, info = compensated.step(actions)
    delta = info["delta"]
    plain = 0.1 * BOUND
    below = before < 100.0
    assert (delta[below] > plain + 1e-12).all()
    np.testing.assert_allclose(delta[~below], plain, rtol=1e-6)
    # Section 3.3: k_p (F_spec - F), capped at max_step, on top of the action.
    expected = plain + np.minimum(1.0e-5 * np.maximum(100.0 - before, 0.0), 0.003)
    np.testing.assert_allclose(delta, expected, rtol=1e-6)


def test_compensator_relief_pays_out_overloaded_ropes():
    from cdpr_ti.envs.task import compensator_command

    cfg = load_config(overrides={"compensator.set_point": 20.0, "compensator.gain": 1e-4, "compensator.max_step": 0.003,
                                 "compensator.relief_point": 130.0})
    tension = np.array([[5.0, 15.0, 20.0, 80.0, 130.0, 135.0, 150.0, 200.0]])
    # Reel in 1e-4 m/N below 20 N (capped at 3 mm), nothing between 20 and 130 N, pay out 1e-4 m/N above 130 N.
    expected = [[0.0015, 0.0005, 0.0, 0.0, 0.0, -0.0005, -0.002, -0.003]]
    np.testing.assert_allclose(compensator_command(cfg, tension), expected, atol=1e-15)
    off = load_config(overrides={"compensator.set_point": 20.0, "compensator.gain": 1e-4})
    assert (compensator_command(off, tension)[0, 3:] == 0.0).all()  # the paper's compensator never pays out


def test_relief_point_must_lie_above_the_set_point():
    with pytest.raises(ValueError, match="compensator.relief_point"):
        load_config(overrides={"compensator.set_point": 40.0, "compensator.relief_point": 30.0})


def test_compensator_off_leaves_commands_alone(history):
    history.reset(seed=0)
    before = history.unwrapped.sim.tension
    assert (before < 100.0).any()
    actions = np.full((N, 8), 0.1, dtype=np.float32)
    _, _, _, _, info = history.step(actions)
    np.testing.assert_allclose(info["delta"], 0.1 * BOUND, rtol=1e-6)


# -- rewards ---------------------------------------------------------------------------------------


def test_paper_reward_matches_hand_computed_eq6():
    cfg = load_config(preset="paper", overrides={**PLAIN, "reward.kind": "paper"})
    position = np.array([[0.3, 0.1, 0.7], [0.8, 0.0, 0.75]])
    tension = np.array([[20.0] * 7 + [23.0], [20.0] * 8])
    got = paper_reward(cfg, position, tension)
    # Robot 0: p - p_t = (-0.5, 0.1, -0.05); ||.|| = sqrt(0.2625); ||F - F_t|| = 3.
    r0 = 100.0 / (math.sqrt(0.2625) + 0.1) - (math.exp(10.0) + math.exp(2.0) + math.exp(1.0)) - 20.0 * math.exp(-3.0)
    # Robot 1: at the target with the target tension: 100 / 0.1 - 3 * e^0 - 20 * e^0.
    r1 = 1000.0 - 3.0 - 20.0
    assert r0 == pytest.approx(163.30596 - 22036.57313 - 0.99574, abs=1e-4)
    np.testing.assert_allclose(got, [r0, r1], rtol=1e-12)


def test_env_reports_paper_reward(compensated):
    compensated.reset(seed=0)
    _, reward, _, _, info = compensated.step(zeros())
    p, f = info["pose"][:, :3], info["tension"]
    expected = (
        100.0 / (np.linalg.norm(p - TARGET, axis=1) + 0.1)
        - np.exp(20.0 * np.abs(p - TARGET)).sum(axis=1)
        - 20.0 * np.exp(-np.linalg.norm(f - 20.0, axis=1))
    )
    np.testing.assert_allclose(reward, expected, rtol=1e-12)


# -- randomization and seeding ---------------------------------------------------------------------


def _in_cube(anchors, nominal, edge):
    return (np.abs(anchors - np.asarray(nominal)[None]) <= edge / 2 + 1e-12).all()


def test_redraw_on_reset_changes_anchors(history):
    history.reset(seed=0)
    sim = history.unwrapped.sim
    first = sim.anchors.copy()
    history.reset()
    second = sim.anchors.copy()
    assert not np.allclose(first, second)
    assert (np.abs(first - second).reshape(N, -1).max(axis=1) > 1e-3).all()  # every robot redrawn
    assert _in_cube(second, PAPER.mechanism.anchors, 0.5)
    # An autoreset at the end of an episode redraws too.
    for _ in range(MAX_STEPS + 1):
        history.step(zeros())
    assert not np.allclose(sim.anchors, second)
    assert _in_cube(sim.anchors, PAPER.mechanism.anchors, 0.5)


def test_redraw_never_keeps_anchors(vec):
    vec.reset(seed=0)
    sim = vec.unwrapped.sim
    first = sim.anchors.copy()
    assert _in_cube(first, PAPER.mechanism.anchors, 0.5)
    assert not np.allclose(first, np.asarray(PAPER.mechanism.anchors)[None])  # they are randomized
    vec.reset()
    np.testing.assert_array_equal(sim.anchors, first)
    for _ in range(MAX_STEPS + 1):  # through an autoreset
        vec.step(zeros())
    np.testing.assert_array_equal(sim.anchors, first)
    # Seeding again draws the same robots.
    vec.reset(seed=0)
    np.testing.assert_array_equal(sim.anchors, first)


def _rollout(envs, seed, steps=10):
    obs, _ = envs.reset(seed=seed)
    trace = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = envs.step(envs.action_space.sample())
        trace += [obs, reward, terminated, truncated]
    return trace


def test_same_seed_same_rollout(vec):
    twin = CDPRVectorEnv(N, preset="paper", overrides=SHORT)
    try:
        a = _rollout(vec, 123)
        b = _rollout(twin, 123)
        assert len(a) == len(b) == 41
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
        # A different seed gives other robots and other observations.
        c = _rollout(twin, 124)
        assert not np.array_equal(a[0], c[0])
        assert not np.array_equal(a[-4], c[-4])
    finally:
        twin.close()
