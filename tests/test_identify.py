"""Static and trajectory identification (issue 4): synthetic recovery, scale fix, gradients, real data."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DATA, REPO

import tendon_jax as tj
import tendon_jax.io  # noqa: F401  (tj.io)
from tendon_jax._identify import SteadyStates, _t_quantile

TRUE = np.array([9.0, 0.05, 1.2, -2.4])  # alpha1, alpha2, c1, c2
N = 6


def _synthetic(theta_deg, w=TRUE, u2=1.6, rng=None, theta_noise_deg=0.0, u_noise=0.0):
    """Exact equilibrium tensions for given theta (u2 fixed, u1 solved), plus optional noise."""
    th = np.radians(np.asarray(theta_deg, float))
    lhs = w[0] * np.sin(N * th) + w[1] * th
    s = np.sin(th)
    u1 = (lhs + w[2] * u2 - w[3] * s * u2) / (w[2] + w[3] * s)
    u = np.stack([u1, np.full_like(u1, u2)], 1)
    if rng is not None:
        th = th + np.radians(theta_noise_deg) * rng.standard_normal(th.shape)
        u = u + u_noise * rng.standard_normal(u.shape)
    k = th.shape[0]
    return SteadyStates(th, np.zeros(k), u, np.zeros((k, 2)), np.full(k, 80), tuple(f"s{i}" for i in range(k)))


THETAS = np.linspace(1.0, 15.0, 15)


def test_static_residual_is_grad_u_minus_g_u():
    """r of Sec. 6.3 is row i of grad U(q) - G(q) u at q = theta 1, for the core model."""
    robot = tj.Robot.paper(alpha1=TRUE[0], alpha2=TRUE[1], g0=TRUE[2], g1_coef=TRUE[3])
    for th, u in ((0.13, np.array([5.0, 1.5])), (-0.2, np.array([0.3, 7.0]))):
        q = jnp.full(N, th)
        ref = tj.potential_gradient(robot, q) - tj.input_matrix(robot, q) @ u
        r = tj.static_residual(TRUE, jnp.array([th]), jnp.array([u]), N)
        np.testing.assert_allclose(np.asarray(ref), float(r[0]) * np.ones(N), rtol=1e-12, atol=1e-12)


def test_static_recovery_clean_within_2_percent():
    data = _synthetic(THETAS)
    fit = tj.fit_static(data, fix={"c1": TRUE[2]})
    assert fit.param("alpha1") == pytest.approx(TRUE[0], rel=0.02)
    assert fit.param("c2") == pytest.approx(TRUE[3], rel=0.02)
    fit = tj.fit_static(data, fix={"alpha1": TRUE[0]})
    assert fit.param("c1") == pytest.approx(TRUE[2], rel=0.02)
    np.testing.assert_allclose(tj.predict_static_theta(fit.values, data.u, N), data.theta, atol=1e-8)


def test_static_scale_fix():
    data = _synthetic(THETAS, rng=np.random.default_rng(1), theta_noise_deg=0.02, u_noise=0.05)
    a = tj.fit_static(data, fix={"c1": 1.0})
    b = tj.fit_static(data, fix={"c1": 3.0})
    np.testing.assert_allclose(b.values, 3.0 * a.values, rtol=1e-9)  # homogeneous: same fit, scaled
    np.testing.assert_allclose(b.se, 3.0 * a.se, rtol=1e-9)
    np.testing.assert_allclose(tj.predict_static_theta(a.values, data.u, N), tj.predict_static_theta(b.values, data.u, N))
    for bad in ({}, {"c1": 0.0}, {"nope": 1.0}):
        with pytest.raises(ValueError, match="fix"):
            tj.fit_static(data, fix=bad)


def test_static_confidence_intervals_cover_the_truth():
    """~95 % of the 95 % intervals contain the true values (robot-like noise, 100 replicates)."""
    rng = np.random.default_rng(0)
    hits = np.zeros(4)
    for _ in range(100):
        data = _synthetic(THETAS, rng=rng, theta_noise_deg=0.005, u_noise=0.1)
        fit = tj.fit_static(data, fix={"c1": TRUE[2]})
        hits += (fit.ci[:, 0] <= TRUE) & (TRUE <= fit.ci[:, 1])
    cover = hits[[0, 1, 3]] / 100
    assert np.all(cover > 0.85) and np.all(cover <= 1.0), cover


def test_static_uncertainty_reports_collinearity():
    data = _synthetic(THETAS, rng=np.random.default_rng(3), theta_noise_deg=0.01, u_noise=0.05)
    fit = tj.fit_static(data)
    assert fit.cond > 100  # sin(n theta) and theta nearly collinear over 0..15 deg
    assert abs(fit.corr[0, 1]) > 0.99
    assert fit.se[1] / abs(TRUE[1]) > 5 * fit.se[0] / TRUE[0]  # alpha2 far worse determined than alpha1


def test_constrained_fit_respects_signs():
    data = _synthetic(THETAS, w=np.array([9.0, -0.5, 1.2, -2.4]), rng=np.random.default_rng(2), u_noise=0.02)
    free = tj.fit_static(data)
    con = tj.fit_static(data, constrained=True)
    assert free.param("alpha2") < 0
    assert con.param("alpha1") >= 0 and con.param("alpha2") >= 0 and con.param("c2") <= 0
    assert con.at_bound[1] and con.se[1] == 0
    assert np.sum(con.residual**2) >= np.sum(free.residual**2) - 1e-12


def test_t_quantile():
    assert _t_quantile(0.95, 10**6) == pytest.approx(1.95996, abs=1e-3)
    assert _t_quantile(0.95, 5) == pytest.approx(2.5706, abs=1e-3)


# ---------------------------------------------------------------------------------
# real data
# ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real():
    cal, _ = tj.io.fit_calibration(DATA)
    runs = [tj.io.read_run(p) for p in sorted((DATA / "closed_loop").glob("regulation_*.csv"))]
    return cal, runs, tj.steady_states(runs, cal)


def test_real_data_static_fit_and_leave_one_out(real):
    cal, runs, ss = real
    fit = tj.fit_static(ss, constrained=True)
    pred = tj.predict_static_theta(fit.values, ss.u, N)
    assert np.max(np.abs(np.degrees(pred - ss.theta))) < 0.2
    loo = tj.leave_one_out(ss, constrained=True)
    five = np.abs(np.degrees(ss.theta) - 5) < 1
    # held-out 5-deg runs are predicted to 0.2 deg; the single 15-deg run is an extrapolation
    assert np.max(np.abs(np.degrees(loo["error"][five]))) < 0.2
    free = tj.fit_static(ss)
    assert free.cond > 100 * fit.cond  # free fit ill-conditioned: alpha2 barely identifiable


def test_paper_values_reproduced_under_paper_assumptions(real):
    """Paper's difference calibration + c1 = 1.2143 and alpha2 = 0.001 fixed -> alpha1, c2 near 8.61, -2.90."""
    cal, runs, ss = real
    ud = np.asarray(tj.io.paper_difference_tensions(ss.lengths))
    data = SteadyStates(ss.theta, ss.theta_sd, ud, ss.lengths, ss.n_samples, ss.names)
    fit = tj.fit_static(data, fix={"c1": 1.2143, "alpha2": 0.001})
    assert fit.param("alpha1") == pytest.approx(8.6114, rel=0.02)
    assert fit.param("c2") == pytest.approx(-2.9015, rel=0.02)


