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


def _split(v: Array, n: int) -> list[Array]:
    return [jnp.squeeze(x, 0) for x in jnp.split(v, n)]  # one split, not n indexings


def _entries(q, qd, qd_r, qdd_r):
    """The non-zero entries of the regressor, as scalars (one sincos per angle)."""
    q1, q2 = _split(q, 2)
    v1, v2 = _split(qd, 2)
    r1, r2 = _split(qd_r, 2)
    u1, u2 = _split(qdd_r, 2)
    S1, C1 = sincos(q1)
    S2, C2 = sincos(q2)
    C12 = C1 * C2 - S1 * S2
    y11 = C2 * (2 * u1 + u2) - S2 * (v2 * r1 + (v1 + v2) * r2)
    y21 = C2 * u1 + S2 * v1 * r1
    return y11, y21, u1, u2, v1, v2, C1, C12


def regressor_times(
    q: Float[ArrayLike, "2"],
    qd: Float[ArrayLike, "2"],
    qd_r: Float[ArrayLike, "2"],
    qdd_r: Float[ArrayLike, "2"],
    a: Float[ArrayLike, "7"],
) -> Float[Array, "2"]:
    r"""$\zeta(q, \dot q, \dot q_r, \ddot q_r)\,a$ without forming $\zeta$; the same value as
    `regressor(q, qd, qd_r, qdd_r) @ a` to rounding.

    Written out for the controllers that evaluate it at every solver stage (adaptive, sliding
    mode): as scalar expressions it fuses with the rest of the vector field, where the matrix
    product of a freshly assembled $\zeta$ does not. Measured on batched Slotine-Li adaptive
    control (4096 arms, 500 steps, 2-core CPU, runs interleaved): 1.3x faster.
    """
    q, qd, qd_r, qdd_r, a = (jnp.asarray(x) for x in (q, qd, qd_r, qdd_r, a))
    y11, y21, u1, u2, v1, v2, C1, C12 = _entries(q, qd, qd_r, qdd_r)
    a0, a1, a2, a3, a4, a5, a6 = _split(a, 7)
    tau1 = y11 * a0 + u1 * a1 + u2 * a2 + v1 * a3 + C1 * a5 + C12 * a6
    tau2 = y21 * a0 + (u1 + u2) * a2 + v2 * a4 + C12 * a6
    return jnp.stack([tau1, tau2])


def regressor_transpose_times(
    q: Float[ArrayLike, "2"],
    qd: Float[ArrayLike, "2"],
    qd_r: Float[ArrayLike, "2"],
    qdd_r: Float[ArrayLike, "2"],
    s: Float[ArrayLike, "2"],
) -> Float[Array, "7"]:
    r"""$\zeta(q, \dot q, \dot q_r, \ddot q_r)^T s$ without forming $\zeta$ (the direction of the
    adaptive update law); the same value as `regressor(...).T @ s` (see [`regressor_times`][])."""
    q, qd, qd_r, qdd_r, s = (jnp.asarray(x) for x in (q, qd, qd_r, qdd_r, s))
    y11, y21, u1, u2, v1, v2, C1, C12 = _entries(q, qd, qd_r, qdd_r)
    s1, s2 = _split(s, 2)
    return jnp.stack(
        [y11 * s1 + y21 * s2, u1 * s1, u2 * s1 + (u1 + u2) * s2, v1 * s1, v2 * s2, C1 * s1, C12 * (s1 + s2)]
    )
