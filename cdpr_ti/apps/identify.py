"""Least-squares identification of a robot's anchors A_i, rope offsets rest_i (and optionally the stiffness k)
from its drives: the poses, tensions and rope commands of several drives from Pos0.

Two relations enter, each whitened by the measurement noise of :class:`cdpr_ti.config.identification.Noise`:

- kinematic, per rope and point: ``||A_i - p - R b_i|| = rest_i - d_i + e_i``, the elongation e_i not measured
  but integrated from the tension and the rope command through the rope law ``f = k e + c dL/dt`` (or on the
  total rate, simulation.damping_rate), a first-order low-pass of the load cells from ``e = f_0 / k`` at rest at
  Pos0, so no pose differentiation; rope samples near slack (where the law is clipped) are left out;
- force balance (Newton-Euler about the centre of mass), per point: ``sum_i f_i (u_i, r_i x u_i) + (m g, 0) =
  (m a, I w' + w x I w)`` with the accelerations from a Savitzky-Golay fit to the poses and the ropes' wrench
  averaged by the kernel that fit implies (so that both sides see the same window).

Only the valid points of each drive (before its first violation) enter. Standard deviations: the Newey-West
sandwich over the residuals of each drive (identification.covariance), or ``s^2 (J^T J)^-1``.

The rope law and its damping c are chosen, where they are not known, by fitting under each candidate and keeping
the lowest fit cost (:func:`identify_rope_model`): a wrong one integrates the wrong elongations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter, savgol_coeffs, savgol_filter

from cdpr_ti.apps.drive_quality import Drives
from cdpr_ti.apps.measurement import rope_length_sigma
from cdpr_ti.config import Config
from cdpr_ti.sim.geometry import euler_to_matrix

UNOBSERVABLE = 1e-9  # singular values below this fraction of the largest leave their direction undetermined
SLACK_LENGTH_STD = 1.0  # m: the rope-length std given to rope samples near slack, which leaves them out of the fit
SLACK_WRENCH_STD = 1.0e4  # N, N m: likewise for force balances left out (a rope near slack in the window)


@dataclass
class Segment:
    """One drive of one robot, cut to its valid prefix (M points): poses (M, 6), tensions (M, n) N, rope commands
    (M, n) m, accelerations (M, 6) (linear m/s^2 of the platform origin, angular rad/s^2 in the world frame), used
    (M,) bool (points in the fit); angular_velocity (M, 3) rad/s, world frame (None: at rest)."""

    poses: np.ndarray
    tensions: np.ndarray
    rope_commands: np.ndarray
    accelerations: np.ndarray
    used: np.ndarray
    angular_velocity: np.ndarray | None = None


@dataclass
class Identified:
    """The identified robot: anchors (n, 3) m, rest (n,) m unstretched rope lengths at d = 0, stiffness N/m, each with
    its std (inf: not determined by the data); residual statistics; singular values of the whitened Jacobian;
    warnings in words. ``true_anchors`` (n, 3) when the data carry them (simulation), else None."""

    anchors: np.ndarray
    rest: np.ndarray
    stiffness: float
    anchor_std: np.ndarray
    rest_std: np.ndarray
    stiffness_std: float
    points: int
    kinematic_rms: float  # m, raw residual
    force_rms: float  # N, raw residual (nan without the force balance)
    residual_sigma: float  # rms of the whitened residuals (1 when the noise model is right)
    fit_cost: float  # mean robust loss per residual that enters the fit (whitened: about 1 where the model fits)
    singular_values: np.ndarray
    rope_rms: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n,) kinematic residual rms per rope, m
    warnings: list[str] = field(default_factory=list)
    true_anchors: np.ndarray | None = None
    success: bool = True

    @property
    def anchor_error(self) -> np.ndarray | None:
        """(n,) distance of each identified anchor to the true one, m (None without truth)."""
        return None if self.true_anchors is None else np.linalg.norm(self.anchors - self.true_anchors, axis=1)

    @property
    def condition(self) -> float:
        s = self.singular_values
        return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


# -- data -----------------------------------------------------------------------------------------


def robot_drives(sets: list[tuple[dict, Drives]], robot: int) -> tuple[list[Drives], np.ndarray | None, list[str]]:
    """The drives of robot ``robot`` (index into every driver's robots) that drove the same robot as the first one
    (same true anchors, or NaN anchors from a rig): one (1, T+1, ...) Drives each; the true anchors (n, 3) or None;
    notes about skipped drivers."""
    ref = sets[0][1].anchors[robot]
    out, notes = [], []
    for meta, d in sets:
        if robot >= len(d.anchors):
            notes.append(f"{meta.get('group', '?')}: {meta.get('label', '?')} has only {len(d.anchors)} robots")
            continue
        a = d.anchors[robot]
        same = (np.isnan(a).all() and np.isnan(ref).all()) or np.allclose(a, ref)
        if not same:
            notes.append(f"{meta.get('group', '?')}: {meta.get('label', '?')} drove other robots (e.g. rotated); skipped")
            continue
        out.append(d.robot(robot))
    truth = None if np.isnan(ref).any() else np.asarray(ref, dtype=float)
    return out, truth, notes


def _segments(cfg: Config, drives: list[Drives]) -> list[Segment]:
    ident, Ts = cfg.identification, cfg.environment.control_period
    window = ident.smoothing | 1
    segs = []
    for d in drives:
        m = int(d.valid_steps[0]) + 1  # start and valid points
        poses = np.asarray(d.poses[0, :m], dtype=float)
        acc, omega = np.zeros_like(poses), np.zeros((m, 3))
        if m >= window:
            acc = savgol_filter(poses, window, 2, deriv=2, delta=Ts, axis=0, mode="interp")
            rate = savgol_filter(poses[:, 3:], window, 2, deriv=1, delta=Ts, axis=0, mode="interp")
            omega, acc[:, 3:] = angular_motion(poses[:, 3:], rate, acc[:, 3:])
        segs.append(Segment(poses, np.asarray(d.tensions[0, :m], float), np.asarray(d.rope_commands[0, :m], float),
                            acc, np.ones(m, dtype=bool), omega))
    total = sum(len(s.poses) for s in segs)
    if total > ident.max_points:  # thin evenly, keeping every segment's integration intact
        keep = ident.max_points / total
        for s in segs:
            idx = np.unique(np.round(np.linspace(0, len(s.poses) - 1, max(2, int(len(s.poses) * keep)))).astype(int))
            s.used[:] = False
            s.used[idx] = True
    return segs


def acceleration_kernel(window: int, Ts: float) -> np.ndarray:
    """(window,) weights w with ``m a_SG = sum_j w_j F(t + j Ts)`` for the Savitzky-Golay second derivative a_SG
    (quadratic, centred) of positions driven by ``m d2x/dt2 = F``, F linear between samples: the second-derivative
    filter ``sum_j c_j x_j`` equals ``int K(s) F(s) ds / m`` with ``K(s) = sum_j c_j (t_j - s)_+``, a hat-like
    kernel of unit integral, piecewise linear like F, so the integral is exact in the samples. The force balance
    compares the accelerations with the wrenches averaged by it instead of the wrench at the point (the ropes'
    tensions vibrate faster than any filter of the poses can follow)."""
    c = savgol_coeffs(window, 2, deriv=2, delta=Ts, use="dot")
    t = (np.arange(window) - window // 2) * Ts
    K = np.maximum(t[None, :] - t[:, None], 0.0) @ c  # K at each sample time (0 at the window's ends)
    return Ts / 6.0 * (4.0 * K + np.r_[0.0, K[:-1]] + np.r_[K[1:], 0.0])  # int K F, both linear between samples


def angular_motion(euler: np.ndarray, rate: np.ndarray, accel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angular velocity and acceleration (M, 3) each, rad/s and rad/s^2, world frame, from Z-Y-X Euler angles,
    their rates and second derivatives (M, 3): ``[omega]_x = dR/dt R^T`` and its time derivative, by central
    differences of the rotation matrix."""
    h = 1e-6

    def omega(angles, rates):
        dR = sum((euler_to_matrix(angles + h * e) - euler_to_matrix(angles - h * e)) / (2 * h) * rates[:, j, None, None]
                 for j, e in enumerate(np.eye(3)))
        w = dR @ np.swapaxes(euler_to_matrix(angles), -1, -2)
        return 0.5 * np.stack([w[:, 2, 1] - w[:, 1, 2], w[:, 0, 2] - w[:, 2, 0], w[:, 1, 0] - w[:, 0, 1]], axis=1)

    w = omega(euler, rate)  # linear in the rates: the acceleration is omega's change along the motion plus omega(accel)
    w_dot = (omega(euler + h * rate, rate) - omega(euler - h * rate, rate)) / (2 * h) + omega(euler, accel)
    return w, w_dot


def elongation(cfg: Config, seg: Segment, stiffness: float) -> np.ndarray:
    """(M, n) rope elongation e, m, integrated from the tensions and rope commands of one drive.

    The simulator's rope law ``f = k e + c (dL/dt + tr dd/dt)`` (tr 1 for simulation.damping_rate 'elongation', 0
    for 'geometric') with ``e = L - rest + d`` is the first-order system ``c de/dt + k e = g + k d + c dd/dt`` in
    ``g = f - k d - tr c dd/dt = k (L - rest) + c dL/dt``, which follows the platform's motion (continuous at the
    samples) while the rope command d moves piecewise linearly (length_profile 'ramp'; 'hold': d, and with it e,
    jumps to its new value at the step's start). Solved exactly for that d and g linear between its samples, from
    rest at the first point (e_0 = f_0 / k). Without damping e = f / k.
    """
    c, Ts = cfg.mechanism.rope_damping, cfg.environment.control_period
    f, d = seg.tensions, seg.rope_commands
    if c <= 0:
        return f / stiffness
    k, M = stiffness, len(f)
    a = k / c
    phi = np.exp(-a * Ts)
    g0 = (1.0 - phi) / a  # response to a unit constant input over one step
    g1 = g0 - (1.0 - phi) / (a * a * Ts) + phi / a  # to a unit ramp's end value
    ramp = cfg.simulation.length_profile == "ramp"
    rate = np.diff(d, axis=0) / Ts if ramp else np.zeros((M - 1, d.shape[1]))
    tr = 1.0 if cfg.simulation.damping_rate == "elongation" else 0.0
    g = f - k * d - tr * c * np.vstack([np.zeros((1, d.shape[1])), rate])  # at rest before the first point
    if ramp:
        forcing = (k / c) * ((g0 - g1) * d[:-1] + g1 * d[1:]) + g0 * rate
    else:  # the rope command's jump moves e at once, by as much
        forcing = (k / c) * g0 * d[1:] + phi * np.diff(d, axis=0)
    forcing += (1.0 / c) * ((g0 - g1) * g[:-1] + g1 * g[1:])
    return lfilter([1.0], [1.0, -phi], np.vstack([f[:1] / k, forcing]), axis=0, zi=np.zeros((1, f.shape[1])))[0]


def _within(flags: np.ndarray, after: int, before: int) -> np.ndarray:
    """``flags`` (M, ...) bool spread along axis 0: True where a flag lies at most ``before`` points later or
    fewer than ``after`` points earlier."""
    count = np.cumsum(np.concatenate([flags, np.zeros((before,) + flags.shape[1:], bool)]), axis=0)
    count[after + before:] -= count[: -(after + before)].copy()
    return count[before:] > 0


# -- model ----------------------------------------------------------------------------------------


class _Problem:
    """Residuals and Jacobian of the whitened least-squares problem for one robot."""

    def __init__(self, cfg: Config, segs: list[Segment]):
        self.cfg, self.segs = cfg, segs
        mech, ident = cfg.mechanism, cfg.identification
        self.n = mech.num_cables
        self.b = np.asarray(mech.attachments, dtype=float)
        self.com = np.asarray(mech.center_of_mass, dtype=float)
        self.fit_k = ident.stiffness
        self.k0 = mech.rope_stiffness
        self.poses = np.concatenate([s.poses[s.used] for s in segs])
        self.ropes = np.concatenate([s.rope_commands[s.used] for s in segs])
        self.all_poses = np.concatenate([s.poses for s in segs])
        self.all_tension = np.concatenate([s.tensions for s in segs])
        self._balance_windows(cfg, segs)
        self.balance = np.einsum("tw,twn->tn", self.window_weight, self.all_tension[self.window_index])  # (N, n)
        self.acc = np.concatenate([s.accelerations[s.used] for s in segs])
        self.omega = np.concatenate([(np.zeros((len(s.poses), 3)) if s.angular_velocity is None else s.angular_velocity)
                                     [s.used] for s in segs])
        self.segment = np.concatenate([np.full(int(s.used.sum()), j) for j, s in enumerate(segs)])  # (N,) drive of points
        self.rot = euler_to_matrix(self.poses[:, 3:])
        self.points = self.poses[:, None, :3] + np.einsum("tij,nj->tni", self.rot, self.b)  # (N, n, 3)
        self.use_force = ident.force_balance
        self.inertia = np.asarray(mech.inertia, dtype=float)
        noise = ident.noise
        self.sig_pose = np.r_[np.full(3, noise.pose_mm * 1e-3), np.full(3, np.radians(noise.angle_deg))]
        self.sig_len2 = rope_length_sigma(noise, ident.model_floor) ** 2 + (noise.tension / self.k0) ** 2
        self.sig_f = noise.tension
        win = ident.smoothing | 1
        gain = np.sqrt((savgol_coeffs(win, 2, deriv=2, delta=cfg.environment.control_period) ** 2).sum())
        self.sig_acc = self.sig_pose * gain
        self.force_floor = ident.force_floor
        self.prior_mean = np.asarray(mech.anchors, dtype=float).ravel()
        self.prior_std = ident.prior_std
        self.robust = 1.0  # per data row: sqrt of the robust loss's IRLS weight (see set_robust)

    def _balance_windows(self, cfg: Config, segs: list[Segment]) -> None:
        """For each point of the fit, the points (N, window) into all points and weights (N, window) that average
        the wrench over its Savitzky-Golay window (:func:`acceleration_kernel`); balance_row (N,): the points with
        a window of their own (at a drive's ends the fit shares its neighbour's; drives shorter than the window:
        quasi-static, the point alone)."""
        window = cfg.identification.smoothing | 1
        half, kernel = window // 2, acceleration_kernel(window, cfg.environment.control_period)
        index, weight, inner, offset = [], [], [], 0
        for seg in segs:
            M, t = len(seg.poses), np.nonzero(seg.used)[0]
            if M >= window:
                index.append(offset + np.clip(t, half, M - 1 - half)[:, None] + np.arange(-half, half + 1))
                weight.append(np.broadcast_to(kernel, (len(t), window)))
                inner.append((t >= half) & (t <= M - 1 - half))
            else:
                index.append(offset + np.repeat(t[:, None], window, 1))
                weight.append(np.broadcast_to(np.eye(window)[0], (len(t), window)))
                inner.append(np.ones(len(t), dtype=bool))
            offset += M
        self.window_index, self.window_weight = np.concatenate(index), np.concatenate(weight)
        self.balance_row = np.concatenate(inner)

    @property
    def size(self) -> int:
        return 4 * self.n + self.fit_k

    def unpack(self, x: np.ndarray):
        anchors = x[: 3 * self.n].reshape(self.n, 3)
        rest = x[3 * self.n: 4 * self.n]
        k = self.k0 * x[4 * self.n] if self.fit_k else self.k0
        return anchors, rest, k

    def _elong(self, k: float) -> np.ndarray:
        return np.concatenate([elongation(self.cfg, s, k)[s.used] for s in self.segs])

    def _near_slack(self, k: float) -> tuple[np.ndarray, np.ndarray]:
        """Where the rope law does not hold: (N, n) rope samples from where a rope's integrated elongation falls
        below identification.min_elongation (near slack the law is clipped, f = max(k e + c dL/dt, 0), and ropes
        chatter between slack and taut within a step) for five time constants c / k after it (the low-pass memory
        of the elongation); (N,) points whose Savitzky-Golay window holds such a sample (their averaged tensions
        alias the chatter)."""
        mech, Ts = self.cfg.mechanism, self.cfg.environment.control_period
        memory = int(np.ceil(5 * mech.rope_damping / k / Ts)) + 1
        half = (self.cfg.identification.smoothing | 1) // 2
        ropes, points = [], []
        for seg in self.segs:
            low = elongation(self.cfg, seg, k) < self.cfg.identification.min_elongation
            ropes.append(_within(low, memory, 0)[seg.used])
            points.append(_within(low.any(axis=1), half + 1, half)[seg.used])
        return np.concatenate(ropes), np.concatenate(points)

    def _geometry(self, anchors):
        seg = anchors[None] - self.points  # (N, n, 3) from platform point to anchor
        length = np.linalg.norm(seg, axis=-1)
        return seg / length[..., None], length

    def set_weights(self, x: np.ndarray) -> None:
        """Whitening (Cholesky factors of the residual covariances per point) at parameters ``x``."""
        anchors, _, _ = self.unpack(x)
        u, _ = self._geometry(anchors)
        # dL_i / dpose: position -u_i; Euler angles by central differences of R b_i.
        jp = np.zeros(u.shape[:2] + (6,))
        jp[..., :3] = -u
        h = 1e-6
        for j in range(3):
            dp = np.zeros(3)
            dp[j] = h
            plus = np.einsum("tij,nj->tni", euler_to_matrix(self.poses[:, 3:] + dp), self.b)
            minus = np.einsum("tij,nj->tni", euler_to_matrix(self.poses[:, 3:] - dp), self.b)
            jp[..., 3 + j] = -(u * (plus - minus) / (2 * h)).sum(-1)
        cov = np.einsum("tik,k,tjk->tij", jp, self.sig_pose**2, jp) + self.sig_len2 * np.eye(self.n)
        slack_ropes, slack_points = self._near_slack(self.unpack(x)[2])
        cov += np.einsum("tn,nm->tnm", np.where(slack_ropes, SLACK_LENGTH_STD**2, 0.0), np.eye(self.n))
        self.chol_kin = np.linalg.cholesky(cov)
        self.fit_rows = ~slack_ropes.ravel()  # data rows that enter the fit (the rest: near slack, left out)
        if self.use_force:
            W = self._structure(u)
            # One sample's tension noise, not the average's: neighbouring windows overlap, and what a fit over
            # many of them sees is the noise's long-run variance, (sum of the kernel)^2 = 1 sample's.
            cov_f = np.einsum("tik,tjk->tij", W, W) * self.sig_f**2
            # The pose noise moves the rope directions and lever arms: d(W f)/dpose by central differences.
            jw = np.zeros((len(self.poses), 6, 6))
            for j in range(6):
                dp = np.zeros(6)
                dp[j] = 1e-6
                jw[:, :, j] = (self._rope_wrench(anchors, self.poses + dp, self.balance)
                               - self._rope_wrench(anchors, self.poses - dp, self.balance)) / 2e-6
            cov_f += np.einsum("tik,k,tjk->tij", jw, self.sig_pose**2, jw)
            lin = (self.cfg.mechanism.mass * self.sig_acc[:3]) ** 2
            ang = (np.abs(self.inertia).max(axis=1) * self.sig_acc[3:]) ** 2
            cov_f += np.diag(np.r_[lin, ang] + self.force_floor**2)
            left_out = slack_points | ~self.balance_row
            cov_f += np.einsum("t,ij->tij", np.where(left_out, SLACK_WRENCH_STD**2, 0.0), np.eye(6))
            self.chol_force = np.linalg.cholesky(cov_f)
            self.fit_rows = np.r_[self.fit_rows, np.repeat(~left_out, 6)]

    def _rope_geometry(self, anchors, poses):
        """At ``poses`` (M, 6): rope directions u (M, n, 3), lengths (M, n) and arms from the centre of mass to the
        attachments (M, n, 3)."""
        rot = euler_to_matrix(poses[:, 3:])
        seg = anchors[None] - poses[:, None, :3] - np.einsum("tij,nj->tni", rot, self.b)
        length = np.linalg.norm(seg, axis=-1)
        return seg / length[..., None], length, np.einsum("tij,nj->tni", rot, self.b - self.com)

    def _rope_wrench(self, anchors, poses, tensions):
        """(M, 6) wrench of ``tensions`` (M, n) about the centre of mass at ``poses`` (M, 6), N and N m."""
        u, _, arm = self._rope_geometry(anchors, poses)
        return np.concatenate([np.einsum("tn,tni->ti", tensions, u),
                               np.einsum("tn,tni->ti", tensions, np.cross(arm, u))], 1)

    def _averaged(self, per_point: np.ndarray) -> np.ndarray:
        """(N, ...) the window average of a quantity given at all points (N_all, ...)."""
        return np.einsum("tw,tw...->t...", self.window_weight, per_point[self.window_index])

    def _structure(self, u):
        r = self.points - self.poses[:, None, :3] - np.einsum("tij,j->ti", self.rot, self.com)[:, None]  # about the COM
        return np.concatenate([u, np.cross(r, u)], axis=-1).transpose(0, 2, 1)  # (N, 6, n)

    def raw(self, x: np.ndarray):
        """Raw residuals: kinematic (N, n) m and force (N, 6) N (None without the force balance)."""
        anchors, rest, k = self.unpack(x)
        _, length = self._geometry(anchors)
        kin = length - rest[None] + self.ropes - self._elong(k)
        if not self.use_force:
            return kin, None
        mech = self.cfg.mechanism
        wrench = self._averaged(self._rope_wrench(anchors, self.all_poses, self.all_tension))
        wrench[:, :3] += mech.mass * (np.asarray(mech.gravity) - self.acc[:, :3])
        inertia = np.einsum("tij,jk,tlk->til", self.rot, self.inertia, self.rot)  # world frame, about the COM
        arm = np.einsum("tij,j->ti", self.rot, self.com)
        com_acc = self.acc[:, :3] + np.cross(self.acc[:, 3:], arm) + np.cross(self.omega, np.cross(self.omega, arm))
        wrench[:, :3] -= mech.mass * (com_acc - self.acc[:, :3])
        momentum = np.einsum("tij,tj->ti", inertia, self.omega)
        wrench[:, 3:] -= np.einsum("tij,tj->ti", inertia, self.acc[:, 3:]) + np.cross(self.omega, momentum)
        return kin, wrench

    def whitened(self, x: np.ndarray) -> np.ndarray:
        """Whitened data residuals, kinematic then force balance (unit variance where the noise model holds)."""
        kin, force = self.raw(x)
        parts = [np.linalg.solve(self.chol_kin, kin[..., None])[..., 0].ravel()]
        if force is not None:
            parts.append(np.linalg.solve(self.chol_force, force[..., None])[..., 0].ravel())
        return np.concatenate(parts)

    def set_robust(self, x: np.ndarray, loss: str, scale: float) -> None:
        """Down-weight outlying data rows by the IRLS weight of ``loss`` at the whitened residuals of ``x``."""
        self.robust = np.sqrt(_robust_loss((self.whitened(x) / scale) ** 2, loss)[1])

    def cost(self, x: np.ndarray, loss: str, scale: float) -> float:
        """Mean robust loss (scipy's rho of ``loss``, times scale^2) of the whitened residuals of ``x`` over the data
        rows that enter the fit: comparable between fits of the same drives under different rope models."""
        return float(scale**2 * _robust_loss((self.whitened(x)[self.fit_rows] / scale) ** 2, loss)[0].mean())

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """Robustly weighted whitened data residuals, then the prior on the anchors."""
        prior = (x[: 3 * self.n] - self.prior_mean) / self.prior_std
        return np.concatenate([self.robust * self.whitened(x), prior])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        prior = np.zeros((3 * self.n, self.size))
        prior[:, : 3 * self.n] = np.eye(3 * self.n) / self.prior_std
        data = self.data_jacobian(x)
        return np.concatenate([data * np.reshape(self.robust, (-1, 1)) if np.ndim(self.robust) else data, prior])

    def data_jacobian(self, x: np.ndarray) -> np.ndarray:
        """Jacobian of :meth:`whitened` (without the robust weights), analytic except the stiffness column."""
        anchors, _, _ = self.unpack(x)
        n, N = self.n, len(self.poses)
        u, length = self._geometry(anchors)
        jk = np.zeros((N, n, self.size))
        for i in range(n):
            jk[:, i, 3 * i: 3 * i + 3] = u[:, i]
            jk[:, i, 3 * n + i] = -1.0
        if self.fit_k:
            h = 1e-6
            jk[:, :, 4 * n] = -(self._elong(self.k0 * (x[4 * n] + h)) - self._elong(self.k0 * (x[4 * n] - h))) / (2 * h)
        blocks = [np.linalg.solve(self.chol_kin, jk).reshape(N * n, self.size)]
        if self.use_force:
            u, length, r = self._rope_geometry(anchors, self.all_poses)  # at all points: windows reach past the fit's
            proj = (np.eye(3)[None, None] - u[..., :, None] * u[..., None, :]) / length[..., None, None]  # du/dA
            du = self.all_tension[..., None, None] * proj  # (N_all, n, 3, 3)
            jf = np.zeros((len(self.all_poses), 6, self.size))
            for i in range(n):
                jf[:, :3, 3 * i: 3 * i + 3] = du[:, i]
                jf[:, 3:, 3 * i: 3 * i + 3] = np.cross(r[:, i, :, None], du[:, i], axis=1)
            jf = self._averaged(jf)
            blocks.append(np.linalg.solve(self.chol_force, jf).reshape(N * 6, self.size))
        return np.concatenate(blocks)


def _robust_loss(z: np.ndarray, loss: str) -> tuple[np.ndarray, np.ndarray]:
    """scipy.optimize.least_squares' robust ``loss`` at ``z`` = (residual / scale)^2: rho(z) and its derivative,
    the IRLS weight."""
    root = np.sqrt(1.0 + z)
    big = np.sqrt(np.maximum(z, 1.0))
    return {"linear": (z, np.ones_like(z)),
            "soft_l1": (2.0 * (root - 1.0), 1.0 / root),
            "huber": (np.where(z <= 1.0, z, 2.0 * big - 1.0), np.where(z <= 1.0, 1.0, 1.0 / big)),
            "cauchy": (np.log1p(z), 1.0 / (1.0 + z))}[loss]


# -- fit ------------------------------------------------------------------------------------------


def identify_robot(cfg: Config, drives: list[Drives], true_anchors: np.ndarray | None = None,
                   initial_anchors: np.ndarray | None = None) -> Identified:
    """Identify one robot from its drives (each a Drives of one robot). Starts from ``initial_anchors`` (n, 3)
    (default: the nominal mechanism.anchors); rest from the first point of the first drive."""
    ident, mech = cfg.identification, cfg.mechanism
    segs = _segments(cfg, drives)
    prob = _Problem(cfg, segs)
    a0 = np.asarray(mech.anchors if initial_anchors is None else initial_anchors, dtype=float)
    first = segs[0]
    length0 = np.linalg.norm(a0 - first.poses[0, :3] - prob.b @ euler_to_matrix(first.poses[0, 3:]).T, axis=1)
    rest0 = length0 + first.rope_commands[0] - first.tensions[0] / mech.rope_stiffness
    x = np.r_[a0.ravel(), rest0, [1.0] * ident.stiffness]
    result = None
    for step in range(3):  # whitening and robust weights (IRLS) from the last solution; the prior stays quadratic
        prob.set_weights(x)
        if step:
            prob.set_robust(x, ident.loss, ident.loss_scale)
        result = least_squares(prob.residuals, x, jac=prob.jacobian, x_scale="jac", method="trf", max_nfev=200)
        x = result.x
    return _report(cfg, prob, x, result.success, true_anchors)


# -- rope model -----------------------------------------------------------------------------------

LAWS_APART = 0.05  # relative difference of the laws' lowest fit costs below which the drives do not tell them apart


@dataclass
class RopeModelFit:
    """One rope model tried on a robot's drives: the law (simulation.damping_rate), the damping c, N s/m, the fit;
    refined: c interpolated between the candidates of identification.rope_model.damping."""

    law: str
    damping: float
    result: Identified
    refined: bool = False


@dataclass
class RopeModelSearch:
    """Every rope model tried on one robot (candidates in order, then the refined damping), the best of them
    (lowest fit cost), ``cfg`` with its law and damping, and warnings in words."""

    fits: list[RopeModelFit]
    best: RopeModelFit
    cfg: Config
    warnings: list[str]


def with_rope_model(cfg: Config, law: str, damping: float) -> Config:
    """``cfg`` with simulation.damping_rate ``law`` and mechanism.rope_damping ``damping`` (N s/m)."""
    from cdpr_ti.config import make_config

    return make_config(cfg, overrides={"simulation.damping_rate": law, "mechanism.rope_damping": float(damping)})


def identify_rope_model(cfg: Config, drives: list[Drives], true_anchors: np.ndarray | None = None,
                        on_fit=None) -> RopeModelSearch:
    """Identify one robot under every law and damping of identification.rope_model and keep the lowest fit cost
    (the estimator's own objective per residual, so a wrong rope law or damping, which integrates the wrong
    elongations, shows as misfit); the best law's damping is then refined at the vertex of a parabola in log c
    through its lowest candidate and their two neighbours. ``on_fit(done, total)`` after each fit."""
    search = cfg.identification.rope_model
    grid = search.damping
    total = len(search.laws) * len(grid) + 1
    fits: list[RopeModelFit] = []

    def fit(law, c, refined=False):
        fits.append(RopeModelFit(law, float(c), identify_robot(with_rope_model(cfg, law, c), drives, true_anchors),
                                 refined))
        if on_fit:
            on_fit(len(fits), total)
        return fits[-1]

    for law in search.laws:
        for c in grid:
            fit(law, c)
    best = min(fits, key=lambda f: f.result.fit_cost)
    row = [f for f in fits if f.law == best.law]
    i = row.index(best)
    warnings = []
    if 0 < i < len(row) - 1:
        x = np.log(grid[i - 1: i + 2])
        y = np.array([f.result.fit_cost for f in row[i - 1: i + 2]])
        refined = fit(best.law, np.exp(_parabola_vertex(x, y)), refined=True)
        best = min(best, refined, key=lambda f: f.result.fit_cost)
    else:
        if on_fit:
            on_fit(total, total)
        if len(grid) > 1:
            warnings.append(f"the lowest fit cost lies at the {'smallest' if i == 0 else 'largest'} damping tried "
                            f"({best.damping:g} N s/m): widen identification.rope_model.damping")
    lowest = {law: min(f.result.fit_cost for f in fits if f.law == law) for law in search.laws}
    if len(lowest) == 2 and abs(lowest["geometric"] - lowest["elongation"]) < LAWS_APART * min(lowest.values()):
        warnings.append(f"the drives hardly tell the rope laws apart (lowest fit costs: geometric "
                        f"{lowest['geometric']:.3f}, elongation {lowest['elongation']:.3f}): drives whose rope speeds "
                        "change faster separate them")
    return RopeModelSearch(fits, best, with_rope_model(cfg, best.law, best.damping), warnings)


def _parabola_vertex(x: np.ndarray, y: np.ndarray) -> float:
    """Abscissa of the vertex of the parabola through three points (x ascending, y[1] the lowest), within x[0]..x[2]."""
    (x0, x1, x2), (y0, y1, y2) = x, y
    den = (x1 - x0) * (y1 - y2) - (x1 - x2) * (y1 - y0)
    if den == 0.0:
        return float(x1)
    num = (x1 - x0) ** 2 * (y1 - y2) - (x1 - x2) ** 2 * (y1 - y0)
    return float(np.clip(x1 - 0.5 * num / den, x0, x2))


def _report(cfg: Config, prob: _Problem, x: np.ndarray, success: bool, true_anchors) -> Identified:
    ident, n = cfg.identification, prob.n
    J = prob.jacobian(x)
    res = prob.residuals(x)
    data = len(res) - 3 * n  # the prior's rows come last
    s2 = float(res[:data] @ res[:data] / max(data - prob.size, 1))
    _, sv, vt = np.linalg.svd(prob.data_jacobian(x), full_matrices=False)
    good = sv > UNOBSERVABLE * sv[0]
    if ident.covariance == "sandwich":
        var = np.diag(_sandwich(prob, J, res, data, _lags(cfg)))
    else:  # the data scaled by the residual variance, plus the prior on the anchors
        Jd = J.copy()
        Jd[:data] *= 1.0 / np.sqrt(max(s2, 1e-12))
        _, sp, vp = np.linalg.svd(Jd, full_matrices=False)
        var = vp.T**2 @ (1.0 / np.maximum(sp, 1e-300) ** 2)
    var = var.copy()
    var[3 * n:] = np.where((np.abs(vt[~good][:, 3 * n:]) > 1e-6).any(axis=0), np.inf, var[3 * n:])  # offsets: no prior
    std = np.sqrt(var)
    anchors, rest, k = prob.unpack(x)
    kin, force = prob.raw(x)
    warnings = []
    if not good.all():
        warnings.append(f"{int((~good).sum())} parameter direction(s) are not determined by the data (singular "
                        f"Jacobian: the drives do not move the platform enough); only the prior (identification.prior_std) "
                        f"holds those anchors")
    a_std = std[: 3 * n].reshape(n, 3)
    for i in range(n):
        for j, axis in enumerate("xyz"):
            if np.isfinite(a_std[i, j]) and a_std[i, j] > ident.warn_std:
                warnings.append(f"anchor {i + 1} {axis}: poorly observed (std {a_std[i, j] * 1e3:.1f} mm > "
                                f"identification.warn_std = {ident.warn_std * 1e3:g} mm)")
    if s2 > 9.0:
        warnings.append(f"residuals are {np.sqrt(s2):.1f} x the noise model: the noise model "
                        "(identification.noise) or the robot model does not fit the data")
    if not success:
        warnings.append("the least-squares solver did not converge")
    return Identified(
        anchors=anchors, rest=rest, stiffness=float(k), anchor_std=a_std, rest_std=std[3 * n: 4 * n],
        stiffness_std=float(std[4 * n] * prob.k0) if prob.fit_k else 0.0, points=len(prob.poses),
        kinematic_rms=float(np.sqrt((kin**2).mean())), force_rms=float(np.sqrt((force**2).mean())) if force is not None else float("nan"),
        residual_sigma=float(np.sqrt(s2)), fit_cost=prob.cost(x, ident.loss, ident.loss_scale), singular_values=sv, rope_rms=np.sqrt((kin**2).mean(axis=0)), warnings=warnings,
        true_anchors=None if true_anchors is None else np.asarray(true_anchors, dtype=float), success=bool(success),
    )

def _lags(cfg: Config) -> int:
    """Newey-West bandwidth, points: identification.hac_lags, or (0) the longer of the Savitzky-Golay window and
    three time constants c / k of the rope law (how far the residuals of one drive stay correlated)."""
    ident, mech = cfg.identification, cfg.mechanism
    if ident.hac_lags:
        return ident.hac_lags
    tau = mech.rope_damping / mech.rope_stiffness / cfg.environment.control_period
    return int(max(ident.smoothing | 1, np.ceil(3 * tau)))


def _sandwich(prob: _Problem, J: np.ndarray, res: np.ndarray, data: int, lags: int) -> np.ndarray:
    """(P, P) heteroscedasticity- and autocorrelation-consistent covariance of the parameters,
    ``H^-1 (S + J_prior^T J_prior) H^-1`` with ``H = J^T J`` (data and prior rows of the weighted whitened problem)
    and S the Newey-West (Bartlett, ``lags`` points) long-run covariance of the per-point scores ``J_t^T r_t``
    within each drive, times N / (N - P) for the P parameters fitted to the N points: it takes the residuals as they are (model error, the low-pass of the tension noise in the
    elongation, the Savitzky-Golay window shared by neighbouring accelerations) instead of independent and as
    modelled."""
    N, n = len(prob.poses), prob.n
    rows = J[:data] * res[:data, None]
    score = rows[: N * n].reshape(N, n, -1).sum(axis=1)
    if data > N * n:
        score += rows[N * n:].reshape(N, 6, -1).sum(axis=1)
    S = score.T @ score
    for lag in range(1, min(lags, N - 1) + 1):
        same = prob.segment[lag:] == prob.segment[:-lag]
        cross = score[lag:][same].T @ score[:-lag][same]
        S += (1.0 - lag / (lags + 1.0)) * (cross + cross.T)
    S *= N / max(N - J.shape[1], 1)
    prior = J[data:]
    H_inv = np.linalg.pinv(J.T @ J)
    return H_inv @ (S + prior.T @ prior) @ H_inv



def identify_all(cfg: Config, sets: list[tuple[dict, Drives]], robots: list[int] | None = None,
                 on_progress=None) -> list[tuple[int, Identified, list[str]]]:
    """Identify every robot index in ``robots`` (default: all of the first driver's) from ``sets``: (index,
    result, notes) per robot."""
    count = len(sets[0][1].anchors)
    out = []
    for j, r in enumerate(range(count) if robots is None else robots):
        drives, truth, notes = robot_drives(sets, r)
        out.append((r, identify_robot(cfg, drives, truth), notes))
        if on_progress:
            on_progress(j + 1)
    return out


# -- output ---------------------------------------------------------------------------------------


def mechanism_toml(cfg: Config, result: Identified, source: str = "", rope_law: bool = False) -> str:
    """The [mechanism] section of ``cfg`` with the identified anchors (and stiffness), as TOML that
    ``load_config(path=...)`` reads; stds, offsets and residuals as comments. ``rope_law``: the rope law and damping
    were identified too (:func:`identify_rope_model`), so a [simulation] section gives the law."""
    from cdpr_ti.config import to_toml

    mech = cfg.mechanism.model_copy(update={"anchors": result.anchors.tolist(),
                                            "rope_stiffness": result.stiffness})
    body = to_toml(cfg.model_copy(update={"mechanism": mech}))
    section = body.split("\n[", 1)[0] if body.startswith("[mechanism]") else body
    lines = [
        "# Identified by `cdpr-ti identify`" + (f" from {source}" if source else "") + ".",
        (f"# {result.points} points; kinematic residual rms {result.kinematic_rms * 1e3:.3f} mm; "
         f"whitened residual sigma {result.residual_sigma:.2f}; condition {result.condition:.3g}."),
        "# Anchor standard deviations (x, y, z), mm:",
        *[f"#   rope {i + 1}: " + ", ".join(f"{s * 1e3:.3f}" for s in row) for i, row in enumerate(result.anchor_std)],
        "# Unstretched rope lengths at rope command 0 (rest), m: " + ", ".join(f"{v:.5f}" for v in result.rest),
    ]
    if cfg.identification.stiffness:
        lines.append(f"# Rope stiffness std: {result.stiffness_std:.4g} N/m")
    lines += [f"# warning: {w}" for w in result.warnings]
    text = "\n".join(lines) + "\n" + section.rstrip() + "\n"
    if rope_law:
        text += (f"\n# Rope law and damping (mechanism.rope_damping) identified: the lowest fit cost of "
                 f"identification.rope_model.\n[simulation]\ndamping_rate = \"{cfg.simulation.damping_rate}\"\n")
    return text


def error_stats(results: list[Identified]) -> dict[str, float]:
    """Over all anchors of robots with known truth: median / p95 / worst position error, mm, and the coverage of the
    reported stds (fraction of coordinates with |error| < 2 std; 0.954 for a right Gaussian error model)."""
    known = [r for r in results if r.true_anchors is not None]
    if not known:
        return {}
    err = np.concatenate([r.anchor_error for r in known]) * 1e3
    z = np.concatenate([(np.abs(r.anchors - r.true_anchors) / r.anchor_std).ravel() for r in known])
    return {"robots": len(known), "median_mm": float(np.median(err)), "p95_mm": float(np.percentile(err, 95)),
            "worst_mm": float(err.max()), "coverage_2std": float((z < 2).mean())}


# -- the whole loop -------------------------------------------------------------------------------


def drive_robots(cfg: Config, anchors: np.ndarray, agents: list, targets) -> list[tuple[dict, Drives]]:
    """Drive robots with true ``anchors`` (R, n, 3) from Pos0, in drive mode with the compensator: with each
    (label, Agent) of ``agents``, or, without agents, with the planner under the nominal geometry toward each
    position of ``targets`` (a user's first drives). Returns (metadata, Drives) pairs like load_trajectories."""
    from cdpr_ti.apps.drive_quality import drive, drive_config, policy_controller
    from cdpr_ti.apps.evaluate import agent_config
    from cdpr_ti.apps.planner import PlannedController, plan_to_goals

    out = []
    for label, agent in agents:
        acfg = drive_config(agent_config(cfg, agent), True)
        out.append(({"group": "agent", "label": label, "kind": "agent"}, drive(acfg, policy_controller(agent.act), anchors)))
    if not agents:
        dcfg = drive_config(cfg, True)
        nominal = np.asarray(cfg.mechanism.anchors, dtype=float)[None]
        for target in targets:
            plan = plan_to_goals(dcfg, nominal, np.repeat(np.asarray(target, float)[None], len(anchors), 0))
            out.append(({"group": "planner, nominal model", "label": str(tuple(target)), "kind": "nominal"},
                        drive(dcfg, PlannedController(dcfg, plan.commands), anchors)))
    return out


def reconstruct(cfg: Config, anchors: np.ndarray, sets: list[tuple[dict, Drives]], on_progress=None) -> dict:
    """Identify every robot from its (noisy) drives ``sets`` and hand it over to the planner: errors of the identified
    anchors and the hand-over metrics (:func:`cdpr_ti.apps.planner.hand_over`) with the identified, true and
    nominal geometry to the goal grid; then each robot identified again from its agents' drives and the identified
    model's hand-over drives (sensor noise added), and the hand-over with that refined geometry."""
    from cdpr_ti.apps.measurement import add_noise
    from cdpr_ti.apps.planner import goal_grid, hand_over

    def progress(what):
        return (lambda j, n=len(anchors): on_progress(what, j, n)) if on_progress else None

    goals = goal_grid(cfg)
    results = identify_all(cfg, sets, on_progress=progress("identify"))
    identified = np.stack([r.anchors for _, r, _ in results])
    beliefs = {"identified": identified, "true": anchors, "nominal": np.asarray(cfg.mechanism.anchors, float)[None]}
    record: dict = {}
    handover = hand_over(cfg, anchors, beliefs, goals, on_progress=progress("hand over"), record=record)
    noise = cfg.identification.noise
    planned = add_noise(record["identified"][1], noise, seed=noise.seed + len(sets))
    G, refined = len(goals), []
    for r, first, _ in results:
        own, truth, _ = robot_drives(sets, r)
        extra = [planned.robot(i) for i in range(r * G, r * G + G)]
        refined.append(identify_robot(cfg, own + [d for d in extra if int(d.valid_steps[0]) > 0], truth,
                                      initial_anchors=first.anchors))
        if on_progress:
            on_progress("refine", r + 1, len(anchors))
    handover.update(hand_over(cfg, anchors, {"refined": np.stack([r.anchors for r in refined])}, goals))
    return {"identification": error_stats([r for _, r, _ in results]), "refined": error_stats(refined),
            "hand_over": handover, "results": results, "goals": goals}


def planner_baselines(cfg: Config, anchors: np.ndarray, agent_drives: list[tuple[str, np.ndarray, Drives]]):
    """The evaluation's planner baselines: from the agents' drives (label, target (3,), Drives) with the sensor noise
    of identification.noise, identify every robot, then drive the planner toward each agent's target with the
    identified and with the true anchors. Returns (group, label, kind, target, Drives) tuples."""
    from cdpr_ti.apps.drive_quality import drive, drive_config
    from cdpr_ti.apps.measurement import add_noise
    from cdpr_ti.apps.planner import PlannedController, plan_to_goals

    noise = cfg.identification.noise
    sets = [({"label": label}, add_noise(d, noise, seed=noise.seed + k)) for k, (label, _, d) in enumerate(agent_drives)]
    identified = np.stack([r.anchors for _, r, _ in identify_all(cfg, sets)])
    dcfg = drive_config(cfg, True)
    out = []
    for label, target, _ in agent_drives:
        goals = np.repeat(np.asarray(target, dtype=float)[None], len(anchors), 0)
        for kind, believed in (("identified", identified), ("true", anchors)):
            plan = plan_to_goals(dcfg, believed, goals)
            out.append((f"planner, {kind} model", label, kind, np.asarray(target, dtype=float),
                        drive(dcfg, PlannedController(dcfg, plan.commands), anchors)))
    return out
