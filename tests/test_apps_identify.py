"""`cdpr-ti identify`: least-squares identification against an independent forward model written here from the
geometry (rope length = |A - p - R b|, Hooke's law, static force balance), the simulator's drives, and the CLI."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import linprog
from scipy.signal import savgol_coeffs
from typer.testing import CliRunner

from cdpr_ti.apps.drive_quality import Drives
from cdpr_ti.apps.identify import (
    Segment,
    acceleration_kernel,
    angular_motion,
    elongation,
    _parabola_vertex,
    _robust_loss,
    error_stats,
    identify_robot,
    identify_rope_model,
    mechanism_toml,
)
from cdpr_ti.apps.measurement import add_noise
from cdpr_ti.config import load_config, make_config
from cdpr_ti.config.identification import Noise

# Undamped ropes (e = f / k exactly) and 0.5 s between samples (drives of a minute: accelerations below 1 mm/s^2)
# so that the quasi-static forward model below needs no dynamics.
CFG = load_config(preset="paper", overrides={"mechanism.rope_damping": 0.0, "environment.control_period": 0.5})
MECH = CFG.mechanism
QUIET = {"identification.noise.pose_mm": 0.0, "identification.noise.angle_deg": 0.0, "identification.noise.tension": 0.0}


def rot_zyx(a, b, g):
    """Z-Y-X Euler angles -> rotation matrix, written out independently of cdpr_ti.sim.geometry."""
    rz = np.array([[np.cos(g), -np.sin(g), 0], [np.sin(g), np.cos(g), 0], [0, 0, 1]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return rz @ ry @ rx


def forward_drives(anchors, seed=0, points=120, move=1.0):
    """Four slow drives from Pos0 (out along four directions, up and down, turning a little) of a robot with
    ``anchors`` (n, 3), as Drives of one robot each: tensions from the quasi-static force balance (closest to 30 N),
    rope commands d = rest + f / k - L with rest fixed by the start. ValueError where a pose cannot be held. ``move`` scales the motion (0: standing still)."""
    rng = np.random.default_rng(seed)
    b = np.asarray(MECH.attachments)
    pose0 = np.asarray(MECH.initial_pose)
    k, m, g = MECH.rope_stiffness, MECH.mass, np.asarray(MECH.gravity)
    rest = None
    out = []
    s = np.linspace(0.0, 1.0, points)
    for j, heading in enumerate(np.radians([0.0, 90.0, 200.0, 300.0]) + rng.uniform(-0.2, 0.2)):
        ramp = 0.5 - 0.5 * np.cos(np.pi * s)  # slow start and stop: quasi-static
        poses = np.repeat(pose0[None], points, 0)
        poses[:, 0] += move * 0.25 * ramp * np.cos(heading)
        poses[:, 1] += move * 0.25 * ramp * np.sin(heading)
        poses[:, 2] += move * 0.1 * np.sin(np.pi * ramp) * (-1) ** j
        poses[:, 3:] += move * np.radians([2.0, -2.0, 4.0])[None] * np.sin(2 * np.pi * ramp)[:, None] * (1 + 0.3 * j)
        tensions = np.zeros((points, len(b)))
        lengths = np.zeros((points, len(b)))
        for t, p in enumerate(poses):
            R = rot_zyx(*p[3:])
            r = (R @ b.T).T
            seg = anchors - (p[:3] + r)
            lengths[t] = np.linalg.norm(seg, axis=1)
            u = seg / lengths[t][:, None]
            W = np.vstack([u.T, np.cross(r, u).T])  # (6, n)
            need = -np.r_[m * g, 0, 0, 0]
            # Exact balance f = f_p + N lam, lam maximizing the smallest tension (up to 30 N): a small LP.
            f_p = np.linalg.pinv(W) @ need
            null = np.linalg.svd(W)[2][6:].T  # (n, n - 6)
            m_null = null.shape[1]
            lp = linprog(np.r_[np.zeros(m_null), -1.0], A_ub=np.hstack([-null, np.ones((len(b), 1))]), b_ub=f_p,
                         bounds=[(None, None)] * m_null + [(None, 30.0)])
            f = f_p + null @ lp.x[:m_null]
            if f.min() < 1.0:
                raise ValueError("a planned pose cannot be held with taut ropes")
            tensions[t] = f
        if rest is None:
            rest = lengths[0] - tensions[0] / k
        ropes = rest + tensions / k - lengths
        out.append(Drives(poses[None], tensions[None], ropes[None], np.ones((1, points), bool), anchors[None]))
    return out


def robot(seed):
    rng = np.random.default_rng(seed)
    return np.asarray(MECH.anchors) + rng.uniform(-0.1, 0.1, (MECH.num_cables, 3))


def test_elongation_matches_the_rope_ode_solved_independently():
    """c de/dt + k e = f + c dd/dt for tensions linear and winch speeds constant within each step, vs solve_ivp."""
    cfg = load_config(preset="paper")  # damped ropes, 25 ms steps
    Ts, k, c = cfg.environment.control_period, cfg.mechanism.rope_stiffness, cfg.mechanism.rope_damping
    rng = np.random.default_rng(1)
    f = 20 + np.cumsum(rng.normal(0, 2, (40, 1)), axis=0)
    d = np.cumsum(rng.uniform(-0.002, 0.002, (40, 1)), axis=0)
    t_knots = np.arange(40) * Ts
    seg = Segment(np.zeros((40, 6)), f, d, np.zeros((40, 6)), np.ones(40, bool))

    def rhs(t, e):
        j = min(int(t / Ts), 38)
        return [(np.interp(t, t_knots, f[:, 0]) + c * (d[j + 1, 0] - d[j, 0]) / Ts - k * e[0]) / c]

    ref = solve_ivp(rhs, (0, t_knots[-1]), [f[0, 0] / k], t_eval=t_knots, rtol=1e-11, atol=1e-14, max_step=Ts / 20)
    np.testing.assert_allclose(elongation(cfg, seg, k)[:, 0], ref.y[0], atol=1e-9)


@pytest.mark.parametrize("damping_rate", ["geometric", "elongation"])
@pytest.mark.parametrize("profile", ["ramp", "hold"])
def test_elongation_follows_the_rope_law_of_every_reading(damping_rate, profile):
    """A smooth rope length L(t) from rest, rope commands moving at constant speed within each step (ramp) or
    jumping at its start (hold), tensions sampled from f = k (L - rest + d) + c (dL/dt + tr dd/dt): the integrated
    elongation is L - rest + d at the samples (the tensions jump with the winch speed under 'elongation')."""
    cfg = load_config(preset="paper", overrides={"simulation.damping_rate": damping_rate,
                                                 "simulation.length_profile": profile})
    Ts, k, c = cfg.environment.control_period, cfg.mechanism.rope_stiffness, cfg.mechanism.rope_damping
    rng = np.random.default_rng(2)
    t = np.arange(80) * Ts
    omega = np.array([0.3, 0.5])
    L = 1.5 + 0.05 * (1 - np.cos(omega * t[:, None]))  # (80, 2), at rest at t = 0
    L_rate = 0.05 * omega * np.sin(omega * t[:, None])
    d = np.vstack([np.zeros((1, 2)), np.cumsum(rng.uniform(-0.002, 0.002, (79, 2)), axis=0)])
    winch = np.vstack([np.zeros((1, 2)), np.diff(d, axis=0) / Ts]) if profile == "ramp" else np.zeros_like(d)
    rest = 1.49
    e = L - rest + d
    f = k * e + c * (L_rate + (damping_rate == "elongation") * winch)
    seg = Segment(np.zeros((80, 6)), f, d, np.zeros((80, 6)), np.ones(80, bool))
    np.testing.assert_allclose(elongation(cfg, seg, k), e, atol=1e-6)


def test_acceleration_kernel_matches_the_savitzky_golay_acceleration_of_a_driven_mass():
    """m x'' = F with F linear between samples, x integrated exactly: m (Savitzky-Golay second derivative of x)
    equals the kernel-weighted forces at the window's centre."""
    window, Ts, m = 11, 0.025, 6.0
    rng = np.random.default_rng(3)
    F = rng.normal(0.0, 20.0, 40)
    x, v = np.zeros(40), np.zeros(40)
    for j in range(39):  # exact for a force linear over the step
        x[j + 1] = x[j] + Ts * v[j] + Ts**2 * (2 * F[j] + F[j + 1]) / (6 * m)
        v[j + 1] = v[j] + Ts * (F[j] + F[j + 1]) / (2 * m)
    c = savgol_coeffs(window, 2, deriv=2, delta=Ts, use="dot")
    kernel = acceleration_kernel(window, Ts)
    for centre in (5, 17, 34):
        sl = slice(centre - 5, centre + 6)
        assert m * (c @ x[sl]) == pytest.approx(kernel @ F[sl], abs=1e-9)
    assert kernel.sum() == pytest.approx(1.0)


