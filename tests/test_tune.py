"""Gain tuning: gamma for a target K_T, transient metrics, K_d for a spec, the CLI done-criterion."""

import csv
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tendon_jax as tj
from tendon_jax import _stiffness as S
from tendon_jax import _tune as T
from tendon_jax.cli import main as cli_main

ROBOT = tj.Robot.paper()


@pytest.mark.parametrize("target_N_per_mm,theta_deg,tau2", [(0.25, 8.0, 0.0), (0.1, 5.0, 0.0), (0.4, -10.0, 12.0)])
def test_tune_gamma_reproduces_target(target_N_per_mm, theta_deg, tau2):
    res = T.tune_gamma(ROBOT, target_N_per_mm * 1e3, math.radians(theta_deg), tau2=tau2)
    assert res.feasible and res.message == ""
    # independent recomputation at the gamma found
    c = tj.Controller.for_robot(ROBOT, theta_ref=math.radians(theta_deg), gamma=res.gamma, tau2=tau2)
    kt = float(S.closed_loop_tip_stiffness(ROBOT, c).K_T)
    assert abs(kt / (target_N_per_mm * 1e3) - 1) < 1e-3
    assert res.reachable[0] < target_N_per_mm * 1e3 < res.reachable[1]
    # the paper's alpha2 = 0.001 never gives global convexity for a useful gamma: a warning
    assert not res.globally_convex and any("n*gamma" in w for w in res.warnings)


def test_tau2_stiffens_so_less_gamma_is_needed():
    th = math.radians(8.0)
    g0 = T.tune_gamma(ROBOT, 250.0, th, tau2=0.0).gamma
    g5 = T.tune_gamma(ROBOT, 250.0, th, tau2=5.0).gamma
    assert g5 < g0


def test_infeasible_targets_are_reported_not_answered():
    th = math.radians(8.0)
    res = T.tune_gamma(ROBOT, 5e3, th)  # 5 N/mm: above the saturation of K_T(gamma)
    assert not res.feasible and math.isnan(res.gamma)
    assert res.reachable[1] < 5e3 and "reachable range" in res.message
    with pytest.raises(T.InfeasibleTargetError, match="reachable range"):
        res.raise_if_infeasible()
    # saturation limit is approached but not exceeded over the range searched
    assert res.reachable[1] == pytest.approx(float(S.transverse_stiffness(
        ROBOT, tj.Controller.for_robot(ROBOT, theta_ref=th, gamma=1e3))), rel=1e-9)
    # a negative bend with tau2 = 0 needs a negative tension: infeasible with a hint
    neg = T.tune_gamma(ROBOT, 200.0, -th, tau2=0.0)
    assert not neg.feasible and "tau2 >=" in neg.message
    with pytest.raises(ValueError, match="target_K_T"):
        T.tune_gamma(ROBOT, -1.0, th)


def _fake_traj(ts, theta, u=None):
    n = 6
    T_ = ts.shape[0]
    q = jnp.repeat(jnp.asarray(theta)[:, None], n, axis=1)
    z = jnp.zeros((T_, n))
    u = jnp.zeros((T_, 2)) if u is None else u
    return tj.Trajectory(ts=ts, q=q, p=z, q_dot=z, u=u, tip=jnp.zeros((T_, 3)), saturated=jnp.zeros(T_, bool),
                         n_saturated=jnp.asarray(0), num_steps=jnp.asarray(0), result=jnp.asarray(0))


def test_step_metrics_exact_and_smooth():
    ts = jnp.linspace(0.0, 3.0, 301)
    # a damped second-order step: overshoot exp(-zeta pi / sqrt(1 - zeta^2))
    zeta, wn, ref = 0.5, 6.0, 0.1
    wd = wn * math.sqrt(1 - zeta**2)
    th = ref * (1 - jnp.exp(-zeta * wn * ts) * (jnp.cos(wd * ts) + zeta / math.sqrt(1 - zeta**2) * jnp.sin(wd * ts)))
    m = T.step_metrics(_fake_traj(ts, th), ref)
    os_exact = 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert float(m.overshoot_pct) == pytest.approx(os_exact, rel=1e-3)
    e = np.abs(np.asarray(th) - ref) / ref
    last = np.nonzero(e > 0.02)[0].max()
    assert float(m.settling_time) == pytest.approx(float(ts[last + 1]))
    sm = T.smooth_step_metrics(_fake_traj(ts, th), ref)
    assert float(sm.overshoot_pct) == pytest.approx(os_exact, abs=1.0)
    assert float(sm.settling_time) == pytest.approx(float(m.settling_time), abs=0.15)
    # never settles within the run -> inf
    assert math.isinf(float(T.step_metrics(_fake_traj(ts, 0.5 * ref * jnp.ones_like(ts)), ref).settling_time))


def _last_json(text):
    return json.loads(text.strip().splitlines()[-1])


def test_cli_stiffness_json(capsys):
    assert cli_main(["stiffness", "--theta-ref", "8", "--gamma", "5", "--json"]) == 0
    out = _last_json(capsys.readouterr().out)
    c = tj.Controller.for_robot(ROBOT, theta_ref=math.radians(8), gamma=5.0)
    assert out["K_T_N_per_mm"] == pytest.approx(float(S.transverse_stiffness(ROBOT, c)) * 1e-3, rel=1e-12)
    assert len(out["K_O_eigenvalues_Nm_per_rad"]) == 6
    assert max(out["K_O_eigenvalues_Nm_per_rad"]) == pytest.approx(6 * 5.0 + 0.001, rel=1e-9)