# ---------------------------------------------------------------------------------
# trajectory identification (tiny: 2 links, non-stiff plant, 1 s horizon)
# ---------------------------------------------------------------------------------

BASE = tj.Robot.paper(2, link_mass=0.05, disk_radius=0.2, damping=0.5)
CAL = tj.io.CableCalibration(111.04, 436.4, -1.9, 13.5)
TRUE_TRAJ = {"alpha1": 2.0, "alpha2": 0.05, "c1": 1.2, "c2": -1.0, "inertia_scale": 1.0, "damping": 0.5,
             "lag": 0.15, "delay": 0.02}
SOLVER = diffrax.Tsit5()


def _replay_reference(robot, cal, lag, delay, t, lengths):
    # the adaptive core at tight tolerances (simulate_replay is jitted: one compiled program
    # serves every synthetic run of one shape)
    return tj.simulate_replay(robot, cal, lag, delay, t, lengths, solver=SOLVER, rtol=1e-10, atol=1e-12)


@eqx.filter_jit
def _replay_fast(robot, cal, lag, delay, t, lengths, substeps=8):
    return tj._identify.simulate_replay_fast(robot, cal, lag, delay, t, lengths, substeps=substeps)


def _true(name):
    return jnp.asarray(TRUE_TRAJ[name], dtype=jnp.result_type(float))


_RUNS_CACHE: dict = {}


