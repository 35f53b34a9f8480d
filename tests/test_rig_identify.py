"""Rig identification: recovery of known parameters from synthetic experiments, and the controller read-back."""

import math
import types
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import tendon_jax as tj
from tendon_jax._rig_identify import (
    RigData, Structure, fit_rig, fit_rig_controller, initial_vector, make_rig, predict, sensor_setup,
)


def _synthetic(structure, z_true):
    """Noise-free experiments simulated by the rig of ``z_true`` (the paper's protocols)."""
    base = tj.Robot.paper()
    rig = make_rig(jnp.asarray(z_true), structure, base)
    rig_cal = sensor_setup(rig, jnp.asarray(z_true), structure)
    k = np.arange(1, 15)
    cal_L = np.stack([0.252 - 2e-3 * k, 0.252 + 1.9e-3 * k], 1)
    ss_L = np.array([[0.2387, 0.2611], [0.2390, 0.2609], [0.2200, 0.2800], [0.2056, 0.2892]])
    command = tj.LengthCommand.paper(L_taut0=0.2495)
    empty = RigData(cal_L, np.zeros((len(k), 2)), ss_L, np.zeros(4), ["a", "b", "c", "d"],
                    np.array([0.0, 5.0, 15.0, 30.0, 45.0]), np.ones(5), np.full(5, 0.1),
                    [(math.radians(8.0), np.array([0.1, 1.0, 3.0, 10.0]), np.ones(4), "closedloop_8deg")], command,
                    np.array([5.0, 5.0, 10.0, 15.0]))
    p = {key: np.asarray(v) for key, v in predict(rig, empty, rig_cal).items()}
    return RigData(cal_L, p["calibration"], ss_L, p["regulation"], empty.ss_names, empty.ol_mu, p["openloop"],
                   empty.ol_rel_sd, [(empty.cl_sets[0][0], empty.cl_sets[0][1], p["closedloop_8deg"], "closedloop_8deg")],
                   command, empty.ss_setpoint)


def test_fit_recovers_known_rig_from_synthetic_experiments():
    st = Structure(friction=True, setups="shared")
    names = st.names()
    truth = dict(alpha1=-0.2, log_alpha2=math.log(2.5), log_g0=math.log(0.027), g1_coef=-0.006,
                 log_k1=math.log(12000.0), Lambda1=0.2535, Lambda2=0.2465, log_u_floor=math.log(1.7),
                 log_sigma=math.log(0.3))
    z_true = np.array([truth[k] for k in names])
    data = _synthetic(st, z_true)
    start = z_true + np.where([n.startswith("log_") for n in names], 0.15, 0.0) \
        + np.where([n.startswith("Lambda") for n in names], 5e-4, 0.0)
    fit = fit_rig(data, st, z0=start)
    got = fit.params()
    for k, v in truth.items():
        name, val = (k[4:], math.exp(v)) if k.startswith("log_") else (k, v)
        assert got[name]["value"] == pytest.approx(val, rel=0.03, abs=2e-4), name
    # the fitted model reproduces every experiment (noise-free data: all errors tiny)
    assert fit.scores["calibration"]["rms_N"] < 0.01
    assert fit.scores["closedloop_8deg"]["mean_rel"] < 0.01


def test_a_fit_whose_every_start_has_no_finite_cost_reports_nan_not_a_crash(monkeypatch):
    # a start where the model has no steady state to fit (e.g. no drive offset holds a stiffness
    # experiment's set-point) leaves the Levenberg-Marquardt with NaN residuals: the fit reports a
    # NaN cost and covariance (before: numpy's SVD raised "did not converge" in the covariance)
    import tendon_jax._rig_identify as ri

    st = Structure(friction=True, setups="shared")
    z_true = np.array([ri.BUNDLED_OPTIMUM.get(k, v) for k, v in zip(st.names(), ri.initial_vector(st))])
    data = _synthetic(st, z_true)

    def failed(y0, w, E, c, mask, mu, sd, arrays, base, max_steps):
        r = jnp.full((40,), jnp.nan)
        return y0, r, jnp.full((40, y0.shape[0]), jnp.nan), 0

    monkeypatch.setattr(ri, "_lm", failed)
    bad = fit_rig(data, st, z0=z_true)
    assert math.isnan(bad.cost) and bad.covariance.shape == (len(z_true),) * 2 and np.all(np.isnan(bad.covariance))
    np.testing.assert_array_equal(bad.z, z_true)  # the start, returned as it was


def test_initial_vector_names_and_priors_cover_every_structure():
    from tendon_jax._rig_identify import CANDIDATES, PRIORS, SLACK_ANTAGONIST_CANDIDATES, TWO_KNEE_CANDIDATES

    for st in CANDIDATES + TWO_KNEE_CANDIDATES + SLACK_ANTAGONIST_CANDIDATES:
        assert len(initial_vector(st)) == len(st.names())
        assert all(k in PRIORS for k in st.names())


@pytest.mark.parametrize("kp, taut_damping", [(0.0, True), (3.0, True), (3.0, False)])
def test_controller_read_back_recovers_a_synthetic_estimator(kp, taut_damping):
    # Commands produced by a known controller (filtered velocity, reversed damping, 2 periods
    # of delay, a position gain, the damping term in the taut cable's command or only in the
    # difference) are read back to the same estimator and taut-cable law.
    from tendon_jax.io import Run

    n = 6
    t = np.arange(0, 6.0, 0.05)
    theta = math.radians(5) * (1 - np.exp(-t / 0.4)) + 0.002 * np.sin(7 * t)
    ctrl = tj.paper_controller(math.radians(5), gamma=1.0, K_d=5.0)
    command = tj.LengthCommand(k_taut=420.0, L_taut0=0.2494, k_diff=223.8, b_diff=0.5622)
    est = tj.Estimator(velocity_filter=0.2, damping_scale=-0.7, delay=2, position_gain=kp, taut_damping=taut_damping)
    st = tj.initial_period_state(theta[0], command.lengths(jnp.zeros(2)), est)
    L = []
    for th in theta:
        _, st, _ = tj.control_period(ctrl, command, st, th, 0.05, est)
        L.append(np.asarray(st.pending[-1]))  # the command this period computed
    L = np.asarray(L)
    # the recorded commands leave the controller `delay` periods late (data labels: L1 = model cable 2)
    rec = np.concatenate([np.repeat(L[:1], 2, 0), L[:-2]], 0)[:, ::-1]
    run = Run(t=t, theta=theta, lengths=rec, name="synthetic_5deg_Kd5_gamma1")
    for line in ("per_run", "pooled"):
        cmd, got, rep = fit_rig_controller([run], [(math.radians(5), 1.0, 5.0)], n, filters=(0.0, 0.1, 0.2, 0.5),
                                           taut_line=line)
        assert got.delay == 2 and float(got.velocity_filter) == pytest.approx(0.2)
        assert float(got.damping_scale) == pytest.approx(-0.7, rel=0.05)
        assert float(got.position_gain) == pytest.approx(kp, abs=0.05)
        assert got.taut_damping is taut_damping
        assert rep["chosen"]["rms_mm"] < 0.05 and rep["taut_law"]["rms_mm"] < 0.01
        assert float(cmd.k_taut) == pytest.approx(420.0, rel=0.02)
        assert float(cmd.L_taut0) == pytest.approx(0.2494, abs=2e-5)


