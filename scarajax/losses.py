r"""Losses on a simulated run, for gain tuning and for comparing controllers.

A loss maps one [`Trajectory`][] (one arm, not a batch: `jax.vmap` it) to a scalar. Each is
an `eqx.Module` whose weights and tolerances are array leaves, and losses combine with `+`
and scalar `*`:

```python
loss = TrackingError() + 1e-4 * Effort() + 10.0 * Overshoot()
```

Integrals over time use the trapezoidal rule on the saved samples (`traj.t`), so they are
independent of `save_every` to the accuracy of the sampling. The tracking error is the one
definition of [`scarajax.tracking`][] ($e = q - q_d$ for a joint target, the tip error
$p(q) - p_d$ for a task target), from the true state by default; `measured=True` takes it
from the angles the controller measured instead (they differ with a sensor).

- [`TrackingError`][]: the integrated squared error $\int_0^T \lVert e \rVert^2 dt$ (rad^2 s).
- [`Effort`][]: $\int_0^T \lVert \tau \rVert^2 dt$ (N^2 m^2 s).
- [`Overshoot`][]: a smooth measure of how far each joint passes its final target in the
  direction it travels, squared and summed over the joints (rad^2).
- [`SettlingTime`][]: a smooth measure of the time the error spends outside a band (s); for
  an error that enters the band once and stays, that is the settling time.
- [`FinalError`][]: $\lVert e(T) \rVert^2$.

The smooth forms exist for the gradient: a hard maximum or indicator has a gradient that is
zero almost everywhere (or undefined), so `tune` would get no signal from it.
"""

from __future__ import annotations

import abc
from typing import final

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .simulation import Trajectory
from .tracking import tracking_error


def _error(traj: Trajectory, who: str, measured: bool) -> Array:
    try:
        return tracking_error(traj, measured=measured)
    except ValueError as err:
        raise ValueError(f"{who}: {err}") from None


def _single(traj: Trajectory, who: str) -> None:
    if not isinstance(traj, Trajectory):
        raise ValueError(f"{who}: expected a Trajectory, got {type(traj).__name__}")
    if traj.q.ndim != 2:
        raise ValueError(f"{who}: expected one run (q of shape (n, 2)); got q of shape {traj.q.shape}: use jax.vmap")


def _integral(f: Array, t: Array) -> Array:
    return jnp.trapezoid(f, t, axis=0)


class Loss(eqx.Module):
    """Abstract base: `loss(traj) -> scalar`; supports `loss_a + loss_b` and `w * loss`."""

    @abc.abstractmethod
    def __call__(self, traj: Trajectory) -> Float[Array, ""]:
        """The loss of one run."""

    def __add__(self, other: Loss) -> Loss:
        if not isinstance(other, Loss):
            return NotImplemented
        return Sum((self, other))

    def __mul__(self, w: ArrayLike) -> Loss:
        return Scaled(jnp.asarray(w, dtype=jnp.result_type(float)), self)

    __rmul__ = __mul__


@final
class Sum(Loss):
    """The sum of several losses."""

    terms: tuple[Loss, ...]

    def __call__(self, traj):
        return sum(term(traj) for term in self.terms)


@final
class Scaled(Loss):
    """`weight * loss`."""

    weight: Float[Array, ""]
    loss: Loss

    def __call__(self, traj):
        return self.weight * self.loss(traj)


@final
class TrackingError(Loss):
    r"""$\int_0^T \lVert e(t) \rVert^2 dt$ of the tracking error (true, or `measured`)."""

    measured: bool = eqx.field(static=True, default=False)

    def __call__(self, traj):
        _single(traj, "TrackingError")
        e = _error(traj, "TrackingError", self.measured)
        return _integral(jnp.sum(e**2, axis=-1), traj.t)


@final
class Effort(Loss):
    r"""$\int_0^T \lVert \tau(t) \rVert^2 dt$ of the applied (saturated) torque."""

    def __call__(self, traj):
        _single(traj, "Effort")
        return _integral(jnp.sum(traj.tau**2, axis=-1), traj.t)


@final
class FinalError(Loss):
    r"""$\lVert e(T) \rVert^2$, the squared tracking error (true, or `measured`) at the last
    saved sample."""

    measured: bool = eqx.field(static=True, default=False)

    def __call__(self, traj):
        _single(traj, "FinalError")
        return jnp.sum(_error(traj, "FinalError", self.measured)[-1] ** 2)


@final
class Overshoot(Loss):
    r"""Smooth overshoot past the final target, $\sum_j o_j^2$ (rad^2).

    With $q_T = q_d(T)$ the final target and $s_j = \mathrm{sign}(q_{T,j} - q_j(0))$ the
    direction of travel, the excess is $x_j(t) = s_j (q_j(t) - q_{T,j})$ (positive past the
    target). $o_j = \epsilon\,\mathrm{logsumexp}_t(\mathrm{softplus}(x_j/\epsilon)) -
    \epsilon \log n$ lies between the mean and the maximum over the $n$ samples of the smooth
    positive part $\epsilon\,\mathrm{softplus}(x_j/\epsilon)$, and tends to the maximum
    overshoot as `epsilon` (rad) goes to zero. Joints that do not move (target within
    `epsilon` of the start) contribute nothing.
    """

    epsilon: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=1e-3)

    def __call__(self, traj):
        _single(traj, "Overshoot")
        if traj.target.q is None:
            raise ValueError("Overshoot: the run's controller has no joint target (its target(t).q is None)")
        eps = self.epsilon.astype(traj.q.dtype)
        target = traj.target.q[-1]
        travel = target - traj.q[0]
        s = jnp.where(jnp.abs(travel) > eps, jnp.sign(travel), 0.0)
        x = s * (traj.q - target)  # (n, 2)
        soft = eps * jax.nn.softplus(x / eps)
        n = traj.q.shape[0]
        o = eps * jax.nn.logsumexp(soft / eps, axis=0) - eps * jnp.log(n)
        return jnp.sum(jnp.where(s != 0, o, 0.0) ** 2)


@final
class SettlingTime(Loss):
    r"""Smooth time outside the band $\lVert e \rVert \le$ `band` (s):
    $\int_0^T \sigma((\lVert e \rVert - b)/w)\,dt$ with the logistic $\sigma$ and width `width`
    (rad; default a tenth of the band)."""

    band: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=1e-2)
    width: Float[Array, ""] | None = eqx.field(default=None)
    measured: bool = eqx.field(static=True, default=False)

    def __call__(self, traj):
        _single(traj, "SettlingTime")
        e = _error(traj, "SettlingTime", self.measured)
        dtype = traj.q.dtype
        b = self.band.astype(dtype)
        w = b / 10 if self.width is None else jnp.asarray(self.width, dtype)
        norm = jnp.sqrt(jnp.sum(e**2, axis=-1) + jnp.finfo(dtype).tiny)  # finite gradient at e = 0
        return _integral(jax.nn.sigmoid((norm - b) / w), traj.t)
