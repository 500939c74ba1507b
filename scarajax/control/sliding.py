r"""Sliding mode control, robust to model errors.

$$s = \dot e + \Lambda e = \dot q - \dot q_r,\quad \dot q_r = \dot q_d - \Lambda e,\quad
\ddot q_r = \ddot q_d - \Lambda\dot e$$
$$\tau = \hat\tau - K\,\mathrm{sgn}(s),\qquad
\hat\tau = \hat M\ddot q_r + \hat C(q, \dot q)\dot q_r + \hat D\dot q + \hat g(q)
= \zeta(q, \dot q, \dot q_r, \ddot q_r)\hat a$$

With $V = \tfrac12 s^T M s$ and $K_i \ge |[\tilde M\ddot q_r + \tilde C\dot q_r + \tilde D\dot q
+ \tilde g]_i| + \eta_i$, $\dot V \le -\sum_i \eta_i |s_i|$: $s$ reaches zero in finite time
and $e$ then decays as $\dot e = -\Lambda e$.

**The boundary layer.** $\mathrm{sgn}(s)$ is discontinuous: an adaptive diffrax step-size
controller sees it as an invalid (non-smooth) right-hand side and shrinks its steps at every
switch, fixed steps chatter at the step rate, and its derivative is zero almost everywhere, so
gradients carry no information. `boundary_layer = phi > 0` replaces it by the saturation
$\mathrm{sat}(s/\phi)$: continuous, chatter-free, differentiable, with the error confined to
$|s_i| \le \phi$. Use `phi > 0` for gradients (gain tuning) and adaptive solvers; `phi = 0`
is the pure `sgn` law of the notes.

Inside the layer the law is a high-gain loop: $s$ relaxes with rate about $K_i/(\phi\,m)$
($m$ the effective inertia, $m_{22}$ for joint 2). With fixed steps keep
$\Delta t\,K_i/(\phi\,m) \lesssim 1$; a thinner layer makes the integrator itself oscillate and the
torque chatters again (on the default arm with $K_2 = 5$, $\Delta t = 1$ ms: $\phi \ge 0.05$).
"""

from __future__ import annotations

from typing import final

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._checks import concrete_or_none
from ..regressor import regressor_times
from ..trajectories import JointReference, as_joint_reference
from .base import Controller, Target, apply, check_gain, gain, model


def switching(s: Array, phi: Array) -> Array:
    r"""$\mathrm{sgn}(s)$ for `phi == 0`, $\mathrm{sat}(s/\phi)$ for `phi > 0` (NaN-free in both)."""
    smooth = phi > 0
    phi_safe = jnp.where(smooth, phi, 1.0)
    return jnp.where(smooth, jnp.clip(s / phi_safe, -1.0, 1.0), jnp.sign(s))


def reference_velocity(reference: JointReference, Lambda: Array, t, q, qd):
    """`(r, e, e_dot, qd_r, qdd_r, s)` for the sliding-mode and adaptive laws."""
    r = reference(t)
    e, ed = q - r.q, qd - r.qd
    qd_r = r.qd - apply(Lambda, e)
    qdd_r = r.qdd - apply(Lambda, ed)
    return r, e, ed, qd_r, qdd_r, qd - qd_r


@final
class SlidingMode(Controller):
    r"""Sliding mode control $\tau = \zeta(q, \dot q, \dot q_r, \ddot q_r)\hat a - K\,\mathrm{sat}(s/\phi)$.

    **Fields:** `reference` (joint), `a_hat` (7,), `Lambda` (sliding-surface slope, symmetric
    positive definite), `K` (switching gain, positive definite diagonal, N m), `boundary_layer`
    $\phi \ge 0$ (`0` = pure `sgn`).
    """

    reference: JointReference = eqx.field(converter=as_joint_reference)
    a_hat: Float[Array, "7"] = eqx.field(converter=model)
    Lambda: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)
    K: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)
    boundary_layer: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True, default=0.0)

    def __check_init__(self):
        check_gain(self.Lambda, "Lambda", "SlidingMode")
        check_gain(self.K, "K", "SlidingMode")
        if self.K.ndim == 2:
            raise ValueError("SlidingMode: K must be diagonal (a scalar or shape (2,)), as in the notes")
        phi = concrete_or_none(self.boundary_layer)
        if phi is not None and not (phi.shape in ((), (2,)) and (phi >= 0).all()):
            raise ValueError(f"SlidingMode: boundary_layer must be >= 0, scalar or (2,); got {phi.tolist()}")

    def __call__(self, t, q, qd, z):
        _, _, _, qd_r, qdd_r, s = reference_velocity(self.reference, self.Lambda, t, q, qd)
        tau_hat = regressor_times(q, qd, qd_r, qdd_r, self.a_hat)
        return tau_hat - self.K * switching(s, self.boundary_layer), z

    def target(self, t) -> Target:
        return Target(q=self.reference(t).q)

    def diagnostics(self, t, q, qd, z):
        r, e, ed, _, _, s = reference_velocity(self.reference, self.Lambda, t, q, qd)
        return dict(q_d=r.q, e=e, e_dot=ed, s=s)
