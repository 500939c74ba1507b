r"""Inverse dynamics by Lagrange's equations, computed by automatic differentiation.

Independent of the closed form: only the centre-of-mass kinematics and the energies are
written down,

$$p_{g1} = [d_1 C_1, d_1 S_1],\quad p_{g2} = [l_1 C_1 + d_2 C_{12}, l_1 S_1 + d_2 S_{12}],\quad
\omega_1 = \dot\theta_1,\quad \omega_2 = \dot\theta_1 + \dot\theta_2$$

$$K = \sum_i \tfrac12 m_i |\dot p_{gi}|^2 + \tfrac12 I_i \omega_i^2,\qquad
P = m_1 g d_1 S_1 + m_2 g (l_1 S_1 + d_2 S_{12}),$$

and $\tau_i = \frac{d}{dt}\frac{\partial L}{\partial \dot q_i} - \frac{\partial L}{\partial q_i}
+ D_i \dot q_i$ with $L = K - P$. The total time derivative is expanded by the chain rule,
$\frac{d}{dt}\partial_{\dot q} L = \partial^2_{\dot q \dot q} L\,\ddot q + \partial^2_{\dot q q} L\,\dot q$,
with both Hessian blocks taken by `jax.jacfwd` of `jax.grad`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .params import ArmParams


def com_positions(p: ArmParams, q: Float[Array, "2"]) -> Float[Array, "2 2"]:
    """Centre-of-mass positions of link 1 and link 2 (rows), m."""
    S1, C1 = jnp.sin(q[0]), jnp.cos(q[0])
    S12, C12 = jnp.sin(q[0] + q[1]), jnp.cos(q[0] + q[1])
    pg1 = jnp.stack([p.d1 * C1, p.d1 * S1])
    pg2 = jnp.stack([p.l1 * C1 + p.d2 * C12, p.l1 * S1 + p.d2 * S12])
    return jnp.stack([pg1, pg2])


def lagrangian(p: ArmParams, q: Float[Array, "2"], qd: Float[Array, "2"]) -> Float[Array, ""]:
    r"""$L = K - P$ from the centre-of-mass velocities (by a JVP of the positions)."""
    pg, pg_dot = jax.jvp(lambda qq: com_positions(p, qq), (q,), (qd,))
    w1, w2 = qd[0], qd[0] + qd[1]
    K = 0.5 * (p.m1 * pg_dot[0] @ pg_dot[0] + p.m2 * pg_dot[1] @ pg_dot[1])
    K = K + 0.5 * (p.I1 * w1**2 + p.I2 * w2**2)
    P = p.g * (p.m1 * pg[0, 1] + p.m2 * pg[1, 1])
    return K - P


def inverse_dynamics_lagrange(
    p: ArmParams, q: Float[Array, "2"], qd: Float[Array, "2"], qdd: Float[Array, "2"]
) -> Float[Array, "2"]:
    r"""$\tau = \partial^2_{\dot q\dot q}L\,\ddot q + \partial^2_{\dot q q}L\,\dot q
    - \partial_q L + D\dot q$ (use `inverse_dynamics(..., method="lagrange")`)."""
    dL_dqd = jax.grad(lagrangian, argnums=2)
    H_qd_q, H_qd_qd = jax.jacfwd(dL_dqd, argnums=(1, 2))(p, q, qd)
    dL_dq = jax.grad(lagrangian, argnums=1)(p, q, qd)
    friction = jnp.stack([p.D1, p.D2]) * qd
    return H_qd_qd @ qdd + H_qd_q @ qd - dL_dq + friction
