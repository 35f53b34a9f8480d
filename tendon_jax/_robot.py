"""The physics of the planar n-link lumped model: kinematics, M(q), U(q), G(q).

Every function here is a pure function of ``(robot, q)``, jit-able, vmap-able and
differentiable with respect to both the configuration and every array field of
:class:`Robot`.

Conventions (asserted by tests, not assumed):

* The base sits at the origin and points along +x; the robot bends in the x-y plane.
* ``q[i]`` is the relative angle of link ``i`` with respect to link ``i-1``
  (counter-clockwise positive), so the absolute angle of link ``i`` is
  ``phi[i] = q[0] + ... + q[i]`` and positive angles bend the tip towards +y.
* Cable 1 is the one whose tension bends the robot towards +theta (``u1 > u2``
  gives ``theta > 0``), as in the paper's model.
* SI units throughout: m, kg, N, rad, s; torques in N m.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._checks import check_choice, check_finite, check_positive

PotentialModel = Literal["quadratic", "nonlinear"]
InputModel = Literal["per_link", "lumped"]

#: The paper's identified static parameters (Sec. 6): g0 + g1(theta) = c1 + c2 sin(theta).
PAPER_ALPHA1 = 8.6114
PAPER_ALPHA2 = 0.001
PAPER_C1 = 1.2143
PAPER_C2 = -2.9015


def _as_float_array(x):
    # Keep a floating dtype the caller chose (float32 stays float32); promote the rest.
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


class Robot(eqx.Module):
    """Parameters of the planar n-link lumped port-Hamiltonian robot model (Sec. 2).

    All fields are arrays (changing a value never retraces, every field can be
    differentiated); the structure (the number of links ``n`` and the choice of
    potential and input-matrix model) is static.

    **Fields** (SI units):

    - ``lengths``: ``(n,)`` link lengths l_i [m]. Paper layout: first link ell, the
      others 2 ell (Assumption 2(b)).
    - ``masses``: ``(n,)`` lumped masses m_i at mid-link [kg].
    - ``inertias``: ``(n,)`` rotational inertia of each link about its mass centre
      [kg m^2]. Point masses alone make M(q) nearly singular (eigenvalues ~3e-8 to
      ~3e-3 kg m^2 at q = 0 for the paper's robot); the robot's 50 mm disks add about
      m R^2 / 4 each, which sets how stiff the equations are.
    - ``damping``: ``(n,)`` diagonal of the joint damping matrix D [N m s/rad].
    - ``alpha1``: coefficient of the "gravitational" potential alpha1 (1 - cos q_sum) [N m].
    - ``alpha2``: elastic stiffness per joint [N m/rad] (Assumption 6: U_E = alpha2/2 |q|^2).
    - ``g0``: constant part of the input matrix, g0 = k_u r [m].
    - ``g1_coef``: amplitude of the configuration-dependent part,
      g1(q_i) = g1_coef sin(q_i), g1_coef = -k_u ell / 2 [m] (Appendix, "Input matrix").
    - ``k_spring``: spring coefficient k_i of the paper's nonlinear elastic potential
      (eq. UE:real), used only when ``potential == "nonlinear"`` [N/m].
    - ``potential``: ``"quadratic"`` (the paper's U, default) or ``"nonlinear"``.
    - ``input_model``: ``"per_link"`` (row i of G uses sin q_i, the Appendix's
      geometry, default) or ``"lumped"`` (every row uses sin(q_sum / n): exactly the
      controller's model g1(q) 1_n of Assumption 4(c)).

    Use :meth:`Robot.paper` for the paper's robot.
    """

    lengths: Float[Array, " n"] = eqx.field(converter=_as_float_array)
    masses: Float[Array, " n"] = eqx.field(converter=_as_float_array)
    inertias: Float[Array, " n"] = eqx.field(converter=_as_float_array)
    damping: Float[Array, " n"] = eqx.field(converter=_as_float_array)
    alpha1: Float[Array, ""] = eqx.field(converter=_as_float_array)
    alpha2: Float[Array, ""] = eqx.field(converter=_as_float_array)
    g0: Float[Array, ""] = eqx.field(converter=_as_float_array)
    g1_coef: Float[Array, ""] = eqx.field(converter=_as_float_array)
    k_spring: Float[Array, ""] = eqx.field(converter=_as_float_array, default=0.0)
    potential: PotentialModel = eqx.field(static=True, default="quadratic")
    input_model: InputModel = eqx.field(static=True, default="per_link")

    def __check_init__(self):
        check_choice("potential", self.potential, ("quadratic", "nonlinear"))
        check_choice("input_model", self.input_model, ("per_link", "lumped"))
        shapes = {
            f: jnp.shape(getattr(self, f))
            for f in ("lengths", "masses", "inertias", "damping")
        }
        n = shapes["lengths"]
        if len(n) != 1 or n[0] < 1:
            raise ValueError(f"lengths: expected a 1-d array of n >= 1 link lengths, got shape {n}")
        for f, s in shapes.items():
            if s != n:
                raise ValueError(f"{f}: expected shape {n} (one value per link), got {s}")
        check_positive("lengths", self.lengths)
        check_positive("masses", self.masses)
        check_positive("inertias", self.inertias, allow_zero=True)
        check_positive("damping", self.damping, allow_zero=True)
        for f in ("alpha1", "alpha2", "g0", "g1_coef", "k_spring"):
            check_finite(f, getattr(self, f))

    @property
    def n(self) -> int:
        """Number of links (static)."""
        return self.lengths.shape[0]

    @classmethod
    def paper(
        cls,
        n: int = 6,
        *,
        total_length: float = 0.252,
        link_mass: float = 0.010,
        disk_radius: float = 0.025,
        damping: float = 0.3,
        alpha1: float = PAPER_ALPHA1,
        alpha2: float = PAPER_ALPHA2,
        g0: float = PAPER_C1,
        g1_coef: float = PAPER_C2,
        k_spring: float = 0.0,
        potential: PotentialModel = "quadratic",
        input_model: InputModel = "per_link",
    ) -> "Robot":
        """The paper's OctRobot-I section as an n-link model (Sec. 6.1, Assumption 2).

        From the paper: n = 6, total length 252 mm, first link ell and the others
        2 ell (so ell = L / (2n - 1)), diameter 50 mm, and the identified static
        parameters alpha1 = 8.6114, alpha2 = 0.001, c1 = g0 = 1.2143,
        c2 = g1_coef = -2.9015 (Sec. 6.3), read as SI (N m and m): with that reading
        the model's open-loop stiffening slope and static tensions agree with the
        paper's measurements to within ~30 % (see README), so the paper's gains keep
        their meaning.

        **Assumptions not in the paper** (to be identified from data): 10 g per link,
        disk inertia m R^2 / 4 with R = 25 mm (about 1.6e-6 kg m^2 per link), joint
        damping D = 0.3 I N m s/rad, ``k_spring = 0`` (quadratic elastic energy).
        The damping is chosen so that the open-loop modes are damped (damping ratio
        >= 0.5), as the robot's smooth measured responses suggest: with D = 0.01 I the
        model's 20 Hz sampled-data loop is unstable for K_d >= 1 (see README, "Model
        defaults").
        """
        if int(n) != n or n < 1:
            raise ValueError(f"n: number of links must be an integer >= 1, got {n!r}")
        n = int(n)
        check_positive("total_length", total_length)
        check_positive("link_mass", link_mass)
        check_positive("disk_radius", disk_radius, allow_zero=True)
        check_positive("damping", damping, allow_zero=True)
        ell = total_length / (2 * n - 1)
        lengths = jnp.full((n,), 2.0 * ell).at[0].set(ell)
        masses = jnp.full((n,), link_mass)
        inertias = jnp.full((n,), link_mass * disk_radius**2 / 4.0)
        return cls(
            lengths=lengths,
            masses=masses,
            inertias=inertias,
            damping=jnp.full((n,), damping),
            alpha1=alpha1,
            alpha2=alpha2,
            g0=g0,
            g1_coef=g1_coef,
            k_spring=k_spring,
            potential=potential,
            input_model=input_model,
        )


# ---------------------------------------------------------------------------------
# Kinematics
# ---------------------------------------------------------------------------------


def link_angles(q: Float[ArrayLike, " n"]) -> Float[Array, " n"]:
    """Absolute link angles phi_i = q_1 + ... + q_i [rad], shape ``(n,)``."""
    return jnp.cumsum(jnp.asarray(q), axis=-1)


def joint_positions(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, "n+1 2"]:
    """Positions of the base, the joints and the tip, shape ``(n + 1, 2)`` [m].

    Row 0 is the base (origin); row n is the tip.
    """
    phi = link_angles(q)
    steps = robot.lengths[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)
    ends = jnp.cumsum(steps, axis=0)
    return jnp.concatenate([jnp.zeros((1, 2), ends.dtype), ends], axis=0)


def mass_positions(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, "n 2"]:
    """Positions of the lumped masses at mid-link, shape ``(n, 2)`` [m] (Fig. 2)."""
    phi = link_angles(q)
    pts = joint_positions(robot, q)
    half = 0.5 * robot.lengths[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)
    return pts[:-1] + half


def tip_pose(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, " 3"]:
    """Tip pose ``(x, y, angle)`` in [m, m, rad]; the tip angle is q_sum."""
    q = jnp.asarray(q)
    xy = joint_positions(robot, q)[-1]
    return jnp.concatenate([xy, jnp.sum(q, keepdims=True)])


def tip_jacobian(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, "2 n"]:
    """Tip position Jacobian d(x, y)/dq, shape ``(2, n)`` [m/rad]; tau_ext = J^T f."""
    return jax.jacfwd(lambda qq: joint_positions(robot, qq)[-1])(jnp.asarray(q))


def mass_jacobians(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, "n 2 n"]:
    """Position Jacobians of the mass points, ``J[i] = d c_i / dq``, shape ``(n, 2, n)``."""
    return jax.jacfwd(lambda qq: mass_positions(robot, qq))(jnp.asarray(q))


def inertia_weights(robot: Robot) -> Float[Array, "n n"]:
    """The configuration-independent weights of M(q) [kg m^2], shape ``(n, n)``.

    S_kl = l_k l_l sum_i m_i w_ik w_il with w_ik = 1 if k < i, 1/2 if k = i, else 0: mass i
    (at the middle of link i) moves with link k's rotation through the lever l_k w_ik.
    """
    n = robot.n
    dtype = robot.lengths.dtype
    i = jnp.arange(n)[:, None]
    k = jnp.arange(n)[None, :]
    w = jnp.where(k < i, 1.0, jnp.where(k == i, 0.5, 0.0)).astype(dtype)
    s = jnp.einsum("i,ik,il->kl", robot.masses, w, w)
    return robot.lengths[:, None] * robot.lengths[None, :] * s


#: Up to this many terms :func:`prefix_sums` / :func:`suffix_sums` are written out as a chain of
#: additions, which XLA fuses with their neighbours: its cumulative sum (a reduce-window) and a
#: product with the triangular ones cost ~4x more inside the fixed-step loops (session 29: the
#: closed-form M(q) and its derivatives, 9.1 -> 2.1 us per step of a 6-link robot on CPU).
UNROLLED_SUMS_MAX = 32


def _running_sums(x, axis: int, reverse: bool):
    x = jnp.asarray(x)
    n = x.shape[axis]
    if n == 0 or n > UNROLLED_SUMS_MAX:
        return jnp.flip(jnp.cumsum(jnp.flip(x, axis), axis), axis) if reverse else jnp.cumsum(x, axis)
    xs = jnp.moveaxis(x, axis, 0)
    order = range(n - 1, -1, -1) if reverse else range(n)
    out = [None] * n
    acc = None
    for i in order:
        acc = xs[i] if acc is None else acc + xs[i]
        out[i] = acc
    return jnp.moveaxis(jnp.stack(out), 0, axis)


def prefix_sums(x, axis: int = 0):
    """A x along ``axis``, A the lower-triangular ones: x_1, x_1 + x_2, ... (``jnp.cumsum``, written out
    up to :data:`UNROLLED_SUMS_MAX` terms)."""
    return _running_sums(x, axis, reverse=False)


def suffix_sums(x, axis: int = 0):
    """A^T x along ``axis``, A the lower-triangular ones (phi = A q): suffix sums (unrolled, see
    :data:`UNROLLED_SUMS_MAX`)."""
    return _running_sums(x, axis, reverse=True)


def ones_congruence(x):
    """A^T x A for a square ``x`` ``(n, n)``, A the lower-triangular ones: suffix sums over both axes."""
    return suffix_sums(suffix_sums(x, 0), 1)


def small_matvec(m, x):
    """``m @ x`` for a small matrix ``(k, n)`` and vector ``(n,)`` as one fused multiply-and-sum:
    in the fixed-step loops XLA's dot for a 6 x 6 matrix costs several times the arithmetic."""
    if jnp.ndim(m) != 2 or jnp.ndim(x) != 1:
        raise ValueError(f"small_matvec: expected a matrix (k, n) and a vector (n,), got shapes {jnp.shape(m)} "
                         f"and {jnp.shape(x)} (vmap for a batch)")
    return jnp.sum(m * x[None, :], axis=-1)


def mass_matrix_from_weights(
    weights: Float[ArrayLike, "n n"], inertias: Float[ArrayLike, " n"], q: Float[ArrayLike, " n"]
) -> Float[Array, "n n"]:
    """M(q) = A^T (S o cos(phi_k - phi_l) + diag(I)) A [kg m^2] from :func:`inertia_weights` S."""
    phi = prefix_sums(jnp.asarray(q))
    c, s = jnp.cos(phi), jnp.sin(phi)
    m_phi = weights * (c[:, None] * c[None, :] + s[:, None] * s[None, :]) + jnp.diag(inertias)
    m = ones_congruence(m_phi)
    return 0.5 * (m + m.T)


def kinetic_force_from_weights(
    weights: Float[ArrayLike, "n n"], q: Float[ArrayLike, " n"], v: Float[ArrayLike, " n"]
) -> Float[Array, " n"]:
    """grad_q T at fixed v, T = 1/2 v^T M(q) v [N m], from :func:`inertia_weights` S.

    With omega = A v: dT/dphi_k = -omega_k sum_l S_kl sin(phi_k - phi_l) omega_l and
    grad_q T = A^T dT/dphi. It is the velocity term of p_dot: -grad_q H at fixed p.
    """
    phi = prefix_sums(jnp.asarray(q))
    c, s = jnp.cos(phi), jnp.sin(phi)
    omega = prefix_sums(jnp.asarray(v))
    return -suffix_sums(omega * (s * small_matvec(weights, c * omega) - c * small_matvec(weights, s * omega)), 0)


def mass_matrix(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, "n n"]:
    """Inertia matrix M(q) = sum_i m_i J_i^T J_i + I_i a_i a_i^T, shape ``(n, n)`` [kg m^2].

    ``J_i`` is the position Jacobian of mass i (:func:`mass_jacobians`), ``a_i`` the
    angular-velocity Jacobian of link i (ones up to i). Computed in closed form
    (:func:`mass_matrix_from_weights`; a test checks it against this definition and an
    independent numpy model): a small program to compile and differentiate. Symmetric
    positive definite; solve with it (:func:`velocity`), never invert it.
    """
    return mass_matrix_from_weights(inertia_weights(robot), robot.inertias, q)


def velocity(
    robot: Robot, q: Float[ArrayLike, " n"], p: Float[ArrayLike, " n"]
) -> Float[Array, " n"]:
    """Joint velocity q_dot = M(q)^-1 p = grad_p H [rad/s], by a Cholesky solve."""
    m = mass_matrix(robot, q)
    factor = jax.scipy.linalg.cho_factor(m, lower=True)
    return jax.scipy.linalg.cho_solve(factor, jnp.asarray(p))


def momentum(
    robot: Robot, q: Float[ArrayLike, " n"], q_dot: Float[ArrayLike, " n"]
) -> Float[Array, " n"]:
    """Generalised momentum p = M(q) q_dot [kg m^2/s]."""
    return mass_matrix(robot, q) @ jnp.asarray(q_dot)


def kinetic_energy(
    robot: Robot, q: Float[ArrayLike, " n"], p: Float[ArrayLike, " n"]
) -> Float[Array, ""]:
    """Kinetic energy 1/2 p^T M(q)^-1 p [J] (eq. (2))."""
    p = jnp.asarray(p)
    return 0.5 * jnp.dot(p, velocity(robot, q, p))


# ---------------------------------------------------------------------------------
# Potential energy
# ---------------------------------------------------------------------------------


def gravitational_potential(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, ""]:
    """U_G = alpha1 (1 - cos q_sum) [J] (Appendix, under Assumption 2)."""
    return robot.alpha1 * (1.0 - jnp.cos(jnp.sum(jnp.asarray(q))))


def elastic_potential(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, ""]:
    """Elastic energy U_E [J], quadratic (Assumption 6) or the paper's nonlinear form.

    Quadratic: U_E = alpha2/2 |q|^2.

    Nonlinear (eq. UE:real): U_E = sum_i k_i [q_i^2 (ell_i^2 cos^2(q_i/2) + r^2) - ell_i^2]
    + k_i' q_i^2 with ell_i = l_i / 2. Its Hessian at q = 0 is 2 (k_i (ell_i^2 + r^2) + k_i'),
    so we set k_i' = alpha2/2 - k_i (ell_i^2 + r^2), which makes both forms share alpha2
    at small angles, and drop the constant U_0. The cable offset r then cancels and
    U_E = sum_i alpha2/2 q_i^2 - k_spring ell_i^2 q_i^2 sin^2(q_i / 2).
    """
    q = jnp.asarray(q)
    quad = 0.5 * robot.alpha2 * jnp.sum(q**2)
    if robot.potential == "quadratic":
        return quad
    ell = 0.5 * robot.lengths
    return quad - robot.k_spring * jnp.sum(ell**2 * q**2 * jnp.sin(0.5 * q) ** 2)


def potential_energy(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, ""]:
    """Total potential U(q) = U_G + U_E [J]; quadratic case alpha1 (1 - cos q_sum) + alpha2/2 |q|^2."""
    return gravitational_potential(robot, q) + elastic_potential(robot, q)


def potential_gradient(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, " n"]:
    """grad U(q) [N m], shape ``(n,)``."""
    return jax.grad(lambda qq: potential_energy(robot, qq))(jnp.asarray(q))


# ---------------------------------------------------------------------------------
# Input matrix
# ---------------------------------------------------------------------------------


def g1_vector(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, " n"]:
    """The configuration-dependent column g1(q) of the input matrix [m], shape ``(n,)``.

    ``per_link``: g1_i = g1_coef sin(q_i) (Appendix). ``lumped``: every entry is
    g1_coef sin(q_sum / n), the controller's model g1(q) 1_n (Assumption 4(c)).
    g1 is odd and vanishes at q = 0 (Assumption 4(a)).
    """
    q = jnp.asarray(q)
    if robot.input_model == "per_link":
        return robot.g1_coef * jnp.sin(q)
    theta = jnp.mean(q)
    return robot.g1_coef * jnp.sin(theta) * jnp.ones_like(q)


def input_matrix(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, "n 2"]:
    """Input matrix G(q) = [g1(q) + g0 1, g1(q) - g0 1], shape ``(n, 2)`` [m] (eq. (4), Assumption 4).

    Row i is k_u [r - (ell/2) sin q_i, -r - (ell/2) sin q_i] in the Appendix's terms, so
    the first column (cable 1) bends towards +theta. ``G(q) @ u`` is the generalised
    force of tensions ``u = (u1, u2)`` [N].
    """
    g1 = g1_vector(robot, q)
    g0 = robot.g0 * jnp.ones_like(g1)
    return jnp.stack([g1 + g0, g1 - g0], axis=-1)


#: T_u of eq. (8): tau = T_u u with tau = (u1 - u2, u2).
T_U = ((1.0, -1.0), (0.0, 1.0))


def tensions_to_tau(u: Float[ArrayLike, "... 2"]) -> Float[Array, "... 2"]:
    """tau = T_u u = (u1 - u2, u2) [N] (eq. (8))."""
    u = jnp.asarray(u)
    return jnp.stack([u[..., 0] - u[..., 1], u[..., 1]], axis=-1)


def tau_to_tensions(tau: Float[ArrayLike, "... 2"]) -> Float[Array, "... 2"]:
    """u = T_u^-1 tau = (tau1 + tau2, tau2) [N] (eq. (u:control))."""
    tau = jnp.asarray(tau)
    return jnp.stack([tau[..., 0] + tau[..., 1], tau[..., 1]], axis=-1)


def input_matrix_tau(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, "n 2"]:
    """G_tau(q) = G(q) T_u^-1 = [rho1, rho2] = [g0 1 + g1, 2 g1] [m] (eq. (10))."""
    g = input_matrix(robot, q)
    return jnp.stack([g[:, 0], g[:, 0] + g[:, 1]], axis=-1)
