"""Rigid-body geometry of a CDPR in plain numpy: rotations, structure matrix, pretension.

Conventions: Euler angles (alpha, beta, gamma) are Z-Y-X, ``R = Rz(gamma) Ry(beta) Rx(alpha)``;
quaternions are ``(w, x, y, z)``; rope i runs from platform point B_i to winch exit point A_i.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

PLANAR_AXES = (0, 2, 4)  # x, z, rotation about y
SPATIAL_AXES = (0, 1, 2, 3, 4, 5)


def active_axes(dof: str) -> tuple[int, ...]:
    """Indices of the generalized coordinates (x, y, z, rx, ry, rz) a robot of this kind moves in."""
    return PLANAR_AXES if dof == "planar" else SPATIAL_AXES


def euler_to_matrix(euler: np.ndarray) -> np.ndarray:
    """(..., 3) Z-Y-X Euler angles, rad -> (..., 3, 3) rotation matrices."""
    a, b, g = np.moveaxis(np.asarray(euler, dtype=float), -1, 0)
    ca, sa, cb, sb, cg, sg = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    rows = [
        [cg * cb, cg * sb * sa - sg * ca, cg * sb * ca + sg * sa],
        [sg * cb, sg * sb * sa + cg * ca, sg * sb * ca - cg * sa],
        [-sb, cb * sa, cb * ca],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_euler(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) Z-Y-X Euler angles (alpha, beta, gamma), rad."""
    rot = np.asarray(rot)
    beta = -np.arcsin(np.clip(rot[..., 2, 0], -1.0, 1.0))
    alpha = np.arctan2(rot[..., 2, 1], rot[..., 2, 2])
    gamma = np.arctan2(rot[..., 1, 0], rot[..., 0, 0])
    return np.stack([alpha, beta, gamma], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z) with w >= 0."""
    rot = np.asarray(rot, dtype=float)
    m = rot.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for j, r in enumerate(m):
        # Shepperd's method: pivot on the largest of the four squared components.
        t = np.array([r.trace(), r[0, 0], r[1, 1], r[2, 2]])
        k = int(np.argmax(t))
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + t[0])
            q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        else:
            i, jj, kk = [(0, 1, 2), (1, 2, 0), (2, 0, 1)][k - 1]
            s = 2.0 * np.sqrt(1.0 + r[i, i] - r[jj, jj] - r[kk, kk])
            q = np.zeros(4)
            q[0] = (r[kk, jj] - r[jj, kk]) / s
            q[1 + i] = 0.25 * s
            q[1 + jj] = (r[jj, i] + r[i, jj]) / s
            q[1 + kk] = (r[kk, i] + r[i, kk]) / s
        q = np.asarray(q)
        out[j] = q if q[0] >= 0 else -q
    return out.reshape(rot.shape[:-2] + (4,))


def structure_matrix(anchors: np.ndarray, attachments_com: np.ndarray, com_position: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Wrench per unit tension of each rope, about the centre of mass, in world axes.

    anchors (N, n, 3) m; attachments_com (n, 3) platform points relative to the centre of mass, m;
    com_position (N, 3) m; rot (N, 3, 3). Returns W (N, 6, n): column i is (u_i, r_i x u_i) with u_i the
    unit vector from the platform point toward the anchor and r_i = R b_i.
    """
    r = np.einsum("nij,cj->nci", rot, attachments_com)
    rope = anchors - (com_position[:, None, :] + r)
    u = rope / np.linalg.norm(rope, axis=-1, keepdims=True)
    return np.concatenate([u, np.cross(r, u)], axis=-1).transpose(0, 2, 1)


@dataclass(frozen=True)
class Pretension:
    """Result of :func:`solve_pretension`: tensions (N, n) in N, feasibility (N,), reason per robot."""

    tension: np.ndarray
    feasible: np.ndarray
    rank_ok: np.ndarray