def test_taut_line_per_run_removes_run_offsets_that_bias_one_pooled_line():
    # Two runs of one controller whose drives were zeroed 1.5 mm apart: the slope within the
    # runs is the controller's, the law's intercept their mean; one line through both is biased
    # because the runs span different tensions.
    from tendon_jax.io import Run

    n = 6
    command = tj.LengthCommand(k_taut=436.4, L_taut0=0.2487, k_diff=223.8, b_diff=0.5622)
    est = tj.Estimator(velocity_filter=0.5, damping_scale=-0.85, delay=2, position_gain=5.0, taut_damping=False)
    runs, gains = [], []
    for deg, shift in ((5.0, 0.0), (15.0, -1.5e-3)):
        t = np.arange(0, 8.0, 0.05)
        theta = math.radians(deg) * (1 - np.exp(-t / 0.4)) + 0.003 * np.sin(5 * t)
        ctrl = tj.paper_controller(math.radians(deg), gamma=1.0, K_d=1.0)
        st = tj.initial_period_state(theta[0], command.lengths(jnp.zeros(2)), est)
        L = []
        for th in theta:
            _, st, _ = tj.control_period(ctrl, command, st, th, 0.05, est)
            L.append(np.asarray(st.pending[-1]) + shift)
        L = np.asarray(L)
        rec = np.concatenate([np.repeat(L[:1], 2, 0), L[:-2]], 0)[:, ::-1]
        runs.append(Run(t=t, theta=theta, lengths=rec, name=f"synthetic_{deg:g}deg_Kd1_gamma1"))
        gains.append((math.radians(deg), 1.0, 1.0))
    cmd, got, rep = fit_rig_controller(runs, gains, n, delays=(2,), filters=(0.5,), taut_line="per_run")
    assert got.taut_damping is False
    assert float(cmd.k_taut) == pytest.approx(436.4, rel=0.005)
    assert float(cmd.L_taut0) == pytest.approx(0.2487 - 0.75e-3, abs=2e-5)
    assert rep["taut_law"]["run_intercepts_mm"] == pytest.approx([248.7, 247.2], abs=0.02)
    # the zeros moved both cables together: the length difference has no per-run offset ...
    assert rep["run_difference_offsets_mm"] == pytest.approx([0.0, 0.0], abs=0.01)
    # ... and one data column moved alone shows up there, as that run's offset
    moved = [runs[0], Run(t=runs[1].t, theta=runs[1].theta, lengths=np.asarray(runs[1].lengths) + np.array([1e-3, 0.0]),
                          name=runs[1].name)]
    _, _, rep_m = fit_rig_controller(moved, gains, n, delays=(2,), filters=(0.5,), taut_line="per_run")
    assert rep_m["run_difference_offsets_mm"][1] - rep_m["run_difference_offsets_mm"][0] == pytest.approx(1.0, abs=0.02)
    cmd_p, _, _ = fit_rig_controller(runs, gains, n, delays=(2,), filters=(0.5,), taut_line="pooled")
    assert abs(float(cmd_p.k_taut) / 436.4 - 1) > 0.02  # the pooled line's slope is off
    with pytest.raises(ValueError, match="taut_line"):
        fit_rig_controller(runs, gains, n, taut_line="mean")


def test_bundled_runs_taut_cable_has_no_damping_term_and_the_papers_calibration_slope():
    # Read back from the nine bundled runs: the taut cable's command follows the law at zero
    # velocity (the damping term is only in the length difference), with the slope of the
    # paper's own calibration of that cable (0.4364 N/mm).
    from tendon_jax._rig_identify import gains_from_name
    from tendon_jax.io import read_run

    paths = sorted((Path(__file__).parents[1] / "experiments" / "data" / "closed_loop").glob("*.csv"))
    runs = [read_run(p) for p in paths]
    gains = []
    for r in runs:
        th, kd, g = gains_from_name(r.name)
        gains.append((math.radians(th), 1.0 if th == 15 else g, kd))
    cmd, est, rep = fit_rig_controller(runs, gains, 6)
    taut = rep["taut_law"]
    assert est.taut_damping is False
    assert taut["rms_mm_without_damping"] < 0.5 * taut["rms_mm_with_damping"]
    assert float(cmd.k_taut) * 1e-3 == pytest.approx(0.4364, rel=0.02)
    # the runs' zeros move both commands together (tendon_jax._rig.drive_offset): over the 5-deg
    # runs the law fits (K_d <= 5) the taut intercepts' sd is 0.19 mm, the difference's 0.02 mm
    five = [i for i, r in enumerate(runs) if gains_from_name(r.name)[0] == 5 and gains_from_name(r.name)[1] <= 5]
    assert len(five) == 7
    sd_taut = np.std(np.asarray(taut["run_intercepts_mm"])[five], ddof=1)
    sd_diff = np.std(np.asarray(rep["run_difference_offsets_mm"])[five], ddof=1)
    assert sd_taut > 0.1 and sd_diff < 0.25 * sd_taut


def test_fit_rig_dynamics_recovers_the_damping_and_lag_of_synthetic_replays():
    # Runs replayed through a rig of known link damping and drives' lag: the fit from the
    # trajectories alone gets both back (and says nothing is at a search bound). A run with a
    # corrupt (non-finite) sample is left out and named, not allowed to make every cost NaN
    # (before: the fit returned the grid's first point, RMSE nan, unannounced).
    from tendon_jax._rig_identify import fit_rig_dynamics
    from tendon_jax.io import Run

    robot = tj.Robot.paper(alpha1=-0.3, alpha2=3.4, g0=0.029, g1_coef=-0.008)
    robot = eqx_set_damping(robot, 0.2)
    truth = tj.RigPlant(robot=robot, k_cable=[20000.0, 15000.0], taut_length=[0.2535, 0.2456], u_floor=1.6,
                        motor_lag=0.03)
    t = np.arange(0, 4.0, 0.05)
    runs = []
    for k, (a, b) in enumerate([((0.2490, 0.2540), (0.2390, 0.2610)), ((0.2490, 0.2540), (0.2300, 0.2700))]):
        cmds = np.where((t >= 0.5)[:, None], np.array(b), np.array(a))
        th = np.asarray(tj.rig_replay(truth, jnp.asarray(t), jnp.asarray(cmds)).theta)
        runs.append(Run(t=t, theta=th, lengths=cmds[:, ::-1], name=f"step{k}"))
    bad = runs[0].lengths.copy()
    bad[30] = np.nan
    runs.append(Run(t=t, theta=runs[0].theta, lengths=bad, name="corrupt"))
    start = eqx_set_damping_rig(truth, 1.0, 0.1)
    got, rep = fit_rig_dynamics(start, runs)
    assert rep["excluded_runs"] == rep["non_finite_runs"] == ["corrupt"]
    assert rep["diverged_grid_points"] == 0 and rep["grid_points"] == 32 and rep["substeps_tried"] == [8]
    assert rep["damping"] == pytest.approx(0.2, rel=0.03)
    assert rep["motor_lag_s"] == pytest.approx(0.03, rel=0.05)
    assert rep["at_bound"] == [] and rep["replay_rmse_deg"] < 1e-3
    assert float(got.robot.damping[0]) == pytest.approx(rep["damping"])
    # corrupt runs are told apart by position, not name (two runs may share one)
    twin = Run(t=t, theta=runs[0].theta, lengths=bad, name=runs[0].name)
    _, rep2 = fit_rig_dynamics(start, [runs[0], twin, runs[1]])
    assert rep2["non_finite_runs"] == ["step0"] and rep2["damping"] == pytest.approx(rep["damping"], rel=1e-6)
    with pytest.raises(ValueError, match="every run has non-finite samples"):
        fit_rig_dynamics(start, [Run(t=t, theta=r.theta, lengths=bad, name=r.name) for r in runs])


