r"""Model reference adaptive control (MRAC): the arm follows the output of a reference model.

The notes name this scheme last (block diagram only). Here it is the reference-model form of
the Slotine-Li law: a stable linear **reference model** turns the command $r(t)$ into the
motion the arm must follow, and the adaptive law of the notes tracks that motion.

**Reference model** (per joint $i$, bandwidth $\omega_{m,i} > 0$, damping $\zeta_{m,i} > 0$):

$$\ddot q_m = \Omega_m^2 (r - q_m) - 2 Z_m \Omega_m \dot q_m,\qquad
\Omega_m = \mathrm{diag}(\omega_m),\ Z_m = \mathrm{diag}(\zeta_m).$$

Its state $(q_m, \dot q_m)$ is a controller state integrated together with the arm, starting
where the arm starts ($q_m(0) = q(0)$, $\dot q_m(0) = \dot q(0)$: no start-up jump); $\ddot q_m$
is known from the state, so no derivative of a measured signal is needed.

**Control and adaptation laws** (the notes' $\Lambda, K_D, \Gamma$ symmetric positive definite,
$\zeta$ the regressor, $a$ the base parameters, $\tilde a = \hat a - a$):

$$e = q - q_m,\quad \dot q_r = \dot q_m - \Lambda e,\quad \ddot q_r = \ddot q_m - \Lambda\dot e,
\quad s = \dot e + \Lambda e = \dot q - \dot q_r,$$
$$\tau = \zeta(q, \dot q, \dot q_r, \ddot q_r)\,\hat a - K_D s,\qquad
\dot{\hat a} = -\Gamma\,\zeta^T(q, \dot q, \dot q_r, \ddot q_r)\,s.$$

**Lyapunov proof.** The arm is $M\ddot q + C\dot q + D\dot q + g = \tau$ and
$\zeta(q, \dot q, \dot q_r, \ddot q_r)a = M\ddot q_r + C\dot q_r + D\dot q + g$, so

$$M\dot s = M\ddot q - M\ddot q_r = \tau - \zeta a - C s = \zeta\tilde a - K_D s - C s.$$

With $V = \tfrac12(s^T M(q) s + \tilde a^T\Gamma^{-1}\tilde a) \ge 0$ and $\dot{\tilde a} = \dot{\hat a}$
($a$ constant),

$$\dot V = s^T M\dot s + \tfrac12 s^T\dot M s + \tilde a^T\Gamma^{-1}\dot{\hat a}
= s^T\zeta\tilde a - s^T K_D s + \tfrac12 s^T(\dot M - 2C)s - \tilde a^T\zeta^T s
= -s^T K_D s \le 0,$$

since $\dot M - 2C$ is skew-symmetric. So $V$ is non-increasing: $s$ and $\tilde a$ stay bounded
(the estimate $\hat a$ stays within $\tilde a^T\Gamma^{-1}\tilde a \le 2V(0)$ of $a$), and
$\int_0^\infty s^T K_D s\,dt \le V(0)$. The reference model is a stable linear filter of the
bounded command, so $q_m, \dot q_m, \ddot q_m$ are bounded; then $\dot q_r, \ddot q_r, \dot q$ and
(from the closed loop) $\dot s$ are bounded, $\dot V$ is uniformly continuous, and by Barbalat's
lemma $s \to 0$. Since $\dot e = -\Lambda e + s$ is a stable filter of $s$, $e = q - q_m \to 0$:
the arm follows the reference model's output. As for Slotine-Li, $\hat a \to a$ only under
persistent excitation. `scarajax.control.lyapunov.mrac_V` and `mrac_Vdot` evaluate $V$ and
$\dot V$ along a run.

**What is tracked.** [`ModelReferenceAdaptive.target`][] is the command $r(t)$, so the
simulator's tracking error `Trajectory.e` (and the losses and Monte Carlo metrics read from it)
is $q - r$, which includes the lag the reference model asks for by design; the error to the
model's output, $e = q - q_m$, which the law drives to zero, is recorded in the diagnostics as
`e_m` (with its rate `e_m_dot`, the model's output `q_m`, `s` and `a_hat`).
"""

from __future__ import annotations

from typing import final

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._checks import concrete_or_none
from ..regressor import regressor_times, regressor_transpose_times
from ..trajectories import JointReference, as_joint_reference
from .base import Controller, Target, apply, check_gain, gain, model


class ModelReferenceState(eqx.Module):
    r"""Internal state of [`ModelReferenceAdaptive`][]: the reference model's output $q_m$ (rad),
    its velocity $\dot q_m$ (rad/s) and the parameter estimate $\hat a$ (7,)."""

    q_m: Float[Array, "2"]
    qd_m: Float[Array, "2"]
    a_hat: Float[Array, "7"]


def reference_model_acceleration(
    omega_m: Float[Array, "*2"],
    zeta_m: Float[Array, "*2"],
    r: Float[Array, "2"],
    q_m: Float[Array, "2"],
    qd_m: Float[Array, "2"],
) -> Float[Array, "2"]:
    r"""$\ddot q_m = \omega_m^2 (r - q_m) - 2\zeta_m\omega_m\dot q_m$, per joint (rad/s^2).

    **Arguments:** `omega_m` bandwidth (rad/s) and `zeta_m` damping (-), each a scalar or `(2,)`;
    the command `r` (rad), the model's output `q_m` (rad) and velocity `qd_m` (rad/s), `(2,)`.
    """
    return omega_m**2 * (r - q_m) - 2.0 * zeta_m * omega_m * qd_m


