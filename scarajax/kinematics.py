r"""Kinematics: DH and modified-DH transforms, tip position, Jacobian, singularities and
closed-form inverse kinematics.

Shorthand of the notes: $S_1 = \sin q_1$, $C_{12} = \cos(q_1 + q_2)$, and so on. The tip is

$$x = l_1 C_1 + l_2 C_{12},\qquad y = l_1 S_1 + l_2 S_{12}.$$

Every function is written for one arm and one configuration; batch with `jax.vmap`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ._checks import as_vector, concrete_or_none, require_single
from .params import ArmParams


def _check(p: ArmParams, func: str) -> None:
    if not isinstance(p, ArmParams):
        raise ValueError(f"{func}: p must be ArmParams, got {type(p).__name__}")
    require_single(p, func)


def dh_transform(theta: ArrayLike, d: ArrayLike, a: ArrayLike, alpha: ArrayLike) -> Float[Array, "4 4"]:
    r"""Standard (distal) Denavit-Hartenberg link transform
    $^{i-1}T_i = R_z(\theta_i) D_z(d_i) D_x(a_i) R_x(\alpha_i)$."""
    ct, st = jnp.cos(theta), jnp.sin(theta)
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    z, o = jnp.zeros_like(ct), jnp.ones_like(ct)
    return jnp.stack(
        [
            jnp.stack([ct, -st * ca, st * sa, a * ct]),
            jnp.stack([st, ct * ca, -ct * sa, a * st]),
            jnp.stack([z, sa * o, ca * o, d * o]),
            jnp.stack([z, z, z, o]),
        ]
    )


def mdh_transform(theta: ArrayLike, d: ArrayLike, a: ArrayLike, alpha: ArrayLike) -> Float[Array, "4 4"]:
    r"""Modified (Craig, proximal) DH link transform
    $^{i-1}T_i = R_x(\alpha_{i-1}) D_x(a_{i-1}) R_z(\theta_i) D_z(d_i)$; `a`, `alpha` are
    the previous link's $a_{i-1}, \alpha_{i-1}$."""
    ct, st = jnp.cos(theta), jnp.sin(theta)
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    z, o = jnp.zeros_like(ct), jnp.ones_like(ct)
    return jnp.stack(
        [
            jnp.stack([ct, -st, z, a * o]),
            jnp.stack([st * ca, ct * ca, -sa * o, -sa * d * o]),
            jnp.stack([st * sa, ct * sa, ca * o, ca * d * o]),
            jnp.stack([z, z, z, o]),
        ]
    )


def link_transforms(p: ArmParams, q: Float[ArrayLike, "2"], *, modified: bool = False) -> Float[Array, "2 4 4"]:
    r"""The two link transforms $^0T_1, ^1T_2$ from the DH table of the notes.

    Standard DH rows: $(\theta_1, 0, l_1, 0), (\theta_2, 0, l_2, 0)$. Modified DH rows:
    $(\theta_1, 0, 0, 0), (\theta_2, 0, l_1, 0)$ (`modified=True`).
    """
    _check(p, "link_transforms")
    q = as_vector(q, 2, "q", "link_transforms")
    zero = jnp.zeros_like(q[0])
    if modified:
        T1 = mdh_transform(q[0], zero, zero, zero)
        T2 = mdh_transform(q[1], zero, p.l1 + zero, zero)
    else:
        T1 = dh_transform(q[0], zero, p.l1 + zero, zero)
        T2 = dh_transform(q[1], zero, p.l2 + zero, zero)
    return jnp.stack([T1, T2])


def base_to_link2(p: ArmParams, q: Float[ArrayLike, "2"], *, modified: bool = False) -> Float[Array, "4 4"]:
    r"""The chain $^0T_2 = {}^0T_1\,{}^1T_2$ in the chosen DH convention."""
    T = link_transforms(p, q, modified=modified)
    return T[0] @ T[1]


def tip_from_transforms(p: ArmParams, q: Float[ArrayLike, "2"], *, modified: bool = False) -> Float[Array, "2"]:
    r"""Tip position through the homogeneous chain: $^0T_2 [0,0,0,1]^T$ (DH) or
    $^0T_2 [l_2,0,0,1]^T$ (modified DH)."""
    T = base_to_link2(p, q, modified=modified)
    origin = jnp.array([0.0, 0.0, 0.0, 1.0], T.dtype)
    local = origin + jnp.array([1.0, 0.0, 0.0, 0.0], T.dtype) * p.l2 if modified else origin
    return (T @ local)[:2]