def test_fit_rig_dynamics_finds_the_commands_time_alignment_and_the_loops_delay():
    """Runs whose commands took effect a sample before their stamps (a rig with command_lead 1):
    among leads 0..2 the fit keeps 1 with the damping and lag back, where lead 0 alone leaves an
    error; fit_rig_loop_dynamics turns a read-back delay of 2 into a loop delay of 1 (of 1 into 0),
    considers only leads up to the read-back delay, and refuses a lead that would make the loop's
    delay negative."""
    import dataclasses

    from tendon_jax._rig_identify import fit_rig_dynamics, fit_rig_loop_dynamics, replay_runs
    from tendon_jax.io import Run

    robot = eqx_set_damping(tj.Robot.paper(alpha1=-0.3, alpha2=3.4, g0=0.029, g1_coef=-0.008), 0.2)
    truth = tj.RigPlant(robot=robot, k_cable=[20000.0, 15000.0], taut_length=[0.2535, 0.2456], u_floor=1.6,
                        motor_lag=0.03, command_lead=1)
    t = np.arange(0, 3.0, 0.05)
    runs = []
    # two runs of different lengths (padded to one inside the fit, the lead applied there to the data)
    for k, (a, b) in enumerate([((0.2490, 0.2540), (0.2390, 0.2610)), ((0.2490, 0.2540), (0.2300, 0.2700))]):
        tk = t[: len(t) - 15 * k]
        cmds = np.where((tk >= 0.5)[:, None], np.array(b), np.array(a))
        th = np.asarray(tj.rig_replay(truth, jnp.asarray(tk), jnp.asarray(cmds)).theta)
        runs.append(Run(t=tk, theta=th, lengths=cmds[:, ::-1], name=f"step{k}"))
    start = dataclasses.replace(eqx_set_damping_rig(truth, 1.0, 0.1), command_lead=0)
    got, rep = fit_rig_dynamics(start, runs, leads=(0, 1, 2))
    # the fit's RMSE is that of the returned rig's own replays (the lead applied inside rig_replay)
    pred = replay_runs(got, runs)
    err = np.concatenate([p - np.asarray(r.theta) for p, r in zip(pred, runs)])
    assert rep["replay_rmse_deg"] == pytest.approx(math.degrees(math.sqrt(float(np.mean(err ** 2)))), rel=1e-6)
    assert rep["command_lead"] == got.command_lead == 1 and set(rep["lead_replay_rmse_deg"]) == {"0", "1", "2"}
    assert rep["replay_rmse_deg"] < 1e-3 < min(rep["lead_replay_rmse_deg"]["0"], rep["lead_replay_rmse_deg"]["2"])
    assert rep["damping"] == pytest.approx(0.2, rel=0.03) and rep["motor_lag_s"] == pytest.approx(0.03, rel=0.05)
    _, rep0 = fit_rig_dynamics(start, runs)  # the rig's own lead (0) alone
    assert rep0["command_lead"] == 0 and rep0["replay_rmse_deg"] > 10 * rep["replay_rmse_deg"]
    read_back = tj.Estimator(delay=2)
    rig, loop, rl = fit_rig_loop_dynamics(start, runs, read_back)
    assert rl["lead_candidates"] == [0, 1, 2] and rig.command_lead == 1 and loop.delay == rl["loop_delay"] == 1
    assert rl["read_back_delay"] == 2 and loop.velocity_filter == read_back.velocity_filter
    # a corrupt first command is left out of where the runs began (none finite: no home)
    bad = Run(t=runs[0].t, theta=runs[0].theta, lengths=np.vstack([[np.nan, np.nan], np.asarray(runs[0].lengths)[1:]]),
              name="bad")
    np.testing.assert_array_equal(tj.runs_start([bad, runs[1]]), tj.runs_start([runs[1]]))
    assert np.all(np.isnan(tj.runs_start([bad])))
    # the loop as run starts where the runs began (their first command; simulate and tune's K_d start there)
    np.testing.assert_allclose(np.asarray(rig.home), [0.2490, 0.2540], rtol=0, atol=1e-15)
    assert rl["home_m"] == pytest.approx([0.2490, 0.2540], abs=1e-15) and start.home is None
    rig1, loop1, rl1 = fit_rig_loop_dynamics(start, runs, tj.Estimator(delay=1))
    assert rl1["lead_candidates"] == [0, 1] and rig1.command_lead == 1 and loop1.delay == 0
    _, loop0, rl0 = fit_rig_loop_dynamics(start, runs, read_back, lead=0)
    assert rl0["lead_candidates"] == [0] and loop0.delay == 2
    for bad in (3, -1, True):
        with pytest.raises(ValueError, match="lead: expected 'auto' or an integer in 0 .. 2"):
            fit_rig_loop_dynamics(start, runs, read_back, lead=bad)
    with pytest.raises(ValueError, match="not shorter than the shortest run"):
        fit_rig_dynamics(start, runs, leads=(0, len(runs[1].t)))
    with pytest.raises(ValueError, match=r"leads: expected one or more integers in 0 \.\. 64"):
        fit_rig_dynamics(start, runs, leads=(0, 65))
    assert dataclasses.replace(start, command_lead=np.int64(2)).command_lead == 2  # a numpy integer is taken


def eqx_set_damping(robot, d):
    return eqx.tree_at(lambda r: r.damping, robot, d * jnp.ones_like(robot.damping))


def eqx_set_damping_rig(rig, d, lag):
    return eqx.tree_at(lambda r: (r.robot.damping, r.motor_lag), rig,
                       (d * jnp.ones_like(rig.robot.damping), jnp.asarray(lag, rig.motor_lag.dtype)))


def test_transient_samples_pair_each_sample_with_the_command_in_effect():
    """transient_samples(command_lead=k): sample i's lengths are the command stamped at i + k - 1
    (clipped to the run; model labels), the last one the drives were sent before that theta, as
    rig_replay applies a lead k; its theta and time stay the sample's own; a bad lead is refused by
    it and by load_rig_data."""
    from tendon_jax._rig_identify import transient_samples
    from tendon_jax.io import Run

    t = np.arange(0.0, 5.0, 0.05)
    th = np.radians(np.where(t < 1.0, 5.0 * t, 5.0 + 0.01 * (t - 1.0)))  # slow after 1 s
    L = np.stack([0.250 - 1e-4 * np.arange(len(t)), 0.254 + 1e-4 * np.arange(len(t))], axis=1)  # a distinct command each sample
    run = Run(t=t, theta=th, lengths=L, name="r")
    L0, th0, t0 = transient_samples(run)
    idx = np.searchsorted(t, t0)
    assert len(idx) > 10 and np.all(t0 >= 1.0)
    for k in (0, 1, 2, 5):
        Lk, thk, tk = transient_samples(run, command_lead=k)
        np.testing.assert_array_equal(tk, t0)
        np.testing.assert_array_equal(thk, th0)
        np.testing.assert_array_equal(Lk, L[np.clip(idx + k - 1, 0, len(t) - 1)][:, ::-1])
    assert np.array_equal(transient_samples(run, command_lead=64)[0][-1], L[-1, ::-1])  # clipped to the run
    for bad in (-1, 1.5, True, 65):
        with pytest.raises(ValueError, match="command_lead: expected an integer in 0 .. 64"):
            transient_samples(run, command_lead=bad)
    for bad in (-1, "auto", 2.5):
        with pytest.raises(ValueError, match=r"command_lead: expected None \(the read-back delay\) or an integer in 0 .. 64"):
            tj.load_rig_data([run], command_lead=bad)


def test_load_rig_data_pairs_the_transients_at_the_read_back_delay_unless_told():
    """load_rig_data(transients=True): each run's slow samples paired as transient_samples pairs
    them, at the read-back delay of the controller it reads back (2 on the bundled runs) or at the
    command_lead given, recorded in the data; each sample knows its run's set-point (its
    regulation fold); without transients nothing is paired (lead 0)."""
    from experiments._common import load_runs
    from tendon_jax import _rig_identify as ri

    runs = load_runs()
    d = ri.load_rig_data(runs, transients=True)
    assert d.estimator.delay == 2 and d.command_lead == 2
    np.testing.assert_array_equal(d.tr_lengths, np.concatenate([ri.transient_samples(r, command_lead=2)[0] for r in runs]))
    assert set(d.tr_setpoint) == {5.0, 15.0} and len(d.tr_setpoint) == len(d.tr_theta) > 100
    n15 = len(ri.transient_samples(runs[[r.name for r in runs].index("regulation_15deg_Kd1_gamma0p1")])[1])
    assert int(np.sum(d.tr_setpoint == 15.0)) == n15
    one = ri.load_rig_data(runs, transients=True, command_lead=1)
    assert one.command_lead == 1 and not np.array_equal(one.tr_lengths, d.tr_lengths)
    np.testing.assert_array_equal(one.tr_theta, d.tr_theta)
    off = ri.load_rig_data(runs)
    assert off.command_lead == 0 and off.tr_theta.size == 0