def test_angular_motion_matches_the_derivatives_of_the_rotation():
    """Angular velocity and acceleration (world frame) from Euler angles and their rates vs numerical derivatives
    of R(t) written independently (rot_zyx): [w]_x = dR/dt R^T."""
    t = np.linspace(0.0, 1.0, 2001)
    dt = t[1] - t[0]
    angles = np.stack([0.3 * np.sin(2 * t), 0.2 * np.cos(3 * t), 0.5 * t**2], 1)
    rates = np.stack([0.6 * np.cos(2 * t), -0.6 * np.sin(3 * t), t], 1)
    accels = np.stack([-1.2 * np.sin(2 * t), -1.8 * np.cos(3 * t), np.ones_like(t)], 1)
    w, w_dot = angular_motion(angles, rates, accels)
    R = np.stack([rot_zyx(*a) for a in angles])
    skew = np.gradient(R, dt, axis=0) @ np.swapaxes(R, -1, -2)
    reference = np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], 1)
    np.testing.assert_allclose(w[2:-2], reference[2:-2], atol=1e-5)
    np.testing.assert_allclose(w_dot[2:-2], np.gradient(reference, dt, axis=0)[2:-2], atol=1e-4)


def test_recovers_anchors_exactly_from_noise_free_data():
    anchors = robot(0)
    cfg = make_config(CFG, overrides=QUIET)
    result = identify_robot(cfg, forward_drives(anchors), anchors)
    assert result.anchor_error.max() < 1e-5, result.anchor_error
    assert result.kinematic_rms < 1e-6
    assert not result.warnings


