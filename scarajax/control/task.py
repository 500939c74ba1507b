r"""Resolved acceleration control in base (task) coordinates.

With $e_p = p - p_d$:

$$\ddot p_a = \ddot p_d - K_d\dot e_p - K_p e_p,\qquad
\ddot q_r = J(q)^{-1}(\ddot p_a - \dot J(q, \dot q)\dot q),\qquad
\tau = \hat\tau(q, \dot q, \ddot q_r)$$

and with an exact model $\ddot e_p + K_d\dot e_p + K_p e_p = 0$.

Near the singular lines ($\theta_2 = 0, \pi$) $J^{-1}$ blows up. When the manipulability
$w = |\det J|$ drops below `dls_threshold` $\cdot\, l_1 l_2$, the inverse is replaced by damped
least squares $J^T(JJ^T + \lambda^2 I)^{-1}$ with $\lambda^2 = \lambda_{max}^2(1 - (w/w_0)^2)$,
which is continuous at the threshold and bounded at the singularity (Nakamura's variable
damping); `diagnostics(...)["dls_active"]` reports when it is active. Tracking is then only
approximate, by design.
"""

from __future__ import annotations

from typing import final

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._checks import as_float, concrete_or_none
from ..dynamics import inverse_dynamics, solve2
from ..kinematics import forward_kinematics, jacobian, jacobian_dot
from ..params import ArmParams
from ..trajectories import JointReference, TaskFromJoint, TaskReference
from .base import Controller, Target, apply, check_gain, gain, model


@final
class ResolvedAcceleration(Controller):
    r"""Resolved acceleration control (task space), with damped least squares near singularities.

    **Fields:**
    - `reference`: a `TaskReference` of the tip (a `JointReference` is mapped through forward
      kinematics).
    - `arm`: the kinematic model (only `l1, l2` are used).
    - `a_hat`: base-parameter estimate for $\hat\tau$.
    - `Kp, Kd`: task-space gains (positive definite; vectors are diagonals), 1/s^2 and 1/s.
    - `dls_damping` $\lambda_{max}$ (m) and `dls_threshold` $w_0/(l_1 l_2)$.
    """

    reference: TaskReference
    arm: ArmParams
    a_hat: Float[Array, "7"] = eqx.field(converter=model)
    Kp: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)
    Kd: Float[Array, "*2"] = eqx.field(converter=gain, kw_only=True)
    dls_damping: Float[Array, ""] = eqx.field(converter=as_float, kw_only=True, default=0.05)
    dls_threshold: Float[Array, ""] = eqx.field(converter=as_float, kw_only=True, default=0.05)

    def __init__(self, reference, arm, a_hat, *, Kp, Kd, dls_damping=0.05, dls_threshold=0.05):
        if isinstance(reference, JointReference):
            reference = TaskFromJoint(reference, arm)
        if not isinstance(reference, TaskReference):
            raise ValueError(
                "ResolvedAcceleration: reference must be a TaskReference or JointReference; "
                f"got {type(reference).__name__}"
            )
        if not isinstance(arm, ArmParams):
            raise ValueError(f"ResolvedAcceleration: arm must be ArmParams; got {type(arm).__name__}")
        self.reference, self.arm, self.a_hat = reference, arm, model(a_hat)
        self.Kp, self.Kd = gain(Kp), gain(Kd)
        self.dls_damping, self.dls_threshold = as_float(dls_damping), as_float(dls_threshold)
        check_gain(self.Kp, "Kp", "ResolvedAcceleration")
        check_gain(self.Kd, "Kd", "ResolvedAcceleration")
        for name in ("dls_damping", "dls_threshold"):
            v = concrete_or_none(getattr(self, name))
            if v is not None and not v >= 0:
                raise ValueError(f"ResolvedAcceleration: {name} must be >= 0; got {float(v)!r}")

    def _resolve(self, q, qd, pdd_a):
        J = jacobian(self.arm, q)
        w = jnp.abs(J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0])
        w0 = self.dls_threshold * self.arm.l1 * self.arm.l2
        active = w < w0
        lam2 = jnp.where(active, self.dls_damping**2 * (1 - (w / jnp.where(active, w0, 1.0)) ** 2), 0.0)
        v = pdd_a - jacobian_dot(self.arm, q, qd) @ qd
        # double-where: the plain inverse only where it exists, DLS only where active
        J_safe = jnp.where(active, jnp.eye(2, dtype=J.dtype), J)
        plain = solve2(J_safe, v)
        A = J @ J.T + lam2 * jnp.eye(2, dtype=J.dtype)
        A_safe = jnp.where(active, A, jnp.eye(2, dtype=J.dtype))
        dls = J.T @ solve2(A_safe, v)
        return jnp.where(active, dls, plain), active, w

    def task_errors(self, t, q, qd):
        r = self.reference(t)
        p = forward_kinematics(self.arm, q)
        pd = jacobian(self.arm, q) @ qd
        return r, p - r.p, pd - r.pd

    def __call__(self, t, q, qd, z):
        r, e, ed = self.task_errors(t, q, qd)
        pdd_a = r.pdd - apply(self.Kd, ed) - apply(self.Kp, e)
        qdd_r, _, _ = self._resolve(q, qd, pdd_a)
        return inverse_dynamics(self.a_hat, q, qd, qdd_r), z

    def target(self, t) -> Target:
        return Target(p=self.reference(t).p)

    @property
    def kinematics(self) -> ArmParams:
        return self.arm

    def diagnostics(self, t, q, qd, z):
        r, e, ed = self.task_errors(t, q, qd)
        pdd_a = r.pdd - apply(self.Kd, ed) - apply(self.Kp, e)
        _, active, w = self._resolve(q, qd, pdd_a)
        return dict(p_d=r.p, e_p=e, e_p_dot=ed, dls_active=active, manipulability=w)
