"""The single-run fast path of the CLI (simulate, tune) against the diffrax core, and its guards."""

import csv
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tendon_jax as tj
import tendon_jax._tune as T
from tendon_jax._diagnose import loop_stability, physical_problems, workspace_limit
from tendon_jax._fast_run import FAST_THETA_TOL, simulate_fast
from tendon_jax.cli import main

from conftest import DATA

ROBOT = tj.Robot.paper()
TS = jnp.linspace(0.0, 10.0, 1001)
REF = tj.SolverOptions(rtol=1e-8, atol=1e-10, max_steps=400_000)


@pytest.mark.parametrize("rate, gains", [(0.0, (1.0, 1.0)), (0.0, (10.0, 0.01)), (20.0, (1.0, 1.0)), (20.0, (0.1, 0.1))])
def test_fast_single_run_within_stated_bound_of_the_core(rate, gains):
    """The accuracy stated in --help and the README: max |dtheta| <= FAST_THETA_TOL over a 10 s, 5 deg step."""
    c = tj.Controller.for_robot(ROBOT, theta_ref=math.radians(5.0), gamma=gains[0], K_d=gains[1])
    fast = simulate_fast(ROBOT, c, TS, rate=rate)
    core = tj.simulate_closed_loop(ROBOT, c, TS, rate=rate, options=REF)
    assert bool(fast.ok) and bool(core.ok)
    err = float(jnp.max(jnp.abs(fast.theta - core.theta)))
    assert err < FAST_THETA_TOL
    assert float(jnp.min(fast.u)) >= 0.0
    np.testing.assert_allclose(np.asarray(fast.tip), np.asarray(jax.vmap(tj.tip_pose, (None, 0))(ROBOT, fast.q)))


def test_cli_fast_and_diffrax_solvers_agree(tmp_path, capsys):
    outs = {}
    for solver in ("fast", "diffrax"):
        out = tmp_path / f"{solver}.csv"
        assert main(["simulate", "--theta-ref", "5", "--duration", "2", "--solver", solver, "--out", str(out)]) == 0
        with out.open() as fh:
            rows = list(csv.DictReader(fh))
        outs[solver] = np.array([float(r["theta_deg"]) for r in rows])
    capsys.readouterr()
    assert outs["fast"].shape == outs["diffrax"].shape
    assert np.max(np.abs(outs["fast"] - outs["diffrax"])) < math.degrees(FAST_THETA_TOL)


def test_workspace_physical_and_loop_stability_checks():
    assert math.degrees(workspace_limit(ROBOT)) == pytest.approx(math.degrees(math.asin(1.2143 / 2.9015)))
    assert physical_problems(ROBOT) == []
    assert any("alpha2" in p for p in physical_problems(tj.Robot.paper(alpha2=-5.0)))
    c = tj.Controller.for_robot(ROBOT, theta_ref=math.radians(5.0))
    assert loop_stability(ROBOT, c, 20.0).stable and loop_stability(ROBOT, c, 0.0).stable
    # README: with D = 0.01 the 20 Hz loop of the model is unstable for K_d >= 1 and stable at 0.1
    light = tj.Robot.paper(damping=0.01)
    for kd, stable in ((0.1, True), (1.0, False), (10.0, False)):
        ck = tj.Controller.for_robot(light, theta_ref=math.radians(5.0), K_d=kd)
        assert loop_stability(light, ck, 20.0).stable is stable
    # the linearised verdict agrees with a simulation: the unstable loop grows, the stable one settles
    bad = tj.Controller.for_robot(light, theta_ref=math.radians(5.0), K_d=10.0)
    tr = simulate_fast(light, bad, jnp.linspace(0.0, 3.0, 301), rate=20.0)
    assert not bool(tr.ok) or float(jnp.max(jnp.abs(tr.theta[-50:] - math.radians(5.0)))) > math.radians(1.0)


def test_tune_kd_fast_meets_spec_on_the_core():
    """Fast transient tuning: the returned K_d meets the spec, checked independently on the diffrax core."""
    c = tj.Controller.for_robot(ROBOT, theta_ref=math.radians(8.0), gamma=7.9, K_d=1.0)
    res = T.tune_kd(ROBOT, c, overshoot_pct=5.0, settling_time=0.5, horizon=1.5, solver="fast")
    assert res.feasible and res.overshoot_pct <= 5.0 and res.settling_time <= 0.5
    assert len(res.candidates) == 64
    ts = np.linspace(0.0, 1.5, 301)
    c2 = tj.Controller.for_robot(ROBOT, theta_ref=math.radians(8.0), gamma=7.9, K_d=res.K_d)
    tr = tj.simulate_closed_loop(ROBOT, c2, ts, rate=20.0, noise_std=math.radians(0.02),
                                 key=jax.random.PRNGKey(0), options=tj.SolverOptions(rtol=1e-8, atol=1e-10))
    m = T.step_metrics(tr, math.radians(8.0))
    assert float(m.overshoot_pct) == pytest.approx(res.overshoot_pct, abs=0.05)
    assert abs(float(m.settling_time) - res.settling_time) <= 1.0 / 60 + 0.005  # one grid step of each
    bad = T.tune_kd(ROBOT, c, overshoot_pct=0.5, settling_time=0.05, horizon=1.5, solver="fast")
    assert not bad.feasible and math.isnan(bad.K_d) and "no K_d" in bad.message


def test_stiffness_vs_gamma_flags_failures_instead_of_raising():
    """Paper controller on a statically fitted plant: gamma = 1 has no rest state, small gammas give K < 0."""
    from tendon_jax.io import fit_calibration, read_run

    runs = [read_run(p) for p in sorted((Path(DATA) / "closed_loop").glob("*.csv"))]
    cal, _ = fit_calibration(DATA)
    plant = tj.fit_static(tj.steady_states(runs, cal), constrained=True).robot()
    ctrl = tj.Controller.for_robot(ROBOT, theta_ref=math.radians(8.0))
    g = np.array([0.1, 1.0, 5.0])
    kt, dk, ok, why = tj.stiffness_vs_gamma(plant, ctrl, g, reasons=True)
    assert list(ok) == [False, False, True]
    assert "not positive" in why[0] and "equilibrium solve failed" in why[1] and why[2] == ""
    assert kt[2] > 0
    # where it is ok, the value and slope are the exact ones (implicit differentiation, as kappa_linearisation)
    kt_p, dk_p, ok_p = tj.stiffness_vs_gamma(ROBOT, ctrl, g)
    assert ok_p.all()
    for i, gi in enumerate(g):
        v, slope, _ = tj.kappa_linearisation(ROBOT, tj.Controller.for_robot(ROBOT, theta_ref=math.radians(8.0), gamma=gi))
        assert kt_p[i] == pytest.approx(float(v), rel=1e-10) and dk_p[i] == pytest.approx(float(slope), rel=1e-8)