def test_noise_degrades_gracefully_and_the_stds_scale_with_it():
    anchors = robot(1)
    clean = forward_drives(anchors)
    runs = {}
    for scale in (0.2, 1.0):
        noise = Noise(pose_mm=scale, angle_deg=0.1 * scale, tension=0.5 * scale)
        cfg = make_config(CFG, overrides={f"identification.noise.{k}": v for k, v in noise.model_dump().items()})
        noisy = [add_noise(d, noise, seed=10 + j) for j, d in enumerate(clean)]
        runs[scale] = identify_robot(cfg, noisy, anchors)
    small, large = runs[0.2], runs[1.0]
    for r in (small, large):
        assert np.all(np.abs(r.anchors - anchors) < 5 * r.anchor_std)  # errors within the error model
        assert 0.5 < r.residual_sigma < 2.0  # the noise model explains the residuals
    ratio = large.anchor_std / small.anchor_std
    assert np.all((ratio > 3.0) & (ratio < 8.0)), ratio  # ~5x the noise, ~5x the std
    assert np.median(large.anchor_error) < 0.02


def test_drives_that_never_move_leave_the_anchors_undetermined():
    anchors = robot(2)
    cfg = make_config(CFG, overrides={"identification.noise.pose_mm": 0.1})
    result = identify_robot(cfg, forward_drives(anchors, move=0.0), anchors)
    assert any("not determined" in w for w in result.warnings), result.warnings
    assert np.isinf(result.anchor_std).any() or (result.anchor_std > cfg.identification.warn_std).any()


