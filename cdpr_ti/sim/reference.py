"""Plain-numpy implementation of one control step: the readable reference for the Taichi kernel.

Same packed arrays, same algorithm, batched over robots with numpy; tests check that the kernel
agrees with it, and benchmarks time the kernel against it.

Per substep of length h (``linear_implicit``): with generalized velocity nu = (v, omega) and the
generalized force Q(nu) of ropes, gravity, gyroscopic and platform damping terms, solve

    (M + sum_i (h c_i + h^2 k_i) w_i w_i^T + h D_p) dnu = h Q + h^2 sum_i k_i edot_i w_i

where w_i = (u_i, b_i x R^T u_i) is rope i's column of the structure matrix (platform-axis torque)
and edot_i its total elongation rate: one Newton step of backward Euler on velocities, linearised
about the substep start, with slack ropes contributing nothing. Then x += h v, q <- q exp(h omega / 2).
``semi_implicit`` instead takes dnu = h M^-1 Q (symplectic Euler). k_i, c_i, the mass matrix M (the model's
times the robot's mass scale) and the rope-law reading are each robot's own (:class:`RobotPhysics`).
"""

from __future__ import annotations

import numpy as np

from cdpr_ti.sim.model import RUNNING, UNSTABLE, RobotModel, RobotPhysics


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_times_rotvec(q: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """q (N, 4) composed on the right with the rotation of rotation vector phi (N, 3), renormalized."""
    th = np.linalg.norm(phi, axis=1)
    half = 0.5 * th
    safe = np.where(th > 1e-8, th, 1.0)
    s = np.where(th > 1e-8, np.sin(half) / safe, 0.5 - th * th / 48.0)
    dq = np.concatenate([np.cos(half)[:, None], s[:, None] * phi], axis=1)
    w1, v1 = q[:, :1], q[:, 1:]
    w2, v2 = dq[:, :1], dq[:, 1:]
    out = np.concatenate(
        [w1 * w2 - (v1 * v2).sum(1, keepdims=True), w1 * v2 + w2 * v1 + np.cross(v1, v2)], axis=1
    )
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def rope_forces(model: RobotModel, x, rot, v, omega, d, d_rate, anchors, rest, physics: RobotPhysics | None = None):
    """Tensions (N, n), structure columns w (N, n, 6) and total elongation rates (N, n) at one instant.

    ``physics`` per robot (None: the model's nominal values for every robot)."""
    if physics is None:
        physics = RobotPhysics.nominal(model, len(x))
    b = model.attachments_com  # (n, 3)
    rb = np.einsum("nij,cj->nci", rot, b)
    rope = anchors - (x[:, None, :] + rb)
    length = np.linalg.norm(rope, axis=-1)
    u = rope / length[..., None]
    u_body = np.einsum("nji,ncj->nci", rot, u)  # R^T u
    w = np.concatenate([u, np.cross(b[None], u_body)], axis=-1)  # (N, n, 6)
    nu = np.concatenate([v, omega], axis=1)
    length_rate = -np.einsum("nci,ni->nc", w, nu)
    elong = length - rest + d
    elong_rate = length_rate + d_rate
    rate = np.where(physics.total_rate[:, None], elong_rate, length_rate)
    damping = physics.damping[:, None] * (
        np.clip(elong / model.smooth_elongation, 0.0, 1.0) if model.rope_law == "smooth" else 1.0
    )
    f = np.where(elong > 0, physics.stiffness[:, None] * elong + damping * rate, 0.0)
    taut = f > 0
    f = np.where(taut, f, 0.0)
    return f, w, elong_rate, np.where(taut, damping, 0.0), taut


def generalized_force(model: RobotModel, x, rot, v, om, d, d_rate, anchors, rest, physics: RobotPhysics):
    """Q (N, 6) of ropes, gravity, gyroscopic and platform damping terms, plus the rope terms of the Jacobian."""
    f, w, elong_rate, c_eff, taut = rope_forces(model, x, rot, v, om, d, d_rate, anchors, rest, physics)
    scale = physics.mass_scale[:, None]
    nu = np.concatenate([v, om], axis=1)
    damp_diag = np.array([model.linear_damping] * 3 + [model.angular_damping] * 3)
    Q = np.einsum("nc,nci->ni", f, w)
    Q[:, :3] += model.mass * model.gravity * scale
    Q[:, 3:] -= np.cross(om, (om @ model.inertia.T) * scale)
    Q -= damp_diag * nu
    return Q, f, w, elong_rate, c_eff, np.where(taut, physics.stiffness[:, None], 0.0)


def mass_matrix(model: RobotModel, physics: RobotPhysics) -> np.ndarray:
    """(N, 6, 6) mass matrices: the model's mass and inertia times each robot's mass scale."""
    M = np.zeros((6, 6))
    M[:3, :3] = model.mass * np.eye(3)
    M[3:, 3:] = model.inertia
    return M[None] * physics.mass_scale[:, None, None]


def iteration_matrix(model: RobotModel, physics: RobotPhysics, gh: float, w, c_eff, k_eff) -> np.ndarray:
    """M + sum_i (gh c_i + gh^2 k_i) w_i w_i^T + gh D_p with the inactive axes replaced by identity rows."""
    damp_diag = np.array([model.linear_damping] * 3 + [model.angular_damping] * 3)
    A = mass_matrix(model, physics) + np.einsum("nc,nci,ncj->nij", gh * c_eff + gh * gh * k_eff, w, w) + gh * np.diag(damp_diag)
    inactive = [j for j in range(6) if j not in model.axes]
    A[:, inactive, :] = 0.0
    A[:, :, inactive] = 0.0
    A[:, inactive, inactive] = 1.0
    return A


def solve(model: RobotModel, A, rhs):
    rhs = rhs.copy()
    rhs[:, [j for j in range(6) if j not in model.axes]] = 0.0
    return np.linalg.solve(A, rhs[..., None])[..., 0]


GAMMA = 1.0 + 1.0 / np.sqrt(2.0)  # ROS2 (Verwer et al. 1999), L-stable, second order


def step(model: RobotModel, state: np.ndarray, params: np.ndarray, delta: np.ndarray) -> None:
    """Advance every running robot by one control step in place. delta (N, n): m reeled in this step."""
    lay = model.layout
    n, h, S = model.num_cables, model.dt, model.substeps
    run = state[:, lay.STATUS] == RUNNING
    st = state[run]
    delta = np.asarray(delta, dtype=state.dtype)[run]
    anchors = params[run][:, lay.ANCHORS].reshape(-1, n, 3)
    rest = params[run][:, lay.REST]
    physics = RobotPhysics.from_columns(params[run][:, lay.PHYSICS])
    x, q, v, om, d0 = st[:, lay.X], st[:, lay.Q], st[:, lay.V], st[:, lay.W], st[:, lay.D]
    ramp = model.length_profile == "ramp"
    d_rate = delta / model.control_period if ramp else np.zeros_like(delta)
    M = mass_matrix(model, physics)
    for s in range(S):
        d = d0 + delta * (s / S) if ramp else d0 + delta
        nu = np.concatenate([v, om], axis=1)
        Q, f, w, e_rate, c_eff, k_eff = generalized_force(model, x, quat_to_matrix(q), v, om, d, d_rate, anchors, rest, physics)
        if model.integrator == "semi_implicit":
            nu = nu + h * solve(model, M, Q)
            v, om = nu[:, :3], nu[:, 3:]
            x, q = x + h * v, quat_times_rotvec(q, h * om)
            continue
        gh = h if model.integrator == "linear_implicit" else GAMMA * h
        A = iteration_matrix(model, physics, gh, w, c_eff, k_eff)
        b1 = solve(model, A, Q + gh * np.einsum("nc,nci->ni", k_eff * e_rate, w))
        if model.integrator == "linear_implicit":
            nu = nu + h * b1
            v, om = nu[:, :3], nu[:, 3:]
            x, q = x + h * v, quat_times_rotvec(q, h * om)
            continue
        # ROS2 second stage at t + h, z + h k1, reusing the iteration matrix.
        a1 = nu + gh * b1
        x2, q2 = x + h * a1[:, :3], quat_times_rotvec(q, h * a1[:, 3:])
        nu2 = nu + h * b1
        d2 = d0 + delta * ((s + 1) / S) if ramp else d
        Q2, *_ = generalized_force(model, x2, quat_to_matrix(q2), nu2[:, :3], nu2[:, 3:], d2, d_rate, anchors, rest,
                                physics)
        r_a = nu2 - 2.0 * a1
        kterm = np.einsum("nc,nci->ni", k_eff * (d_rate + np.einsum("nci,ni->nc", w, r_a)), w)
        b2 = solve(model, A, Q2 - 2.0 * np.einsum("nij,nj->ni", M, b1) - gh * kterm)
        a2 = r_a + gh * b2
        x, q = x + h * (1.5 * a1[:, :3] + 0.5 * a2[:, :3]), quat_times_rotvec(q, h * (1.5 * a1[:, 3:] + 0.5 * a2[:, 3:]))
        nu = nu + h * (1.5 * b1 + 0.5 * b2)
        v, om = nu[:, :3], nu[:, 3:]
    d = d0 + delta
    f, *_ = rope_forces(model, x, quat_to_matrix(q), v, om, d, d_rate, anchors, rest, physics)
    new = np.concatenate([x, q, v, om, d, f], axis=1)
    bad = ~np.isfinite(new).all(axis=1) | (np.abs(v).max(1) > model.max_speed) | (np.abs(om).max(1) > model.max_speed)
    rows = np.flatnonzero(run)
    state[rows[~bad], : lay.STATUS] = new[~bad]
    state[rows[bad], lay.STATUS] = UNSTABLE
