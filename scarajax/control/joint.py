r"""Joint-space controllers of the notes: gravity compensation + PD, and the inverse-dynamics
family (feedforward, feedforward + PD, feedback + PD, computed torque).

With the model estimate $\hat a$ (hats: estimated values) the inverse dynamics is
$\hat\tau(q, \dot q, \ddot q) = \hat M(q)\ddot q + \hat h(q, \dot q) + \hat D\dot q + \hat g(q)$,
and $e = q - q_d$.
"""

from __future__ import annotations

from typing import final

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._checks import as_float
from ..dynamics import gravity_torque, inverse_dynamics
from ..trajectories import JointReference, as_joint_reference
from .base import Controller, Target, apply, check_gain, gain, model


class AbstractJointTracking(Controller):
    """Abstract: a joint reference, a model estimate, the joint target and error diagnostics."""

    reference: JointReference = eqx.field(converter=as_joint_reference)
    a_hat: Float[Array, "7"] = eqx.field(converter=model)

    def errors(self, t, q, qd):
        r"""`(r, e, e_dot)`: the reference sample and $e = q - q_d$, $\dot e = \dot q - \dot q_d$."""
        r = self.reference(t)
        return r, q - r.q, qd - r.qd

    def target(self, t) -> Target:
        return Target(q=self.reference(t).q)

    def diagnostics(self, t, q, qd, z):
        r, e, ed = self.errors(t, q, qd)
        return dict(q_d=r.q, e=e, e_dot=ed)


class AbstractPD(AbstractJointTracking):
    """Abstract: a joint tracking controller with PD gains `Kp`, `Kd` (symmetric positive
    definite; a vector is a diagonal gain), checked once for every subclass."""

    Kp: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)
    Kd: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)

    def __check_init__(self):
        check_gain(self.Kp, "Kp", type(self).__name__)
        check_gain(self.Kd, "Kd", type(self).__name__)


@final
class GravityPD(AbstractPD):
    r"""Gravity compensation + PD (point-to-point):

    $$\tau = -K_p(q - q_d) - K_d\dot q + \hat g(q)$$

    `Kp`, `Kd` positive definite (a vector is a diagonal gain). With exact gravity
    compensation the Lyapunov function
    $V = \tfrac12(\dot q^T M \dot q + e^T K_p e)$ has $\dot V = -\dot q^T (K_d + D)\dot q \le 0$,
    so $(q_d, 0)$ is asymptotically stable (see `scarajax.control.lyapunov`). The reference is
    normally a set point; for a moving reference only its position is used, as in the notes.
    """

    def __call__(self, t, q, qd, z):
        r = self.reference(t)
        tau = -apply(self.Kp, q - r.q) - apply(self.Kd, qd) + gravity_torque(self.a_hat, q)
        return tau, z


@final
class InverseDynamicsFF(AbstractJointTracking):
    r"""Inverse-dynamics feedforward: $\tau = \hat\tau(q_d, \dot q_d, \ddot q_d)$.

    Open loop: with a perfect model the error obeys $M e_{dd} + D e_d = \varepsilon_{ff}$ only
    to first order, and any initial error or model error persists."""

    def __call__(self, t, q, qd, z):
        r = self.reference(t)
        return inverse_dynamics(self.a_hat, r.q, r.qd, r.qdd), z


@final
class InverseDynamicsFFPD(AbstractPD):
    r"""Feedforward + PD: $\tau = \hat\tau(q_d, \dot q_d, \ddot q_d) - K_p e - K_d\dot e$."""

    def __call__(self, t, q, qd, z):
        r, e, ed = self.errors(t, q, qd)
        tau = inverse_dynamics(self.a_hat, r.q, r.qd, r.qdd) - apply(self.Kp, e) - apply(self.Kd, ed)
        return tau, z


@final
class InverseDynamicsFBPD(AbstractPD):
    r"""Feedback + PD, the model evaluated at the measured state:
    $\tau = \hat\tau(q, \dot q, \ddot q_d) - K_p e - K_d\dot e$."""

    def __call__(self, t, q, qd, z):
        r, e, ed = self.errors(t, q, qd)
        tau = inverse_dynamics(self.a_hat, q, qd, r.qdd) - apply(self.Kp, e) - apply(self.Kd, ed)
        return tau, z


@final
class ComputedTorque(AbstractPD):
    r"""Computed torque (feedback linearization plus servo compensation):

    $$\tau = \hat\tau(q, \dot q, \ddot q_a),\qquad \ddot q_a = \ddot q_d - K_d\dot e - K_p e$$

    With an exact model the closed loop is exactly $\ddot e + K_d\dot e + K_p e = 0$.
    """

    def __call__(self, t, q, qd, z):
        r, e, ed = self.errors(t, q, qd)
        qdd_a = r.qdd - apply(self.Kd, ed) - apply(self.Kp, e)
        return inverse_dynamics(self.a_hat, q, qd, qdd_a), z

    @staticmethod
    def critically_damped(omega) -> tuple[Array, Array]:
        r"""Gains for $\ddot e + 2\omega\dot e + \omega^2 e = 0$ per joint: `(Kp, Kd)`."""
        w = jnp.broadcast_to(as_float(omega), (2,))
        return w**2, 2 * w
