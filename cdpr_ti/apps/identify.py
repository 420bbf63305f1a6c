"""Least-squares identification of a robot's anchors A_i, rope offsets rest_i (and optionally the stiffness k)
from its drives: the poses, tensions and rope commands of several drives from Pos0.

Two relations enter, each whitened by the measurement noise of :class:`cdpr_ti.config.identification.Noise`:

- kinematic, per rope and point: ``||A_i - p - R b_i|| = rest_i - d_i + e_i``, the elongation e_i not measured
  but integrated from the tension and the rope command through the rope law ``f = k e + c dL/dt`` with
  ``dL/dt = de/dt - dd/dt`` (damping on the geometric rate), i.e. ``c de/dt + k e = f + c dd/dt`` from
  ``e = f_0 / k`` at rest at Pos0 — a first-order low-pass of the load cells, so no pose differentiation;
- force balance, per point: ``sum_i f_i (u_i, r_i x u_i) + (m g, 0) = (m a, I alpha)`` with the accelerations
  from a Savitzky-Golay fit to the poses (quasi-static where the platform is still).

Only the valid points of each drive (before its first violation) enter. Standard deviations come from the
whitened Jacobian at the solution, ``s^2 (J^T J)^-1`` with ``s^2`` the residual variance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_coeffs, savgol_filter

from cdpr_ti.apps.drive_quality import Drives
from cdpr_ti.apps.measurement import rope_length_sigma
from cdpr_ti.config import Config
from cdpr_ti.sim.geometry import euler_to_matrix

UNOBSERVABLE = 1e-9  # singular values below this fraction of the largest leave their direction undetermined


@dataclass
class Segment:
    """One drive of one robot, cut to its valid prefix (M points): poses (M, 6), tensions (M, n) N, rope commands
    (M, n) m, accelerations (M, 6) (linear m/s^2, Euler-angle rad/s^2), used (M,) bool (points in the fit)."""

    poses: np.ndarray
    tensions: np.ndarray
    rope_commands: np.ndarray
    accelerations: np.ndarray
    used: np.ndarray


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
        sl = slice(robot, robot + 1)
        out.append(Drives(d.poses[sl], d.tensions[sl], d.rope_commands[sl], d.valid[sl], d.anchors[sl]))
    truth = None if np.isnan(ref).any() else np.asarray(ref, dtype=float)
    return out, truth, notes


def _segments(cfg: Config, drives: list[Drives]) -> list[Segment]:
    ident, Ts = cfg.identification, cfg.environment.control_period
    window = ident.smoothing | 1
    segs = []
    for d in drives:
        m = int(d.valid_steps[0]) + 1  # start and valid points
        poses = np.asarray(d.poses[0, :m], dtype=float)
        if m >= window:
            acc = savgol_filter(poses, window, 2, deriv=2, delta=Ts, axis=0, mode="interp")
        else:
            acc = np.zeros_like(poses)
        segs.append(Segment(poses, np.asarray(d.tensions[0, :m], float), np.asarray(d.rope_commands[0, :m], float),
                            acc, np.ones(m, dtype=bool)))
    total = sum(len(s.poses) for s in segs)
    if total > ident.max_points:  # thin evenly, keeping every segment's integration intact
        keep = ident.max_points / total
        for s in segs:
            idx = np.unique(np.round(np.linspace(0, len(s.poses) - 1, max(2, int(len(s.poses) * keep)))).astype(int))
            s.used[:] = False
            s.used[idx] = True
    return segs


def elongation(cfg: Config, seg: Segment, stiffness: float) -> np.ndarray:
    """(M, n) rope elongation e, m, integrated from the tensions and rope commands of one drive.

    ``c de/dt + k e = f + c dd/dt`` (simulation.damping_rate 'geometric'; 'elongation': without the dd/dt term),
    tensions linear and rope commands at constant speed within a control step (length_profile 'ramp'), exact for
    that input; from rest at the first point (e_0 = f_0 / k). Without damping e = f / k.
    """
    c, Ts = cfg.mechanism.rope_damping, cfg.environment.control_period
    f, d = seg.tensions, seg.rope_commands
    if c <= 0:
        return f / stiffness
    a = stiffness / c
    phi = np.exp(-a * Ts)
    g = (1.0 - phi) / a  # response to a unit constant input over one step
    g1 = g - (1.0 - phi) / (a * a * Ts) + phi / a  # to a unit ramp's end value
    winch = np.diff(d, axis=0) / Ts if cfg.simulation.damping_rate == "geometric" else np.zeros((len(d) - 1, d.shape[1]))
    u = f / c
    e = np.empty_like(f)
    e[0] = f[0] / stiffness
    for j in range(len(f) - 1):
        e[j + 1] = phi * e[j] + (g - g1) * u[j] + g1 * u[j + 1] + g * winch[j]
    return e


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
        self.tension = np.concatenate([s.tensions[s.used] for s in segs])
        self.acc = np.concatenate([s.accelerations[s.used] for s in segs])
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
        self.chol_kin = np.linalg.cholesky(cov)
        if self.use_force:
            W = self._structure(u)
            cov_f = np.einsum("tik,tk,tjk->tij", W, np.broadcast_to(self.sig_f**2, self.tension.shape), W)
            # The pose noise moves the rope directions and lever arms: d(W f)/dpose by central differences.
            jw = np.zeros((len(self.poses), 6, 6))
            for j in range(6):
                dp = np.zeros(6)
                dp[j] = 1e-6
                jw[:, :, j] = (self._rope_wrench(anchors, self.poses + dp) - self._rope_wrench(anchors, self.poses - dp)) / 2e-6
            cov_f += np.einsum("tik,k,tjk->tij", jw, self.sig_pose**2, jw)
            lin = (self.cfg.mechanism.mass * self.sig_acc[:3]) ** 2
            ang = (np.abs(self.inertia).max(axis=1) * self.sig_acc[3:]) ** 2
            cov_f += np.diag(np.r_[lin, ang] + self.force_floor**2)
            self.chol_force = np.linalg.cholesky(cov_f)

    def _rope_wrench(self, anchors, poses):
        """(N, 6) wrench of the measured tensions about the centre of mass at ``poses`` (N, 6), N and N m."""
        rot = euler_to_matrix(poses[:, 3:])
        arm = np.einsum("tij,nj->tni", rot, self.b - self.com)  # from the COM to each attachment
        seg = anchors[None] - poses[:, None, :3] - np.einsum("tij,nj->tni", rot, self.b)
        u = seg / np.linalg.norm(seg, axis=-1, keepdims=True)
        return np.concatenate([np.einsum("tn,tni->ti", self.tension, u), np.einsum("tn,tni->ti", self.tension, np.cross(arm, u))], 1)

    def _structure(self, u):
        r = self.points - self.poses[:, None, :3] - np.einsum("tij,j->ti", self.rot, self.com)[:, None]  # about the COM
        return np.concatenate([u, np.cross(r, u)], axis=-1).transpose(0, 2, 1)  # (N, 6, n)

    def raw(self, x: np.ndarray):
        """Raw residuals: kinematic (N, n) m and force (N, 6) N (None without the force balance)."""
        anchors, rest, k = self.unpack(x)
        u, length = self._geometry(anchors)
        kin = length - rest[None] + self.ropes - self._elong(k)
        if not self.use_force:
            return kin, None
        mech = self.cfg.mechanism
        wrench = np.einsum("tjn,tn->tj", self._structure(u), self.tension)
        wrench[:, :3] += mech.mass * (np.asarray(mech.gravity) - self.acc[:, :3])
        wrench[:, 3:] -= np.einsum("tij,jk,tk->ti", self.rot, self.inertia, np.einsum("tji,tj->ti", self.rot, self.acc[:, 3:]))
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
        z = (self.whitened(x) / scale) ** 2
        weight = {"linear": np.ones_like(z), "soft_l1": 1.0 / np.sqrt(1.0 + z),
                  "huber": np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0))), "cauchy": 1.0 / (1.0 + z)}[loss]
        self.robust = np.sqrt(weight)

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
            r = self.points - self.poses[:, None, :3] - np.einsum("tij,j->ti", self.rot, self.com)[:, None]
            proj = (np.eye(3)[None, None] - u[..., :, None] * u[..., None, :]) / length[..., None, None]  # du/dA
            du = self.tension[..., None, None] * proj  # (N, n, 3, 3)
            jf = np.zeros((N, 6, self.size))
            for i in range(n):
                jf[:, :3, 3 * i: 3 * i + 3] = du[:, i]
                jf[:, 3:, 3 * i: 3 * i + 3] = np.cross(r[:, i, :, None], du[:, i], axis=1)
            blocks.append(np.linalg.solve(self.chol_force, jf).reshape(N * 6, self.size))
        return np.concatenate(blocks)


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


def _report(cfg: Config, prob: _Problem, x: np.ndarray, success: bool, true_anchors) -> Identified:
    ident, n = cfg.identification, prob.n
    J = prob.jacobian(x)
    res = prob.residuals(x)
    data = len(res) - 3 * n  # the prior's rows come last
    s2 = float(res[:data] @ res[:data] / max(data - prob.size, 1))
    _, sv, vt = np.linalg.svd(prob.data_jacobian(x), full_matrices=False)
    good = sv > UNOBSERVABLE * sv[0]
    # Posterior covariance: data scaled by the residual variance, plus the prior on the anchors.
    Jd = J.copy()
    Jd[:data] *= 1.0 / np.sqrt(max(s2, 1e-12))
    _, sp, vp = np.linalg.svd(Jd, full_matrices=False)
    var = vp.T**2 @ (1.0 / np.maximum(sp, 1e-300) ** 2)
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
        residual_sigma=float(np.sqrt(s2)), singular_values=sv, rope_rms=np.sqrt((kin**2).mean(axis=0)), warnings=warnings,
        true_anchors=None if true_anchors is None else np.asarray(true_anchors, dtype=float), success=bool(success),
    )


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


def mechanism_toml(cfg: Config, result: Identified, source: str = "") -> str:
    """The [mechanism] section of ``cfg`` with the identified anchors (and stiffness), as TOML that
    ``load_config(path=...)`` reads; stds, offsets and residuals as comments."""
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
    return "\n".join(lines) + "\n" + section.rstrip() + "\n"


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
    nominal geometry to the goal grid."""
    from cdpr_ti.apps.planner import goal_grid, hand_over

    results = identify_all(cfg, sets, on_progress=(lambda j: on_progress("identify", j, len(anchors))) if on_progress else None)
    identified = np.stack([r.anchors for _, r, _ in results])
    beliefs = {"identified": identified, "true": anchors, "nominal": np.asarray(cfg.mechanism.anchors, float)[None]}
    handover = hand_over(cfg, anchors, beliefs, goal_grid(cfg),
                         on_progress=(lambda j, n: on_progress("hand over", j, n)) if on_progress else None)
    return {"identification": error_stats([r for _, r, _ in results]), "hand_over": handover,
            "results": results, "goals": goal_grid(cfg)}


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
