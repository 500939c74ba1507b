r"""The regressor: the dynamics are linear in the base parameters $a$.

$$M(q)\ddot q_r + C(q, \dot q)\dot q_r + D\dot q + g(q) = \zeta(q, \dot q, \dot q_r, \ddot q_r)\, a,
\qquad a = [M_{12}, m_{11}, m_{22}, D_1, D_2, g_1, g_2]$$

$\dot q_r$ and $\ddot q_r$ are a reference velocity and acceleration (underlined in the notes):
with $\dot q_r = \dot q$, $\ddot q_r = \ddot q$ it is the plain inverse dynamics; the sliding
mode and adaptive controllers use $\dot q_r = \dot q_d - \Lambda e$. Friction uses the measured
$\dot q$, as in the notes.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._checks import as_vector


def regressor(
    q: Float[ArrayLike, "2"],
    qd: Float[ArrayLike, "2"],
    qd_r: Float[ArrayLike, "2"],
    qdd_r: Float[ArrayLike, "2"],
) -> Float[Array, "2 7"]:
    r"""The regressor matrix $\zeta(q, \dot q, \dot q_r, \ddot q_r)$ of the notes:

    $$\zeta = \begin{bmatrix}
    C_2(2\ddot q_{r1} + \ddot q_{r2}) - S_2(\dot q_2 \dot q_{r1} + (\dot q_1 + \dot q_2)\dot q_{r2})
      & \ddot q_{r1} & \ddot q_{r2} & \dot q_1 & 0 & C_1 & C_{12} \\
    C_2 \ddot q_{r1} + S_2 \dot q_1 \dot q_{r1} & 0 & \ddot q_{r1} + \ddot q_{r2} & 0 & \dot q_2 & 0 & C_{12}
    \end{bmatrix}$$

    **Arguments:** `q` (rad), `qd` measured velocity (rad/s), `qd_r` reference velocity, `qdd_r`
    reference acceleration, each of shape `(2,)`.

    **Returns:** shape `(2, 7)`, columns in the order of `a`.
    """
    q = as_vector(q, 2, "q", "regressor")
    qd = as_vector(qd, 2, "qd", "regressor")
    qd_r = as_vector(qd_r, 2, "qd_r", "regressor")
    qdd_r = as_vector(qdd_r, 2, "qdd_r", "regressor")
    S2, C2 = jnp.sin(q[1]), jnp.cos(q[1])
    C1, C12 = jnp.cos(q[0]), jnp.cos(q[0] + q[1])
    z = jnp.zeros_like(S2)
    row1 = jnp.stack(
        [
            C2 * (2 * qdd_r[0] + qdd_r[1]) - S2 * (qd[1] * qd_r[0] + (qd[0] + qd[1]) * qd_r[1]),
            qdd_r[0],
            qdd_r[1],
            qd[0],
            z,
            C1,
            C12,
        ]
    )
    row2 = jnp.stack([C2 * qdd_r[0] + S2 * qd[0] * qd_r[0], z, qdd_r[0] + qdd_r[1], z, qd[1], z, C12])
    return jnp.stack([row1, row2])
