"""An independent continuous-time model of CDPRs, integrated by scipy's Radau at tight tolerance.

Written apart from the simulator on purpose: world-frame angular velocity and a rotation-matrix
state (dR/dt = [omega]x R), Euler's equation in world axes, rope rates from point velocities. It
shares nothing with ``cdpr_ti.sim`` except the physics of Eq. 1-4 and the conventions in the README.
The robots of a batch are stacked into one ODE with a block-diagonal Jacobian sparsity.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp
from scipy.sparse import block_diag

SIZE = 18  # p (3), R (9), v (3), omega_world (3)


class ReferenceBatch:
    """R robots of one mechanism: anchors (R, n, 3) m and unstretched lengths at d = 0, rest (R, n) m."""

    def __init__(self, mech, anchors, rest, damping_on="elongation"):
        self.m = mech.mass
        self.I_body = np.asarray(mech.inertia, float)
        self.g = np.asarray(mech.gravity, float)
        self.k = mech.rope_stiffness
        self.c = mech.rope_damping
        self.a = np.asarray(anchors, float)
        self.b = np.asarray(mech.attachments, float) - np.asarray(mech.center_of_mass, float)
        self.rest = np.asarray(rest, float)
        self.damping_on = damping_on

    def unpack(self, y):
        y = y.reshape(len(self.a), SIZE)
        return y[:, :3], y[:, 3:12].reshape(-1, 3, 3), y[:, 12:15], y[:, 15:18]

    def tensions(self, y, d, d_rate):
        """Tensions (R, n), unit rope directions (R, n, 3) and lever arms (R, n, 3) at state y."""
        p, R, v, w = self.unpack(y)
        arms = np.einsum("rij,nj->rni", R, self.b)
        seg = self.a - (p[:, None, :] + arms)
        length = np.linalg.norm(seg, axis=-1)
        u = seg / length[..., None]
        point_velocity = v[:, None, :] + np.cross(w[:, None, :], arms)
        length_rate = -(u * point_velocity).sum(-1)
        e = length - self.rest + d
        e_rate = length_rate + d_rate if self.damping_on == "elongation" else length_rate
        f = np.where(e > 0, np.maximum(0.0, self.k * e + self.c * e_rate), 0.0)
        return f, u, arms

    def rhs(self, t, y, d_start, d_rate):
        p, R, v, w = self.unpack(y)
        f, u, arms = self.tensions(y, d_start + d_rate * t, d_rate)
        pull = f[..., None] * u
        force = self.m * self.g + pull.sum(1)
        torque = np.cross(arms, pull).sum(1)
        I_world = R @ self.I_body @ R.transpose(0, 2, 1)
        w_dot = np.linalg.solve(I_world, (torque - np.cross(w, np.einsum("rij,rj->ri", I_world, w)))[..., None])[..., 0]
        skew = np.zeros((len(w), 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
        skew -= skew.transpose(0, 2, 1)
        R_dot = skew @ R
        return np.concatenate([v, R_dot.reshape(-1, 9), force / self.m, w_dot], axis=1).ravel()


def simulate(batch: ReferenceBatch, com0, R0, actions, Ts, rtol=1e-9, atol=1e-12):
    """Drive the robots with rope changes ``actions`` (T, R, n) m, ramped over each control step of Ts s.

    Returns centre-of-mass positions (T, R, 3), rotations (T, R, 3, 3) and tensions (T, R, n) at step ends.
    """
    num = len(batch.a)
    y = np.tile(np.concatenate([com0, np.asarray(R0, float).ravel(), np.zeros(6)]), num)
    sparsity = block_diag([np.ones((SIZE, SIZE))] * num)
    d = np.zeros(actions.shape[1:])
    pos, rots, tens = [], [], []
    for a in actions:
        rate = a / Ts
        sol = solve_ivp(
            batch.rhs, (0.0, Ts), y, method="Radau", rtol=rtol, atol=atol, args=(d, rate), jac_sparsity=sparsity
        )
        if not sol.success:
            raise RuntimeError(sol.message)
        y = sol.y[:, -1]
        d = d + a
        p, R, _, _ = batch.unpack(y)
        pos.append(p.copy())
        rots.append(R.copy())
        tens.append(batch.tensions(y, d, rate)[0])
    return np.array(pos), np.array(rots), np.array(tens)


def straight_line_commands(mech, anchors, steps: int, peak: float) -> np.ndarray:
    """(steps, R, n) rope reeled in per step (m) that moves each robot's platform along +x with its orientation
    held, speeding up over 8 steps, scaled so that its largest rope change per step is ``peak`` m. Inverse
    kinematics of straight ropes from anchors (R, n, 3) to the attachments of ``mech`` only."""
    speed = np.minimum(np.arange(1, steps + 1) / 8, 1.0)
    pose0 = np.asarray(mech.initial_pose, dtype=float)
    offsets = 1e-3 * np.concatenate([[0.0], np.cumsum(speed)])
    rot0 = _euler_zyx(pose0[3:])
    points = pose0[:3] + np.asarray(mech.attachments, float) @ rot0.T  # (n, 3) at Pos0
    lengths = np.stack([np.linalg.norm(np.asarray(anchors, float) - (points + [dx, 0.0, 0.0]), axis=-1) for dx in offsets])
    delta = -np.diff(lengths, axis=0)  # reeled in = shortening
    return delta * (peak / np.abs(delta).max(axis=(0, 2)))[None, :, None]


def _euler_zyx(angles) -> np.ndarray:
    """R = Rz(gamma) Ry(beta) Rx(alpha) for angles (alpha, beta, gamma) rad."""
    a, b, g = angles
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(g), -np.sin(g), 0], [np.sin(g), np.cos(g), 0], [0, 0, 1]])
    return rz @ ry @ rx