def forward_kinematics(p: ArmParams, q: Float[ArrayLike, "2"]) -> Float[Array, "2"]:
    r"""Tip position $p = [l_1 C_1 + l_2 C_{12},\ l_1 S_1 + l_2 S_{12}]$ in metres.

    **Arguments:** `p` one arm; `q` joint angles `[theta1, theta2]` (rad), shape `(2,)`.
    """
    _check(p, "forward_kinematics")
    q = as_vector(q, 2, "q", "forward_kinematics")
    q12 = q[0] + q[1]
    return jnp.stack([p.l1 * jnp.cos(q[0]) + p.l2 * jnp.cos(q12), p.l1 * jnp.sin(q[0]) + p.l2 * jnp.sin(q12)])


def joint_positions(p: ArmParams, q: Float[ArrayLike, "2"]) -> Float[Array, "3 2"]:
    """Base, elbow and tip positions (rows), for drawing the arm."""
    _check(p, "joint_positions")
    q = as_vector(q, 2, "q", "joint_positions")
    elbow = jnp.stack([p.l1 * jnp.cos(q[0]), p.l1 * jnp.sin(q[0])])
    return jnp.stack([jnp.zeros_like(elbow), elbow, forward_kinematics(p, q)])


def jacobian(p: ArmParams, q: Float[ArrayLike, "2"]) -> Float[Array, "2 2"]:
    r"""Analytic Jacobian $J(q)$ with $\dot p = J(q) \dot q$:

    $$J = \begin{bmatrix} -l_1 S_1 - l_2 S_{12} & -l_2 S_{12} \\
    l_1 C_1 + l_2 C_{12} & l_2 C_{12} \end{bmatrix}$$
    """
    _check(p, "jacobian")
    q = as_vector(q, 2, "q", "jacobian")
    S1, C1 = jnp.sin(q[0]), jnp.cos(q[0])
    S12, C12 = jnp.sin(q[0] + q[1]), jnp.cos(q[0] + q[1])
    return jnp.stack(
        [
            jnp.stack([-p.l1 * S1 - p.l2 * S12, -p.l2 * S12]),
            jnp.stack([p.l1 * C1 + p.l2 * C12, p.l2 * C12]),
        ]
    )


def jacobian_dot(p: ArmParams, q: Float[ArrayLike, "2"], qd: Float[ArrayLike, "2"]) -> Float[Array, "2 2"]:
    r"""Time derivative $\dot J(q, \dot q)$, so that $\ddot p = J \ddot q + \dot J \dot q$."""
    _check(p, "jacobian_dot")
    q = as_vector(q, 2, "q", "jacobian_dot")
    qd = as_vector(qd, 2, "qd", "jacobian_dot")
    S1, C1 = jnp.sin(q[0]), jnp.cos(q[0])
    S12, C12 = jnp.sin(q[0] + q[1]), jnp.cos(q[0] + q[1])
    w12 = qd[0] + qd[1]
    return jnp.stack(
        [
            jnp.stack([-p.l1 * C1 * qd[0] - p.l2 * C12 * w12, -p.l2 * C12 * w12]),
            jnp.stack([-p.l1 * S1 * qd[0] - p.l2 * S12 * w12, -p.l2 * S12 * w12]),
        ]
    )


def jacobian_det(p: ArmParams, q: Float[ArrayLike, "2"]) -> Float[Array, ""]:
    r"""$\det J(q) = l_1 l_2 S_2$: zero on the singular lines $\theta_2 = 0, \pi$."""
    _check(p, "jacobian_det")
    q = as_vector(q, 2, "q", "jacobian_det")
    return p.l1 * p.l2 * jnp.sin(q[1])


def manipulability(p: ArmParams, q: Float[ArrayLike, "2"]) -> Float[Array, ""]:
    r"""Yoshikawa's manipulability $w = \sqrt{\det(J J^T)} = |\det J| = l_1 l_2 |S_2|$."""
    return jnp.abs(jacobian_det(p, q))


def is_singular(p: ArmParams, q: Float[ArrayLike, "2"], *, tol: float = 1e-6) -> Bool[Array, ""]:
    r"""Whether `rank J(q) < 2` to relative tolerance `tol`: $|\det J| \le$ `tol` $l_1 l_2$."""
    return manipulability(p, q) <= tol * p.l1 * p.l2


def reachable(p: ArmParams, xy: Float[ArrayLike, "2"]) -> Bool[Array, ""]:
    r"""Whether the tip can reach `xy`: $|l_1 - l_2| \le L \le l_1 + l_2$, $L = |xy|$
    (with a few ulps of slack, so a point computed by forward kinematics always counts)."""
    _check(p, "reachable")
    xy = as_vector(xy, 2, "xy", "reachable")
    L = jnp.sqrt(xy[0] ** 2 + xy[1] ** 2)
    slack = 16 * jnp.finfo(xy.dtype).eps * (p.l1 + p.l2)
    return (L <= p.l1 + p.l2 + slack) & (L >= jnp.abs(p.l1 - p.l2) - slack)