def test_transient_samples_are_the_slow_samples_and_score_the_statics_at_their_commands():
    """``transients``: a run's slow samples between rise and steady state, read as statics at the
    commanded lengths. On a run whose theta *is* a rig's statics at its commands, that rig scores
    ~0 there, and a rig whose released cable still pulls (the session-6 failure: the high-K_d
    runs' lengthened cable 6-14 mm long, theta unmoved) does not."""
    import equinox as eqx
    import jax

    from tendon_jax._rig_identify import SIGMA_TRANSIENT, _arrays, _weighted_residuals, scores, transient_samples
    from tendon_jax.io import Run

    st = Structure(friction=True, setups="shared")
    truth = dict(alpha1=-0.2, log_alpha2=math.log(2.5), log_g0=math.log(0.027), g1_coef=-0.006,
                 log_k1=math.log(12000.0), Lambda1=0.2535, Lambda2=0.2465, log_u_floor=math.log(1.7),
                 log_sigma=math.log(0.3))
    z = np.array([truth[k] for k in st.names()])
    rig = make_rig(jnp.asarray(z), st, tj.Robot.paper())
    t = np.arange(0.0, 6.0, 0.05)
    pull = 0.2535 - 0.012 * (1 - np.exp(-t / 0.5))            # model cable 1, shortened
    antag = 0.2535 + 0.010 * (1 - np.exp(-t / 0.5)) + 0.012 * np.exp(-((t - 1.5) / 0.4) ** 2)  # released, then back
    cmds = np.stack([pull, antag], 1)
    th = np.asarray(jax.jit(jax.vmap(lambda c: tj.static_theta(rig, c, 0.05)))(jnp.asarray(cmds)))
    run = Run(t, th, cmds[:, ::-1], name="regulation_5deg_Kd10_gamma1")  # data labels
    # theta here is the statics at the command stamped with it: a log whose commands took effect a
    # sample before their stamps (lead 1), so that each sample's command in effect is its own
    L, th_s, ts = transient_samples(run, command_lead=1)
    rate = np.degrees(np.gradient(th, t))
    assert len(ts) > 5 and np.all((ts >= 1.0) & (ts < 4.0))
    assert np.all(np.abs(np.interp(ts, t, rate)) < 1.0)
    np.testing.assert_allclose(L, cmds[np.searchsorted(t, ts)])  # model labels
    e2, e0 = np.zeros((0, 2)), np.zeros(0)
    data = RigData(e2, e2, e2, e0, [], e0, e0, e0, [], tj.LengthCommand.paper(), tr_lengths=L, tr_theta=th_s,
                   tr_names=[f"s{i}" for i in range(len(ts))])
    assert data.groups() == ["transients"]
    good = scores(rig, data)["transients"]
    assert good["max_abs_deg"] < 1e-6 and len(good["errors_deg"]) == len(ts)
    # the antagonist taut 12 mm further out (taut where the truth is slack): the statics move, and the residual sees it
    other = make_rig(jnp.asarray(np.where(np.array(st.names()) == "Lambda2", z + 12e-3, z)), st, tj.Robot.paper())
    bad = scores(other, data)["transients"]
    assert bad["rms_deg"] > 2 * math.degrees(SIGMA_TRANSIENT)
    r = eqx.filter_jit(_weighted_residuals)(other, _arrays(data), jnp.ones(1))  # in sigmas, group weight 1
    np.testing.assert_allclose(np.asarray(r), np.radians(bad["errors_deg"]) / SIGMA_TRANSIENT, rtol=1e-9)


def test_slack_antagonist_pins_cable_2_short_so_that_it_carries_only_its_floor_in_closed_loop():
    # Structure(antagonist_slack=True): Lambda2 is not a free parameter but Lambda1 - 50 mm; at
    # the bundled optimum's other parameters the released cable then carries u_floor at the
    # set-point under the law's commands (5 and 15 deg), where the default structure's
    # (Lambda2 fitted) is taut at 5 deg.
    from tendon_jax._rig import LengthCommand, cable_tensions, commanded_lengths
    from tendon_jax._rig_identify import ANTAGONIST_SLACK_OFFSET, BUNDLED_OPTIMUM, DEFAULT_STRUCTURE, paper_controller

    slack = Structure(friction=True, knee=True, antagonist_slack=True)
    assert "Lambda2" not in slack.names() and len(slack.names()) == len(DEFAULT_STRUCTURE.names()) - 1
    assert slack.label.endswith("slack antagonist")
    with pytest.raises(ValueError, match="antagonist_slack needs the calibration's own setup"):
        Structure(antagonist_slack=True, setups="shared")
    base = tj.Robot.paper()
    command = LengthCommand(k_taut=439.1, L_taut0=0.248588, k_diff=223.8, b_diff=0.5622)
    tensions = {}
    for st in (DEFAULT_STRUCTURE, slack):
        z = np.array([BUNDLED_OPTIMUM[k] for k in st.names()])
        rig = make_rig(jnp.asarray(z), st, base)
        if st is slack:
            assert float(rig.taut_length[1]) == pytest.approx(BUNDLED_OPTIMUM["Lambda1"] - ANTAGONIST_SLACK_OFFSET, abs=1e-12)
            # the calibration setup keeps its own (fitted) taut lengths
            assert float(sensor_setup(rig, jnp.asarray(z), st).taut_length[1]) == pytest.approx(BUNDLED_OPTIMUM["Lambda_cal2"])
        for deg in (5.0, 15.0):
            th = math.radians(deg)
            L = commanded_lengths(paper_controller(th, 1.0, 1.0), command, th)
            tensions[st.label, deg] = np.asarray(cable_tensions(rig, th * jnp.ones(rig.n), L))
        u_floor = math.exp(BUNDLED_OPTIMUM["log_u_floor"])
    assert tensions[DEFAULT_STRUCTURE.label, 5.0][1] > u_floor + 1.0  # the fitted antagonist: taut at 5 deg
    for deg in (5.0, 15.0):
        assert tensions[slack.label, deg][1] == pytest.approx(u_floor, abs=1e-6)
        # the pulling cable is the same cable in both
        assert tensions[slack.label, deg][0] == pytest.approx(tensions[DEFAULT_STRUCTURE.label, deg][0])


def test_progressive_structure_is_the_kept_one_plus_a_stiffening_closed_loop_cable():
    # Structure(progressive=True): one more free parameter (log_kp); the closed-loop cables get
    # k_progressive = exp(log_kp), the load-cell setup keeps a linear branch; every other
    # structure has k_progressive exactly 0 (so its fits are unchanged by the extra slot).
    from tendon_jax._rig_identify import BUNDLED_OPTIMUM, DEFAULT_STRUCTURE, initial_vector

    prog = Structure(friction=True, knee=True, progressive=True)
    nm = prog.names()
    assert nm[nm.index("log_knee") + 1] == "log_kp"
    assert set(prog.names()) - set(DEFAULT_STRUCTURE.names()) == {"log_kp"}
    assert prog.label.endswith("+progressive")
    with pytest.raises(ValueError, match="progressive needs setups 'offsets\\+k'"):
        Structure(progressive=True, setups="offsets")
    base = tj.Robot.paper()
    z = np.array([BUNDLED_OPTIMUM.get(k, v) for k, v in zip(prog.names(), initial_vector(prog))])
    z[prog.names().index("log_kp")] = math.log(3e5)
    rig = make_rig(jnp.asarray(z), prog, base)
    assert float(rig.k_progressive) == pytest.approx(3e5, rel=1e-12)
    assert float(sensor_setup(rig, jnp.asarray(z), prog).k_progressive) == 0.0
    z0 = np.array([BUNDLED_OPTIMUM[k] for k in DEFAULT_STRUCTURE.names()])
    assert float(make_rig(jnp.asarray(z0), DEFAULT_STRUCTURE, base).k_progressive) == 0.0


