"""The rig plant: routing, one-sided elastic cables, statics, stiffness, the rig's control period, replay."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.optimize import brentq

import tendon_jax as tj
from tendon_jax._rig import stretch_of_tension, taut_offset_at, tension_of_stretch


def make_rig(input_model="per_link", sigma=0.0, knee=2e-4, lag=0.05):
    robot = tj.Robot.paper(alpha1=-0.3, alpha2=3.4, g0=0.029, g1_coef=-0.008, input_model=input_model)
    return tj.RigPlant(robot=robot, k_cable=[20000.0, 15000.0], taut_length=[0.2535, 0.2456], u_floor=1.6,
                       sigma=sigma, motor_lag=lag, knee=knee)


def held_command():
    """A length law whose difference leaves make_rig's cable 2 slack near 8 deg, so that a drive
    offset of both commands (``tendon_jax._rig.drive_offset``) holds the set-point: with the
    paper's b_diff (0.56 N) this rig's cable 2 stays taut at every common offset and none does."""
    return tj.LengthCommand(k_taut=436.4, L_taut0=0.2485, k_diff=223.8, b_diff=5.0)


@pytest.mark.parametrize("input_model", ["per_link", "lumped"])
def test_virtual_work_path_derivative_is_minus_G(input_model):
    # dL_j/dq = -G_j(q): a tension u_j does work -u_j dP_j, so G u is the generalised force.
    rig = make_rig(input_model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = jnp.asarray(rng.uniform(-0.3, 0.3, rig.n))
        dP = jax.jacfwd(lambda qq: tj.cable_path_change(rig.robot, qq))(q)
        np.testing.assert_allclose(np.asarray(dP), -np.asarray(tj.input_matrix(rig.robot, q)).T, atol=1e-14)
    # and the sign convention: cable 1 shortens when the robot bends towards +theta
    d = np.asarray(tj.cable_path_change(rig.robot, 0.05 * jnp.ones(rig.n)))
    assert d[0] < 0 < d[1]


def test_cable_is_one_sided_spring_and_inverse():
    rig = make_rig()
    s = jnp.array([-5e-3, 10e-3])
    u = np.asarray(tension_of_stretch(rig, s))
    assert u[0] == pytest.approx(1.6, abs=1e-9)  # slack: the residual tension only
    assert u[1] == pytest.approx(1.6 + 15000.0 * 10e-3, rel=1e-6)  # taut: Hooke
    back = np.asarray(stretch_of_tension(rig, jnp.array([5.0, 40.0])))
    np.testing.assert_allclose(np.asarray(tension_of_stretch(rig, jnp.asarray(back))), [5.0, 40.0], rtol=1e-10)


def test_one_knee_per_cable_and_its_params_file_round_trip():
    """A (2,) knee: each cable its own softplus width (numpy reference), one number in the file
    when both are equal (every file before per-cable knees), a list of 2 otherwise."""
    from tendon_jax._rig import rig_from_dict, rig_to_dict
    from tendon_jax._rig_identify import Structure

    rig = make_rig(knee=[2e-4, 2e-3])
    s = np.array([1e-4, 1e-4])
    w = np.array([2e-4, 2e-3])
    want = 1.6 + np.array([20000.0, 15000.0]) * w * np.log1p(np.exp(s / w))
    np.testing.assert_allclose(np.asarray(tension_of_stretch(rig, jnp.asarray(s))), want, rtol=1e-12)
    d = rig_to_dict(rig)
    assert d["knee"] == [2e-4, 2e-3]
    np.testing.assert_array_equal(np.asarray(rig_from_dict(rig.robot, d).knee), w)
    assert rig_to_dict(make_rig(knee=[3e-4, 3e-4]))["knee"] == 3e-4
    with pytest.raises(ValueError, match="knee"):
        rig_from_dict(rig.robot, {**d, "knee": [1e-4]})
    with pytest.raises(ValueError, match="knee"):
        make_rig(knee=[1e-4, 2e-4, 3e-4])
    with pytest.raises(ValueError, match="knee2"):
        Structure(knee2=True)


def test_substeps_travel_with_the_rig_into_replays_and_params_files():
    """RigPlant.substeps (static, default 8) is what rig_replay and rig_closed_loop take by default;
    a params file writes it only when it is not 8 and reads it back; a bad value is refused."""
    import dataclasses

    from tendon_jax._rig import rig_from_dict, rig_to_dict

    rig = make_rig(sigma=0.2)
    fine = dataclasses.replace(rig, substeps=32)
    t = jnp.arange(0.0, 1.0, 0.05)
    cmds = jnp.where((t >= 0.2)[:, None], jnp.array([0.2440, 0.2560]), jnp.array([0.2490, 0.2540]))
    np.testing.assert_array_equal(np.asarray(tj.rig_replay(fine, t, cmds).theta),
                                  np.asarray(tj.rig_replay(rig, t, cmds, substeps=32).theta))
    assert not np.array_equal(np.asarray(tj.rig_replay(rig, t, cmds).theta), np.asarray(tj.rig_replay(fine, t, cmds).theta))
    assert "substeps" not in rig_to_dict(rig) and rig_to_dict(fine)["substeps"] == 32
    assert rig_from_dict(rig.robot, rig_to_dict(fine)).substeps == 32
    assert rig_from_dict(rig.robot, rig_to_dict(rig)).substeps == 8
    for bad in (0, 2.5, True, 5000):
        with pytest.raises(ValueError, match="substeps"):
            rig_from_dict(rig.robot, {**rig_to_dict(rig), "substeps": bad})
    with pytest.raises(ValueError, match="substeps"):
        dataclasses.replace(rig, substeps=0)


def test_home_is_where_a_closed_loop_starts_and_travels_in_params_files():
    """RigPlant.home: rig_closed_loop starts at rest there by default (the same trajectory as
    lengths0 = home), without it at the zero-tension command; an explicit lengths0 wins; a params
    file writes it only when set and reads it back; a bad value is refused, naming rig.home."""
    import dataclasses

    from tendon_jax._rig import rig_from_dict, rig_to_dict

    rig = make_rig(sigma=0.2)
    ctrl = tj.paper_controller(math.radians(5.0), 1.0, 0.1, n=rig.n)
    cmd = held_command()
    zero = np.asarray(cmd.lengths(jnp.zeros(2)))
    home = np.array([0.2520, 0.2520])  # both cables paid out past the zero-tension command
    homed = dataclasses.replace(rig, home=home)
    a = tj.rig_closed_loop(homed, ctrl, cmd, 1.0, 18.0)
    b = tj.rig_closed_loop(rig, ctrl, cmd, 1.0, 18.0, lengths0=jnp.asarray(home))
    c = tj.rig_closed_loop(rig, ctrl, cmd, 1.0, 18.0)
    np.testing.assert_array_equal(np.asarray(a.theta), np.asarray(b.theta))
    np.testing.assert_allclose(np.asarray(a.lengths[0]), home, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(c.lengths[0]), zero, rtol=0, atol=1e-15)
    assert float(a.theta[0]) == pytest.approx(float(tj.static_theta(rig, jnp.asarray(home), 0.0)), abs=1e-9)
    assert abs(float(a.theta[5]) - float(c.theta[5])) > 1e-4  # where the loop starts shows
    d = tj.rig_closed_loop(homed, ctrl, cmd, 1.0, 18.0, lengths0=jnp.asarray(zero))
    np.testing.assert_array_equal(np.asarray(d.theta), np.asarray(c.theta))
    assert "home" not in rig_to_dict(rig) and rig_to_dict(homed)["home"] == [0.252, 0.252]
    np.testing.assert_array_equal(np.asarray(rig_from_dict(rig.robot, rig_to_dict(homed)).home), home)
    assert rig_from_dict(rig.robot, rig_to_dict(rig)).home is None
    for bad in ([0.25], [0.25, -0.1], [0.25, "x"], 0.25, [0.25, float("nan")]):
        with pytest.raises(ValueError, match=r"rig\.home"):
            rig_from_dict(rig.robot, {**rig_to_dict(rig), "home": bad})
    with pytest.raises(ValueError, match="home: expected shape"):
        dataclasses.replace(rig, home=[0.25, 0.25, 0.25])


def test_command_lead_applies_each_recorded_command_early_and_travels_in_params_files():
    """RigPlant.command_lead (static, samples): rig_replay applies command k + lead at sample k, the
    last held (a numpy reference); 0 is the commands as stamped; a params file writes it only when
    nonzero and reads it back; a bad value is refused, naming the field."""
    import dataclasses

    from tendon_jax._rig import rig_from_dict, rig_to_dict

    rig = make_rig(sigma=0.2)
    t = jnp.arange(0.0, 1.0, 0.05)
    cmds = np.where((np.asarray(t) >= 0.2)[:, None], [0.2440, 0.2560], [0.2490, 0.2540])
    cmds[-3:] = [0.2470, 0.2550]  # a change near the end: the held tail is its last command
    ref = np.vstack([cmds[2:], cmds[-1:], cmds[-1:]])
    np.testing.assert_array_equal(np.asarray(tj.lead_commands(cmds, 2)), ref)
    np.testing.assert_array_equal(np.asarray(tj.lead_commands(np.stack([cmds, cmds]), 2)), np.stack([ref, ref]))
    np.testing.assert_array_equal(np.asarray(tj.lead_commands(cmds, 0)), cmds)
    led = dataclasses.replace(rig, command_lead=2)
    tr = tj.rig_replay(led, t, jnp.asarray(cmds))
    np.testing.assert_array_equal(np.asarray(tr.theta), np.asarray(tj.rig_replay(rig, t, jnp.asarray(ref)).theta))
    np.testing.assert_array_equal(np.asarray(tr.command), ref)
    assert not np.array_equal(np.asarray(tr.theta), np.asarray(tj.rig_replay(rig, t, jnp.asarray(cmds)).theta))
    # the drives and the robot start at rest at the first command as stamped (before the log began),
    # not at the first command as applied: here a step at the second sample, led by one
    step = cmds.copy()
    step[1:4] = [0.2440, 0.2560]
    led1 = dataclasses.replace(rig, command_lead=1)
    at_rest = tj.rig_replay(rig, t, jnp.asarray(tj.lead_commands(step, 1)), rest_command=jnp.asarray(step[0]))
    np.testing.assert_array_equal(np.asarray(tj.rig_replay(led1, t, jnp.asarray(step)).theta), np.asarray(at_rest.theta))
    assert float(at_rest.theta[0]) == pytest.approx(float(tj.static_theta(rig, jnp.asarray(step[0]), 0.0)), abs=1e-9)
    assert float(at_rest.lengths[0, 0]) == step[0, 0]  # the drives too
    assert "command_lead" not in rig_to_dict(rig) and rig_to_dict(led)["command_lead"] == 2
    assert rig_from_dict(rig.robot, rig_to_dict(led)).command_lead == 2
    assert rig_from_dict(rig.robot, rig_to_dict(rig)).command_lead == 0
    for bad in (-1, 1.0, True, 1000):
        with pytest.raises(ValueError, match=r"rig\.command_lead"):
            rig_from_dict(rig.robot, {**rig_to_dict(rig), "command_lead": bad})
    with pytest.raises(ValueError, match="lead: expected an integer >= 0"):
        tj.lead_commands(cmds, -1)
    with pytest.raises(ValueError, match="not shorter than the 20 commands"):
        tj.lead_commands(cmds, 20)


def test_progressive_taut_branch_stiffens_with_stretch_and_inverts():
    """k_progressive: u = u_floor + k e + kp e^2 / 2 on e = w softplus(s / w) (numpy reference),
    stiffness k + kp e once taut; the inverse recovers the stretch; 0 is the linear branch to the
    last bit; the params file writes it only when nonzero and reads files without it."""
    from tendon_jax._rig import rig_from_dict, rig_to_dict

    lin = make_rig()
    rig = eqx.tree_at(lambda r: r.k_progressive, lin, jnp.asarray(2e6))
    s = np.array([-5e-3, 4e-3])
    w = 2e-4
    e = w * np.log1p(np.exp(s / w))
    want = 1.6 + np.array([20000.0, 15000.0]) * e + 0.5 * 2e6 * e**2
    np.testing.assert_allclose(np.asarray(tension_of_stretch(rig, jnp.asarray(s))), want, rtol=1e-12)
    k_tangent = np.asarray(jax.jacfwd(lambda x: tension_of_stretch(rig, x))(jnp.asarray(s)))[1, 1]
    assert k_tangent == pytest.approx(15000.0 + 2e6 * e[1], rel=1e-6)  # 15 N/mm + 8 N/mm at 4 mm
    back = np.asarray(stretch_of_tension(rig, jnp.array([5.0, 40.0])))
    np.testing.assert_allclose(np.asarray(tension_of_stretch(rig, jnp.asarray(back))), [5.0, 40.0], rtol=1e-10)
    zero = eqx.tree_at(lambda r: r.k_progressive, lin, jnp.asarray(0.0))
    ss = jnp.asarray([1e-4, 3e-3])
    np.testing.assert_array_equal(np.asarray(tension_of_stretch(zero, ss)), np.asarray(tension_of_stretch(lin, ss)))
    assert "k_progressive" not in rig_to_dict(lin)
    d = rig_to_dict(rig)
    assert d["k_progressive"] == 2e6
    assert float(rig_from_dict(rig.robot, d).k_progressive) == 2e6
    assert float(rig_from_dict(lin.robot, rig_to_dict(lin)).k_progressive) == 0.0
    with pytest.raises(ValueError, match="k_progressive"):
        rig_from_dict(rig.robot, {**d, "k_progressive": -1.0})
    with pytest.raises(ValueError, match="unknown field"):
        rig_from_dict(rig.robot, {**d, "k_progresive": 1.0})


def _uniform_residual_numpy(theta, L, p):
    # independent re-implementation of the uniform statics: row i of -grad U + G u at q = theta 1
    n, g0, g1, a1, a2 = 6, 0.029, -0.008, p.get("a1", -0.3), 3.4
    k1, k2 = p.get("k", (20000.0, 15000.0))
    dP1 = -(g0 * n * theta + g1 * n * (1 - math.cos(theta)))
    dP2 = g0 * n * theta - g1 * n * (1 - math.cos(theta))
    w = p["knee"]
    sp = lambda x: w * math.log1p(math.exp(x / w)) if x / w < 50 else x  # noqa: E731
    u1 = 1.6 + k1 * sp(0.2535 + dP1 - L[0])
    u2 = 1.6 + k2 * sp(0.2456 + dP2 - L[1])
    return -(a1 * math.sin(n * theta) + a2 * theta) + (g0 + g1 * math.sin(theta)) * u1 + (g1 * math.sin(theta) - g0) * u2


@pytest.mark.parametrize("L", [(0.2490, 0.2540), (0.2387, 0.2611), (0.2300, 0.2700)])
def test_static_theta_matches_independent_root(L):
    rig = make_rig()
    th = float(tj.static_theta(rig, jnp.asarray(L)))
    ref = brentq(_uniform_residual_numpy, -0.5, 0.8, args=(L, {"knee": 2e-4}), xtol=1e-14)
    assert th == pytest.approx(ref, abs=1e-9)
    r = tj.rig_static_residual(rig, th * jnp.ones(rig.n), jnp.asarray(L))
    assert float(jnp.max(jnp.abs(r))) < 1e-9


def test_static_tensions_along_a_sweep_follow_their_branch_and_snap_through_at_its_fold():
    """Soft cables on a non-convex U (alpha1 = -2.8): three equilibria while cable 1 is shortened
    by up to 28 mm, one beyond (the near-straight branch folds). Solved by continuation, the sweep
    stays on the branch it starts on (each point the independent root nearest the previous one:
    the near branch from the default start, the bent one from theta0 = 0.4) and, past the fold,
    takes the one root left, as the rig snaps through. A fixed start (``static_tensions``) agrees
    before the fold and is no equilibrium after it (plain Newton stalls)."""
    robot = tj.Robot.paper(alpha1=-2.8, alpha2=3.4, g0=0.029, g1_coef=-0.008)
    rig = tj.RigPlant(robot=robot, k_cable=[1000.0, 1000.0], taut_length=[0.2535, 0.2456], u_floor=1.6,
                      sigma=0.0, motor_lag=0.05, knee=2e-4)
    p = {"knee": 2e-4, "a1": -2.8, "k": (1000.0, 1000.0)}
    L = np.stack([0.2535 - 2e-3 * np.arange(20), np.full(20, 0.2456)], 1)
    grid = np.linspace(-0.6, 0.7, 1301)
    roots = []
    for l in L:
        r = np.array([_uniform_residual_numpy(t, l, p) for t in grid])
        i = np.nonzero(np.diff(np.sign(r)) != 0)[0]
        roots.append(np.array([brentq(_uniform_residual_numpy, grid[j], grid[j + 1], args=(l, p), xtol=1e-14) for j in i]))
    n_roots = [len(r) for r in roots]
    assert n_roots == [3] * 15 + [1] * 5, n_roots

    def follows(th, start):
        prev = start
        for t, rr in zip(np.asarray(th), roots):
            assert t == pytest.approx(rr[np.argmin(np.abs(rr - prev))], abs=1e-9)
            prev = t

    th_near, u_near = tj.static_tensions_along(rig, jnp.asarray(L))
    follows(th_near, 0.05)
    assert np.all(np.asarray(th_near)[:15] < 0) and np.all(np.asarray(th_near)[15:] > math.radians(15))  # the snap
    th_bent, _ = tj.static_tensions_along(rig, jnp.asarray(L), theta0=0.4)
    follows(th_bent, 0.4)
    assert np.all(np.asarray(th_bent) > math.radians(15))
    fixed_th, fixed_u = jax.vmap(lambda l: tj.static_tensions(rig, l))(jnp.asarray(L))
    np.testing.assert_allclose(np.asarray(th_near)[:15], np.asarray(fixed_th)[:15], atol=1e-12)
    np.testing.assert_allclose(np.asarray(u_near)[:15], np.asarray(fixed_u)[:15], atol=1e-9)
    stalled = [abs(_uniform_residual_numpy(float(t), l, p)) for t, l in zip(np.asarray(fixed_th)[15:], L[15:])]
    assert min(stalled) > 1e-3

    # the derivative through the retry (past the fold) and through the continued Newton (before it):
    # jacfwd in alpha2 against central differences of the independent root
    def theta_of(a2):
        r = eqx.tree_at(lambda x: x.robot.alpha2, rig, a2)
        return tj.static_tensions_along(r, jnp.asarray(L))[0]

    d = np.asarray(jax.jacfwd(theta_of)(jnp.asarray(3.4)))
    h = 1e-5
    for i in (10, 17):
        def root(a2, i=i):
            def f(t):
                q = dict(p)
                return _uniform_residual_numpy(t, L[i], q) + (3.4 - a2) * t  # alpha2 enters as -alpha2 theta
            t0 = float(np.asarray(th_near)[i])
            return brentq(f, t0 - 0.05, t0 + 0.05, xtol=1e-15)
        fd = (root(3.4 + h) - root(3.4 - h)) / (2 * h)
        assert d[i] == pytest.approx(fd, rel=1e-5)


def test_calibration_branches_come_out_of_the_model():
    # A load-cell sweep as in the paper's calibration: shorten one drive by 2 mm steps, lengthen
    # the other by 1.9 mm: the shortened cable gives a taut branch (slope below k: part of the
    # shortening bends the robot), the lengthened one a flat slack branch at the residual tension.
    rig = make_rig()
    k = np.arange(1, 15)
    L = np.stack([0.252 - 2e-3 * k, 0.252 + 1.9e-3 * k], 1)
    th, u = jax.vmap(lambda l: tj.static_tensions(rig, l))(jnp.asarray(L))
    u = np.asarray(u)
    assert np.all(np.diff(np.asarray(th)) > 0)
    slope = -np.polyfit(L[:, 0], u[:, 0], 1)[0]
    assert 0 < slope < 20000.0
    np.testing.assert_allclose(u[:, 1], 1.6, atol=1e-2)  # flat: the residual tension (within 10 mN)


def _tip_equilibrium(rig, ctrl, command, f, q0, reading="angle"):
    # independent n-dim root find of the closed loop under a tip force (no linearisation)
    def fn(q, _):
        L = tj.commanded_lengths(ctrl, command, tj.tracker_theta(rig.robot, q, reading))
        return tj.rig_static_residual(rig, q, L, f)

    return optx.root_find(fn, optx.Newton(rtol=1e-10, atol=1e-12), q0, max_steps=200, throw=False).value


@pytest.mark.parametrize("reading", ["angle", "position"])
def test_closed_loop_stiffness_equals_finite_force_response(reading):
    rig = make_rig(sigma=0.0)
    ctrl = tj.paper_controller(math.radians(8), gamma=3.0)
    command = tj.LengthCommand.paper(L_taut0=0.2485)
    est = None if reading == "angle" else tj.Estimator(tip_reading=reading)
    K_T, th = tj.rig_closed_loop_stiffness(rig, ctrl, command, at="steady_state", estimator=est)
    q0 = th * jnp.ones(rig.n)
    n_perp = np.asarray(tj.transverse_direction(q0))
    eps = 1e-4  # N
    q1 = _tip_equilibrium(rig, ctrl, command, jnp.asarray(eps * n_perp), q0, reading)
    q2 = _tip_equilibrium(rig, ctrl, command, jnp.asarray(-eps * n_perp), q0, reading)
    x = lambda q: np.asarray(tj.tip_pose(rig.robot, q))[:2]  # noqa: E731
    delta = (x(q1) - x(q2)) @ n_perp / 2
    assert float(K_T) == pytest.approx(eps / delta, rel=1e-5)


def test_tracker_theta_readings_agree_on_an_equal_bend_and_match_the_hardware_estimate():
    # The pose -> theta estimate the rig's loop sees (Estimator.tip_reading) against the device
    # layer's own (numpy Gauss-Newton, what AuroraTracker(method="position") runs on the hardware).
    from tendon_jax.device import theta_from_pose
    from tendon_jax.device._aurora import pose_for_theta, theta_from_position

    robot = tj.Robot.paper(6)
    lengths = np.asarray(robot.lengths)
    assert lengths[0] != lengths[1]  # unequal links: the chord's direction alone is not exact
    for th in (0.0, math.radians(3.0), math.radians(-9.0)):
        q = th * jnp.ones(6)
        for reading in ("angle", "position"):
            assert float(tj.tracker_theta(robot, q, reading)) == pytest.approx(th, abs=1e-13)
        est = theta_from_pose(pose_for_theta(lengths, th), np.eye(4), lengths)
        assert est["theta_position"] == pytest.approx(th, abs=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(5):  # unequal bends: the tip pushed, the links bent unequally
        q = math.radians(8.0) + rng.normal(0.0, math.radians(1.5), 6)
        phi = np.cumsum(q)
        xy = (np.sum(lengths * np.cos(phi)), np.sum(lengths * np.sin(phi)))
        ref, _ = theta_from_position(lengths, xy, theta0=0.1)
        assert float(tj.tracker_theta(robot, jnp.asarray(q), "position")) == pytest.approx(ref, abs=1e-12)
        assert float(tj.tracker_theta(robot, jnp.asarray(q), "angle")) == pytest.approx(np.mean(q), abs=1e-15)
    # its gradient (what the closed-loop stiffness linearises) against central differences of
    # the hardware's estimate; a push (dq_i ~ the lever arm to the tip) reads larger by position
    q0 = np.full(6, math.radians(8.0))
    grad = np.asarray(jax.grad(lambda qq: tj.tracker_theta(robot, qq, "position"))(jnp.asarray(q0)))

    def hw(q):
        phi = np.cumsum(q)
        return theta_from_position(lengths, (np.sum(lengths * np.cos(phi)), np.sum(lengths * np.sin(phi))), 0.14)[0]

    h = 1e-6
    fd = np.array([(hw(q0 + h * e) - hw(q0 - h * e)) / (2 * h) for e in np.eye(6)])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-9)
    lever = np.cumsum(lengths[::-1])[::-1]  # joint i's distance to the tip (straight chain)
    assert grad @ lever > 1.1 * np.mean(lever)  # the angle reading's response is mean(lever)
    with pytest.raises(ValueError, match="tip_reading"):
        tj.Estimator(tip_reading="pose")
    with pytest.raises(ValueError, match="tip_reading"):
        tj.tracker_theta(robot, q0, "pose")


def test_stiffness_vs_gamma_pads_to_one_program_and_returns_each_gamma_unpadded():
    # every call up to GAMMA_BATCH gammas is the same compiled program (a tuning's grid and its
    # bisection's single points); each value is the point's own closed-loop stiffness
    from tendon_jax._cli_cache import _LOADED
    from tendon_jax._rig_tune import GAMMA_BATCH, rig_stiffness_vs_gamma

    rig = make_rig(sigma=0.2)
    command = tj.LengthCommand.paper(L_taut0=0.2485)
    tpl = tj.paper_controller(math.radians(8), gamma=1.0)
    gs = np.array([0.3, 1.0, 3.0])
    K, th = rig_stiffness_vs_gamma(rig, tpl, command, gs)
    assert K.shape == th.shape == (3,)
    n_programs = len(_LOADED)
    for i, g in enumerate(gs):
        k1, th1 = rig_stiffness_vs_gamma(rig, tpl, command, np.array([g]))
        ref, _ = tj.rig_closed_loop_stiffness(rig, eqx.tree_at(lambda c: c.gamma, tpl, jnp.asarray(g)), command)
        assert k1.shape == (1,) and float(k1[0]) == pytest.approx(float(K[i]), rel=1e-12)
        assert float(K[i]) == pytest.approx(float(ref), rel=1e-9)
    K_full, _ = rig_stiffness_vs_gamma(rig, tpl, command, np.geomspace(0.1, 10.0, GAMMA_BATCH))
    assert K_full.shape == (GAMMA_BATCH,) and len(_LOADED) == n_programs  # no new program
    assert np.all(np.diff(np.asarray(K_full)) > 0)  # K_T rises with gamma on this rig
    with pytest.raises(ValueError, match="gammas"):
        rig_stiffness_vs_gamma(rig, tpl, command, np.array([]))


def test_tune_on_the_rig_refuses_a_set_point_whose_law_asks_for_a_negative_tension():
    # at theta* < 0 with tau2* = 0 the paper's law needs u1 < 0 (its length law would pay cable 1
    # out instead): refused before any solve, naming the tau2* that holds it; with that tau2* it tunes
    from tendon_jax._rig_tune import tune_gamma_rig

    rig = make_rig(sigma=0.2)
    command = tj.LengthCommand.paper(L_taut0=0.2485)
    tpl = tj.paper_controller(math.radians(-8), gamma=1.0)
    u = np.asarray(tj.equilibrium_tensions(tpl))
    assert u[0] < 0 <= u[1]  # the law itself, not the rig: an independent check of the premise
    res = tune_gamma_rig(rig, tpl, command, 300.0)
    need = float(tj.min_feasible_tau2(tpl))
    assert not res.feasible and math.isnan(res.gamma) and res.grid[0].size == 0
    assert "tau2 >= " in res.message and f"{need:.4g}" in res.message
    ok = tune_gamma_rig(rig, eqx.tree_at(lambda c: c.tau2, tpl, jnp.asarray(need + 1.0)), command, 300.0, grid=9)
    assert ok.grid[0].size == 9  # simulated: the set-point is held with that tau2*


def test_tune_on_the_rig_hits_the_target_and_reports_the_offset_and_tensions_at_its_gamma():
    # the section search (GAMMA_BATCH points a call) ends on the target, in a handful of calls of
    # the grid's program; the drive offset and tensions it returns are those the stiffness
    # command reports at that gamma (its own program, _rig_report)
    import tendon_jax._rig_tune as RT
    from tendon_jax._cli_analysis import _rig_report

    rig = make_rig(sigma=0.2)
    command = tj.LengthCommand.paper(L_taut0=0.2485)
    tpl = tj.paper_controller(math.radians(8), gamma=1.0)
    est = tj.Estimator(position_gain=2.0)
    calls = []
    real = RT._gamma_points

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(RT, "_gamma_points", counting)
        K_lo, K_hi = (float(RT.rig_stiffness_vs_gamma(rig, tpl, command, np.array([g]), est)[0][0]) for g in (0.1, 30.0))
        calls.clear()
        target = math.sqrt(K_lo * K_hi)
        res = RT.tune_gamma_rig(rig, tpl, command, target, estimator=est)
    assert res.feasible and res.K_T == pytest.approx(target, rel=RT.TARGET_RTOL)
    assert len(calls) <= 8  # the grid, 5 section steps, the point itself (a bisection took ~30)
    ref = _rig_report((rig, eqx.tree_at(lambda x: x.gamma, tpl, jnp.asarray(res.gamma)), command, est))
    assert res.K_T == pytest.approx(float(ref["K_T"]), rel=1e-9)
    assert res.drive_offset == pytest.approx(float(ref["b"]), abs=1e-12) and abs(res.drive_offset) > 0
    assert res.tensions == pytest.approx(tuple(float(x) for x in ref["u"]), rel=1e-9)
    bad = RT.tune_gamma_rig(rig, tpl, command, 1e4 * K_hi, estimator=est)  # beyond what gamma = 1000 reaches
    assert not bad.feasible and math.isnan(bad.drive_offset) and all(math.isnan(x) for x in bad.tensions)


def _synthetic_k(k_of_g, eig_of_g=None):
    # a stand-in for the rig's program: K_T(gamma) [N/m] given (and the least eigenvalue of the
    # loop's joint stiffness, default 1: stable), the rest zeros
    def points(rig, template, command, gammas, estimator=None):
        g = np.atleast_1d(np.asarray(gammas, float))
        return {"K_T": k_of_g(g), "theta": np.zeros_like(g), "drive_offset": np.zeros_like(g),
                "tensions": np.zeros((g.size, 2)), "eig_min": np.ones_like(g) if eig_of_g is None else eig_of_g(g)}
    return points


def test_tune_on_the_rig_falling_and_valley_shaped_stiffness_and_an_unstable_loop():
    # K_T(gamma) falling (600 - 100 log10 gamma: the target 500 at gamma = 10; before, only a rising
    # crossing bracketed, and this was refused as "jumps over it"), valley-shaped (400 + 50
    # log10(gamma)^2: 600 first at gamma = 0.01, the smallest gamma that reaches it), and a K_T > 0
    # where the loop's joint stiffness has a negative eigenvalue (unusable: refused, with why)
    import tendon_jax._rig_tune as RT

    tpl = tj.paper_controller(math.radians(8), gamma=1.0)
    falling = _synthetic_k(lambda g: 600.0 - 100.0 * np.log10(g))
    valley = _synthetic_k(lambda g: 400.0 + 50.0 * np.log10(g) ** 2)
    unstable = _synthetic_k(lambda g: 100.0 * g + 200.0, lambda g: np.where(g > 1.5, -3.0, 1.0))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(RT, "_gamma_points", falling)
        res = RT.tune_gamma_rig(None, tpl, None, 500.0)
        assert res.feasible and res.gamma == pytest.approx(10.0, rel=1e-8) and not res.monotone
        mp.setattr(RT, "_gamma_points", valley)
        res = RT.tune_gamma_rig(None, tpl, None, 600.0)
        assert res.feasible and res.gamma == pytest.approx(0.01, rel=1e-8)
        mp.setattr(RT, "_gamma_points", unstable)
        res = RT.tune_gamma_rig(None, tpl, None, 400.0)  # K_T 400 at gamma = 2, where K is unstable
        assert not res.feasible and "not reachable" in res.message and "[0.2001, 0.3] N/mm" in res.message
        res = RT.tune_gamma_rig(None, tpl, None, 300.0)  # at gamma = 1: stable
        assert res.feasible and res.gamma == pytest.approx(1.0, rel=1e-8)


def test_tune_kd_on_the_rig_never_picks_a_candidate_without_metrics():
    # a candidate whose overshoot is not a number (a degenerate step) ranks last: before, the
    # Python max(nan, x) kept the NaN for the first such candidate, np.argmin chose it, and the
    # spec was declared unmet although K_d = 1 meets it
    from tendon_jax._rig_tune import tune_kd_rig

    tpl = tj.paper_controller(math.radians(8), gamma=1.0)

    def runner(name, fn, args):  # the batch's metrics, given: overshoot 10 |log10 K_d| %, NaN below 0.05
        kd = np.asarray(args[3])
        z = np.zeros_like(kd)
        return {"overshoot_pct": np.where(kd < 0.05, np.nan, 10.0 * np.abs(np.log10(kd))),
                "settling_time": z + 0.1, "final_theta": z, "std_last": z}

    res = tune_kd_rig(None, tpl, None, overshoot_pct=5.0, settling_time=2.0, runner=runner)
    assert res.feasible and res.K_d == pytest.approx(1.0, rel=0.15) and res.overshoot_pct <= 5.0


def test_tune_on_the_rig_refuses_a_stiffness_of_an_unstable_loop():
    # a position gain of the wrong sign: K_T > 0 over gamma in [0.01, 1] on this rig, but K has a
    # negative eigenvalue there (before: "gamma = 0.522 gives K_T = 4 N/mm", min eig K -125 N m/rad)
    from tendon_jax._rig import rig_pushed_point
    from tendon_jax._rig_tune import tune_gamma_rig

    rig = make_rig(sigma=0.2)
    command = tj.LengthCommand.paper(L_taut0=0.2485)
    tpl = tj.paper_controller(math.radians(8), gamma=0.5)
    est = tj.Estimator(position_gain=-60.0)
    p = rig_pushed_point(rig, tpl, command, estimator=est, stability=True)
    assert float(p["K_T"]) > 0 and float(p["eig_min"]) < 0  # the premise, at gamma = 0.5
    res = tune_gamma_rig(rig, tpl, command, 4000.0, gamma_range=(0.01, 1.0), estimator=est)
    assert not res.feasible and math.isnan(res.gamma)
    assert "eigenvalue <= 0" in res.message or "eigenvalue of" in res.message, res.message


def test_tune_on_the_rig_brackets_around_gammas_without_a_stiffness_and_refuses_a_jump():
    # K_T(gamma) = 100 gamma + 200 N/m, without a value (no stable equilibrium) on 1.8 < gamma < 1.94,
    # inside the grid's bracket (1.54, 2.37) of the target 400 (gamma = 2): the search keeps those
    # points inside its bracket and ends at 2 (closing the bracket at the first of them, as a
    # bisection that counted NaN as "not below" did, would end at 1.8 with K_T 380). K_T that jumps
    # over the target (400 -> 500 at gamma = 2) is refused, naming where.
    import tendon_jax._rig_tune as RT

    tpl = tj.paper_controller(math.radians(8), gamma=1.0)
    gap = _synthetic_k(lambda g: np.where((g > 1.8) & (g < 1.94), np.nan, 100.0 * g + 200.0))
    jump = _synthetic_k(lambda g: 100.0 * g + np.where(g < 2.0, 200.0, 300.0))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(RT, "_gamma_points", gap)
        res = RT.tune_gamma_rig(None, tpl, None, 400.0)
        assert res.feasible and res.gamma == pytest.approx(2.0, rel=1e-8) and res.K_T == pytest.approx(400.0, rel=1e-9)
        mp.setattr(RT, "_gamma_points", jump)
        res = RT.tune_gamma_rig(None, tpl, None, 450.0)
    assert not res.feasible and math.isnan(res.gamma) and "jumps over it" in res.message
    assert "gamma = 2" in res.message  # the bracket closed on the jump


@pytest.mark.parametrize("share", [0.0, 1.0])
def test_stiffness_at_the_set_point_uses_the_drive_offset_that_holds_it_there(share):
    # at="set_point" linearises at theta* with the small drive offset b that makes theta* a
    # steady state (the robot sat at its set-point when pushed): on cable 1's command alone
    # (offset_share 0, the default) or on both (1: the mode in which the runs' zeros vary)
    from tendon_jax._rig import _transverse, drive_offset, offset_mode, taut_offset_at

    rig = eqx.tree_at(lambda r: r.offset_share, make_rig(sigma=0.2), jnp.asarray(share))
    ctrl = tj.paper_controller(math.radians(8), gamma=3.0)
    th = math.radians(8)
    paper = tj.LengthCommand.paper(L_taut0=0.2485)
    if share:
        # with the paper's length difference (b_diff 0.56 N) this rig's cable 2 stays taut at every
        # common offset and none holds theta*: NaN, not the last Newton iterate (which was b = 7.8 mm
        # with a 0.26 N m residual, both cables slack); a difference that leaves cable 2 slack has one
        assert math.isnan(float(taut_offset_at(rig, ctrl, paper, th)))
        assert math.isnan(float(tj.rig_closed_loop_stiffness(rig, ctrl, paper)[0]))
        command = held_command()
    else:
        command = paper
    b = float(taut_offset_at(rig, ctrl, command, th))
    off = drive_offset(b, share)
    r = tj.rig_static_residual(rig, th * jnp.ones(6), tj.commanded_lengths(ctrl, command, th) + off)
    assert float(jnp.max(jnp.abs(r))) < 1e-9 and abs(b) > 1e-5  # an offset was needed, and it holds theta*
    k_sp, th_sp = tj.rig_closed_loop_stiffness(rig, ctrl, command)
    assert float(th_sp) == pytest.approx(th) and float(k_sp) > 0
    # with that offset in the command, the steady-state reading at theta* is the same number
    K = tj.rig_joint_stiffness(rig, th * jnp.ones(6), lambda qq: tj.commanded_lengths(ctrl, command, jnp.mean(qq)) + off)
    assert float(_transverse(rig.robot, th * jnp.ones(6), K)) == pytest.approx(float(k_sp), rel=1e-12)
    assert np.asarray(off).tolist() == ([b, b] if share else [b, 0.0])
    assert offset_mode(share) == ("both cables' commands together" if share else "cable 1's command alone")
    # where no offset holds the set-point, NaN with either mode (here 30 deg, which the cables
    # cannot hold: before, the last Newton iterate, unchecked)
    far = tj.paper_controller(math.radians(30), gamma=3.0)
    assert math.isnan(float(taut_offset_at(rig, far, command, math.radians(30))))
    # the params file carries the mode (written only when not the default)
    from tendon_jax._rig import rig_from_dict, rig_to_dict

    d = rig_to_dict(rig)
    assert ("offset_share" in d) == bool(share)
    back = rig_from_dict(rig.robot, d)
    assert float(back.offset_share) == share


def test_drive_offset_is_found_in_float32_too():
    # the offset's residual test is by dtype (Newton's converged float32 residual is ~1e-7 N m,
    # above float64's 1e-9 tolerance: every set-point was NaN in float32 with one tolerance)
    from tendon_jax._rig import taut_offset_at

    with jax.enable_x64(False):
        rig = make_rig(sigma=0.2)
        ctrl = tj.paper_controller(math.radians(5), gamma=1.0)
        b = taut_offset_at(rig, ctrl, tj.LengthCommand.paper(L_taut0=0.2485), jnp.float32(math.radians(5)))
        assert b.dtype == jnp.float32 and math.isfinite(float(b))
    b64 = float(taut_offset_at(make_rig(sigma=0.2), tj.paper_controller(math.radians(5), gamma=1.0),
                               tj.LengthCommand.paper(L_taut0=0.2485), math.radians(5)))
    assert float(b) == pytest.approx(b64, abs=1e-6)


def test_friction_adds_load_proportional_joint_stiffness():
    rig0, rig1 = make_rig(sigma=0.0), make_rig(sigma=0.4)
    q = 0.1 * jnp.ones(6)
    L = jnp.array([0.240, 0.262])
    K0 = tj.rig_joint_stiffness(rig0, q, lambda qq: L)
    K1 = tj.rig_joint_stiffness(rig1, q, lambda qq: L)
    u = np.asarray(tj.cable_tensions(rig0, q, L))
    np.testing.assert_allclose(np.asarray(K1 - K0), 0.4 * u.sum() * np.eye(6), atol=1e-12)
    # and stiffening with the load in the open-loop experiment
    ks = [float(tj.rig_open_loop_stiffness(rig1, mu)) for mu in (5.0, 20.0, 40.0)]
    assert ks[0] < ks[1] < ks[2]


def test_closed_loop_reads_the_tracker_as_the_estimator_says():
    # Estimator.tip_reading in rig_closed_loop: the law sees the position estimate, which differs
    # from the tip angle / n only while the links bend unequally (the transient), so both loops
    # head for the same rest
    rig = make_rig()
    ctrl = tj.paper_controller(math.radians(5), gamma=1.0, K_d=0.5)
    command = tj.LengthCommand.paper(L_taut0=0.2485)
    a = tj.rig_closed_loop(rig, ctrl, command, 4.0, 18.0)
    p = tj.rig_closed_loop(rig, ctrl, command, 4.0, 18.0, estimator=tj.Estimator(tip_reading="position"))
    d = np.degrees(np.abs(np.asarray(p.theta - a.theta)))
    assert d.max() > 1e-3  # the transient: a different estimate, a different command
    assert d[-1] < 0.02 * d.max()


def test_closed_loop_steady_state_derivative_matches_central_differences():
    """d theta_ss / d L_taut0 by jax.jvp through closed_loop_theta (the Newton solve's implicit
    derivative; experiments/rig_model.py's steady-state band) against central differences of
    converged solves."""
    import equinox as eqx

    rig = make_rig()
    ctrl = tj.paper_controller(math.radians(5), gamma=1.0)
    est = tj.Estimator(position_gain=5.0, delay=2, damping_scale=-0.85, velocity_filter=0.5)
    command = tj.LengthCommand.paper(L_taut0=0.2485)

    def ss(l0):
        return tj.closed_loop_theta(rig, ctrl, eqx.tree_at(lambda c: c.L_taut0, command, l0), estimator=est)

    l0 = jnp.asarray(0.2485)
    th, dth = jax.jvp(ss, (l0,), (jnp.ones_like(l0),))
    h = 1e-6
    fd = (float(ss(l0 + h)) - float(ss(l0 - h))) / (2 * h)
    assert abs(float(dth)) > 1.0  # rad per m: the intercept moves the loop's rest
    assert float(dth) == pytest.approx(fd, rel=1e-4)


def test_control_period_delay_and_velocity():
    ctrl = tj.paper_controller(math.radians(5), gamma=1.0, K_d=0.5)
    command = tj.LengthCommand.paper(L_taut0=0.2485)
    st = tj.initial_period_state(0.0, jnp.array([0.25, 0.25]))  # delay 1, raw velocity
    out1, st, u1 = tj.control_period(ctrl, command, st, 0.01, 0.05)
    np.testing.assert_allclose(np.asarray(out1), [0.25, 0.25])  # one period of delay
    expect = tj.control_law(ctrl, 0.01 * jnp.ones(6), (0.01 / 0.05) * jnp.ones(6)).u
    np.testing.assert_allclose(np.asarray(u1), np.asarray(expect), rtol=1e-12)
    out2, st, _ = tj.control_period(ctrl, command, st, 0.012, 0.05)
    np.testing.assert_allclose(np.asarray(out2), np.asarray(command.lengths(expect)), rtol=1e-12)
    # delay 0: the command from a measurement is applied from its own sample on (nothing pending)
    est0 = tj.Estimator(delay=0)
    st0 = tj.initial_period_state(0.0, jnp.array([0.25, 0.25]), est0)
    out0, st0, u0 = tj.control_period(ctrl, command, st0, 0.01, 0.05, est0)
    np.testing.assert_allclose(np.asarray(u0), np.asarray(expect), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(out0), np.asarray(command.lengths(expect)), rtol=1e-12)
    assert st0.pending.shape == (0, 2)
    for bad in (-1, True, 1.0):
        with pytest.raises(ValueError, match="delay: periods of command delay, an integer >= 0"):
            tj.Estimator(delay=bad)


def test_closed_loop_with_no_delay_applies_the_first_measurements_command_at_once():
    """rig_closed_loop with Estimator.delay 0 applies the law's command from the first period on;
    with delay 1 the drives hold lengths0 for a period and then get that same command (both loops
    start from the same rest, so their first measurement is the same)."""
    rig = make_rig(sigma=0.2)
    ctrl = tj.paper_controller(math.radians(5), gamma=1.0, K_d=0.5)
    command = tj.LengthCommand.paper(L_taut0=0.2485)
    L0 = jnp.array([0.2490, 0.2540])
    tr0 = tj.rig_closed_loop(rig, ctrl, command, 0.5, 20.0, lengths0=L0, estimator=tj.Estimator(delay=0))
    tr1 = tj.rig_closed_loop(rig, ctrl, command, 0.5, 20.0, lengths0=L0, estimator=tj.Estimator(delay=1))
    assert float(tr0.theta[0]) == float(tr1.theta[0])
    np.testing.assert_array_equal(np.asarray(tr1.command[0]), np.asarray(L0))
    np.testing.assert_allclose(np.asarray(tr1.command[1]), np.asarray(tr0.command[0]), rtol=0, atol=1e-15)
    assert float(jnp.max(jnp.abs(tr0.command[0] - L0))) > 1e-4  # the law's command, not the rest
    assert float(tr0.theta[3]) != float(tr1.theta[3])


def test_as_run_law_adds_the_position_gain_and_scales_the_damping():
    # The rig's implementation of the law: tau1 gets -k_p (theta - theta*) / g(theta), the damping
    # term is scaled; with no estimator it is the paper's law itself.
    ctrl = tj.paper_controller(math.radians(5), gamma=1.0, K_d=0.5)
    th, v = math.radians(3.0), 0.2
    ones = jnp.ones(6)
    paper = tj.control_law(ctrl, th * ones, v * ones)
    np.testing.assert_allclose(np.asarray(tj.as_run_law(ctrl, th, v).u), np.asarray(paper.u), rtol=1e-14)
    est = tj.Estimator(damping_scale=-0.8, position_gain=4.0)
    got = tj.as_run_law(ctrl, th, v, est)
    g = float(ctrl.g0) + float(ctrl.g1_coef) * math.sin(th)
    reversed_ = tj.control_law(eqx.tree_at(lambda c: c.K_d, ctrl, -0.8 * ctrl.K_d), th * ones, v * ones)
    np.testing.assert_allclose(float(got.u_raw[0]), float(reversed_.u_raw[0]) - 4.0 * (th - math.radians(5)) / g,
                               rtol=1e-12)
    assert float(got.u_raw[1]) == pytest.approx(float(reversed_.u_raw[1]))
    # at the set-point and at rest the position gain is silent
    at = tj.as_run_law(ctrl, math.radians(5), 0.0, est)
    np.testing.assert_allclose(np.asarray(at.u), np.asarray(tj.control_law(ctrl, math.radians(5) * ones, 0 * ones).u),
                               rtol=1e-14)
    # and the static helpers see it: a positive gain makes the closed loop stiffer
    rig = make_rig()
    command = tj.LengthCommand.paper(L_taut0=0.2485)
    ctrl8 = tj.paper_controller(math.radians(8), gamma=1.0)
    k0, _ = tj.rig_closed_loop_stiffness(rig, ctrl8, command)
    k1, _ = tj.rig_closed_loop_stiffness(rig, ctrl8, command, estimator=tj.Estimator(position_gain=4.0))
    assert float(k1) > float(k0) * 1.05


def test_taut_damping_off_keeps_the_damping_out_of_the_taut_cable_only():
    # Estimator(taut_damping=False): the taut cable's command is the law's at zero velocity, the
    # length difference still carries the whole law (damping included); True is the paper's law.
    ctrl = tj.paper_controller(math.radians(5), gamma=1.0, K_d=5.0)
    command = tj.LengthCommand.paper(L_taut0=0.2485)
    period, th0, th1 = 0.05, math.radians(2.0), math.radians(2.5)  # moving: v = 0.175 rad/s
    out = {}
    for td in (True, False):
        est = tj.Estimator(damping_scale=-0.85, position_gain=5.0, taut_damping=td)
        st = tj.initial_period_state(th0, command.lengths(jnp.zeros(2)), est)
        _, st, u = tj.control_period(ctrl, command, st, th1, period, est)
        out[td] = (np.asarray(st.pending[-1]), np.asarray(u))
    v = (th1 - th0) / period
    u_static = np.asarray(tj.as_run_law(ctrl, th1, 0.0, tj.Estimator(damping_scale=-0.85, position_gain=5.0)).u)
    L_on, u_on = out[True]
    L_off, u_off = out[False]
    np.testing.assert_allclose(u_on, u_off, rtol=1e-14)  # the law itself is the same
    np.testing.assert_allclose(L_on, np.asarray(command.lengths(u_on)), rtol=1e-14)
    assert L_off[0] == pytest.approx(float(command.L_taut0) - u_static[0] / float(command.k_taut), abs=1e-12)
    assert L_off[1] - L_off[0] == pytest.approx(L_on[1] - L_on[0], abs=1e-12)
    assert abs(L_on[0] - L_off[0]) > 1e-4 and v > 0  # the damping term moved the taut cable by > 0.1 mm
    with pytest.raises(ValueError, match="taut_damping"):
        tj.Estimator(taut_damping=1)


def test_replay_runs_equals_each_runs_own_replay():
    # the runs padded to one length and vmapped (one program) replay each run as rig_replay does
    from types import SimpleNamespace

    from tendon_jax._rig_identify import replay_runs

    rig = make_rig(lag=0.08)
    L_a, L_b = np.array([0.2490, 0.2540]), np.array([0.2390, 0.2610])
    runs = []
    for T, t_step in ((2.0, 0.4), (3.1, 0.9)):
        t = np.arange(0, T, 0.05)
        cmds = np.where((t >= t_step)[:, None], L_b, L_a)
        # a run's lengths are (L2, L1) in the files' labels; replay_runs flips them like identify
        runs.append(SimpleNamespace(t=t, theta=np.zeros_like(t), lengths=cmds[:, ::-1], name=f"r{T}"))
    got = replay_runs(rig, runs)
    for r, th in zip(runs, got):
        ref = np.asarray(tj.rig_replay(rig, jnp.asarray(r.t), jnp.asarray(r.lengths[:, ::-1])).theta)
        assert th.shape == r.t.shape
        np.testing.assert_allclose(th, ref, rtol=0, atol=1e-12)
    assert replay_runs(rig, []) == []


def test_replay_settles_at_static_equilibrium_with_the_drives_lag():
    rig = make_rig(lag=0.1)
    t = jnp.arange(0, 3.0, 0.05)
    L_a, L_b = jnp.array([0.2490, 0.2540]), jnp.array([0.2390, 0.2610])
    cmds = jnp.where((t >= 0.5)[:, None], L_b, L_a)
    tr = tj.rig_replay(rig, t, cmds)
    th_end = float(tj.static_theta(rig, L_b))
    assert float(tr.theta[-1]) == pytest.approx(th_end, abs=1e-6)
    # the drives are first order: 1 - e^-1 of the step one lag after it was applied (held from t = 0.5)
    i = int(np.argmin(np.abs(np.asarray(t) - 0.65)))
    frac = (np.asarray(tr.lengths)[i, 0] - 0.2490) / (0.2390 - 0.2490)
    assert frac == pytest.approx(1 - math.exp(-(float(t[i]) - 0.5) / 0.1), abs=1e-9)
    # the dynamic mechanics and the quasi-static limit agree once settled
    tq = tj.rig_replay(rig, t, cmds, dynamic=False)
    assert float(jnp.max(jnp.abs(tq.theta[-10:] - tr.theta[-10:]))) < 1e-5
    # read by tip position (Estimator.tip_reading): the same at rest, different while the links
    # bend unequally in the transient
    tp = tj.rig_replay(rig, t, cmds, tip_reading="position")
    assert float(tp.theta[-1]) == pytest.approx(th_end, abs=1e-6)
    np.testing.assert_allclose(np.asarray(tp.lengths), np.asarray(tr.lengths), rtol=0, atol=0)
    assert float(jnp.max(jnp.abs(tp.theta - tr.theta))) > 1e-6


def test_repeated_calls_reuse_one_compiled_program():
    # The public rig solves and simulations are jitted programs: a second call with new values
    # (other lengths, another rig of the same structure, another gamma) traces and compiles
    # nothing. Called eagerly, each lax.scan / custom_root was traced and compiled again on every
    # call (~2 s per replay or closed loop, ~0.3 s per static solve).
    traced = []
    listener = lambda event, duration, **kw: traced.append(event)  # noqa: E731
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        t = jnp.arange(0.0, 0.6, 0.05)
        cmds = jnp.where((t >= 0.2)[:, None], jnp.array([0.2390, 0.2610]), jnp.array([0.2490, 0.2540]))
        cmd = tj.LengthCommand.paper()
        calls = [
            lambda rig, k: tj.rig_replay(rig, t, cmds + 1e-5 * k).theta,
            lambda rig, k: tj.rig_closed_loop(rig, tj.paper_controller(math.radians(5), gamma=1.0 + k), cmd, 0.3).theta,
            lambda rig, k: tj.static_theta(rig, cmds[-1] + 1e-5 * k),
            lambda rig, k: tj.static_tensions_along(rig, cmds + 1e-5 * k)[0],
            lambda rig, k: tj.closed_loop_theta(rig, tj.paper_controller(math.radians(8), gamma=1.0 + k), cmd),
            lambda rig, k: tj.rig_closed_loop_stiffness(rig, tj.paper_controller(math.radians(8), gamma=1.0 + k), cmd)[0],
            lambda rig, k: taut_offset_at(rig, tj.paper_controller(math.radians(8), gamma=1.0 + k), cmd,
                                             math.radians(8 + k)),  # (at theta* gamma does not move it)
        ]
        rig, other = make_rig(lag=0.05), make_rig(lag=0.08)
        first = [np.asarray(f(rig, 0)) for f in calls]
        del traced[:]
        again = [np.asarray(f(other, 1)) for f in calls]
        compiled = [e for e in traced if e in ("/jax/core/compile/jaxpr_trace_duration",
                                                 "/jax/core/compile/backend_compile_duration")]
        assert not compiled, compiled
        # and the second calls computed something else (the inputs did reach the programs)
        assert all(np.all(np.isfinite(b)) and not np.array_equal(a, b) for a, b in zip(first, again))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
