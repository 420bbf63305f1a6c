"""Physics of the batched simulator against independent references."""

import numpy as np
import pytest
from reference_ode import ReferenceBatch, simulate

from cdpr_ti import BatchSim, load_config
from cdpr_ti.sim import reference
from cdpr_ti.sim.batch import draw_anchors
from cdpr_ti.sim.geometry import pretension_for, quat_to_matrix


@pytest.fixture(scope="module")
def paper():
    return load_config(preset="paper")


@pytest.mark.parametrize("anchors", ["nominal", "random"])
def test_static_equilibrium_holds_for_200_steps(paper, anchors):
    n = 32
    given = np.repeat(np.asarray(paper.mechanism.anchors)[None], n, 0) if anchors == "nominal" else None
    sim = BatchSim(paper, n, anchors=given)
    assert sim.feasible.all()
    p0, f0 = sim.position, sim.tension
    np.testing.assert_array_equal(f0, sim.pretension)
    for _ in range(200):
        sim.step(np.zeros((n, 8)))
    assert np.abs(sim.position - p0).max() < 1e-6
    assert np.abs(sim.tension - f0).max() < 1e-3


def test_pretension_balances_gravity_within_the_margin(paper):
    sim = BatchSim(paper, 64)
    mech = paper.mechanism
    lo, hi = mech.tension_min + mech.pretension_margin, mech.tension_max - mech.pretension_margin
    assert (sim.pretension >= lo - 1e-9).all() and (sim.pretension <= hi + 1e-9).all()
    # Net force of the pretensioned ropes at Pos0 cancels gravity (independent of the solver's internals).
    points = np.asarray(mech.attachments) + np.asarray(mech.initial_pose[:3])
    u = sim.anchors - points
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    force = (sim.pretension[..., None] * u).sum(1)
    np.testing.assert_allclose(force, np.tile([0, 0, mech.mass * 9.81], (64, 1)), atol=1e-8)


def test_matches_fine_tolerance_ode_reference_on_random_robots(paper):
    """16 random robots (d_rnd = 0.5 m), 40 steps of random rope commands up to +-0.2 mm per step.

    Default settings: ROS2, 2 substeps per 25 ms step, ramped rope commands, damping on dL/dt.
    """
    rng = np.random.default_rng(7)
    drawn = draw_anchors(paper, rng, 40)
    pre = pretension_for(paper.mechanism, drawn)
    anchors = drawn[pre.feasible][:16]
    actions = rng.uniform(-2e-4, 2e-4, (40, 16, 8))
    sim = BatchSim(paper, 16, anchors=anchors)
    positions, tensions = [], []
    for a in actions:
        sim.step(a)
        positions.append(sim.position)
        tensions.append(sim.tension)
    rest = sim.params.numpy()[:, sim.layout.REST]
    ref_pos, _, ref_tension = simulate(
        ReferenceBatch(paper.mechanism, anchors, rest, damping_on=paper.simulation.damping_rate),
        sim.model.com0,
        np.eye(3),
        actions,
        paper.environment.control_period,
    )
    assert ref_tension.min() > 0.5, "the check is meant for the taut regime"
    assert np.abs(np.array(positions) - ref_pos).max() < 1e-4
    assert np.abs(np.array(tensions) - ref_tension).max() < 0.5


@pytest.mark.parametrize("preset", ["paper", "planar4"])
@pytest.mark.parametrize("integrator", ["rosenbrock2", "linear_implicit", "semi_implicit"])
@pytest.mark.parametrize("damping", ["geometric", "elongation"])
def test_kernel_matches_numpy_reference(preset, integrator, damping):
    substeps = 60 if integrator == "semi_implicit" else 3
    cfg = load_config(
        preset=preset,
        overrides={"simulation.integrator": integrator, "simulation.substeps": substeps, "simulation.damping_rate": damping},
    )
    sim = BatchSim(cfg, 24)
    n = cfg.mechanism.num_cables
    state, params = sim.state.numpy().copy(), sim.params.numpy().copy()
    rng = np.random.default_rng(3)
    for _ in range(30):
        a = rng.uniform(-5e-4, 5e-4, (24, n))
        sim.step(a)
        reference.step(sim.model, state, params, a)
    np.testing.assert_allclose(sim.state.numpy(), state, rtol=0, atol=1e-9)


