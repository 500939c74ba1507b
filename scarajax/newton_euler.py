r"""Inverse dynamics by the Newton-Euler recursion of the notes, in link frames.

Frame $i$ sits at the far end of link $i$ (standard DH), joint axes are $z_0 = [0, 0, 1]$,
gravity enters as an upward base acceleration $\dot v_0 = [0, g, 0]$.
$^{i}p_i = [l_i, 0, 0]$ is the origin of frame $i$ seen from frame $i-1$'s origin (in frame
$i$), and $^{i}s_i = [d_i - l_i, 0, 0]$ is the centre of mass relative to frame $i$'s origin.

Forward ($i = 1, 2$), with $R = {}^{i-1}R_i$:

$$\omega_i = R^T\omega_{i-1} + z_0\dot q_i,\quad
\dot\omega_i = R^T\dot\omega_{i-1} + z_0\ddot q_i + (R^T\omega_{i-1})\times(z_0\dot q_i)$$
$$\dot v_i = R^T\dot v_{i-1} + \dot\omega_i\times p_i + \omega_i\times(\omega_i\times p_i),\quad
a_i = \dot v_i + \dot\omega_i\times s_i + \omega_i\times(\omega_i\times s_i)$$

Backward ($i = 2, 1$), no load at the tip:

$$F_i = m_i a_i,\ N_i = I_i\dot\omega_i + \omega_i\times(I_i\omega_i),\
f_i = F_i + R_{i+1}f_{i+1},\
n_i = R_{i+1}n_{i+1} + p_i\times(R_{i+1}f_{i+1}) + (p_i + s_i)\times F_i + N_i$$

$$\tau_i = n_i\cdot z_0 + D_i\dot q_i$$

Each link's inertia tensor is taken as $\mathrm{diag}(I_i, I_i, I_i)$; only its $zz$ entry
acts in planar motion.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .params import ArmParams


def _rot_z(theta: Array) -> Float[Array, "3 3"]:
    c, s = jnp.cos(theta), jnp.sin(theta)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def newton_euler(p: ArmParams, q: Float[Array, "2"], qd: Float[Array, "2"], qdd: Float[Array, "2"]) -> dict[str, Array]:
    """The full recursion: returns `tau` and the link-frame forces `f` and moments `n`
    exerted on each link by its predecessor (shape `(2, 3)` each), plus the kinematic terms
    `w, wd, vd, a` per link."""
    dtype = q.dtype
    z0 = jnp.array([0.0, 0.0, 1.0], dtype)
    zero = jnp.zeros(3, dtype)
    R = [_rot_z(q[0]), _rot_z(q[1])]  # ^0R_1, ^1R_2
    l, d = [p.l1, p.l2], [p.d1, p.d2]
    m, inertia = [p.m1, p.m2], [p.I1, p.I2]
    pvec = [jnp.stack([li, 0 * li, 0 * li]) for li in l]
    svec = [jnp.stack([di - li, 0 * li, 0 * li]) for li, di in zip(l, d, strict=True)]

    w_prev, wd_prev = zero, zero
    vd_prev = jnp.stack([0 * p.g, p.g, 0 * p.g]).astype(dtype)
    w, wd, vd, acc = [], [], [], []
    for i in range(2):
        Rt = R[i].T
        wi = Rt @ w_prev + z0 * qd[i]
        wdi = Rt @ wd_prev + z0 * qdd[i] + jnp.cross(Rt @ w_prev, z0 * qd[i])
        vdi = Rt @ vd_prev + jnp.cross(wdi, pvec[i]) + jnp.cross(wi, jnp.cross(wi, pvec[i]))
        ai = vdi + jnp.cross(wdi, svec[i]) + jnp.cross(wi, jnp.cross(wi, svec[i]))
        w.append(wi), wd.append(wdi), vd.append(vdi), acc.append(ai)
        w_prev, wd_prev, vd_prev = wi, wdi, vdi

    f_next, n_next = zero, zero
    R_next = jnp.eye(3, dtype=dtype)  # ^2R_3: no link beyond the tip
    f, n = [None, None], [None, None]
    for i in (1, 0):
        F = m[i] * acc[i]
        Ii = inertia[i] * jnp.eye(3, dtype=dtype)
        N = Ii @ wd[i] + jnp.cross(w[i], Ii @ w[i])
        Rf = R_next @ f_next
        f[i] = F + Rf
        n[i] = R_next @ n_next + jnp.cross(pvec[i], Rf) + jnp.cross(pvec[i] + svec[i], F) + N
        f_next, n_next, R_next = f[i], n[i], R[i]

    friction = jnp.stack([p.D1, p.D2]) * qd
    tau = jnp.stack([n[0] @ z0, n[1] @ z0]) + friction
    return dict(
        tau=tau,
        f=jnp.stack(f),
        n=jnp.stack(n),
        w=jnp.stack(w),
        wd=jnp.stack(wd),
        vd=jnp.stack(vd),
        a=jnp.stack(acc),
    )


def inverse_dynamics_newton_euler(
    p: ArmParams, q: Float[Array, "2"], qd: Float[Array, "2"], qdd: Float[Array, "2"]
) -> Float[Array, "2"]:
    """Joint torques by the recursion (use `inverse_dynamics(..., method="newton_euler")`)."""
    return newton_euler(p, q, qd, qdd)["tau"]