def solve_pretension(
    structure: np.ndarray,
    external: np.ndarray,
    lower: float | np.ndarray,
    upper: float,
    target: float | np.ndarray,
    chunk: int = 4096,
) -> Pretension:
    """Tensions f that balance an external wrench, within [lower, upper], closest to ``target``.

    Solves, per robot, min ||f - target||^2 s.t. W f + external = 0, lower <= f <= upper, exactly:
    f = f_p + N lam with N an orthonormal null-space basis, so the problem is the Euclidean projection
    of lam* = N^T (target - f_p) onto a polytope of dimension m = n - rank; the optimum is the
    projection onto the affine hull of one set of at most m active bounds, and every such set is tried.
    structure (N, d, n), external (N, d) (wrench to balance, e.g. gravity); ``lower`` a number or (N, n). Returns f (N, n).
    """
    structure = np.asarray(structure, dtype=float)
    num, dofs, n = structure.shape
    m = n - dofs
    subsets = [()] + [
        s for k in range(1, m + 1) for s in itertools.combinations(range(2 * n), k) if len({i % n for i in s}) == k
    ]
    if len(subsets) > 20000:
        raise ValueError(f"{n} ropes on {dofs} DOF give redundancy {m}: too many active sets for the exact pretension solver")
    tension = np.zeros((num, n))
    feasible = np.zeros(num, dtype=bool)
    rank_ok = np.zeros(num, dtype=bool)
    target = np.broadcast_to(np.asarray(target, dtype=float), (n,))
    for start in range(0, num, chunk):
        sl = slice(start, min(num, start + chunk))
        low = lower[sl] if np.ndim(lower) == 2 else lower
        f, ok, rk = _solve_chunk(structure[sl], np.asarray(external, dtype=float)[sl], low, upper, target, subsets, m)
        tension[sl], feasible[sl], rank_ok[sl] = f, ok, rk
    return Pretension(tension, feasible, rank_ok)


def _solve_chunk(W, ext, lower, upper, target, subsets, m):
    num, dofs, n = W.shape
    _, sv, vt = np.linalg.svd(W)  # vt (N, n, n)
    rank_ok = sv[:, -1] > 1e-9 * sv[:, 0]
    w_pinv = np.linalg.pinv(W)
    f_p = -np.einsum("nij,nj->ni", w_pinv, ext)
    null = vt[:, dofs:, :].transpose(0, 2, 1)  # (N, n, m)
    lam_star = np.einsum("nim,ni->nm", null, target - f_p)
    G = np.concatenate([null, -null], axis=1)  # (N, 2n, m)
    h = np.concatenate([upper - f_p, f_p - lower], axis=1)  # (N, 2n)
    tol = 1e-9 * max(1.0, abs(upper))
    best = np.full(num, np.inf)
    best_lam = np.zeros((num, m))
    for size in range(0, m + 1):
        if size == 0:
            lam = lam_star[:, None, :]
            valid = np.ones((num, 1), dtype=bool)
        else:
            group = np.array([s for s in subsets if len(s) == size], dtype=int)
            gs = G[:, group, :]  # (N, C, k, m)
            hs = h[:, group]  # (N, C, k)
            gram = gs @ gs.transpose(0, 1, 3, 2)  # (N, C, k, k)
            det = np.linalg.det(gram)
            valid = det > 1e-10
            gram[~valid] = np.eye(size)
            resid = np.einsum("ncki,ni->nck", gs, lam_star) - hs
            mult = np.linalg.solve(gram, resid[..., None])[..., 0]
            lam = lam_star[:, None, :] - np.einsum("ncki,nck->nci", gs, mult)
        slack = np.einsum("nji,nci->ncj", G, lam) - h[:, None, :]
        valid &= slack.max(axis=-1) <= tol
        dist = np.where(valid, ((lam - lam_star[:, None, :]) ** 2).sum(-1), np.inf)
        j = dist.argmin(axis=1)
        d = dist[np.arange(num), j]
        better = d < best
        best = np.where(better, d, best)
        best_lam[better] = lam[np.arange(num), j][better]
    feasible = np.isfinite(best) & rank_ok
    f = f_p + np.einsum("nim,nm->ni", null, best_lam)
    f = np.where(feasible[:, None], np.clip(f, lower, upper), np.nan)
    return f, feasible, rank_ok


def gravity_wrench(mass: float, gravity, num: int) -> np.ndarray:
    """(num, 6) wrench of gravity about the centre of mass, world axes, N and N m."""
    w = np.zeros((num, 6))
    w[:, :3] = mass * np.asarray(gravity, dtype=float)
    return w