def _safe_arccos(c: Array) -> Array:
    # Double-where: arccos has an infinite slope at +-1, so evaluate it only strictly inside and
    # use the clipped constant (0 or pi) outside; gradients stay finite (zero) there.
    inside = jnp.abs(c) < 1
    c_in = jnp.where(inside, c, jnp.zeros_like(c))
    return jnp.where(inside, jnp.arccos(c_in), jnp.where(c >= 1, 0.0, jnp.pi).astype(c.dtype))


def _check_elbow(elbow: ArrayLike, func: str) -> Array:
    """`elbow` must be `+1` or `-1`: a `ValueError` naming it when its value is known (a Python
    number even under `jit`), an `eqx.error_if` when it is traced (under `jit`/`vmap` of an
    elbow array)."""
    rule = "elbow must be +1 (theta2 >= 0) or -1 (theta2 <= 0)"
    if isinstance(elbow, (str, bytes)) or jnp.shape(elbow) != ():
        raise ValueError(f"{func}: {rule}, a scalar; got elbow={elbow!r}")
    e = concrete_or_none(elbow)
    if e is not None:
        if not (np.issubdtype(e.dtype, np.number) and float(e) in (1.0, -1.0)):
            raise ValueError(f"{func}: {rule}; got elbow={e.item()!r}")
        return jnp.asarray(elbow)
    e = jnp.asarray(elbow)
    return eqx.error_if(e, (e != 1) & (e != -1), f"{func}: {rule} (a traced elbow was neither)")


# The tip of the returned pose must be within this fraction of the arm's reach l1 + l2 of the
# target for `ok`. The closed form loses accuracy where an arccos argument nears +-1 (the angle
# error there is ~sqrt(eps)): measured at most 1.4 sqrt(eps) in float64 and 4 sqrt(eps) in
# float32 over the whole workspace of arms with l2/l1 = 1/100 ... 100.
_IK_SQRT_EPS_TOL = 16.0


def _tip_matches(p: ArmParams, q: Array, xy: Array) -> Array:
    """Whether the tip of `q` is on `xy` to `_IK_SQRT_EPS_TOL sqrt(eps) (l1 + l2)`."""
    d = forward_kinematics(p, q) - xy
    tol = _IK_SQRT_EPS_TOL * np.sqrt(jnp.finfo(xy.dtype).eps) * (p.l1 + p.l2)
    return d[0] ** 2 + d[1] ** 2 <= tol**2  # squared: no sqrt to differentiate at zero


def _raise_if_unreachable(p: ArmParams, xy: Array, ok: Array, func: str) -> None:
    """`ValueError` for an unreachable target when every value is concrete. Under any
    transformation of `xy` or `p` (`jit`, `vmap`, `grad`, `jacfwd`) nothing is raised: the
    returned flag says it."""
    values = [concrete_or_none(x) for x in (ok, xy, p.l1, p.l2)]
    if any(v is None for v in values):
        return
    ok_c, xy_c, l1, l2 = values
    if not bool(ok_c):
        L = float(np.hypot(*xy_c))
        l1, l2 = float(l1), float(l2)
        raise ValueError(
            f"{func}: target xy={xy_c.tolist()} is unreachable: L={L!r} is outside "
            f"[|l1-l2|, l1+l2] = [{abs(l1 - l2)!r}, {l1 + l2!r}]"
        )


