"""The model-based planner: speed profile against the analytic trapezoid, slowing instead of stopping where the
feasible tension range narrows, and (slow) driving the simulator to goals with the true geometry."""

import numpy as np
import pytest

from cdpr_ti.apps.drive_quality import evaluation_anchors
from cdpr_ti.apps.planner import (
    goal_grid,
    goal_poses,
    plan_to_goals,
    speed_limits,
    spread_goals,
    velocity_profile,
)
from cdpr_ti.config import load_config, make_config

CFG = load_config(preset="paper")


def test_velocity_profile_is_the_trapezoid_under_a_constant_limit():
    arc = np.linspace(0.0, 0.3, 301)
    v = velocity_profile(arc, np.full_like(arc, 0.002), accel=1e-5)
    expected = np.minimum.reduce([np.full_like(arc, 0.002), np.sqrt(2e-5 * arc), np.sqrt(2e-5 * (0.3 - arc))])
    np.testing.assert_allclose(v, expected, atol=1e-12)


def test_velocity_profile_never_exceeds_a_varying_limit_nor_the_acceleration():
    rng = np.random.default_rng(0)
    arc = np.cumsum(rng.uniform(0.0005, 0.002, 200))
    limit = rng.uniform(0.0005, 0.002, 200)
    v = velocity_profile(arc, limit, accel=2e-5)
    assert np.all(v <= limit + 1e-15) and v[0] == 0 and v[-1] == 0
    assert np.all(np.abs(np.diff(v**2)) <= 2 * 2e-5 * np.diff(arc) + 1e-15)


def test_goal_grid_spans_the_box_without_pos0():
    cfg = make_config(CFG, overrides={"identification.planner.goal_grid": 3, "identification.planner.goal_extent": [0.3, 0.2, 0.1]})
    goals = goal_grid(cfg)
    pose0 = np.asarray(CFG.mechanism.initial_pose[:3])
    assert goals.shape == (26, 3)
    np.testing.assert_allclose(np.abs(goals - pose0).max(axis=0), [0.3, 0.2, 0.1])
    assert np.linalg.norm(goals - pose0, axis=1).min() > 0


def test_damping_tension_slows_the_plan_where_the_range_narrows_but_does_not_stop_it():
    """With rope damping a lengthening rope needs c dL/dt more tension: the speed limit drops where the feasible range
    is narrow, the drive takes longer, and it still gets exactly as far as without damping (static feasibility)."""
    anchors = evaluation_anchors(CFG, 4, 3)
    goals = np.repeat(np.array([[0.35, 0.0, 0.75]]), 4, 0)
    undamped = make_config(CFG, overrides={"mechanism.rope_damping": 0.0})
    plans = {name: plan_to_goals(cfg, anchors, goals, steps=600) for name, cfg in (("damped", CFG), ("undamped", undamped))}
    np.testing.assert_allclose(plans["damped"].reach, plans["undamped"].reach)
    assert plans["damped"].reach.min() > 0
    arc = np.linspace(0.0, 0.4, 21)[None].repeat(4, 0)
    grid = np.linspace(0.0, 1.0, 21)
    damped_limit, _ = speed_limits(CFG, anchors, goal_poses(CFG, goals), grid, arc)
    undamped_limit, _ = speed_limits(undamped, anchors, goal_poses(CFG, goals), grid, arc)
    assert np.all(undamped_limit == CFG.identification.planner.speed)
    assert (damped_limit < undamped_limit).any() and (damped_limit > 0).all()

    def arrival(plan):  # first step within 0.1 mm of the plan's end
        end = plan.poses[:, -1:, :3]
        return np.argmax(np.linalg.norm(plan.poses[..., :3] - end, axis=-1) < 1e-4, axis=1)

    assert (arrival(plans["damped"]) >= arrival(plans["undamped"])).all()
    assert (arrival(plans["damped"]) > arrival(plans["undamped"])).any()