def _synthetic_runs(noise_deg=0.0, seed=0, cal=CAL, l1_share=0.7):
    # several tests share the same runs (computed once per process; their arrays read-only)
    key = (noise_deg, seed, id(cal), l1_share)
    if key not in _RUNS_CACHE:
        _RUNS_CACHE[key] = (cal, _make_synthetic_runs(noise_deg, seed, cal, l1_share))
    return list(_RUNS_CACHE[key][1])


def _make_synthetic_runs(noise_deg, seed, cal, l1_share):
    t = np.linspace(0.0, 1.0, 26)
    ramp = (1 - np.exp(-t / 0.2)) ** 2  # smooth start: no kink in the interpolated input at t = delay
    out = []
    for amp in (6.0, 12.0):
        lengths = 1e-3 * np.stack([252 + l1_share * amp * ramp, 252 - amp * ramp], 1)
        theta = _replay_reference(tj.model_robot(BASE, [TRUE_TRAJ[k] for k in tj._identify.TRAJ_NAMES]), cal,
                                  _true("lag"), _true("delay"), jnp.asarray(t), jnp.asarray(lengths))
        theta = np.asarray(theta) + np.radians(noise_deg) * np.random.default_rng(seed + int(amp)).standard_normal(t.shape)
        run = tj.io.Run(t, theta, lengths, name=f"syn{amp:g}")
        for a in (run.t, run.theta, run.lengths):
            a.setflags(write=False)
        out.append(run)
    return tuple(out)


def test_gradient_through_the_solve_matches_finite_differences():
    # Hooke law on both cables, L1 held: both stay on one branch, so the loss is smooth in the
    # parameters (the max() of the two-branch calibration puts a kink in the right-hand side
    # at a parameter-dependent time, which a discrete gradient only approximates).
    cal = tj.io.CableCalibration(111.04, 436.4, 0.0, 0.0)
    runs = _synthetic_runs(cal=cal, l1_share=0.0)
    start = {**TRUE_TRAJ, "alpha1": 2.3, "lag": 0.1}
    spec = tj.make_spec(start, free=("alpha1", "lag", "delay"))
    batch = tj.batch_runs(runs[1:])
    z = spec.pack(spec.values)
    loss = jax.jit(lambda zz: tj.trajectory_loss(zz, spec, BASE, cal, batch, rtol=1e-10, atol=1e-12, solver=SOLVER))
    g = np.asarray(jax.jit(jax.grad(lambda zz: tj.trajectory_loss(zz, spec, BASE, cal, batch, rtol=1e-10, atol=1e-12,
                                                                  solver=SOLVER)))(z))
    h = 1e-5
    fd = np.array([(float(loss(z.at[i].add(h))) - float(loss(z.at[i].add(-h)))) / (2 * h) for i in range(z.shape[0])])
    # adaptive steps make the discrete loss piecewise smooth in z: agree to 0.1 % of the gradient's scale
    np.testing.assert_allclose(g, fd, rtol=2e-3, atol=1e-3 * np.max(np.abs(fd)))
    assert np.all(np.abs(g) > 0)


def test_trajectory_lm_recovers_known_parameters():
    runs = _synthetic_runs(noise_deg=0.02)
    free = ("alpha1", "c2", "lag")
    start = {**TRUE_TRAJ, "alpha1": 2.6, "c2": -0.7, "lag": 0.08}
    fit = tj.fit_trajectory_lm(runs[1:], CAL, base=BASE, init=start, free=free, max_steps=30, solver=SOLVER,
                               rtol=1e-8, atol=1e-10)
    for k in free:
        i = tj._identify.TRAJ_NAMES.index(k)
        assert fit.ci[i, 0] <= TRUE_TRAJ[k] <= fit.ci[i, 1], (k, fit.values[i], fit.ci[i])
        assert fit.values[i] == pytest.approx(TRUE_TRAJ[k], rel=0.1)
    assert np.sqrt(fit.loss) < 0.03  # ~ the 0.02 deg noise
    assert fit.sigma_deg == pytest.approx(0.02, rel=0.5)


# ---------------------------------------------------------------------------------
# CLI (static path only: no ODE compile)
# ---------------------------------------------------------------------------------