def test_common_drive_offset_structure_carries_offset_share_1_into_both_setups():
    # Structure(drive_offset="both"): no new free parameter; the runs' rig (and the load-cell
    # setup built from it) get offset_share = 1, every other structure 0 exactly
    from tendon_jax._rig_identify import BUNDLED_OPTIMUM, COMMON_OFFSET_CANDIDATES, DEFAULT_STRUCTURE

    st = Structure(friction=True, knee=True, drive_offset="both")
    assert st.names() == DEFAULT_STRUCTURE.names() and st.label.endswith("+common drive offset")
    assert all(c.drive_offset == "both" for c in COMMON_OFFSET_CANDIDATES)
    with pytest.raises(ValueError, match="drive_offset='cable2'"):
        Structure(drive_offset="cable2")
    base = tj.Robot.paper()
    z = jnp.asarray([BUNDLED_OPTIMUM[k] for k in st.names()])
    rig = make_rig(z, st, base)
    assert float(rig.offset_share) == 1.0 and float(sensor_setup(rig, z, st).offset_share) == 1.0
    assert float(make_rig(z, DEFAULT_STRUCTURE, base).offset_share) == 0.0


def test_one_sensor_offset_setup_shifts_both_cables_taut_lengths_by_one_delta():
    # setups="sensor+k": the load-cell setup's taut lengths are the runs' plus one shared offset
    # (Lambda_cal_j = Lambda_j + delta_cal), its own stiffness k_cal; the runs' rig is unchanged.
    from tendon_jax._rig_identify import PRIORS, initial_vector

    st = Structure(friction=True, knee=True, setups="sensor+k")
    nm = st.names()
    assert "delta_cal" in nm and "log_k_cal" in nm and "Lambda_cal1" not in nm and "Lambda_cal2" not in nm
    assert len(initial_vector(st)) == len(nm) and all(k in PRIORS for k in nm)
    assert st.label.endswith("one sensor offset")
    z = initial_vector(st)
    z[nm.index("Lambda1")], z[nm.index("Lambda2")] = 0.251, 0.247
    z[nm.index("delta_cal")] = 0.0042
    z[nm.index("log_k_cal")] = math.log(600.0)
    base = tj.Robot.paper()
    rig = make_rig(jnp.asarray(z), st, base)
    cal = sensor_setup(rig, jnp.asarray(z), st)
    np.testing.assert_allclose(np.asarray(rig.taut_length), [0.251, 0.247], rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(cal.taut_length), [0.2552, 0.2512], rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(cal.k_cable), [600.0, 600.0], rtol=1e-12)
    with pytest.raises(ValueError, match="setups='sensor'"):
        Structure(setups="sensor")
    with pytest.raises(ValueError, match="antagonist_slack pins Lambda2"):
        Structure(antagonist_slack=True, setups="sensor+k")


def test_cross_validate_all_starts_keeps_the_lowest_training_cost_and_reports_the_spread(monkeypatch):
    """starts="all": each fold keeps the start with the lowest *training* cost (not the best held-out
    score), and reports the range over the starts within NEAR_OPTIMAL_COST of it and the score from
    the full fit. The fits are stand-ins with set costs: this checks the selection rule only."""
    from types import SimpleNamespace

    from tendon_jax import _rig_identify as ri

    class D:
        def groups(self):
            return ["calibration", "openloop"]

    # start 0 is the full fit's z; starts 1..3 the standard ones (here three)
    monkeypatch.setattr(ri, "_starts", lambda st: [np.array([1.0]), np.array([2.0]), np.array([3.0])])
    # training cost and held-out score per (held-out group, start)
    table = {("calibration", 0): (10.5, 5.0), ("calibration", 1): (9.5, 1.0), ("calibration", 2): (9.0, 2.0),
             ("calibration", 3): (30.0, 0.1),
             ("openloop", 0): (7.0, 0.3), ("openloop", 1): (np.nan, 0.0), ("openloop", 2): (12.0, 0.01),
             ("openloop", 3): (7.5, 0.5)}

    def fake_fit(data, structure, base, z0, weights):
        g = data.groups()[int(np.argmin(weights))]
        cost, v = table[(g, int(z0[0]))]
        key = "rms_N" if g == "calibration" else "mean_rel"
        return SimpleNamespace(cost=cost, z=np.asarray(z0), scores={g: {key: v, "errors_deg": []}})

    monkeypatch.setattr(ri, "fit_rig", fake_fit)
    full = SimpleNamespace(z=np.array([0.0]))
    cv = ri.cross_validate(D(), ri.DEFAULT_STRUCTURE, full=full, starts="all")
    c, o = cv["calibration"], cv["openloop"]
    assert c["rms_N"] == 2.0 and c["starts"]["chosen"] == 2           # lowest training cost, not the best score
    assert c["starts"]["n_near"] == 2 and c["starts"]["range"]["rms_N"] == [1.0, 2.0]  # 9.0 and 9.5 within 1
    assert c["starts"]["from_full"] == {"rms_N": 5.0}
    assert o["mean_rel"] == 0.3 and o["starts"]["chosen"] == 0          # a non-finite cost is never chosen
    assert o["starts"]["range"]["mean_rel"] == [0.3, 0.5]
    lo, hi = ri.held_out_cost_range(cv)
    assert lo < ri.held_out_cost(cv) < hi  # calibration at 1.0 / 2.0 N, open loop at 30 / 50 %
    assert lo == pytest.approx(ri.held_out_cost({"calibration": {"rms_N": 1.0}, "openloop": {"mean_rel": 0.3}}))
    assert ri.held_out_cost_from_full(cv) == pytest.approx(ri.held_out_cost({"calibration": {"rms_N": 5.0},
                                                                            "openloop": {"mean_rel": 0.3}}))
    # the default keeps the old behaviour: the full fit's start only
    cv_full = ri.cross_validate(D(), ri.DEFAULT_STRUCTURE, full=full)
    assert cv_full["calibration"]["rms_N"] == 5.0 and "starts" not in cv_full["calibration"]
    with pytest.raises(ValueError, match="starts"):
        ri.cross_validate(D(), ri.DEFAULT_STRUCTURE, full=full, starts="best")