def test_identified_mechanism_toml_loads_back(tmp_path):
    anchors = robot(3)
    cfg = make_config(CFG, overrides=QUIET)
    result = identify_robot(cfg, forward_drives(anchors), anchors)
    path = tmp_path / "robot.toml"
    path.write_text(mechanism_toml(cfg, result, "test"))
    loaded = load_config(path=path)
    np.testing.assert_allclose(loaded.mechanism.anchors, result.anchors, atol=1e-12)
    assert loaded.mechanism.attachments == MECH.attachments


def coverage_over_robots(cfg, noisy, count=30):
    """error_stats of ``count`` robots identified from the forward model's drives with ``noisy(drive, seed)``."""
    results = []
    for seed in range(100):
        anchors = robot(100 + seed)
        try:
            clean = forward_drives(anchors, seed=seed, points=60)
        except ValueError:  # a robot that cannot hold some pose of the drives
            continue
        results.append(identify_robot(cfg, [noisy(d, 1000 * seed + j) for j, d in enumerate(clean)], anchors))
        if len(results) == count:
            break
    assert len(results) == count
    return error_stats(results)


@pytest.mark.slow
def test_reported_stds_cover_the_actual_errors_over_many_robots():
    """Coverage: |error| < 2 std for close to 95% of the anchor coordinates of 30 robots with noisy data."""
    noise = Noise(pose_mm=1.0, angle_deg=0.1, tension=0.5)
    cfg = make_config(CFG, overrides={"identification.loss": "linear"})
    stats = coverage_over_robots(cfg, lambda d, seed: add_noise(d, noise, seed=seed))
    assert 0.88 < stats["coverage_2std"] < 0.99, stats


@pytest.mark.slow
def test_sandwich_stds_cover_errors_of_noise_correlated_in_time_where_independent_ones_do_not():
    """Load-cell noise correlated from sample to sample (AR(1), 0.6, like a filtered load cell): the sandwich
    covariance takes the residuals as they are and still covers ~95 %; s^2 (J^T J)^-1, which assumes them
    independent, falls far short."""
    sigma, rho = 0.5, 0.6

    def noisy(d, seed):
        rng = np.random.default_rng(seed)
        white = rng.normal(0.0, sigma * np.sqrt(1 - rho**2), d.tensions.shape)
        white[:, 0] *= 1 / np.sqrt(1 - rho**2)  # stationary from the first sample
        tensions = np.array(d.tensions)
        noise = np.zeros(d.tensions.shape[::2])
        for t in range(d.tensions.shape[1]):
            noise = rho * noise + white[:, t]
            tensions[:, t] += noise
        poses = add_noise(d, Noise(pose_mm=0.2, angle_deg=0.02, tension=0.0), seed=seed).poses
        return Drives(poses, tensions, d.rope_commands, d.valid, d.anchors)

    over = {"identification.loss": "linear", "identification.noise.pose_mm": 0.2,
            "identification.noise.angle_deg": 0.02, "identification.noise.tension": sigma}
    sandwich = coverage_over_robots(make_config(CFG, overrides=over), noisy)
    jacobian = make_config(CFG, overrides={**over, "identification.covariance": "jacobian"})
    independent = coverage_over_robots(jacobian, noisy)
    assert 0.88 < sandwich["coverage_2std"] < 0.99, sandwich
    assert independent["coverage_2std"] < 0.8, independent