def test_robot_is_bit_identical_alone_and_in_a_batch_of_4096(paper):
    rng = np.random.default_rng(11)
    anchors = draw_anchors(paper, rng, 4096)
    anchors[0] = np.asarray(paper.mechanism.anchors) + 0.1
    alone = BatchSim(paper, 1, anchors=anchors[:1])
    batch = BatchSim(paper, 4096, anchors=anchors)
    actions = rng.uniform(-1e-3, 1e-3, (20, 4096, 8))
    for a in actions:
        alone.step(a[:1])
        batch.step(a)
    assert np.array_equal(alone.state.numpy()[0], batch.state.numpy()[0])


def test_same_seed_same_result(paper):
    runs = []
    for _ in range(2):
        sim = BatchSim(paper, 64)
        rng = np.random.default_rng(5)
        for _ in range(10):
            sim.step(rng.uniform(-1e-3, 1e-3, (64, 8)))
        runs.append(sim.state.numpy().copy())
    assert np.array_equal(runs[0], runs[1])


def test_slack_rope_carries_exactly_zero_and_never_pushes(paper):
    sim = BatchSim(paper, 16)
    rng = np.random.default_rng(2)
    for k in range(60):
        delta = rng.uniform(-3e-3, 3e-3, (16, 8))
        delta[:, 0] = -3e-3  # keep paying out rope 1: it must go slack
        sim.step(delta)
        t = sim.tension
        assert (t >= 0.0).all()
        # Elongation from the state: e = L - rest + d; a rope with e <= 0 must carry exactly 0 N.
        rot = sim.rotation
        com = sim.state.numpy()[:, sim.layout.X]
        points = com[:, None, :] + np.einsum("nij,cj->nci", rot, sim.model.attachments_com)
        length = np.linalg.norm(sim.anchors - points, axis=-1)
        elong = length - sim.params.numpy()[:, sim.layout.REST] + sim.rope_command
        assert (t[elong <= 0] == 0.0).all()
    assert (sim.tension[:, 0] == 0.0).all()


def test_rotation_stays_orthonormal_over_10000_steps(paper):
    sim = BatchSim(paper, 2)
    rng = np.random.default_rng(4)
    for _ in range(10_000):
        sim.step(rng.uniform(-3e-4, 3e-4, (2, 8)))
    rot = sim.rotation
    err = np.abs(rot @ rot.transpose(0, 2, 1) - np.eye(3)).max()
    assert err < 1e-9
    assert (sim.status == 0).all()


def test_unstable_robot_is_frozen_and_flagged_without_touching_the_others(paper):
    cfg = load_config(preset="paper", overrides={"simulation.max_speed": 0.05})
    sim = BatchSim(cfg, 4)
    before = sim.state.numpy().copy()
    delta = np.full((4, 8), 1e-4)
    delta[2] = [3e-3, -3e-3, 3e-3, -3e-3, 3e-3, -3e-3, 3e-3, -3e-3]  # violent command on robot 2
    sim.step(delta)
    assert sim.unstable.tolist() == [False, False, True, False]
    np.testing.assert_array_equal(sim.state.numpy()[2, : sim.layout.STATUS], before[2, : sim.layout.STATUS])
    ref = BatchSim(cfg, 4)
    ref.step(np.full((4, 8), 1e-4))
    np.testing.assert_array_equal(sim.state.numpy()[[0, 1, 3]], ref.state.numpy()[[0, 1, 3]])
    frozen = sim.state.numpy()[2].copy()
    sim.step(delta)
    np.testing.assert_array_equal(sim.state.numpy()[2], frozen)
    assert np.isfinite(sim.state.numpy()).all()


def test_planar_robot_stays_in_its_plane():
    cfg = load_config(preset="planar4")
    sim = BatchSim(cfg, 8)
    rng = np.random.default_rng(9)
    for _ in range(50):
        sim.step(rng.uniform(-1e-3, 1e-3, (8, 4)))
    pose = sim.pose
    assert (pose[:, 1] == 0).all() and (pose[:, 3] == 0).all() and (pose[:, 5] == 0).all()
    assert np.abs(pose[:, 0]).max() > 1e-5 and np.abs(pose[:, 4]).max() > 1e-6