def test_a_regulation_fold_weighs_out_its_own_runs_transients_only():
    """The transients' residuals carry their run's regulation weight too: a regulation fold (its
    weight 0) zeroes its own set-point's transient samples with its steady states and keeps the
    other set-point's; the transients' own fold zeroes them all; a sample whose set-point has no
    steady state carries the transients' weight alone."""
    from tendon_jax._rig_identify import _arrays, _weighted_residuals

    st = Structure(friction=True, setups="shared")
    z = np.array([{"alpha1": -0.2, "log_alpha2": math.log(2.5), "log_g0": math.log(0.027), "g1_coef": -0.006,
                   "log_k1": math.log(12000.0), "Lambda1": 0.2535, "Lambda2": 0.2465, "log_u_floor": math.log(1.7),
                   "log_sigma": math.log(0.3)}[k] for k in st.names()])
    rig = make_rig(jnp.asarray(z), st, tj.Robot.paper())
    e2, e0 = np.zeros((0, 2)), np.zeros(0)
    ss_L = np.array([[0.2490, 0.2560], [0.2400, 0.2650]])
    tr_L = np.array([[0.2492, 0.2558], [0.2491, 0.2559], [0.2402, 0.2648], [0.2401, 0.2649], [0.2450, 0.2600]])
    data = RigData(e2, e2, ss_L, np.radians([5.3, 15.4]), ["a", "b"], e0, e0, e0, [], tj.LengthCommand.paper(),
                   ss_setpoint=np.array([5.0, 15.0]), tr_lengths=tr_L, tr_theta=np.radians([5.2, 5.25, 15.3, 15.35, 9.0]),
                   tr_names=[f"s{i}" for i in range(5)], tr_setpoint=np.array([5.0, 5.0, 15.0, 15.0, 10.0]))
    assert data.groups() == ["regulation_5deg", "regulation_15deg", "transients"]
    np.testing.assert_array_equal(data.tr_group_index(), [0, 0, 1, 1, -1])
    a = _arrays(data)
    full = np.asarray(_weighted_residuals(rig, a, jnp.ones(3)))
    assert full.shape == (7,) and np.all(np.abs(full) > 1e-6)  # every residual nonzero at weight 1

    def res(w):
        return np.asarray(_weighted_residuals(rig, a, jnp.asarray(w, float)))

    r5 = res([0.0, 1.0, 1.0])  # the 5-deg fold: its steady state and its two transient samples out
    np.testing.assert_array_equal(r5[[0, 2, 3]], 0.0)
    np.testing.assert_array_equal(r5[[1, 4, 5, 6]], full[[1, 4, 5, 6]])
    r15 = res([1.0, 0.0, 1.0])
    np.testing.assert_array_equal(r15[[1, 4, 5]], 0.0)
    np.testing.assert_array_equal(r15[[0, 2, 3, 6]], full[[0, 2, 3, 6]])
    np.testing.assert_array_equal(res([1.0, 1.0, 0.0])[2:], 0.0)  # the transients' own fold
    np.testing.assert_allclose(res([1.0, 1.0, 0.5])[2:], 0.5 * full[2:], rtol=1e-15)
    # built without set-points (RigData's default): every sample carries the transients' weight alone
    plain = RigData(e2, e2, ss_L, data.ss_theta, ["a", "b"], e0, e0, e0, [], tj.LengthCommand.paper(),
                    ss_setpoint=data.ss_setpoint, tr_lengths=tr_L, tr_theta=data.tr_theta, tr_names=data.tr_names)
    np.testing.assert_array_equal(plain.tr_group_index(), [-1] * 5)
    np.testing.assert_array_equal(np.asarray(_weighted_residuals(rig, _arrays(plain), jnp.asarray([0.0, 0.0, 1.0])))[2:],
                                  full[2:])


def test_cross_validate_holds_out_one_experiment_per_fold(monkeypatch):
    """Each fold zeroes only its own experiment's weight (a regulation fold's transients go with it
    through the residuals' weights, tested above)."""
    from types import SimpleNamespace

    from tendon_jax import _rig_identify as ri

    groups = ["calibration", "regulation_5deg", "regulation_15deg", "transients", "closedloop_8deg"]

    class D:
        def groups(self):
            return groups

    seen = {}

    def fake_fit(data, structure, base, z0, weights):
        off = tuple(g for g, w in zip(groups, weights) if w == 0)
        seen[off[0]] = off
        return SimpleNamespace(cost=1.0, z=np.asarray(z0), scores={g: {"max_abs_deg": 0.1, "errors_deg": []}
                                                                     for g in groups})

    monkeypatch.setattr(ri, "fit_rig", fake_fit)
    ri.cross_validate(D(), ri.DEFAULT_STRUCTURE, full=SimpleNamespace(z=np.array([0.0])))
    assert seen == {g: (g,) for g in groups}


def test_cross_validate_pooled_starts_each_fold_from_the_others_optima_until_no_cost_falls(monkeypatch):
    """starts="pooled": after the eight starts, every fold starts from every other fold's optimum
    (and the full fit from theirs) in rounds, keeps the lowest training cost, and stops when no cost
    falls. Stand-in fits on a set landscape: problem x start -> (training cost, optimum reached)."""
    from types import SimpleNamespace

    from tendon_jax import _rig_identify as ri

    class D:
        def groups(self):
            return ["a", "b", "c"]

    monkeypatch.setattr(ri, "_starts", lambda st: [np.array([1.0]), np.array([2.0])])
    # (problem, start) -> (cost, optimum); problem "full" is every weight 1; default: stays, cost 100
    land = {("a", 1): (10.0, 11), ("b", 2): (5.0, 22), ("c", 0): (7.0, 33),
            ("a", 22): (8.0, 44),          # a from b's optimum: lower -> a's optimum moves (round 1)
            ("c", 44): (6.0, 55),          # c from a's new optimum: lower again (round 2)
            ("full", 55): (3.0, 66),       # the full fit from c's optimum falls (round 3): round 4 starts the folds from it
            ("b", 66): (4.0, 77)}          # ... and b from the improved full fit: lower (round 4)
    calls = []

    def fake_fit(data, structure, base, z0, weights):
        g = "full" if np.all(np.asarray(weights) == 1) else data.groups()[int(np.argmin(weights))]
        calls.append((g, int(z0[0])))
        cost, zo = land.get((g, int(z0[0])), (100.0, int(z0[0])))
        return SimpleNamespace(cost=cost, z=np.array([float(zo)]), scores={g: {"rms_N": float(zo)}})

    monkeypatch.setattr(ri, "fit_rig", fake_fit)
    full = SimpleNamespace(z=np.array([0.0]), cost=50.0)
    cv = ri.cross_validate(D(), ri.DEFAULT_STRUCTURE, full=full, starts="pooled", max_rounds=5)
    assert cv["a"]["rms_N"] == 44 and cv["a"]["starts"]["origin"][cv["a"]["starts"]["chosen"]] == "fold b (round 1)"
    assert cv["c"]["rms_N"] == 55 and cv["c"]["starts"]["origin"][cv["c"]["starts"]["chosen"]] == "fold a (round 2)"
    assert cv["b"]["rms_N"] == 77 and cv["b"]["starts"]["origin"][cv["b"]["starts"]["chosen"]] == "full fit (round 4)"
    assert cv.full.cost == 3.0 and float(cv.full.z[0]) == 66.0  # the improved full fit comes back
    assert cv["a"]["starts"]["from_full"] == {"rms_N": 0.0}  # the original full fit's fold
    # round 4 started the folds from the improved full fit; b fell, so round 5 started the others
    # from b's new optimum, and nothing fell: done
    assert cv.rounds == 5 and cv.converged
    assert ("a", 77) in calls and ("c", 77) in calls and ("full", 77) in calls
    # only what moved is offered again: 9 starts, round 1 every fold from the two others and the
    # full fit from all three (9), then one moved optimum a round (2 folds + the full fit: 3), and
    # in round 4 the improved full fit to the three folds
    assert len(calls) == 9 + 9 + 3 + 3 + 3 + 3
    assert ("a", 11) not in calls[3 * 3:]  # a fold never restarts from its own optimum
    # no round needed: max_rounds=0 is the eight starts ("all")
    calls.clear()
    cv0 = ri.cross_validate(D(), ri.DEFAULT_STRUCTURE, full=full, starts="pooled", max_rounds=0)
    assert cv0.rounds == 0 and len(calls) == 9 and cv0["a"]["rms_N"] == 11 and not cv0.converged
    cv2 = ri.cross_validate(D(), ri.DEFAULT_STRUCTURE, full=full, starts="pooled", max_rounds=2)
    assert cv2.rounds == 2 and not cv2.converged  # c's optimum still falling at the cap
    assert ri.cross_validate(D(), ri.DEFAULT_STRUCTURE, full=full, starts="all").converged
    with pytest.raises(ValueError, match="max_rounds"):
        ri.cross_validate(D(), ri.DEFAULT_STRUCTURE, full=full, starts="pooled", max_rounds=-1)


