r"""The notes' third route: each link's translational and rotational equations with the
joint reaction forces $H_i$ (horizontal, x) and $V_i$ (vertical, y) that link $i-1$ exerts on
link $i$, then the reactions eliminated.

Translation of the centres of mass $(x_i, y_i)$:

$$m_1\ddot x_1 = H_1 - H_2,\quad m_1\ddot y_1 = V_1 - V_2 - m_1 g,\quad
m_2\ddot x_2 = H_2,\quad m_2\ddot y_2 = V_2 - m_2 g$$

Rotation about the centres of mass:

$$I_1\ddot\theta_1 = -\{V_1 d_1 + V_2(l_1 - d_1)\}C_1 + \{H_1 d_1 + H_2(l_1 - d_1)\}S_1
+ \tau_1 - \tau_2 - D_1\dot\theta_1 + D_2\dot\theta_2$$
$$I_2(\ddot\theta_1 + \ddot\theta_2) = -V_2 d_2 C_{12} + H_2 d_2 S_{12} + \tau_2 - D_2\dot\theta_2$$

Given the motion, the translational equations give the reactions from the tip inwards, and
the rotational ones then give $\tau_2$ and $\tau_1$.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .params import ArmParams


def com_accelerations(
    p: ArmParams, q: Float[Array, "2"], qd: Float[Array, "2"], qdd: Float[Array, "2"]
) -> Float[Array, "2 2"]:
    r"""$[\ddot x_i, \ddot y_i]$ of both centres of mass (rows), differentiated by hand."""
    S1, C1 = jnp.sin(q[0]), jnp.cos(q[0])
    S12, C12 = jnp.sin(q[0] + q[1]), jnp.cos(q[0] + q[1])
    w1, w12 = qd[0], qd[0] + qd[1]
    a1, a12 = qdd[0], qdd[0] + qdd[1]
    # d^2/dt^2 [r cos(phi), r sin(phi)] = r [-sin(phi) phidd - cos(phi) phid^2, cos(phi) phidd - sin(phi) phid^2]
    acc1 = p.d1 * jnp.stack([-S1 * a1 - C1 * w1**2, C1 * a1 - S1 * w1**2])
    elbow = p.l1 * jnp.stack([-S1 * a1 - C1 * w1**2, C1 * a1 - S1 * w1**2])
    acc2 = elbow + p.d2 * jnp.stack([-S12 * a12 - C12 * w12**2, C12 * a12 - S12 * w12**2])
    return jnp.stack([acc1, acc2])


def inverse_dynamics_reaction_forces(
    p: ArmParams, q: Float[Array, "2"], qd: Float[Array, "2"], qdd: Float[Array, "2"]
) -> tuple[Float[Array, "2"], Float[Array, "2 2"]]:
    r"""Joint torques and joint reaction forces.

    **Returns:** `(tau, reactions)` with `reactions = [[H1, V1], [H2, V2]]` (N): the force
    link $i-1$ (the base for $i = 1$) exerts on link $i$ at joint $i$, in base coordinates.
    """
    S1, C1 = jnp.sin(q[0]), jnp.cos(q[0])
    S12, C12 = jnp.sin(q[0] + q[1]), jnp.cos(q[0] + q[1])
    acc = com_accelerations(p, q, qd, qdd)
    H2 = p.m2 * acc[1, 0]
    V2 = p.m2 * acc[1, 1] + p.m2 * p.g
    H1 = p.m1 * acc[0, 0] + H2
    V1 = p.m1 * acc[0, 1] + p.m1 * p.g + V2
    tau2 = p.I2 * (qdd[0] + qdd[1]) + V2 * p.d2 * C12 - H2 * p.d2 * S12 + p.D2 * qd[1]
    tau1 = (
        p.I1 * qdd[0]
        + (V1 * p.d1 + V2 * (p.l1 - p.d1)) * C1
        - (H1 * p.d1 + H2 * (p.l1 - p.d1)) * S1
        + tau2
        + p.D1 * qd[0]
        - p.D2 * qd[1]
    )
    return jnp.stack([tau1, tau2]), jnp.stack([jnp.stack([H1, V1]), jnp.stack([H2, V2])])