def test_cli_identify_static_writes_params(tmp_path, capsys):
    from tendon_jax.cli import main

    files = [str(p) for p in sorted((DATA / "closed_loop").glob("regulation_*.csv"))]
    out = tmp_path / "p.json"
    assert main(["identify", *files, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "alpha1" in text and "corr(alpha1, c2)" in text and "regulation_15deg" in text
    robot, meta = tj.io.load_params(out)
    assert meta["method"] == "static" and len(meta["data_files"]) == 9
    assert meta["static"]["constrained"]["parameters"]["c1"]["status"] == "fixed (scale)"
    assert float(robot.alpha1) == pytest.approx(meta["static"]["constrained"]["parameters"]["alpha1"]["value"])
    assert tj.io.CableCalibration.from_dict(meta["calibration"]).to_dict() == meta["calibration"]
    # errors are one line, exit 2
    assert main(["identify", files[0], "--out", str(out), "--calibration-dir", str(tmp_path)]) == 2
    assert main(["identify", files[0], "--out", str(out), "--scale", "c1=0"]) == 2
    assert main(["replay", files[0], "--params", str(tmp_path / "missing.json"), "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("tendon-jax") >= 3 and "Traceback" not in err


def test_cli_replay_runs_the_fast_path_by_default_within_its_stated_accuracy_of_the_core(tmp_path, capsys):
    # `replay` on the tension-input plant: by default the fixed-grid ROS2 replay (8 steps per sample),
    # `--solver diffrax` the adaptive core; --help states 0.007-0.020 deg between them on the bundled
    # runs. One bundled run cut to its first 3 s (the step and its approach: where they differ most),
    # the paper's robot with a 60 ms actuator lag and a 50 ms delay
    import csv

    from tendon_jax.cli import main

    src = DATA / "closed_loop" / "regulation_5deg_Kd1_gamma1.csv"
    header, *rows = csv.reader(src.read_text().splitlines())
    kept = [r for r in rows if float(r[header.index("time_s")]) <= 3.0]
    run = tmp_path / "run.csv"
    run.write_text("\n".join(",".join(r) for r in [header, *kept]) + "\n")
    params = tmp_path / "p.json"
    tj.io.save_params(params, tj.Robot.paper())
    out = {}
    for solver in ("fast", "diffrax"):
        argv = ["replay", str(run), "--params", str(params), "--calibration-dir", str(DATA), "--lag", "0.06",
                "--delay", "0.05", "--out", str(tmp_path / f"{solver}.csv")]
        assert main(argv + ([] if solver == "fast" else ["--solver", "diffrax"])) == 0
        said = capsys.readouterr().out
        assert ("8 ROS2 steps per sample" if solver == "fast" else "adaptive Kvaerno5") in said
        out[solver] = np.loadtxt(tmp_path / f"{solver}.csv", delimiter=",", skiprows=1)
        assert out[solver].shape == (len(kept), 2)  # one row per run row
    np.testing.assert_array_equal(out["fast"][:, 0], out["diffrax"][:, 0])
    moved = np.ptp(out["diffrax"][:, 1])
    err = np.max(np.abs(out["fast"][:, 1] - out["diffrax"][:, 1]))
    # two integrators (so the default is not the core under another name), within what --help says
    assert moved > 3.0 and 1e-6 < err <= 0.02, (moved, err)  # [deg]
    # a rig params file has no adaptive replay: refused in one line, nothing written
    rig = REPO / "tests" / "data" / "stiff_cable_rig.json"
    assert main(["replay", str(run), "--params", str(rig), "--solver", "diffrax", "--out", str(tmp_path / "r.csv")]) == 2
    assert "fixed grid" in capsys.readouterr().err and not (tmp_path / "r.csv").exists()


def test_gauss_newton_covariance_survives_a_near_null_direction():
    # A Jacobian with a known SVD whose smallest singular value is 1e-10 of the largest, along a
    # direction that mixes all three parameters (a parameter at its bound, correlated with the
    # rest). The exact covariance is s2 V S^-2 V^T. An eigendecomposition of J^T J (condition
    # 1e20) gives a negative eigenvalue there and, floored, se of 1e148 for every parameter: the
    # trajectory fit's uncertainties were that (identify --method trajectory: alpha1 +- 2e144).
    from tendon_jax._identify import gauss_newton_covariance

    rng = np.random.default_rng(0)
    U, _ = np.linalg.qr(rng.normal(size=(200, 3)))
    V, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    S = np.array([40.0, 3.0, 4e-9])
    jac = (U * S) @ V.T
    r = rng.normal(0.0, 0.1, 200)
    cov, s2, dof = gauss_newton_covariance(jac, r)
    assert dof == 197 and s2 == pytest.approx(float(r @ r) / 197)
    exact = s2 * (V / S**2) @ V.T
    np.testing.assert_allclose(cov, exact, rtol=1e-6)
    # and a full-rank, well-conditioned case equals the textbook inverse
    j2 = rng.normal(size=(50, 4))
    c2, s22, _ = gauss_newton_covariance(j2, rng.normal(size=50))
    np.testing.assert_allclose(c2, s22 * np.linalg.inv(j2.T @ j2), rtol=1e-10)


def test_fast_replay_matches_the_adaptive_core():
    # The fixed-grid ROS2 replay (the trajectory fit's default on the command line) against the
    # adaptive core at tight tolerances, on the synthetic runs and with the two-branch calibration.
    runs = _synthetic_runs()
    p = [TRUE_TRAJ[k] for k in tj._identify.TRAJ_NAMES]
    robot = tj.model_robot(BASE, p)
    for r in runs:
        args = (robot, CAL, _true("lag"), _true("delay"), jnp.asarray(r.t), jnp.asarray(r.lengths))
        ref = np.asarray(_replay_reference(*args))
        fast = np.asarray(_replay_fast(*args))
        coarse = np.asarray(_replay_fast(*args, substeps=2))
        err, err2 = np.max(np.abs(fast - ref)), np.max(np.abs(coarse - ref))
        assert err < 1e-2 * np.max(np.abs(ref))  # first order in the input coupling: 0.54 % at 8 substeps
        assert err < 0.5 * err2  # and it converges with the substeps (1.6 % at 2)


def test_trajectory_lm_on_the_fast_replay_recovers_known_parameters():
    # Data from the fast replay itself plus noise, fitted on the fast path from a wrong start:
    # the optimiser, its forward-mode Jacobian through the scan and the covariance returned
    # with it recover the truth within their intervals (the scheme's own error against the
    # adaptive core is the test above).
    p = [TRUE_TRAJ[k] for k in tj._identify.TRAJ_NAMES]
    robot = tj.model_robot(BASE, p)
    runs = []
    for r in _synthetic_runs():
        th = np.asarray(_replay_fast(robot, CAL, _true("lag"), _true("delay"), jnp.asarray(r.t), jnp.asarray(r.lengths)))
        th = th + np.radians(0.02) * np.random.default_rng(len(runs)).standard_normal(th.shape)
        runs.append(tj.io.Run(r.t, th, r.lengths, name=r.name))
    free = ("alpha1", "c2", "lag")
    start = {**TRUE_TRAJ, "alpha1": 2.6, "c2": -0.7, "lag": 0.08}
    fit = tj.fit_trajectory_lm(runs, CAL, base=BASE, init=start, free=free, max_steps=30, solver="fast")
    for k in free:
        i = tj._identify.TRAJ_NAMES.index(k)
        assert fit.values[i] == pytest.approx(TRUE_TRAJ[k], rel=0.02)
        assert fit.ci[i, 0] <= TRUE_TRAJ[k] <= fit.ci[i, 1], (k, fit.values[i], fit.ci[i])
    assert np.sqrt(fit.loss) < 0.03  # ~ the 0.02 deg noise
    assert fit.sigma_deg == pytest.approx(0.02, rel=0.5)


def test_simulate_replay_called_again_runs_without_compiling(caplog):
    # jitted with every input an argument: another lag, delay or run of the same shape reuses
    # the compiled solve (it compiled one per call when the inputs were closed over)
    import logging

    runs = _synthetic_runs()
    robot = tj.model_robot(BASE, [TRUE_TRAJ[k] for k in tj._identify.TRAJ_NAMES])
    first = tj.simulate_replay(robot, CAL, 0.15, 0.02, runs[0].t, runs[0].lengths, solver=SOLVER)
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        again = tj.simulate_replay(robot, CAL, 0.12, 0.03, runs[1].t, runs[1].lengths, solver=SOLVER)
        same = tj.simulate_replay(robot, CAL, 0.15, 0.02, runs[0].t, runs[0].lengths, solver=SOLVER)
    compiled = [r.getMessage() for r in caplog.records if "Finished XLA compilation" in r.getMessage()]
    assert compiled == []  # nothing at all: neither the solve nor an eager op around it
    np.testing.assert_array_equal(np.asarray(same), np.asarray(first))
    assert np.all(np.isfinite(np.asarray(again)))