@pytest.mark.slow
def test_recovers_simulated_robots_from_the_simulators_drives():
    """The simulator (Taichi dynamics, damped ropes, compensator) is independent of the identifier: planner drives
    toward the four paper targets (planned with the true anchors, so they go far) identify the anchors to about a
    millimetre without noise."""
    from cdpr_ti.apps.drive_quality import drive, drive_config, evaluation_anchors
    from cdpr_ti.apps.planner import PlannedController, plan_to_goals
    from cdpr_ti.apps.train import PAPER_TARGETS

    cfg = load_config(preset="paper", overrides=QUIET)
    dcfg = drive_config(cfg, True)
    anchors = evaluation_anchors(cfg, 2, 5)
    drives = []
    for target in PAPER_TARGETS:
        plan = plan_to_goals(dcfg, anchors, np.repeat(np.asarray(target)[None], 2, 0))
        drives.append(drive(dcfg, PlannedController(dcfg, plan.commands), anchors))
    results = []
    for r in range(2):
        own = [Drives(d.poses[r:r + 1], d.tensions[r:r + 1], d.rope_commands[r:r + 1], d.valid[r:r + 1], d.anchors[r:r + 1])
               for d in drives]
        results.append(identify_robot(cfg, own, anchors[r]))
    stats = error_stats(results)
    assert stats["median_mm"] < 1.0 and stats["worst_mm"] < 5.0, stats


def test_parabola_vertex_is_the_minimum_of_the_parabola_through_three_samples():
    x = np.log([100.0, 300.0, 1000.0])
    assert np.exp(_parabola_vertex(x, 2.0 * (x - np.log(420.0)) ** 2 + 0.6)) == pytest.approx(420.0, rel=1e-9)
    rng = np.random.default_rng(0)
    for _ in range(50):  # against numpy's least-squares quadratic (exact through three points)
        xs = np.sort(rng.uniform(0.0, 8.0, 3))
        ys = np.r_[rng.uniform(0.1, 2.0), 0.0, rng.uniform(0.1, 2.0)]
        a, b, _ = np.polyfit(xs, ys, 2)
        assert _parabola_vertex(xs, ys) == pytest.approx(-b / (2 * a), abs=1e-9)
        assert xs[0] <= _parabola_vertex(xs, ys) <= xs[2]
    assert _parabola_vertex(x, np.array([1.0, 1.0, 1.0])) == x[1]  # flat: the middle sample


@pytest.mark.parametrize("loss", ["linear", "soft_l1", "huber", "cauchy"])
def test_robust_loss_is_scipys_and_its_weight_the_derivative(loss):
    """rho against the cost scipy's least_squares reports for fixed residuals (0.5 scale^2 sum rho((r/scale)^2)),
    the IRLS weight against a central difference of rho."""
    from scipy.optimize import least_squares

    r, scale = np.linspace(-7.0, 7.0, 41), 3.0
    rho, weight = _robust_loss((r / scale) ** 2, loss)
    fixed = least_squares(lambda x: r + 0.0 * x[0], [0.0], loss=loss, f_scale=scale, max_nfev=1)
    assert 0.5 * scale**2 * rho.sum() == pytest.approx(fixed.cost, rel=1e-12)
    z, h = np.array([0.3, 0.8, 2.5, 20.0]), 1e-6
    numeric = (_robust_loss(z + h, loss)[0] - _robust_loss(z - h, loss)[0]) / (2 * h)
    assert np.allclose(_robust_loss(z, loss)[1], numeric, rtol=1e-6)


def test_rope_model_candidates_must_ascend_and_name_each_law_once():
    from cdpr_ti.config import ConfigError

    for bad in ({"identification.rope_model.damping": [300.0, 100.0]},
                {"identification.rope_model.laws": ["geometric", "geometric"]},
                {"identification.rope_model.damping": [-1.0]}):
        with pytest.raises(ConfigError) as e:
            load_config(overrides=bad)
        assert any("rope_model" in path for path, _ in e.value.problems), e.value.problems