def test_select_keeps_the_structure_in_use_unless_the_held_out_cost_says_otherwise_by_more_than_the_tolerance():
    from tendon_jax._rig_identify import DEFAULT_STRUCTURE, select

    def row(label, cost, n, cl=0.1):
        return {"label": label, "held_out_cost": cost, "n_params": n, "cv": {}, "fit": {"closedloop_8deg": {"mean_rel": cl}}}

    kept = DEFAULT_STRUCTURE.label
    # within 5 % and as many parameters: the structure in use stays
    assert select([row("other", 5.81, 13), row(kept, 5.87, 13)])["label"] == kept
    # better by more than 5 %: the other one
    assert select([row("other", 5.0, 13), row(kept, 5.87, 13)])["label"] == "other"
    # within 5 %, fewer parameters: the simpler one, whatever is in use
    assert select([row("simpler", 5.9, 12), row(kept, 5.87, 13)])["label"] == "simpler"
    # the lowest held-out cost among equals when the one in use is not among them
    assert select([row("a", 5.9, 13), row("b", 5.85, 13), row(kept, 9.0, 13)])["label"] == "b"
    # an inadmissible structure (in-sample closed-loop K_T above 20 %) is never kept while another is
    assert select([row("good_cv_bad_fit", 1.0, 12, cl=0.5), row(kept, 5.87, 13)])["label"] == kept


def test_closed_loop_behaviour_scores_each_run_as_its_own_closed_loop_and_flags_what_does_not_settle():
    """Every run named with its gains is the rig's closed loop with those gains (batched: the same
    numbers as one rig_closed_loop each); a run settles when the simulation's 4-8 s mean is within
    0.5 deg of the measured steady state and its std <= 0.1 deg; a diverged loop does not settle;
    gamma = 10 at 5 deg is added; on request the simulated trajectories come back, one row per case.
    Each loop starts at rest at its run's first recorded command (the gamma = 10 loop at their
    median), or with start="law" at the law's zero-tension command."""
    from tendon_jax._rig_identify import SETTLE_ERR_DEG, closed_loop_behaviour, paper_controller, runs_rate

    robot = tj.Robot.paper(alpha1=-0.3, alpha2=3.4, g0=0.029, g1_coef=-0.008)
    rig = tj.RigPlant(robot=robot, k_cable=[20000.0, 15000.0], taut_length=[0.2535, 0.2456], u_floor=1.6,
                      sigma=0.0, motor_lag=0.05, knee=2e-4)
    command = tj.LengthCommand.paper(L_taut0=0.2485)
    est = tj.Estimator()
    t = np.arange(0, 10.0, 1 / 20.0)
    # the runs' own rate (20 Hz to the rounding of their time stamps): every call below, the default
    # rate's too, is then one compiled program (the loop's rate is static in it)
    rate = runs_rate([tj.io.Run(t=t, theta=np.zeros_like(t), lengths=np.full((t.size, 2), 0.25), name="t")])
    assert rate == pytest.approx(20.0, rel=1e-12)

    def sim(th, g, kd, l0=None):  # one compiled program for every case (rig_closed_loop is jitted)
        return np.asarray(tj.rig_closed_loop(rig, paper_controller(math.radians(th), g, kd), command, 11.0, rate,
                                             noise_std=math.radians(0.02), estimator=est,
                                             lengths0=None if l0 is None else jnp.asarray(l0)).theta)

    # (theta*, gamma, K_d, offset of the "measured" run from its simulation [rad]): on this rig
    # K_d = 0.1 settles, K_d = 5 diverges; the third run settles 1 deg away from what it "measured"
    cases = [(5, 1.0, 0.1, 0.0), (5, 1.0, 5.0, 0.0), (5, 10.0, 0.1, math.radians(2 * SETTLE_ERR_DEG))]
    runs, sims = [], []
    firsts = [np.array([0.2500, 0.2520]), np.array([0.2505, 0.2510]), np.array([0.2490, 0.2500])]  # data labels
    for (th, g, kd, off), first in zip(cases, firsts):
        x = sim(th, g, kd, first[::-1])  # model labels
        sims.append(np.degrees(x))
        meas = np.where(np.isfinite(x), x, math.radians(th))[: t.size] + off
        name = f"regulation_{th}deg_Kd{str(kd).replace('.', 'p')}_gamma{str(g).replace('.', 'p')}"
        lengths = np.full((t.size, 2), 0.25)
        lengths[0] = first
        runs.append(tj.io.Run(t=t, theta=meas, lengths=lengths, name=name))
    # a run without gains in its name, between the others: skipped, the rows stay aligned with the runs
    runs.insert(1, tj.io.Run(t=t, theta=np.zeros_like(t), lengths=np.full((t.size, 2), 0.25), name="no_gains_here"))
    b = closed_loop_behaviour(rig, runs, command, est, rate=rate, traces=True)
    assert b["of"] == 3 and b["of_total"] == 4
    # the trajectories themselves, on request: one row per case (the runs', then gamma = 10)
    tr = b["traces"]
    assert tr["cases"] == [(th, g, kd) for th, g, kd, _ in cases] + [(5.0, 10.0, 1.0)]
    assert tr["theta_deg"].shape == (4, sims[0].size) and tr["t_s"].shape == (sims[0].size,)
    np.testing.assert_allclose(tr["t_s"], np.arange(sims[0].size) / rate, rtol=1e-12)
    for x, row in zip(sims, tr["theta_deg"]):
        if np.all(np.isfinite(x)):
            np.testing.assert_allclose(row, x, rtol=1e-9, atol=1e-9)
        else:  # a diverging loop amplifies rounding: where it leaves the numbers differs, not that it does
            assert not np.all(np.isfinite(row))
    assert "traces" not in closed_loop_behaviour(rig, runs, command, est, rate=rate)
    ts = np.arange(sims[0].size) / rate
    w = (ts >= 4) & (ts <= 8)
    for r, x in zip(b["runs"], sims):
        if np.all(np.isfinite(x)):
            assert r["ss_deg"] == pytest.approx(float(np.mean(x[w])), abs=1e-10)
            assert r["std_deg"] == pytest.approx(float(np.std(x[w])), abs=1e-10)
        else:
            assert math.isnan(r["ss_deg"])
    assert [r["settled"] for r in b["runs"]] == [True, False, False]
    assert b["runs"][2]["std_deg"] <= 0.1  # steady, but 1 deg from what it measured
    median = np.median(np.vstack(firsts), axis=0)[::-1]
    np.testing.assert_allclose(tr["lengths0"], np.vstack([f[::-1] for f in firsts] + [median]), rtol=0, atol=1e-15)
    x10 = np.degrees(sim(5, 10.0, 1.0, median))
    np.testing.assert_allclose(tr["theta_deg"][3], x10, rtol=1e-9, atol=1e-9)
    # from the law's zero-tension command instead (rig_closed_loop's default)
    law = closed_loop_behaviour(rig, runs, command, est, rate=rate, traces=True, start="law")
    np.testing.assert_allclose(law["traces"]["theta_deg"][0], np.degrees(sim(*cases[0][:3])), rtol=1e-9, atol=1e-9)
    assert not np.allclose(law["traces"]["theta_deg"][0], tr["theta_deg"][0])
    with pytest.raises(ValueError, match="start: expected 'run' or 'law'"):
        closed_loop_behaviour(rig, runs, command, est, start="rest")
    assert b["gamma10_std_last_3s_deg"] == pytest.approx(float(np.std(x10[ts >= ts[-1] - 3.0])), abs=1e-10)
    assert b["gamma10_oscillates"] == (float(np.std(x10[ts >= ts[-1] - 3.0])) > 0.1)
    assert b["settled"] == 1 and b["reproduced"] == 1 + int(b["gamma10_oscillates"])
    # by default the loop runs at the runs' median sample rate
    assert closed_loop_behaviour(rig, runs, command, est)["rate_hz"] == pytest.approx(20.0, rel=1e-12)
    with pytest.raises(ValueError, match="rate"):
        closed_loop_behaviour(rig, runs, command, est, rate=-1.0)