@pytest.mark.slow
def test_planner_with_the_true_geometry_drives_the_simulator_to_the_goals():
    from cdpr_ti.apps.planner import hand_over

    cfg = make_config(CFG, overrides={"identification.planner.goal_grid": 2, "identification.planner.goal_extent": [0.2, 0.2, 0.1],
                                      "identification.planner.duration": 15.0})
    anchors = evaluation_anchors(cfg, 3, 7)
    metrics = hand_over(cfg, anchors, {"true": anchors, "nominal": np.asarray(cfg.mechanism.anchors)[None]}, goal_grid(cfg))
    true, nominal = metrics["true"], metrics["nominal"]
    assert true["valid_fraction"] > 0.95 and true["tracking_mm"] < 3.0
    assert true["reached"] > 0 and true["reached"] >= nominal["reached"]
    assert true["valid_fraction"] >= nominal["valid_fraction"]


@pytest.mark.slow
def test_evaluate_adds_the_identified_and_true_model_planner_baselines():
    from conftest import fixed_policy

    from cdpr_ti.apps.evaluate import evaluate
    from cdpr_ti.envs.task import DriveTask

    cfg = make_config(CFG, overrides={"evaluation.robots": 2, "evaluation.baselines": False, "evaluation.compare_compensator": False,
                                      "environment.episode_duration": 1.0, "identification.evaluate_planner": True})
    agent = fixed_policy(DriveTask(cfg, 1).obs_dim, CFG.mechanism.num_cables)
    agent.config = cfg
    result = evaluate(cfg, [("a", agent)])
    for group in ("planner, identified model", "planner, true model"):
        assert result.groups[group]["members"] == 1
        assert 0.0 <= result.groups[group]["valid_fraction"] <= 1.0


@pytest.mark.slow
def test_cli_reconstruct_runs_the_whole_loop_on_one_robot(tmp_path):
    import json

    from typer.testing import CliRunner

    from cli.main import app

    result = CliRunner().invoke(app, ["reconstruct", "--robots", "1", "--json", str(tmp_path / "r.json"),
                                      "--set", "identification.planner.goal_grid=2", "--set", "identification.planner.duration=3"],
                                env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.stdout
    data = json.loads((tmp_path / "r.json").read_text())
    assert set(data["hand_over"]) == {"identified", "true", "nominal", "refined"}
    assert data["identification"]["robots"] == 1 and data["refined"]["robots"] == 1


def test_spread_goals_starts_far_and_keeps_apart():
    grid = np.stack(np.meshgrid(*[np.linspace(-1, 1, 3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    chosen = spread_goals(grid, 2, np.zeros(3))
    assert np.linalg.norm(chosen[0]) == pytest.approx(np.sqrt(3))  # a corner first
    np.testing.assert_allclose(chosen[1], -chosen[0])  # then the opposite corner


def test_planned_drives_carry_out_the_same_rope_path_whatever_the_agents_command():
    """A model-based baseline under an agent configuration whose actions are rope accelerations (the robust
    recipe) reels the same rope, step for step, as under rope-step actions with the same winch limit."""
    from cdpr_ti.apps.baselines import ModelBasedController
    from cdpr_ti.apps.drive_quality import drive, drive_config

    limit = {"environment.winch_acceleration": 0.3, "environment.episode_duration": 2.0}
    steps = drive_config(make_config(CFG, overrides=limit), True)
    accelerations = make_config(steps, overrides={"environment.action_meaning": "rope_acceleration"})
    anchors = evaluation_anchors(steps, 3, 5)
    target = steps.environment.target
    by_step = drive(steps, ModelBasedController(steps, anchors, target, 0.001), anchors)
    by_acceleration = drive(accelerations, ModelBasedController(accelerations, anchors, target, 0.001), anchors)
    assert np.abs(by_step.rope_commands[:, -1]).max() > 0.05  # the plan moves the ropes by centimetres
    np.testing.assert_allclose(by_acceleration.rope_commands, by_step.rope_commands, atol=1e-12)
    assert by_step.valid.mean() > 0.9