@pytest.mark.slow
@pytest.mark.parametrize("law, damping", [("elongation", 300.0), ("geometric", 1000.0)])
def test_rope_model_search_finds_the_simulators_rope_law_and_damping(law, damping):
    """Planner drives of a simulated robot (Taichi dynamics, the compensator, sensor noise added) whose ropes damp
    under ``law`` at ``damping``: of both laws at dampings over more than a decade around the truth, the lowest fit
    cost is the true law with a damping within a factor 1.5, and its anchors beat those of the other law's best fit
    (a wrong rope model integrates the wrong elongations)."""
    from cdpr_ti.apps.drive_quality import drive, drive_config, evaluation_anchors
    from cdpr_ti.apps.planner import PlannedController, plan_to_goals
    from cdpr_ti.apps.train import PAPER_TARGETS

    cfg = load_config(preset="paper", overrides={"simulation.damping_rate": law, "mechanism.rope_damping": damping,
                                                 "identification.rope_model.damping": [100.0, 300.0, 1000.0, 3000.0]})
    dcfg = drive_config(cfg, True)
    anchors = evaluation_anchors(cfg, 1, 5)
    drives = []
    for j, target in enumerate(PAPER_TARGETS[:2]):
        plan = plan_to_goals(dcfg, anchors, np.asarray(target, dtype=float)[None])
        drives.append(add_noise(drive(dcfg, PlannedController(dcfg, plan.commands), anchors), cfg.identification.noise, seed=j))
    search = identify_rope_model(cfg, drives, anchors[0])
    assert search.best.law == law and damping / 1.5 < search.best.damping < damping * 1.5, search.best
    other = min((f for f in search.fits if f.law != law), key=lambda f: f.result.fit_cost)
    assert search.best.result.anchor_error.max() < 0.5 * other.result.anchor_error.max()
    assert search.cfg.simulation.damping_rate == law and search.cfg.mechanism.rope_damping == search.best.damping


def test_cli_identify_writes_a_loadable_robot_and_rejects_a_bad_robot_index(tmp_path):
    from cdpr_ti.apps.evaluate import DriveSet, Evaluation, save_trajectories
    from cli.main import app

    anchors = robot(4)
    drives = forward_drives(anchors)
    sets = [DriveSet(group="test", label=f"d{j}", kind="true", target=np.zeros(3), compensator=False, frame_yaw_deg=0.0,
                     speed=None, drives=d) for j, d in enumerate(drives)]
    path = tmp_path / "drives.npz"
    save_trajectories(Evaluation(CFG, sets, {}, 0.0), path)
    runner = CliRunner()
    result = runner.invoke(app, ["identify", str(path), "-o", str(tmp_path / "robot.toml"),
                                 "--set", "identification.noise.pose_mm=0.01"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.stdout
    assert "error mm" in result.stdout
    loaded = load_config(path=tmp_path / "robot.toml")
    assert np.abs(np.asarray(loaded.mechanism.anchors) - anchors).max() < 1e-3  # float32 storage of the drives
    bad = runner.invoke(app, ["identify", str(path), "--robot", "3"])
    assert bad.exit_code == 2 and "--robot" in bad.stdout + bad.stderr


def test_cli_identify_rope_model_tables_the_candidates_and_writes_the_law(tmp_path):
    """Quasi-static drives of ropes without damping: the least damping tried fits best, at the edge of the
    candidates (a warning says so), and the robot file carries the law and damping and loads back."""
    from cdpr_ti.apps.evaluate import DriveSet, Evaluation, save_trajectories
    from cli.main import app

    anchors = robot(4)
    sets = [DriveSet(group="test", label=f"d{j}", kind="true", target=np.zeros(3), compensator=False, frame_yaw_deg=0.0,
                     speed=None, drives=d) for j, d in enumerate(forward_drives(anchors))]
    path = tmp_path / "drives.npz"
    save_trajectories(Evaluation(CFG, sets, {}, 0.0), path)
    result = CliRunner().invoke(app, ["identify", str(path), "--rope-model", "-o", str(tmp_path / "robot.toml"),
                                      "--set", "identification.noise.pose_mm=0.01",
                                      "--set", "identification.rope_model.damping=[10.0,100.0,1000.0]"],
                                env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.stdout
    assert "Rope models fitted to robot 0" in result.stdout and "smallest damping tried" in result.stdout
    loaded = load_config(path=tmp_path / "robot.toml")
    assert loaded.mechanism.rope_damping == 10.0
    assert loaded.simulation.damping_rate in ("geometric", "elongation")
    assert np.abs(np.asarray(loaded.mechanism.anchors) - anchors).max() < 1e-3
