"""An independent numpy reference of the robot and the controller, for tests only.

Written from the paper's equations without importing tendon_jax, in the Lagrangian
form M(q) q_ddot + h(q, q_dot) + grad U + D q_dot = G(q) u + J^T f (the library uses
the port-Hamiltonian (q, p) form), with the mass matrix and its derivatives computed
analytically by explicit loops.
"""

from __future__ import annotations

import numpy as np


class RefRobot:
    """Plain-numpy copy of the model's parameters (SI units)."""

    def __init__(self, lengths, masses, inertias, damping, alpha1, alpha2, g0, g1_coef,
                 input_model="per_link"):
        self.l = np.asarray(lengths, float)
        self.m = np.asarray(masses, float)
        self.I = np.asarray(inertias, float)
        self.d = np.asarray(damping, float)
        self.alpha1, self.alpha2 = float(alpha1), float(alpha2)
        self.g0, self.g1c = float(g0), float(g1_coef)
        self.input_model = input_model
        self.n = len(self.l)


def _e(phi):
    return np.array([np.cos(phi), np.sin(phi)])


def _e_perp(phi):
    return np.array([-np.sin(phi), np.cos(phi)])


def mass_jacobian(r: RefRobot, q, i):
    """d c_i / dq, (2, n): mass i sits at mid-link i."""
    phi = np.cumsum(q)
    jac = np.zeros((2, r.n))
    for j in range(i + 1):
        col = 0.5 * r.l[i] * _e_perp(phi[i])
        for k in range(j, i):
            col = col + r.l[k] * _e_perp(phi[k])
        jac[:, j] = col
    return jac


def mass_jacobian_dq(r: RefRobot, q, i, ell):
    """d/dq_ell of mass_jacobian(r, q, i), (2, n)."""
    phi = np.cumsum(q)
    out = np.zeros((2, r.n))
    for j in range(i + 1):
        col = np.zeros(2)
        if ell <= i:
            col -= 0.5 * r.l[i] * _e(phi[i])
        for k in range(max(j, ell), i):
            col -= r.l[k] * _e(phi[k])
        out[:, j] = col
    return out


def mass_matrix(r: RefRobot, q):
    m = np.zeros((r.n, r.n))
    for i in range(r.n):
        jac = mass_jacobian(r, q, i)
        m += r.m[i] * jac.T @ jac
        a = np.zeros(r.n)
        a[: i + 1] = 1.0
        m += r.I[i] * np.outer(a, a)
    return m


def mass_matrix_dq(r: RefRobot, q, ell):
    dm = np.zeros((r.n, r.n))
    for i in range(r.n):
        jac = mass_jacobian(r, q, i)
        djac = mass_jacobian_dq(r, q, i, ell)
        dm += r.m[i] * (djac.T @ jac + jac.T @ djac)
    return dm


def tip(r: RefRobot, q):
    phi = np.cumsum(q)
    return sum(r.l[k] * _e(phi[k]) for k in range(r.n))


def tip_jacobian(r: RefRobot, q):
    phi = np.cumsum(q)
    jac = np.zeros((2, r.n))
    for j in range(r.n):
        jac[:, j] = sum(r.l[k] * _e_perp(phi[k]) for k in range(j, r.n))
    return jac


def grad_potential(r: RefRobot, q):
    return r.alpha1 * np.sin(np.sum(q)) * np.ones(r.n) + r.alpha2 * q


def input_matrix(r: RefRobot, q):
    s = np.sin(q) if r.input_model == "per_link" else np.sin(np.mean(q)) * np.ones(r.n)
    g1 = r.g1c * s
    return np.stack([g1 + r.g0, g1 - r.g0], axis=1)


def control(r_ctrl: RefRobot, q, q_dot, theta_ref, gamma, K_d, tau2):
    """The PBC law with the corrected energy-shaping sign; returns (u1, u2) before clipping."""
    n = r_ctrl.n
    qs = np.sum(q)
    qs_ref = n * theta_ref
    # grad U - grad U_d = (alpha1 sin(q_sum) - gamma sin(q_sum - q_sum*)) 1 + alpha2 q*
    shaped = r_ctrl.alpha1 * np.sin(qs) - gamma * np.sin(qs - qs_ref) + r_ctrl.alpha2 * theta_ref
    g1 = r_ctrl.g1c * np.sin(qs / n)
    tau1 = (shaped - K_d * np.sum(q_dot) - 2.0 * g1 * tau2) / (r_ctrl.g0 + g1)
    return np.array([tau1 + tau2, tau2])


def rhs(t, x, r: RefRobot, u_fn, tip_force=None):
    """Lagrangian right-hand side for x = (q, q_dot)."""
    n = r.n
    q, qd = x[:n], x[n:]
    m = mass_matrix(r, q)
    dms = [mass_matrix_dq(r, q, ell) for ell in range(n)]
    m_dot = sum(dms[ell] * qd[ell] for ell in range(n))
    h = m_dot @ qd - 0.5 * np.array([qd @ dms[k] @ qd for k in range(n)])
    u = u_fn(t, q, qd)
    force = input_matrix(r, q) @ u - grad_potential(r, q) - r.d * qd - h
    if tip_force is not None:
        force = force + tip_jacobian(r, q).T @ np.asarray(tip_force)
    qdd = np.linalg.solve(m, force)
    return np.concatenate([qd, qdd])
