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
from ._trig import sincos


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
    # one float64 sincos per angle and C12 = C1 C2 - S1 S2 (see `scarajax.dynamics`, Speed):
    # the adaptive controllers evaluate this at every solver stage
    S1, C1 = sincos(q[0])
    S2, C2 = sincos(q[1])
    C12 = C1 * C2 - S1 * S2
    y11 = C2 * (2 * qdd_r[0] + qdd_r[1]) - S2 * (qd[1] * qd_r[0] + (qd[0] + qd[1]) * qd_r[1])
    y21 = C2 * qdd_r[0] + S2 * qd[0] * qd_r[0]
    # The entries without trigonometry are stacked; those with it are set by indexed updates.
    # For speed under vmap (measured ~2x on batched adaptive control): XLA's CPU backend emits
    # a stack of computed entries as one scalar loop that recomputes, per entry, the
    # trigonometry the entries share, whereas each update is its own vectorized loop.
    z = jnp.zeros_like(qd[0] + qd_r[0] + qdd_r[0])
    Y = jnp.stack(
        [
            jnp.stack([z, qdd_r[0], qdd_r[1], qd[0], z, z, z]),
            jnp.stack([z, z, qdd_r[0] + qdd_r[1], z, qd[1], z, z]),
        ]
    )
    for (i, j), v in {(0, 0): y11, (0, 5): C1, (0, 6): C12, (1, 0): y21, (1, 6): C12}.items():
        Y = Y.at[i, j].set(v)
    return Y
