r"""Dynamics in closed form (the notes' first derivation), and the entry point that selects
one of the four routes.

$$\tau = M(q)\ddot q + h(q, \dot q) + D \dot q + g(q) = M(q)\ddot q + C(q, \dot q)\dot q + D\dot q + g(q)$$

$$M(q) = \begin{bmatrix} 2M_{12}C_2 + m_{11} & M_{12}C_2 + m_{22} \\ M_{12}C_2 + m_{22} & m_{22}\end{bmatrix},\quad
h = \begin{bmatrix} -M_{12}S_2(\dot\theta_2^2 + 2\dot\theta_1\dot\theta_2) \\ M_{12}S_2\dot\theta_1^2\end{bmatrix},\quad
g = \begin{bmatrix} g_1C_1 + g_2C_{12} \\ g_2C_{12}\end{bmatrix}$$

The closed-form functions take either the physical parameters (`ArmParams`) or a
base-parameter vector `a` of shape `(7,)` (for instance an estimate `a_hat` returned by
identification), so that a controller's model and the true plant use the same code.
All functions are written for one arm and one state; batch with `jax.vmap`.

**Speed.** `forward_dynamics` and the closed-form inverse dynamics are the inner loop of every
batched simulation, so they are written on scalars (one `jnp.stack` at the end: under `vmap`
each intermediate stack/slice would be a concatenate or strided gather over the batch) and
take their trigonometry from one float64 `sincos` per joint angle (`scarajax._trig`: XLA's
float64 `sin`/`cos` are scalar calls costing ~50 multiply-adds each on CPU), with
$C_{12} = C_1C_2 - S_1S_2$ instead of a third call. Values agree with the textbook
`jnp.cos`/`jnp.sin` form to rounding.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from ._checks import as_vector, require_single
from ._trig import sincos
from .params import ArmParams, as_base_parameters

Method = Literal["closed_form", "lagrange", "newton_euler", "reaction_forces"]
METHODS: tuple[str, ...] = ("closed_form", "lagrange", "newton_euler", "reaction_forces")

ParamsLike = ArmParams | Float[ArrayLike, "7"]


def _base(p: ParamsLike, func: str) -> Array:
    require_single(p, func)
    a = as_base_parameters(p, name=f"{func}: p")
    if a.shape != (7,):
        raise ValueError(
            f"{func}: p must be one arm (base parameters of shape (7,)); got shape {a.shape}; "
            "map over a batch with jax.vmap"
        )
    return a


def _unstack(v: Array) -> tuple[Array, ...]:
    """The entries of a short vector, taken by one `split` rather than by indexing each: in
    reverse mode the split transposes to one concatenate, which XLA folds against the stack
    the cotangent meets, where each index would transpose to a pad of its own (measured:
    the pads took ~30 % of a batched gradient's time)."""
    return tuple(jnp.squeeze(x, 0) for x in jnp.split(v, v.shape[0]))


def _trig_of(q1: Array, q2: Array) -> tuple[Array, Array, Array, Array, Array]:
    """`(S1, C1, S2, C2, C12)` of the joint angles, from two `sincos` (see the module)."""
    s1, c1 = sincos(q1)
    s2, c2 = sincos(q2)
    return s1, c1, s2, c2, c1 * c2 - s1 * s2


def _trig(q: Array) -> tuple[Array, Array, Array, Array, Array]:
    """`_trig_of` of one joint state vector."""
    return _trig_of(*_unstack(q))


def _mass_entries(a: Array, c2: Array) -> tuple[Array, Array, Array]:
    """`(M11, M12 = M21, M22)` of the inertia matrix, given `C2`."""
    c = a[0] * c2
    return 2 * c + a[1], c + a[2], a[2] + 0 * c  # `0 * c`: M22 gets the batch shape of c


def _bias_entries(a: Array, trig, qd: Array) -> tuple[Array, Array]:
    """`h + D qd + g` per joint (every torque but the inertial one), from `_trig`."""
    _, c1, s2, _, c12 = trig
    v1, v2 = _unstack(qd)
    s = a[0] * s2
    h1, h2 = -s * (v2**2 + 2 * v1 * v2), s * v1**2
    return h1 + a[3] * v1 + (a[5] * c1 + a[6] * c12), h2 + a[4] * v2 + a[6] * c12


def mass_matrix(p: ParamsLike, q: Float[ArrayLike, "2"]) -> Float[Array, "2 2"]:
    r"""Inertia matrix $M(q)$ (symmetric positive definite for a physical arm), kg m^2."""
    a = _base(p, "mass_matrix")
    q = as_vector(q, 2, "q", "mass_matrix")
    m11, m12, m22 = _mass_entries(a, sincos(q[1])[1])
    return jnp.stack([m11, m12, m12, m22]).reshape(2, 2)


def coriolis_matrix(p: ParamsLike, q: Float[ArrayLike, "2"], qd: Float[ArrayLike, "2"]) -> Float[Array, "2 2"]:
    r"""The Coriolis/centrifugal matrix $C(q, \dot q)$ with $h = C \dot q$ and
    $\dot M - 2C$ skew-symmetric:

    $$C = \begin{bmatrix} -M_{12}S_2\dot\theta_2 & -M_{12}S_2(\dot\theta_1 + \dot\theta_2) \\
    M_{12}S_2\dot\theta_1 & 0\end{bmatrix}$$
    """
    a = _base(p, "coriolis_matrix")
    q = as_vector(q, 2, "q", "coriolis_matrix")
    qd = as_vector(qd, 2, "qd", "coriolis_matrix")
    s = a[0] * sincos(q[1])[0]
    return jnp.stack([-s * qd[1], -s * (qd[0] + qd[1]), s * qd[0], 0 * s]).reshape(2, 2)


def coriolis_centrifugal(p: ParamsLike, q: Float[ArrayLike, "2"], qd: Float[ArrayLike, "2"]) -> Float[Array, "2"]:
    r"""Centrifugal and Coriolis torques $h(q, \dot q) = C(q, \dot q)\dot q$, N m."""
    a = _base(p, "coriolis_centrifugal")
    q = as_vector(q, 2, "q", "coriolis_centrifugal")
    qd = as_vector(qd, 2, "qd", "coriolis_centrifugal")
    s = a[0] * sincos(q[1])[0]
    return jnp.stack([-s * (qd[1] ** 2 + 2 * qd[0] * qd[1]), s * qd[0] ** 2])


def gravity_torque(p: ParamsLike, q: Float[ArrayLike, "2"]) -> Float[Array, "2"]:
    r"""Gravity torques $g(q) = [g_1 C_1 + g_2 C_{12},\ g_2 C_{12}]$, N m."""
    a = _base(p, "gravity_torque")
    q = as_vector(q, 2, "q", "gravity_torque")
    _, C1, _, _, C12 = _trig(q)
    return jnp.stack([a[5] * C1 + a[6] * C12, a[6] * C12])


def friction_torque(p: ParamsLike, qd: Float[ArrayLike, "2"]) -> Float[Array, "2"]:
    r"""Viscous friction torques $D \dot q$, $D = \mathrm{diag}(D_1, D_2)$, N m."""
    a = _base(p, "friction_torque")
    qd = as_vector(qd, 2, "qd", "friction_torque")
    return a[3:5] * qd


def kinetic_energy(p: ParamsLike, q: Float[ArrayLike, "2"], qd: Float[ArrayLike, "2"]) -> Float[Array, ""]:
    r"""Kinetic energy $K = \tfrac12 \dot q^T M(q) \dot q$, J."""
    qd = as_vector(qd, 2, "qd", "kinetic_energy")
    return 0.5 * qd @ mass_matrix(p, q) @ qd


def potential_energy(p: ParamsLike, q: Float[ArrayLike, "2"]) -> Float[Array, ""]:
    r"""Potential energy $P = m_1 g d_1 S_1 + m_2 g (l_1 S_1 + d_2 S_{12}) = g_1 S_1 + g_2 S_{12}$, J
    (zero at the base height), so that $g(q) = \partial P / \partial q$."""
    a = _base(p, "potential_energy")
    q = as_vector(q, 2, "q", "potential_energy")
    S1, C1, S2, C2, _ = _trig(q)
    return a[5] * S1 + a[6] * (S1 * C2 + C1 * S2)


def _closed_form(a: Array, q: Array, qd: Array, qdd: Array) -> Array:
    """`M(q) qdd + h + D qd + g` on scalars, stacked once (see the module's note on speed)."""
    trig = _trig(q)
    m11, m12, m22 = _mass_entries(a, trig[3])
    b1, b2 = _bias_entries(a, trig, qd)
    u1, u2 = _unstack(qdd)
    return jnp.stack([(m11 * u1 + m12 * u2) + b1, (m12 * u1 + m22 * u2) + b2])


def inverse_dynamics(
    p: ParamsLike,
    q: Float[ArrayLike, "2"],
    qd: Float[ArrayLike, "2"],
    qdd: Float[ArrayLike, "2"],
    *,
    method: Method = "closed_form",
) -> Float[Array, "2"]:
    r"""Joint torques $\tau = M(q)\ddot q + h(q, \dot q) + D\dot q + g(q)$ (friction included), N m.

    **Arguments:**
    - `p`: one arm (`ArmParams`), or base parameters `a` of shape `(7,)` for `"closed_form"`.
    - `q, qd, qdd`: joint angles (rad), velocities (rad/s), accelerations (rad/s^2), each `(2,)`.
    - `method`: the derivation: `"closed_form"` (the notes' formulas), `"lagrange"` (autodiff
      of $L = K - P$ from the centre-of-mass kinematics), `"newton_euler"` (link-frame
      recursion) or `"reaction_forces"` (per-link equations with the joint reactions
      eliminated). All four agree to rounding.
    """
    q = as_vector(q, 2, "q", "inverse_dynamics")
    qd = as_vector(qd, 2, "qd", "inverse_dynamics")
    qdd = as_vector(qdd, 2, "qdd", "inverse_dynamics")
    if method == "closed_form":
        return _closed_form(_base(p, "inverse_dynamics"), q, qd, qdd)
    if method not in METHODS:
        raise ValueError(f"inverse_dynamics: method must be one of {METHODS}; got {method!r}")
    if not isinstance(p, ArmParams):
        raise ValueError(
            f"inverse_dynamics: method={method!r} needs the physical parameters (ArmParams); "
            f"got {type(p).__name__} (base parameters work only with method='closed_form')"
        )
    require_single(p, "inverse_dynamics")
    if method == "lagrange":
        from .lagrange import inverse_dynamics_lagrange

        return inverse_dynamics_lagrange(p, q, qd, qdd)
    if method == "newton_euler":
        from .newton_euler import inverse_dynamics_newton_euler

        return inverse_dynamics_newton_euler(p, q, qd, qdd)
    from .reaction_forces import inverse_dynamics_reaction_forces

    return inverse_dynamics_reaction_forces(p, q, qd, qdd)[0]


def solve2(M: Float[Array, "2 2"], b: Float[Array, "2"]) -> Float[Array, "2"]:
    r"""Solve the 2x2 system $M x = b$ in closed form (Cramer's rule).

    Written by hand because a library solve (`jnp.linalg.solve`) dispatches a LAPACK call per
    system, which under `vmap` over thousands of arms costs far more than these six
    multiply-adds; for a symmetric positive definite $M$ this is as accurate.
    """
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    return jnp.stack([M[1, 1] * b[0] - M[0, 1] * b[1], M[0, 0] * b[1] - M[1, 0] * b[0]]) / det


def _accelerations(a: Array, q1, q2, v1, v2, t1, t2) -> tuple[Array, Array]:
    """The two joint accelerations from scalar components (see `forward_dynamics`)."""
    trig = _trig_of(q1, q2)
    m11, m12, m22 = _mass_entries(a, trig[3])
    b1, b2 = _bias_entries(a, trig, jnp.stack([v1, v2]))
    r1, r2 = t1 - b1, t2 - b2
    det = m11 * m22 - m12 * m12
    # each acceleration divided by det, not multiplied by 1/det: XLA's CPU backend duplicates
    # cheap producers (the trigonometry) into every consumer loop, but never an expensive one
    # such as a division; each acceleration thus becomes one loop that later stages read
    return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det


def forward_dynamics(
    p: ParamsLike, q: Float[ArrayLike, "2"], qd: Float[ArrayLike, "2"], tau: Float[ArrayLike, "2"]
) -> Float[Array, "2"]:
    r"""Joint accelerations $\ddot q = M(q)^{-1}(\tau - h(q, \dot q) - D\dot q - g(q))$, by a
    2x2 solve (no general inverse).

    The inner loop of the simulator: written on scalars with one `sincos` per angle (see the
    module); the same arithmetic as `solve2(mass_matrix(p, q), tau - bias)`.
    """
    a = _base(p, "forward_dynamics")
    q = as_vector(q, 2, "q", "forward_dynamics")
    qd = as_vector(qd, 2, "qd", "forward_dynamics")
    tau = as_vector(tau, 2, "tau", "forward_dynamics")
    # divide before stacking: a consumer taking the stack apart again then sees plain scalars
    return jnp.stack(_accelerations(a, *_unstack(q), *_unstack(qd), *_unstack(tau)))


def forward_dynamics_components(
    p: ParamsLike,
    q: tuple[Float[ArrayLike, ""], Float[ArrayLike, ""]],
    qd: tuple[Float[ArrayLike, ""], Float[ArrayLike, ""]],
    tau: tuple[Float[ArrayLike, ""], Float[ArrayLike, ""]],
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    r"""[`forward_dynamics`][scarajax.forward_dynamics] on the components of `q`, `qd` and
    `tau` (pairs of scalars), returning $(\ddot\theta_1, \ddot\theta_2)$: the same values.

    For batched inner loops: under `vmap` the vector form stacks the two components of each
    argument into a `(B, 2)` array that the dynamics take apart again, and XLA's CPU backend
    materializes such arrays once per use; the simulator keeps every component as its own
    `(B,)` array and calls this form.
    """
    a = _base(p, "forward_dynamics_components")
    return _accelerations(a, *(jnp.asarray(x) for x in (*q, *qd, *tau)))


def mass_matrix_dot(p: ParamsLike, q: Float[ArrayLike, "2"], qd: Float[ArrayLike, "2"]) -> Float[Array, "2 2"]:
    r"""$\dot M(q, \dot q) = \frac{\partial M}{\partial q}\dot q$, by a forward-mode JVP."""
    a = _base(p, "mass_matrix_dot")
    q = as_vector(q, 2, "q", "mass_matrix_dot")
    qd = as_vector(qd, 2, "qd", "mass_matrix_dot")
    return jax.jvp(lambda qq: mass_matrix(a, qq), (q,), (qd,))[1]


def skew_symmetry_matrix(p: ParamsLike, q: Float[ArrayLike, "2"], qd: Float[ArrayLike, "2"]) -> Float[Array, "2 2"]:
    r"""$N = \dot M(q) - 2 C(q, \dot q)$, skew-symmetric for every state, so $x^T N x = 0$."""
    return mass_matrix_dot(p, q, qd) - 2 * coriolis_matrix(p, q, qd)


def is_skew_symmetric(N: Float[ArrayLike, "n n"], *, rtol: float = 1e-10) -> Bool[Array, ""]:
    """Whether `N + N^T` vanishes relative to the size of `N`."""
    N = jnp.asarray(N)
    scale = jnp.maximum(jnp.max(jnp.abs(N)), jnp.finfo(N.dtype).tiny)
    return jnp.max(jnp.abs(N + N.T)) <= rtol * scale


def is_positive_definite(M: Float[ArrayLike, "n n"]) -> Bool[Array, ""]:
    """Whether the symmetric part of `M` has only positive eigenvalues."""
    M = jnp.asarray(M)
    return jnp.all(jnp.linalg.eigvalsh(0.5 * (M + M.T)) > 0)
