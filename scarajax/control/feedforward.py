r"""A learned periodic feedforward torque added to another controller (a repeated task).

For a task that repeats with period $2\pi/\omega$, a torque correction that is itself periodic
can cancel what the feedback's model gets wrong along the task, in the spirit of iterative
learning control: the coefficients are learned from runs of the task (for instance by
[`tune`][scarajax.tuning.tune] differentiating through the rollouts), not from a model.

$$\tau = \tau_{inner}(t, q, \dot q, z) + \tau_{ff}(t),\qquad
\tau_{ff,j}(t) = c_j + \sum_{k=1}^{n} a_{jk}\cos(k\omega t) + b_{jk}\sin(k\omega t)$$
"""

from __future__ import annotations

from typing import final

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._checks import as_float, concrete_or_none
from ..params import ArmParams
from .base import Controller, Target


@final
class FourierFeedforward(Controller):
    r"""Another controller plus the feedforward torque $\tau_{ff}(t)$ of the module docstring.

    **Fields:**
    - `controller`: the inner controller (its state, target and kinematics are this one's).
    - `c`: the constant term per joint, `(2,)` (N m).
    - `a`, `b`: the cosine and sine coefficients, `(2, n)` (N m), harmonic $k = 1 \dots n$.
    - `omega`: the fundamental angular frequency $\omega$ (rad/s), a positive scalar.

    The coefficients are signed: tune them as free parameters
    (`tune(..., gains=("c", "a", "b"), free=("c", "a", "b"))`). [`zeros`][] builds one with no
    correction yet.
    """

    controller: Controller
    c: Float[Array, "2"] = eqx.field(converter=as_float)
    a: Float[Array, "2 n"] = eqx.field(converter=as_float)
    b: Float[Array, "2 n"] = eqx.field(converter=as_float)
    omega: Float[Array, ""] = eqx.field(converter=as_float)

    def __check_init__(self):
        if not isinstance(self.controller, Controller):
            raise ValueError(
                f"FourierFeedforward: controller must be a scarajax Controller; got {type(self.controller).__name__}"
            )
        if self.c.shape != (2,):
            raise ValueError(f"FourierFeedforward: c must have shape (2,); got {self.c.shape}")
        if self.a.ndim != 2 or self.a.shape[0] != 2 or self.b.shape != self.a.shape:
            raise ValueError(
                f"FourierFeedforward: a and b must have the same shape (2, n); got {self.a.shape} and {self.b.shape}"
            )
        if self.omega.shape != ():
            raise ValueError(f"FourierFeedforward: omega must be a scalar; got shape {self.omega.shape}")
        w = concrete_or_none(self.omega)
        if w is not None and not (np.isfinite(w) and w > 0):
            raise ValueError(f"FourierFeedforward: omega must be positive and finite; got {float(w)!r}")
        for name in ("c", "a", "b"):
            v = concrete_or_none(getattr(self, name))
            if v is not None and not np.all(np.isfinite(v)):
                raise ValueError(f"FourierFeedforward: {name} must be finite; got {np.asarray(v).tolist()}")

    @staticmethod
    def zeros(controller: Controller, n: int, omega) -> FourierFeedforward:
        """`controller` with a zero feedforward of `n` harmonics of `omega` (rad/s)."""
        if not (isinstance(n, int | np.integer) and n >= 1):
            raise ValueError(f"FourierFeedforward.zeros: n must be a positive integer; got {n!r}")
        return FourierFeedforward(controller, np.zeros(2), np.zeros((2, n)), np.zeros((2, n)), omega)

    def torque(self, t) -> Float[Array, "2"]:
        r"""$\tau_{ff}(t)$ (N m)."""
        dtype = jnp.result_type(self.a.dtype, t)
        k = jnp.arange(1, self.a.shape[1] + 1, dtype=dtype)
        phase = k * self.omega.astype(dtype) * t
        return self.c.astype(dtype) + self.a.astype(dtype) @ jnp.cos(phase) + self.b.astype(dtype) @ jnp.sin(phase)

    def init_state(self, q0, qd0):
        return self.controller.init_state(q0, qd0)

    def __call__(self, t, q, qd, z):
        tau, dz = self.controller(t, q, qd, z)
        return tau + self.torque(t).astype(tau.dtype), dz

    def target(self, t) -> Target:
        return self.controller.target(t)

    @property
    def kinematics(self) -> ArmParams | None:
        return self.controller.kinematics

    def diagnostics(self, t, q, qd, z):
        return dict(self.controller.diagnostics(t, q, qd, z), tau_ff=self.torque(t))