def test_infeasible_given_anchors_are_flagged_and_frozen(paper):
    anchors = np.repeat(np.asarray(paper.mechanism.anchors)[None], 2, 0)
    anchors[1, 4:, 2] = 0.0  # lower winches on the floor: no rope pulls the platform up
    sim = BatchSim(paper, 2, anchors=anchors)
    assert sim.feasible.tolist() == [True, False]
    assert sim.status.tolist() == [0, 2]
    frozen = sim.state.numpy()[1].copy()
    sim.step(np.full((2, 8), 1e-3))
    np.testing.assert_array_equal(sim.state.numpy()[1], frozen)


def test_random_draws_redraw_infeasible_robots():
    cfg = load_config(preset="paper", overrides={"randomization.cube_edge": 1.0, "randomization.seed": 3})
    sim = BatchSim(cfg, 256)
    assert sim.feasible.all() and sim.redraws > 0
    nominal = np.asarray(cfg.mechanism.anchors)
    assert (np.abs(sim.anchors - nominal) <= 0.5).all()
    flagged = BatchSim(load_config(preset="paper", overrides={
        "randomization.cube_edge": 1.0, "randomization.seed": 3, "randomization.on_infeasible": "flag"}), 256)
    assert not flagged.feasible.all()
    assert (flagged.status[~flagged.feasible] == 2).all()


def test_torch_views_share_memory_with_the_simulator(paper):
    import torch

    sim = BatchSim(paper, 4)
    tension = sim.tensors()["tension"]
    sim.step(torch.full((4, 8), 1e-3, dtype=torch.float64))
    np.testing.assert_array_equal(tension.numpy(), sim.tension)
    np.testing.assert_allclose(quat_to_matrix(sim.tensors()["quat"].numpy()), sim.rotation)


@pytest.mark.parametrize(
    "overrides, atol",
    [
        ({"simulation.length_profile": "hold"}, 1e-9),
        ({"simulation.rope_law": "smooth", "simulation.smooth_elongation": 2e-3}, 1e-9),
        ({"simulation.precision": "f32"}, 5e-3),  # f32 kernel against the f64 reference (tensions in N)
        ({"mechanism.platform_linear_damping": 50.0, "mechanism.platform_angular_damping": 2.0,
          "mechanism.center_of_mass": [0.01, -0.02, 0.3]}, 1e-9),
    ],
)
def test_kernel_matches_numpy_reference_for_model_options(overrides, atol):
    cfg = load_config(preset="paper", overrides=overrides)
    sim = BatchSim(cfg, 16)
    state, params = sim.state.numpy().astype(np.float64), sim.params.numpy().astype(np.float64)
    rng = np.random.default_rng(8)
    for _ in range(30):
        a = rng.uniform(-3e-4, 3e-4, (16, 8))
        sim.step(a)
        reference.step(sim.model, state, params, a)
    np.testing.assert_allclose(sim.state.numpy().astype(np.float64), state, rtol=0, atol=atol)


def test_smooth_rope_law_is_continuous_at_slack():
    """Under the smooth law the tension goes to 0 as the elongation does, whatever the rate."""
    from cdpr_ti.sim.model import RobotModel

    cfg = load_config(preset="paper", overrides={"simulation.rope_law": "smooth", "simulation.damping_rate": "elongation"})
    model = RobotModel.from_config(cfg)
    x, rot = model.com0[None], np.eye(3)[None]
    anchors = np.asarray(cfg.mechanism.anchors)[None]
    length = np.linalg.norm(anchors - (model.com0 + model.attachments_com), axis=-1)
    for e in (1e-6, 1e-8, 0.0, -1e-8):
        f, *_ = reference.rope_forces(model, x, rot, np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 8)),
                                      np.full((1, 8), 0.1), anchors, length - e)
        assert (f <= cfg.mechanism.rope_stiffness * max(e, 0) + cfg.mechanism.rope_damping * 0.1 * max(e, 0) / 1e-4 + 1e-12).all()
