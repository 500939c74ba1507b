r"""Adaptive control: Slotine-Li's adaptive law, and a self-tuning controller.

**Slotine-Li** (model errors and parameter drift). With $s = \dot q - \dot q_r$,
$\dot q_r = \dot q_d - \Lambda e$:

$$\tau = \zeta(q, \dot q, \dot q_r, \ddot q_r)\hat a - K_D s,\qquad \dot{\hat a} = -\Gamma\zeta^T s$$

$V = \tfrac12(s^T M s + \tilde a^T\Gamma^{-1}\tilde a)$ gives $\dot V = -s^T K_D s \le 0$
($\tilde a = \hat a - a$): the tracking error converges; $\hat a$ converges to $a$ only under
persistent excitation.

**Self-tuning** (the notes' last slide: online identification feeding a model-based
controller). Recursive least squares on a *filtered* regressor estimates $a$ online, and
computed torque uses the current estimate. Accelerations are never needed: writing the
dynamics as $\tau = \frac{d}{dt}[W_1(q, \dot q)a] + W_2(q, \dot q)a$ with
$W_1 a = M(q)\dot q$ (the generalized momentum) and filtering both sides with
$\lambda_f/(s + \lambda_f)$ gives the linear model

$$\tau_f = Y_f a,\qquad Y_f = \lambda_f(W_1 - W_{1f}) + W_{2f},$$

where $W_{1f}, W_{2f}, \tau_f$ are low-pass filtered signals (controller states). The
continuous-time RLS law with forgetting is
$\dot{\hat a} = P Y_f^T(\tau_f - Y_f\hat a)$, $\dot P = \beta P - P Y_f^T Y_f P$.
"""

from __future__ import annotations

from typing import final

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._checks import concrete_or_none
from ..dynamics import inverse_dynamics
from ..regressor import regressor, regressor_times, regressor_transpose_times
from ..trajectories import JointReference, as_joint_reference
from .base import Controller, Target, apply, check_gain, gain, model
from .sliding import reference_velocity


@final
class Adaptive(Controller):
    r"""Slotine-Li adaptive control; the controller state is $\hat a$ (7,).

    **Fields:** `reference` (joint), `a_hat0` initial estimate (7,), `Lambda` (2x2 or (2,)),
    `K_D` (2x2 or (2,)), `Gamma` adaptation gain (7x7, (7,) diagonal, or scalar), all
    symmetric positive definite.
    """

    reference: JointReference = eqx.field(converter=as_joint_reference)
    a_hat0: Float[Array, "7"] = eqx.field(converter=model)
    Lambda: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)
    K_D: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)
    Gamma: Float[Array, "*7"] = eqx.field(converter=gain, kw_only=True)

    def __check_init__(self):
        check_gain(self.Lambda, "Lambda", "Adaptive")
        check_gain(self.K_D, "K_D", "Adaptive")
        check_gain(self.Gamma, "Gamma", "Adaptive", n=7)

    def init_state(self, q0, qd0):
        return self.a_hat0.astype(jnp.result_type(q0))

    def __call__(self, t, q, qd, a_hat):
        _, _, _, qd_r, qdd_r, s = reference_velocity(self.reference, self.Lambda, t, q, qd)
        tau = regressor_times(q, qd, qd_r, qdd_r, a_hat) - apply(self.K_D, s)
        a_hat_dot = -apply(self.Gamma, regressor_transpose_times(q, qd, qd_r, qdd_r, s))
        return tau, a_hat_dot

    def target(self, t) -> Target:
        return Target(q=self.reference(t).q)

    def diagnostics(self, t, q, qd, a_hat):
        r, e, ed, _, _, s = reference_velocity(self.reference, self.Lambda, t, q, qd)
        return dict(q_d=r.q, e=e, e_dot=ed, s=s, a_hat=a_hat)


def momentum_regressor(q: Float[Array, "2"], qd: Float[Array, "2"]) -> Float[Array, "2 7"]:
    r"""$W_1(q, \dot q)$ with $W_1 a = M(q)\dot q$: the inertia columns of $\zeta(q, 0, 0, \dot q)$."""
    mask = jnp.array([1, 1, 1, 0, 0, 0, 0], q.dtype)
    return regressor(q, jnp.zeros_like(qd), jnp.zeros_like(qd), qd) * mask