def _check_per_joint(x: Array, name: str, owner: str) -> None:
    """`ValueError` naming `name` unless it is a positive scalar or a positive `(2,)` vector
    (a per-joint quantity, never a matrix); values are checked when concrete (check_gain)."""
    if x.shape not in ((), (2,)):
        raise ValueError(f"{owner}: {name} must be a scalar or shape (2,) (one value per joint); got shape {x.shape}")
    check_gain(x, name, owner)


@final
class ModelReferenceAdaptive(Controller):
    r"""Model reference adaptive control (see the module docstring for the laws and the proof).

    The controller state is a [`ModelReferenceState`][] $(q_m, \dot q_m, \hat a)$.

    **Fields:**
    - `reference`: the command $r(t)$, a joint reference (a `SetPoint`, a `Quintic`, a
      `FourierSeries`, ...; a task reference through `as_joint_reference`); only its position
      drives the reference model.
    - `a_hat0`: the initial estimate of the base parameters `(7,)` (or an `ArmParams`).
    - `omega_m`: the reference model's bandwidth per joint (rad/s), scalar or `(2,)`, positive.
    - `zeta_m`: its damping per joint (-), scalar or `(2,)`, positive (default 1, critical).
    - `Lambda`, `K_D`: `(2,)` or `(2, 2)`; `Gamma`: scalar, `(7,)` or `(7, 7)`; all symmetric
      positive definite.

    All numeric fields are arrays, so `jax.vmap` batches over them and `scarajax.tuning.tune`
    can tune any of them (by default the servo gains `Lambda, K_D, Gamma`; the reference model
    with `gains=("omega_m", "zeta_m", ...)`).
    """

    reference: JointReference = eqx.field(converter=as_joint_reference)
    a_hat0: Float[Array, "7"] = eqx.field(converter=model)
    omega_m: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)
    Lambda: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)
    K_D: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)
    Gamma: Float[Array, "*7"] = eqx.field(converter=gain, kw_only=True)
    zeta_m: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True, default=1.0)

    def __check_init__(self):
        owner = "ModelReferenceAdaptive"
        _check_per_joint(self.omega_m, "omega_m", owner)
        _check_per_joint(self.zeta_m, "zeta_m", owner)
        check_gain(self.Lambda, "Lambda", owner)
        check_gain(self.K_D, "K_D", owner)
        check_gain(self.Gamma, "Gamma", owner, n=7)
        a = concrete_or_none(self.a_hat0)
        if a is not None and not bool(jnp.all(jnp.isfinite(a))):
            raise ValueError(f"{owner}: a_hat0 must be finite; got {a.tolist()}")

    def init_state(self, q0, qd0) -> ModelReferenceState:
        dt = jnp.result_type(q0)
        return ModelReferenceState(q_m=jnp.asarray(q0, dt), qd_m=jnp.asarray(qd0, dt), a_hat=self.a_hat0.astype(dt))

    def signals(self, t, q: Float[Array, "2"], qd: Float[Array, "2"], z: ModelReferenceState) -> dict[str, Array]:
        r"""The law's signals at one time: the command `r`, the model's acceleration `qdd_m`,
        `e = q - q_m`, `e_dot`, `qd_r`, `qdd_r` and `s` (each `(2,)`)."""
        r = self.reference(t).q
        qdd_m = reference_model_acceleration(self.omega_m, self.zeta_m, r, z.q_m, z.qd_m)
        e, ed = q - z.q_m, qd - z.qd_m
        qd_r = z.qd_m - apply(self.Lambda, e)
        qdd_r = qdd_m - apply(self.Lambda, ed)
        return dict(r=r, qdd_m=qdd_m, e=e, e_dot=ed, qd_r=qd_r, qdd_r=qdd_r, s=qd - qd_r)

    def __call__(self, t, q, qd, z: ModelReferenceState):
        x = self.signals(t, q, qd, z)
        tau = regressor_times(q, qd, x["qd_r"], x["qdd_r"], z.a_hat) - apply(self.K_D, x["s"])
        a_hat_dot = -apply(self.Gamma, regressor_transpose_times(q, qd, x["qd_r"], x["qdd_r"], x["s"]))
        dz = ModelReferenceState(q_m=z.qd_m, qd_m=x["qdd_m"], a_hat=a_hat_dot)
        # rates in the state's own precision (float64 gains must not promote a float32 run)
        dz = jax.tree.map(lambda d, v: d.astype(v.dtype), dz, z)
        return tau.astype(jnp.result_type(q)), dz

    def target(self, t) -> Target:
        return Target(q=self.reference(t).q)

    def diagnostics(self, t, q, qd, z: ModelReferenceState):
        x = self.signals(t, q, qd, z)
        return dict(q_m=z.q_m, e_m=x["e"], e_m_dot=x["e_dot"], s=x["s"], a_hat=z.a_hat)
