"""Geometry and the batched pretension solver against scipy."""

import numpy as np
import pytest
from scipy.optimize import linprog, minimize

from cdpr_ti import load_config
from cdpr_ti.envs.robots import draw_anchors
from cdpr_ti.sim.geometry import (
    euler_to_matrix,
    gravity_wrench,
    matrix_to_euler,
    matrix_to_quat,
    pretension_for,
    quat_to_matrix,
    structure_matrix,
)


def test_rotation_conversions_round_trip():
    rng = np.random.default_rng(0)
    euler = rng.uniform([-1, -1.4, -3], [1, 1.4, 3], (50, 3))
    rot = euler_to_matrix(euler)
    np.testing.assert_allclose(matrix_to_euler(rot), euler, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(rot)), rot, atol=1e-12)
    # Z-Y-X: a pure gamma turns x into y.
    np.testing.assert_allclose(euler_to_matrix(np.array([0, 0, np.pi / 2])) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_paper_nominal_pretension_matches_notes():
    cfg = load_config(preset="paper", overrides={"mechanism.pretension_margin": 0.0})
    pre = pretension_for(cfg.mechanism, np.asarray(cfg.mechanism.anchors)[None])
    np.testing.assert_allclose(pre.tension[0, :4], 10.0, atol=1e-9)
    np.testing.assert_allclose(pre.tension[0, 4:], 42.4686, atol=1e-3)


def _scipy_pretension(W, ext, lo, hi, target):
    n = W.shape[1]
    feas = linprog(np.zeros(n), A_eq=W, b_eq=-ext, bounds=[(lo, hi)] * n, method="highs")
    if feas.status != 0:
        return None
    res = minimize(
        lambda f: 0.5 * ((f - target) ** 2).sum(),
        feas.x,
        jac=lambda f: f - target,
        constraints=[{"type": "eq", "fun": lambda f: W @ f + ext, "jac": lambda f: W}],
        bounds=[(lo, hi)] * n,
        method="SLSQP",
        options={"ftol": 1e-11, "maxiter": 1000},
    )
    assert res.success, res.message
    return res.x


@pytest.mark.parametrize("preset,edge", [("paper", 0.5), ("paper", 1.2), ("alt8", 0.5), ("planar4", 0.4)])
def test_pretension_matches_general_solver(preset, edge):
    cfg = load_config(preset=preset, overrides={"randomization.cube_edge": edge})
    mech = cfg.mechanism
    anchors = draw_anchors(cfg, np.random.default_rng(1), 120)
    pre = pretension_for(mech, anchors)
    axes = [0, 2, 4] if mech.dof == "planar" else list(range(6))
    W = structure_matrix(anchors, np.asarray(mech.attachments), np.tile(mech.initial_pose[:3], (120, 1)), np.tile(np.eye(3), (120, 1, 1)))
    W = W[:, axes]
    ext = gravity_wrench(mech.mass, mech.gravity, 120)[:, axes]
    lo, hi = mech.tension_min + mech.pretension_margin, mech.tension_max - mech.pretension_margin
    for i in range(120):
        expected = _scipy_pretension(W[i], ext[i], lo, hi, mech.target_pretension)
        assert pre.feasible[i] == (expected is not None), i
        if expected is not None:
            np.testing.assert_allclose(pre.tension[i], expected, atol=1e-3)
    if edge > 1:
        assert 0 < pre.feasible.sum() < 120  # this cube is large enough to contain infeasible robots