def test_anchor_scores_use_the_papers_fit_only_at_its_own_set_points():
    """The paper's affine fits exist at 8 and 10 deg only; every series also gets its own
    least-squares affine fit and a constant (all in-sample). Before, the 8-deg fit was reported
    as "the paper's" for a series at any set-point."""
    import types

    from tendon_jax._rig_identify import anchor_scores

    g = np.array([0.1, 1.0, 2.0, 5.0, 10.0])
    k8 = np.array([0.198, 0.270, 0.259, 0.40, 0.51]) * 1e3  # N/m
    k12 = (0.05 * g + 0.6) * 1e3 * np.array([1.0, 1.1, 0.9, 1.05, 1.0])
    data = types.SimpleNamespace(cl_sets=[(math.radians(8.0), g, k8, "closedloop_8deg"),
                                          (math.radians(12.0), g, k12, "closedloop_12deg")])
    a = anchor_scores(data)
    assert a["closedloop_8deg"]["paper_affine"] == (0.0288, 0.2332)
    np.testing.assert_allclose(a["closedloop_8deg"]["paper_affine_mean_rel"],
                               np.mean(np.abs((0.0288 * g + 0.2332) * 1e3 / k8 - 1)), rtol=1e-12)
    assert a["closedloop_12deg"]["paper_affine"] is None and a["closedloop_12deg"]["paper_affine_mean_rel"] is None
    for name, k in (("closedloop_8deg", k8), ("closedloop_12deg", k12)):
        # the least-squares line by its normal equations (N/mm)
        A = np.stack([g, np.ones_like(g)], 1)
        ref = np.linalg.solve(A.T @ A, A.T @ (k * 1e-3))
        np.testing.assert_allclose(a[name]["own_affine"], ref, rtol=1e-10)
        np.testing.assert_allclose(a[name]["own_affine_mean_rel"], np.mean(np.abs(A @ ref * 1e3 / k - 1)), rtol=1e-10)
        np.testing.assert_allclose(a[name]["constant_mean_rel"], np.mean(np.abs(k.mean() / k - 1)), rtol=1e-12)


def test_fit_rig_dynamics_refines_the_step_where_a_stiff_rig_replay_diverges():
    """A rig whose cable is near-rigid (198 N/mm: identify's fit with a 10-deg stiffness series
    added, kept in tests/data): at the default 8 substeps per sample the 15-deg run's replay
    diverges at 10 of the 32 grid points (and errs by tenths of a degree where it does not), so
    the fit runs again at 32, and the rig it returns carries that (replays and closed loops on it
    take 32 by default; the params file keeps it)."""
    from conftest import DATA
    from tendon_jax._rig_identify import fit_rig_dynamics
    from tendon_jax.io import load_plant, read_run

    rig = load_plant(Path(__file__).parent / "data" / "stiff_cable_rig.json").rig
    assert rig.substeps == 8
    run = read_run(DATA / "closed_loop" / "regulation_15deg_Kd1_gamma0p1.csv")
    t, cmds = jnp.asarray(run.t), jnp.asarray(np.asarray(run.lengths)[:, ::-1])
    assert not np.all(np.isfinite(np.asarray(tj.rig_replay(rig, t, cmds).theta)))  # the premise, at 8
    got, rep = fit_rig_dynamics(rig, [run])
    assert rep["substeps_tried"] == [8, 32] and rep["substeps"] == 32 == got.substeps
    assert rep["excluded_runs"] == [] and math.isfinite(rep["replay_rmse_deg"]) and rep["replay_rmse_deg"] < 1.0
    th = np.asarray(tj.rig_replay(got, t, cmds).theta)  # the rig's own substeps: finite now
    assert np.all(np.isfinite(th))
    # its steady state converged: at 64 substeps the same within 1e-3 deg over t >= 4 s (in the
    # transient 32 and 64 still differ by up to ~0.4 deg on this rig: the knee, see the CHANGELOG)
    d = np.abs(np.degrees(th - np.asarray(tj.rig_replay(got, t, cmds, substeps=64).theta)))
    assert np.max(d[np.asarray(run.t) >= 4.0]) < 1e-3


def test_prewarm_compiles_the_very_programs_the_fit_and_its_dynamics_call_next(monkeypatch):
    """prewarm_programs (run by `identify` on its second core while the static fit compiles)
    calls rig_predict and rig_replay_res with the same keys (structure, static values, shapes)
    as the scores after the fit and the dynamics' replays at the fitted rig: otherwise its work
    would be thrown away and the programs compiled again."""
    import tendon_jax._rig_identify as ri
    from tendon_jax._cli_cache import program_key
    from tendon_jax.io import Run

    structure = ri.DEFAULT_STRUCTURE
    data = _synthetic(structure, ri.initial_vector(structure))
    t = np.arange(0, 8.5, 0.05)  # past the closed-loop check's steady-state window (4-8 s)
    runs = []
    for k, b in enumerate([(0.2390, 0.2610), (0.2300, 0.2700)]):
        cmds = np.where((t >= 0.5)[:, None], np.array(b), np.array((0.2490, 0.2540)))
        runs.append(Run(t=t, theta=np.zeros_like(t), lengths=cmds[:, ::-1], name=f"step{k}"))
    seen = []
    real = ri._program

    def spy(name, fn, args, static=""):
        seen.append((name, program_key(name, args, static=static)))
        return real(name, fn, args, static=static)

    monkeypatch.setattr(ri, "_program", spy)
    assert ri.prewarm_programs(data, runs) == ["rig_predict", "rig_replay_res"]
    warm = set(seen)
    seen.clear()
    # from another start (its values differ from the prewarm's: the keys do not); the LM program
    # is the one the first test compiled (same data shapes, every structure one program)
    fit = ri.fit_rig(data, structure, z0=ri.initial_vector(structure) + 0.05)
    # (these made-up runs' replays diverge at some grid points: a refit at finer substeps is
    # another program, not prewarmed; max_substeps=8 keeps to the first)
    ri.fit_rig_dynamics(fit.rig, runs, grid=(2, 2), refine=1, leads=(0, 1), max_substeps=8)
    first = {n: k for n, k in reversed(seen)}  # each program's first key
    assert set(first) >= {"rig_predict", "rig_replay_res"}
    assert {(n, first[n]) for n in ("rig_predict", "rig_replay_res")} <= warm, (first, warm)
    # the closed-loop check's program, for runs read back at 2 periods and the lead given
    import dataclasses

    named = [Run(t=r.t, theta=r.theta, lengths=r.lengths, name=f"regulation_5deg_Kd1_gamma{g}")
             for r, g in zip(runs, ("1", "0p1"))]
    # (the tracker read as `identify` reads it by default; the lead "auto" = the read-back delay)
    data2 = dataclasses.replace(data, estimator=tj.Estimator(delay=2, tip_reading="position"))
    seen.clear()
    assert ri.prewarm_programs(data2, runs, lead="auto") == ["rig_predict", "rig_replay_res"]  # no gains: no check
    seen.clear()
    assert ri.prewarm_programs(data2, named, lead="auto") == ["rig_predict", "rig_replay_res", "rig_cl_behaviour"]
    warm = set(seen)
    seen.clear()
    rig, est, _ = ri.fit_rig_loop_dynamics(fit.rig, named, data2.estimator, lead=2, grid=(2, 2), refine=1,
                                           max_substeps=8)
    ri.closed_loop_behaviour(rig, named, data2.command, est)
    first = {n: k for n, k in reversed(seen)}
    assert {(n, first[n]) for n in ("rig_replay_res", "rig_cl_behaviour")} <= warm, (first, warm)