def momentum_remainder(q: Float[Array, "2"], qd: Float[Array, "2"]) -> Float[Array, "2 7"]:
    r"""$W_2(q, \dot q)$ with $\tau = \frac{d}{dt}(W_1 a) + W_2 a$:
    $W_2 = \zeta(q, \dot q, \dot q, 0) - \frac{\partial W_1}{\partial q}\dot q$ (a JVP)."""
    dW1 = jax.jvp(lambda x: momentum_regressor(x, qd), (q,), (qd,))[1]
    return regressor(q, qd, qd, jnp.zeros_like(qd)) - dW1


class SelfTuningState(eqx.Module):
    """Internal state of [`SelfTuning`][]: filters, the estimate and the RLS covariance."""

    W1f: Float[Array, "2 7"]
    W2f: Float[Array, "2 7"]
    tau_f: Float[Array, "2"]
    a_hat: Float[Array, "7"]
    P: Float[Array, "7 7"]


@final
class SelfTuning(Controller):
    r"""Self-tuning controller: continuous RLS on the filtered regressor feeding computed torque.

    **Fields:** `reference` (joint), `a_hat0` (7,), `Kp, Kd` (computed-torque gains),
    `P0` initial covariance (scalar, (7,) or 7x7), `filter_bandwidth` $\lambda_f$ (rad/s),
    `forgetting` $\beta \ge 0$ (1/s).
    """

    reference: JointReference = eqx.field(converter=as_joint_reference)
    a_hat0: Float[Array, "7"] = eqx.field(converter=model)
    Kp: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)
    Kd: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)
    P0: Float[Array, "*7"] = eqx.field(converter=gain, kw_only=True, default=10.0)
    filter_bandwidth: Float[Array, ""] = eqx.field(converter=gain, kw_only=True, default=20.0)
    forgetting: Float[Array, ""] = eqx.field(converter=gain, kw_only=True, default=0.0)

    def __check_init__(self):
        check_gain(self.Kp, "Kp", "SelfTuning")
        check_gain(self.Kd, "Kd", "SelfTuning")
        check_gain(self.P0, "P0", "SelfTuning", n=7)
        for name in ("filter_bandwidth", "forgetting"):
            v = concrete_or_none(getattr(self, name))
            ok = v is None or (v.shape == () and (v > 0 if name == "filter_bandwidth" else v >= 0))
            if not ok:
                kind = "positive" if name == "filter_bandwidth" else "non-negative"
                raise ValueError(f"SelfTuning: {name} must be a {kind} scalar; got {v!r}")

    def init_state(self, q0, qd0):
        dt = jnp.result_type(q0)
        P0 = self.P0.astype(dt)
        P = P0 * jnp.eye(7, dtype=dt) if P0.ndim == 0 else (jnp.diag(P0) if P0.ndim == 1 else P0)
        # W1f(0) = W1(0), W2f(0) = 0, tau_f(0) = 0 make tau_f = Y_f a hold exactly from t = 0
        # (Y_f(0) = 0): no start-up transient in the prediction error.
        return SelfTuningState(
            W1f=momentum_regressor(q0, qd0),
            W2f=jnp.zeros((2, 7), dt),
            tau_f=jnp.zeros(2, dt),
            a_hat=self.a_hat0.astype(dt),
            P=P,
        )

    def _torque(self, t, q, qd, a_hat):
        r = self.reference(t)
        e, ed = q - r.q, qd - r.qd
        qdd_a = r.qdd - apply(self.Kd, ed) - apply(self.Kp, e)
        return inverse_dynamics(a_hat, q, qd, qdd_a)

    def __call__(self, t, q, qd, z: SelfTuningState):
        lam = self.filter_bandwidth
        tau = self._torque(t, q, qd, z.a_hat)
        W1, W2 = momentum_regressor(q, qd), momentum_remainder(q, qd)
        Yf = lam * (W1 - z.W1f) + z.W2f
        err = z.tau_f - Yf @ z.a_hat
        PY = z.P @ Yf.T
        dz = SelfTuningState(
            W1f=lam * (W1 - z.W1f),
            W2f=lam * (W2 - z.W2f),
            tau_f=lam * (tau - z.tau_f),
            a_hat=PY @ err,
            P=self.forgetting * z.P - PY @ PY.T,
        )
        return tau, dz

    def target(self, t) -> Target:
        return Target(q=self.reference(t).q)

    def diagnostics(self, t, q, qd, z: SelfTuningState):
        r = self.reference(t)
        lam = self.filter_bandwidth
        Yf = lam * (momentum_regressor(q, qd) - z.W1f) + z.W2f
        return dict(q_d=r.q, e=q - r.q, e_dot=qd - r.qd, a_hat=z.a_hat, prediction_error=z.tau_f - Yf @ z.a_hat)
