"""State-dependent tip forces: ContactForce / StateTipForce in the core simulator."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tendon_jax as tj


def _wall_at(robot, theta_deg, k=200.0, d=0.0):
    y = float(tj.tip_pose(robot, jnp.full((robot.n,), math.radians(theta_deg)))[1])
    return tj.ContactForce(wall_point=[0.0, y], normal=[0.0, -1.0], stiffness=k, damping=d)


def test_contact_force_law_and_bad_input():
    wall = tj.ContactForce([0.0, 0.1], [0.0, -2.0], stiffness=500.0, damping=1.0)
    assert np.allclose(wall.normal, [0.0, -1.0])  # normalised
    # 1 mm inside, moving further in at 10 mm/s: 500 * 1e-3 + 1 * 1e-2
    f = wall(0.0, jnp.array([0.2, 0.101]), jnp.array([0.0, 0.01]))
    assert np.allclose(f, [0.0, -0.51])
    assert np.allclose(wall(0.0, jnp.array([0.2, 0.099]), jnp.array([0.0, 0.01])), 0.0)  # outside
    # a fast release: the damper would pull; the foam only pushes
    assert np.allclose(wall(0.0, jnp.array([0.2, 0.101]), jnp.array([0.0, -1.0])), 0.0)
    assert float(wall.energy(jnp.array([0.2, 0.102]))) == pytest.approx(0.5 * 500.0 * 0.002**2)
    with pytest.raises(ValueError, match="normal"):
        tj.ContactForce([0.0, 0.0], [0.0, 0.0], 1.0)
    with pytest.raises(ValueError, match="stiffness"):
        tj.ContactForce([0.0, 0.0], [0.0, 1.0], -1.0)
    with pytest.raises(ValueError, match="damping"):
        tj.ContactForce([0.0, 0.0], [0.0, 1.0], 1.0, damping=-0.5)


def test_state_tip_force_equals_contact_and_time_callables_still_work():
    robot = tj.Robot.paper()
    wall = _wall_at(robot, 4.0, k=300.0, d=1.5)
    same = tj.StateTipForce(lambda t, x, v: wall(t, x, v))
    q = jnp.full((6,), math.radians(5.0))
    qd = jnp.full((6,), 0.1)
    f1 = tj.tip_force_at(robot, wall, 0.0, q, qd)
    assert float(jnp.linalg.norm(f1)) > 0
    assert np.allclose(f1, tj.tip_force_at(robot, same, 0.0, q, qd))
    # a plain callable is time-only; a constant is a constant
    assert np.allclose(tj.tip_force_at(robot, lambda t: jnp.array([t, 0.0]), 2.0, q, qd), [2.0, 0.0])
    assert np.allclose(tj.tip_force_at(robot, jnp.array([0.1, 0.2]), 0.0, q, qd), [0.1, 0.2])


def test_contact_energy_is_conserved_without_damping_and_dissipated_with_it():
    """u = 0, D = 0, d = 0: H + k delta^2 / 2 is conserved through impacts; with d > 0 it decays."""
    robot = tj.Robot.paper(damping=0.0)
    y0 = tj.initial_state(robot, q=0.0, q_dot=1.0)  # bending towards +y at 1 rad/s per joint
    ts = jnp.linspace(0.0, 0.06, 61)
    opts = tj.SolverOptions(rtol=1e-7, atol=1e-10)

    def energy(wall, tr):
        h = jax.vmap(lambda q, p: tj.hamiltonian(robot, q, p))(tr.q, tr.p)
        return np.asarray(h + jax.vmap(wall.energy)(tr.tip[:, :2]))

    wall = _wall_at(robot, 1.0, k=2000.0)
    tr = tj.simulate_open_loop(robot, jnp.zeros(2), ts, y0, tip_force=wall, options=opts)
    pen = np.asarray(wall.penetration(tr.tip[:, :2]))
    hit = int(np.argmax(pen > 1e-3))
    assert pen[hit] > 1e-3 and np.any(pen[hit:] < 0)  # it hits the wall and later comes off it
    e = energy(wall, tr)
    assert np.max(np.abs(e - e[0])) < 1e-5 * e[0]
    soft = _wall_at(robot, 1.0, k=2000.0, d=5.0)
    tr_d = tj.simulate_open_loop(robot, jnp.zeros(2), ts, y0, tip_force=soft, options=opts)
    e_d = energy(soft, tr_d)
    assert np.all(np.diff(e_d) <= 1e-6 * e_d[0])  # non-increasing up to the solver tolerance
    assert e_d[-1] < 0.9 * e[0]


@pytest.mark.parametrize("rate", [0.0, 20.0])  # the continuous loop: ~15 s on 2 cores
def test_closed_loop_rest_in_contact_matches_static_balance(rate):
    """Target beyond a foam wall: the simulated rest penetration equals an independent root find."""
    from scipy.optimize import brentq

    robot = tj.Robot.paper()
    ctrl = tj.Controller.for_robot(robot, theta_ref=math.radians(6.0), gamma=2.0, K_d=0.01)
    wall = _wall_at(robot, 5.0, k=200.0, d=2.0)
    ts = jnp.linspace(0.0, 3.0, 61)
    tr = tj.simulate_closed_loop(robot, ctrl, ts, rate=rate, tip_force=wall)
    assert bool(tr.ok)
    pen_sim = float(wall.penetration(tr.tip[-1, :2]))
    f_sim = np.asarray(tj.tip_force_history(robot, wall, tr))[-1]

    n = jnp.asarray(wall.normal)

    def resid(force):  # F = k * penetration(q_eq(F n)), q_eq from the static closed-loop balance
        q = tj.closed_loop_equilibrium(robot, ctrl, tip_force=force * n).q
        return force - 200.0 * float(wall.penetration(tj.tip_pose(robot, q)[:2]))

    pen0 = float(wall.penetration(tj.tip_pose(robot, ctrl.q_ref)[:2]))
    force = brentq(resid, 0.0, 200.0 * pen0, xtol=1e-12)
    assert pen_sim > 1e-3
    assert pen_sim == pytest.approx(force / 200.0, rel=2e-3)
    assert float(np.linalg.norm(f_sim)) == pytest.approx(force, rel=5e-3)
    assert np.allclose(f_sim / np.linalg.norm(f_sim), np.asarray(n))