def pose_structure(mechanism, anchors: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(N, d, n) structure matrices about the centre of mass, in the robot's active axes, for anchors (N, n, 3) m
    and platform poses (N, 6) m and rad."""
    poses = np.asarray(poses, dtype=float)
    rot = euler_to_matrix(poses[:, 3:])
    com_local = np.asarray(mechanism.center_of_mass, float)
    b_com = np.asarray(mechanism.attachments, float) - com_local
    W = structure_matrix(np.asarray(anchors, dtype=float), b_com, poses[:, :3] + rot @ com_local, rot)
    return W[:, list(active_axes(mechanism.dof)), :]


def tension_distribution(mechanism, anchors: np.ndarray, poses: np.ndarray, lower: np.ndarray | None = None) -> Pretension:
    """Static tensions holding the platform against gravity at given poses, per the mechanism's limits and margin.

    anchors (N, n, 3) m; poses (N, 6) m and rad. The closest tensions to ``target_pretension`` inside
    [F_min + margin, F_max - margin] that balance gravity (see :func:`solve_pretension`). ``lower`` (N, n) N
    raises the lower bound per rope (never below F_min + margin).
    """
    W = pose_structure(mechanism, anchors, poses)
    ext = gravity_wrench(mechanism.mass, mechanism.gravity, len(W))[:, list(active_axes(mechanism.dof))]
    margin = mechanism.pretension_margin
    floor = mechanism.tension_min + margin
    if lower is not None:
        floor = np.maximum(np.asarray(lower, dtype=float), floor)
    return solve_pretension(W, ext, floor, mechanism.tension_max - margin, mechanism.target_pretension)


def pretension_for(mechanism, anchors: np.ndarray) -> Pretension:
    """Pretension at Pos0 of each robot with anchors (N, n, 3) m, per the mechanism's limits and margin."""
    anchors = np.asarray(anchors, dtype=float)
    poses = np.broadcast_to(np.asarray(mechanism.initial_pose, dtype=float), (anchors.shape[0], 6))
    return tension_distribution(mechanism, anchors, poses)


def rope_lengths(mechanism, anchors: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(N, n) straight-line rope lengths, m, for anchors (N, n, 3) and platform poses (N, 6)."""
    rot = euler_to_matrix(np.asarray(poses, dtype=float)[:, 3:])
    points = np.asarray(poses, dtype=float)[:, None, :3] + np.einsum("nij,cj->nci", rot, np.asarray(mechanism.attachments, float))
    return np.linalg.norm(np.asarray(anchors, dtype=float) - points, axis=-1)


def rotation_z(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` rad about the world z axis."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotate_pose_z(poses: np.ndarray, angle: float) -> np.ndarray:
    """(..., 6) poses of a platform rotated with the whole robot by ``angle`` rad about the world z axis.

    With Z-Y-X angles a world z rotation adds to gamma (wrapped to [-pi, pi)); alpha and beta are unchanged.
    """
    poses = np.array(poses, dtype=float)
    poses[..., :3] = poses[..., :3] @ rotation_z(angle).T
    poses[..., 5] = (poses[..., 5] + angle + np.pi) % (2 * np.pi) - np.pi
    return poses


def check_nominal_geometry(mechanism) -> None:
    """Raise ValueError naming the problem if the nominal robot is not fully constrained or not pretensionable."""
    anchors = np.asarray(mechanism.anchors, dtype=float)[None]
    result = pretension_for(mechanism, anchors)
    lo = mechanism.tension_min + mechanism.pretension_margin
    hi = mechanism.tension_max - mechanism.pretension_margin
    if not result.rank_ok[0]:
        raise ValueError(
            "mechanism.anchors / mechanism.attachments: the structure matrix at mechanism.initial_pose is rank-deficient, "
            "so the ropes cannot hold the platform in every direction"
        )
    if not result.feasible[0]:
        raise ValueError(
            f"mechanism: no rope tensions in [{lo:g}, {hi:g}] N (tension_min + pretension_margin .. tension_max - "
            "pretension_margin) hold the platform against gravity at mechanism.initial_pose; widen the tension range, "
            "lower the margin or move the anchors"
        )