def inverse_kinematics(
    p: ArmParams, xy: Float[ArrayLike, "2"], elbow: int | ArrayLike = 1
) -> tuple[Float[Array, "2"], Bool[Array, ""]]:
    r"""Closed-form inverse kinematics, with $L = \sqrt{x^2 + y^2}$:

    $$\theta_1 = \operatorname{atan2}(y, x) \mp \cos^{-1}\frac{l_1^2 + L^2 - l_2^2}{2 l_1 L},\qquad
    \theta_2 = \pm\left(\pi - \cos^{-1}\frac{l_1^2 + l_2^2 - L^2}{2 l_1 l_2}\right)$$

    **Arguments:**
    - `p`: one arm.
    - `xy`: target tip position, shape `(2,)` (m).
    - `elbow`: `+1` for the branch with `theta2 >= 0`, `-1` for `theta2 <= 0` (may be an array
      under `vmap`).

    **Returns:** `(q, ok)`: `ok` is true when the target is reachable and the tip of `q` is on
    it (to `16 sqrt(eps)` of the reach $l_1 + l_2$). With concrete inputs (no `jit`, `vmap`,
    `grad` or `jacfwd` acting on `p` or `xy`) an unreachable target raises `ValueError`;
    under any of them the flag is `False` and `q` is the finite, gradient-safe closest
    configuration (the arm stretched or folded towards the target), with finite gradients.

    **The origin.** With $l_1 = l_2$ the origin is reached by the folded arm $\theta_2 = \pm\pi$
    at every $\theta_1$; the returned pose is $\theta_1 = 0$, $\theta_2 = $ `elbow` $\cdot\,\pi$.
    """
    _check(p, "inverse_kinematics")
    xy = as_vector(xy, 2, "xy", "inverse_kinematics")
    e = _check_elbow(elbow, "inverse_kinematics").astype(xy.dtype)
    ok = reachable(p, xy)
    _raise_if_unreachable(p, xy, ok, "inverse_kinematics")
    r2 = xy[0] ** 2 + xy[1] ** 2
    nonzero = r2 > 0
    L = jnp.sqrt(jnp.where(nonzero, r2, jnp.ones_like(r2)))  # safe sqrt at the origin
    # at the origin theta1 is free (l1 = l2): c1 = 1 picks theta1 = phi = 0
    c1 = jnp.where(nonzero, (p.l1**2 + r2 - p.l2**2) / (2 * p.l1 * L), 1.0)
    c2 = (p.l1**2 + p.l2**2 - r2) / (2 * p.l1 * p.l2)
    x_s = jnp.where(nonzero, xy[0], jnp.ones_like(xy[0]))
    y_s = jnp.where(nonzero, xy[1], jnp.zeros_like(xy[1]))
    phi = jnp.where(nonzero, jnp.arctan2(y_s, x_s), 0.0)
    theta1 = phi - e * _safe_arccos(c1)
    theta2 = e * (jnp.pi - _safe_arccos(c2))
    q = jnp.stack([theta1, theta2])
    ok = ok & _tip_matches(p, q, xy) & ((e == 1) | (e == -1))
    return q, ok


def inverse_kinematics_circles(
    p: ArmParams, xy: Float[ArrayLike, "2"], elbow: int | ArrayLike = 1
) -> tuple[Float[Array, "2"], Bool[Array, ""]]:
    r"""Inverse kinematics by the notes' construction: the elbow is an intersection of the
    circle of radius $l_1$ about the origin and the circle of radius $l_2$ about the target.

    Same arguments, returns and errors as [`inverse_kinematics`][]; angles are wrapped to
    $(-\pi, \pi]$. At the origin (with $l_1 = l_2$) the elbow is put at $\theta_1 = $
    `-elbow` $\cdot\,\pi/2$.
    """
    _check(p, "inverse_kinematics_circles")
    xy = as_vector(xy, 2, "xy", "inverse_kinematics_circles")
    e = _check_elbow(elbow, "inverse_kinematics_circles").astype(xy.dtype)
    ok = reachable(p, xy)
    _raise_if_unreachable(p, xy, ok, "inverse_kinematics_circles")
    r2 = xy[0] ** 2 + xy[1] ** 2
    nonzero = r2 > 0
    L = jnp.sqrt(jnp.where(nonzero, r2, jnp.ones_like(r2)))
    u = jnp.where(nonzero, xy / L, jnp.array([1.0, 0.0], xy.dtype))  # unit vector to the target
    n = jnp.stack([-u[1], u[0]])  # its left normal
    # Distance along u from the origin to the chord joining the two intersections.
    along = (L**2 + p.l1**2 - p.l2**2) / (2 * L)
    h2 = p.l1**2 - along**2
    pos = h2 > 0
    h = jnp.where(pos, jnp.sqrt(jnp.where(pos, h2, jnp.ones_like(h2))), 0.0)  # double-where
    along = jnp.clip(along, -p.l1, p.l1)
    # theta2 >= 0 (elbow=+1) puts the elbow on the right of the base-to-target line.
    elbow_pt = along * u - e * h * n
    theta1 = jnp.arctan2(elbow_pt[1], elbow_pt[0])
    d = xy - elbow_pt
    theta12 = jnp.arctan2(d[1], d[0])
    rel = theta12 - theta1
    theta2 = jnp.arctan2(jnp.sin(rel), jnp.cos(rel))
    q = jnp.stack([theta1, theta2])
    ok = ok & _tip_matches(p, q, xy) & ((e == 1) | (e == -1))
    return q, ok