def test_cli_done_criterion_tune_then_simulate(capsys, tmp_path):
    """tendon-jax tune --target-stiffness K --theta-ref 8 --json, then simulate with a transverse force."""
    K = 0.25  # N/mm, inside the measured 0.2-0.5 N/mm at 8 deg
    assert cli_main(["tune", "--target-stiffness", str(K), "--theta-ref", "8", "--json"]) == 0
    tuned = _last_json(capsys.readouterr().out)
    assert tuned["feasible"] and tuned["K_T_N_per_mm"] == pytest.approx(K, rel=1e-3)
    a = 6 * math.radians(8.0)  # tip tangent angle at theta = 8 deg
    f = 0.005  # N, transverse
    fx, fy = -f * math.sin(a), f * math.cos(a)
    tips = []
    for force in ((fx, fy), (0.0, 0.0)):
        out = tmp_path / f"run_{force[0]:.6f}.csv"
        rc = cli_main(["simulate", "--theta-ref", "8", "--gamma", repr(tuned["gamma"]), "--kd", repr(tuned["K_d"]),
                       "--rate", "0", "--duration", "3", "--dt-save", "1.5",
                       "--tip-force", repr(force[0]), repr(force[1]), "--out", str(out)])
        assert rc == 0
        with out.open() as fh:
            last = list(csv.DictReader(fh))[-1]
        tips.append(np.array([float(last["tip_x_mm"]), float(last["tip_y_mm"])]))
    capsys.readouterr()
    d_mm = float(np.array([-math.sin(a), math.cos(a)]) @ (tips[0] - tips[1]))
    assert f / d_mm == pytest.approx(K, rel=0.02)


def test_cli_tune_infeasible_exits_nonzero(capsys):
    assert cli_main(["tune", "--target-stiffness", "5", "--theta-ref", "8", "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "reachable range" in err[0]


# The transient tuners differentiate through the sampled-data loop (a diffrax solve per
# 50 ms period, forward mode): each is one compiled program reused for every evaluation
# (formerly opt-in behind TENDON_JAX_SLOW_TESTS=1, ~45 s and ~93 s; issue 13).


def test_tune_kd_meets_spec_on_true_metric_or_reports_none():
    c = tj.Controller.for_robot(ROBOT, theta_ref=math.radians(8.0), gamma=7.9, K_d=1.0)
    kw = dict(n_grid=4, n_iter=2, horizon=1.5)
    res = T.tune_kd(ROBOT, c, overshoot_pct=1.0, settling_time=0.14, **kw)
    assert res.feasible and res.overshoot_pct <= 1.0 and res.settling_time <= 0.14
    # independent check of the returned K_d on the true metric
    ts = np.linspace(0.0, 1.5, 76)
    c2 = tj.Controller.for_robot(ROBOT, theta_ref=math.radians(8.0), gamma=7.9, K_d=res.K_d)
    tr = tj.simulate_closed_loop(ROBOT, c2, ts, rate=20.0, noise_std=math.radians(0.02),
                                 key=jax.random.PRNGKey(0), options=T.TRANSIENT_OPTIONS)
    m = T.step_metrics(tr, math.radians(8.0))
    assert float(m.overshoot_pct) == pytest.approx(res.overshoot_pct, rel=1e-6)
    assert float(m.settling_time) == pytest.approx(res.settling_time)
    # the surrogate and its forward-mode derivative are finite everywhere they were evaluated
    assert all(np.isfinite(cand[3]) and np.isfinite(cand[4]) for cand in res.candidates)
    # a spec no K_d meets (faster than the open-loop modes allow)
    bad = T.tune_kd(ROBOT, c, overshoot_pct=0.5, settling_time=0.05, **kw)
    assert not bad.feasible and math.isnan(bad.K_d) and "no K_d" in bad.message


def test_tune_joint_moves_each_target_towards_its_spec():
    # stiffness + tension limit + a loose settling bound, two targets in one vmapped run
    spec = T.JointSpec(K_T=200.0, overshoot_pct=jnp.inf, settling_time=0.9, u_max=40.0)
    res = T.tune_joint(ROBOT, jnp.radians(jnp.array([5.0, 10.0])), spec, init=(2.0, 1.0, 1.0),
                       iterations=6, learning_rate=0.15, horizon=1.0)
    assert res.gamma.shape == (2,) and np.all(np.isfinite(res.loss))
    assert np.all(res.loss < 0.5 * res.loss_history[0])
    # independent check of K_T at the returned gains: closer to the target than the start
    for i, th in enumerate(np.asarray(res.theta_ref)):
        c = tj.Controller.for_robot(ROBOT, theta_ref=float(th), gamma=float(res.gamma[i]), tau2=float(res.tau2[i]))
        kt = float(S.transverse_stiffness(ROBOT, c))
        c0 = tj.Controller.for_robot(ROBOT, theta_ref=float(th), gamma=2.0, tau2=1.0)
        assert abs(kt / 200.0 - 1) < abs(float(S.transverse_stiffness(ROBOT, c0)) / 200.0 - 1)
        assert kt == pytest.approx(res.K_T[i], rel=1e-9)


def test_cli_stiffness_infeasible_tensions_exit_2(capsys):
    assert cli_main(["stiffness", "--theta-ref", "-8", "--gamma", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--tau2 >=" in err[0]
