"""Equilibria and stiffness: Prop. 1, K_O closed forms, K_T against a simulated experiment."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DATA

import tendon_jax as tj
from tendon_jax import _stiffness as S

ROBOT = tj.Robot.paper()
LUMPED = tj.Robot.paper(input_model="lumped")


def _ctrl(robot, theta_deg, gamma, K_d=1.0, tau2=0.0):
    return tj.Controller.for_robot(robot, theta_ref=math.radians(theta_deg), gamma=gamma, K_d=K_d, tau2=tau2)


def test_prop1_open_loop_stiffening():
    mu = jnp.array([0.0, 2.0, 5.0, 10.0, 20.0, 40.0])
    st = S.open_loop_stiffening(ROBOT, mu)
    # q stays at the equilibrium 0 for every mu (Prop. 1), the solver agrees
    np.testing.assert_allclose(st.q, 0.0, atol=1e-12)
    # K_T strictly increases with mu
    assert np.all(np.diff(np.asarray(st.K_T)) > 0)
    # closed form of the per-link model at q = 0: alpha1 11^T + (alpha2 - 2 g1_coef mu) I
    n = ROBOT.n
    for m, K in zip(np.asarray(mu), np.asarray(st.K)):
        expect = float(ROBOT.alpha1) * np.ones((n, n)) + (float(ROBOT.alpha2) - 2 * float(ROBOT.g1_coef) * m) * np.eye(n)
        np.testing.assert_allclose(K, expect, rtol=1e-10, atol=1e-10)
    # lumped input model: d g1/dq = g1_coef/n 1^T in every row, so the stiffening is
    # -2 g1_coef mu 11^T / n: along the common mode only, none for the other n-1 modes
    Kl = S.open_loop_joint_stiffness(LUMPED, jnp.zeros(n), jnp.array([10.0, 10.0]))
    expect = (float(ROBOT.alpha1) - 2 * float(ROBOT.g1_coef) * 10.0 / n) * np.ones((n, n)) + float(ROBOT.alpha2) * np.eye(n)
    np.testing.assert_allclose(Kl, expect, rtol=1e-10)


@pytest.mark.parametrize("theta_deg,gamma,tau2", [(8.0, 5.0, 0.0), (-5.0, 0.3, 9.0), (12.0, 20.0, 3.0)])
def test_closed_loop_K_closed_forms(theta_deg, gamma, tau2):
    n = ROBOT.n
    ones = np.ones((n, n))
    # lumped input model, model = plant: exactly the paper's K_O = gamma 11^T + alpha2 I
    c = _ctrl(LUMPED, theta_deg, gamma, tau2=tau2)
    stl = S.closed_loop_tip_stiffness(LUMPED, c)
    np.testing.assert_allclose(stl.q, c.q_ref, atol=1e-12)
    np.testing.assert_allclose(stl.K, tj.closed_loop_stiffness(c), rtol=1e-10, atol=1e-10)
    # per-link plant (derived in _stiffness): K_O + s (I - 11^T/n), s = -g1_coef cos(theta) (u1 + u2)
    c = _ctrl(ROBOT, theta_deg, gamma, tau2=tau2)
    st = S.closed_loop_tip_stiffness(ROBOT, c)
    np.testing.assert_allclose(st.q, c.q_ref, atol=1e-12)
    u = np.asarray(tj.equilibrium_tensions(c))
    s = -float(ROBOT.g1_coef) * math.cos(math.radians(theta_deg)) * u.sum()
    expect = np.asarray(tj.closed_loop_stiffness(c)) + s * (np.eye(n) - ones / n)
    np.testing.assert_allclose(st.K, expect, rtol=1e-10, atol=1e-9)
    # K_T from the 2x2 compliance along the tip normal; Cartesian stiffness inverts it
    C = np.asarray(st.compliance)
    nrm = np.array([-math.sin(n * math.radians(theta_deg)), math.cos(n * math.radians(theta_deg))])
    np.testing.assert_allclose(float(st.K_T), 1.0 / (nrm @ C @ nrm), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(st.cartesian_stiffness) @ C, np.eye(2), atol=1e-9)


def test_K_T_of_gamma_closed_form_and_saturation():
    # With K = (n gamma + alpha2) 11^T/n + (alpha2 + s) P, P = I - 11^T/n:
    # 1/K_T = (n_perp^T J 1)^2 / (n (n gamma + alpha2)) + n_perp^T J P J^T n_perp / (alpha2 + s),
    # so K_T(gamma) is not affine: it rises to the finite limit (alpha2 + s) / (n^T J P J^T n).
    n = ROBOT.n
    th = math.radians(8.0)
    q = th * jnp.ones(n)
    J = np.asarray(tj.tip_jacobian(ROBOT, q))
    nrm = np.asarray(S.transverse_direction(q))
    P = np.eye(n) - np.ones((n, n)) / n
    u = np.asarray(tj.equilibrium_tensions(_ctrl(ROBOT, 8.0, 1.0)))
    s = -float(ROBOT.g1_coef) * math.cos(th) * u.sum()
    a2 = float(ROBOT.alpha2)
    a = (nrm @ J @ np.ones(n)) ** 2 / n
    b = nrm @ J @ P @ J.T @ nrm
    gammas = (0.1, 1.0, 10.0, 1e3, 1e5)
    kts = np.array([float(S.transverse_stiffness(ROBOT, _ctrl(ROBOT, 8.0, g))) for g in gammas])
    expect = np.array([1.0 / (a / (n * g + a2) + b / (a2 + s)) for g in gammas])
    np.testing.assert_allclose(kts, expect, rtol=1e-9)
    assert np.all(np.diff(kts) > 0)
    np.testing.assert_allclose(kts[-1], (a2 + s) / b, rtol=1e-3)


def test_implicit_gradients_match_finite_differences():
    # A plant that differs from the controller's model: the equilibrium moves off q_star,
    # so d K_T / d gain goes through the implicit function theorem.
    plant = tj.Robot.paper(alpha1=9.5, g0=1.1)
    c0 = tj.Controller.for_robot(ROBOT, theta_ref=math.radians(8.0), gamma=3.0, K_d=1.0, tau2=2.0)
    q = S.closed_loop_tip_stiffness(plant, c0).q
    assert float(jnp.max(jnp.abs(q - c0.q_ref))) > 1e-3
    assert float(jnp.max(jnp.abs(S.closed_loop_static_force(plant, c0, q)))) < 1e-12

    # kappa1 = dK_T/dgamma by implicit differentiation, against central differences
    K_T, k1, k2 = S.kappa_linearisation(plant, c0)
    h = 1e-4
    fd = (S.transverse_stiffness(plant, eqx.tree_at(lambda cc: cc.gamma, c0, 3.0 + h))
          - S.transverse_stiffness(plant, eqx.tree_at(lambda cc: cc.gamma, c0, 3.0 - h))) / (2 * h)
    np.testing.assert_allclose(k1, fd, rtol=1e-6)
    np.testing.assert_allclose(k1 * 3.0 + k2, K_T, rtol=1e-12)


def test_equilibrium_under_tip_force_is_linearised_by_K():
    c = _ctrl(ROBOT, 8.0, 5.0)
    st = S.closed_loop_tip_stiffness(ROBOT, c)
    f = 1e-4 * st.n_perp
    eq = S.closed_loop_tip_stiffness(ROBOT, c, f)  # same compiled solve, shifted equilibrium
    assert float(jnp.max(jnp.abs(S.closed_loop_static_force(ROBOT, c, eq.q, f)))) < 1e-12
    dq = np.asarray(eq.q - st.q)
    np.testing.assert_allclose(dq, np.linalg.solve(np.asarray(st.K), np.asarray(st.J).T @ np.asarray(f)), rtol=1e-3)
    d = float(st.n_perp @ (tj.tip_pose(ROBOT, eq.q)[:2] - tj.tip_pose(ROBOT, st.q)[:2]))
    np.testing.assert_allclose(1e-4 / d, st.K_T, rtol=1e-3)
    # under a large tip force the equilibrium is not homogeneous and K is not symmetric
    # (G(q) u(q) is not a gradient): the general solve still predicts the deflection
    f0 = jnp.array([0.0, 0.5])
    ld = S.closed_loop_tip_stiffness(ROBOT, c, f0)
    assert float(ld.asymmetry) > 1e-3
    h = 1e-5
    q_p = S.closed_loop_tip_stiffness(ROBOT, c, f0 + h * ld.n_perp).q
    q_m = S.closed_loop_tip_stiffness(ROBOT, c, f0 - h * ld.n_perp).q
    d = float(ld.n_perp @ (tj.tip_pose(ROBOT, q_p)[:2] - tj.tip_pose(ROBOT, q_m)[:2])) / (2 * h)
    np.testing.assert_allclose(1.0 / d, float(ld.K_T), rtol=1e-5)
    Ksym = 0.5 * (ld.K + ld.K.T)
    kt_sym = float(S.tip_stiffness(ROBOT, ld.q, Ksym).K_T)
    assert abs(kt_sym / float(ld.K_T) - 1) > 10 * abs(1.0 / (d * float(ld.K_T)) - 1)  # symmetrising is wrong
    # open loop: residual of the root is zero, and u1 > u2 bends to +theta
    eq_o = S.open_loop_equilibrium(ROBOT, jnp.array([6.0, 5.0]))
    assert float(eq_o.residual) < 1e-12 and float(jnp.mean(eq_o.q)) > 0


# One compiled simulation serves all cases (same shapes, values differ).
@pytest.mark.parametrize(
    "theta_deg,gamma,K_d,model_alpha1",
    [(5.0, 1.0, 0.05, None), (8.0, 5.0, 0.2, None), (12.0, 15.0, 0.5, None), (8.0, 3.0, 0.1, 9.5)],
)
def test_virtual_stiffness_experiment_matches_K_T(theta_deg, gamma, K_d, model_alpha1):
    plant = ROBOT if model_alpha1 is None else tj.Robot.paper(alpha1=model_alpha1)
    c = _ctrl(ROBOT, theta_deg, gamma, K_d=K_d)
    ana = S.closed_loop_tip_stiffness(plant, c)
    v = S.virtual_stiffness_experiment(plant, c, force=0.005, t_rest=3.0, t_load=3.0)
    assert bool(v.ok)
    assert float(v.speed_rest) < 1e-6 and float(v.speed_loaded) < 1e-6
    np.testing.assert_allclose(v.direction, ana.n_perp, atol=1e-6)
    np.testing.assert_allclose(float(v.K_T), float(ana.K_T), rtol=0.01)


def test_fit_kappa_recovers_and_reproduces_paper_fit():
    g = jnp.linspace(0.1, 10.0, 11)
    k1, k2, rms = S.fit_kappa(g, 0.03 * g + 0.2)
    np.testing.assert_allclose([k1, k2, rms], [0.03, 0.2, 0.0], atol=1e-12)
    data = np.loadtxt(DATA / "closedloop_stiffness_vs_gamma_8deg.csv", delimiter=",", skiprows=1)
    k1, k2, _ = S.fit_kappa(data[:, 0], data[:, 1])
    # the paper's caption for fig. stiffness_8deg: kappa1 = 0.0288, kappa2 = 0.2332
    np.testing.assert_allclose([float(k1), float(k2)], [0.0288, 0.2332], atol=6e-4)
    mu = np.loadtxt(DATA / "openloop_stiffness_vs_mu.csv", delimiter=",", skiprows=1)
    k1, k2, _ = S.fit_kappa(mu[:, 0], mu[:, 1])  # the paper's fit: 0.02491 mu - 0.04697
    np.testing.assert_allclose([float(k1), float(k2)], [0.02491, -0.04697], atol=6e-4)


def test_assignability_prop2():
    th = math.radians(8.0)
    a = S.assignability(ROBOT, th * jnp.ones(ROBOT.n))
    assert bool(a.assignable) and float(a.tau2_min) == pytest.approx(0.0, abs=1e-9) and np.isinf(float(a.tau2_max))
    u = np.asarray(a.u)
    np.testing.assert_allclose(tj.input_matrix(ROBOT, th * jnp.ones(ROBOT.n)) @ u,
                               tj.potential_gradient(ROBOT, th * jnp.ones(ROBOT.n)), atol=1e-10)
    # negative bend: cable 2 must pull at least min_feasible_tau2
    b = S.assignability(ROBOT, -th * jnp.ones(ROBOT.n))
    c = tj.Controller.for_robot(ROBOT, theta_ref=-th)
    np.testing.assert_allclose(float(b.tau2_min), float(tj.min_feasible_tau2(c)), rtol=1e-9)
    # with a tension limit below what is needed, nothing holds it
    assert not bool(S.assignability(ROBOT, th * jnp.ones(ROBOT.n), u_max=5.0).assignable)
    # a single bent joint needs a negative tension (in range of G, but infeasible)
    assert not bool(S.assignability(ROBOT, jnp.array([0.1, 0, 0, 0, 0, 0.0])).assignable)
