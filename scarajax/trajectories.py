r"""Reference trajectories with exact derivatives, as pytrees.

A joint-space reference maps time to `JointSample(q, qd, qdd)`; a task-space reference maps
time to `TaskSample(p, pd, pdd)`. All derivatives are analytic (no finite differences), so the
error dynamics of a controller can be checked to integration tolerance. Every numeric field is
an array leaf: references can be vmapped over and differentiated (e.g. an excitation
trajectory's Fourier coefficients).

Task-space references are mapped to joints by [`JointFromTask`][] (inverse kinematics, with
$\dot q = J^{-1}\dot p$ and $\ddot q = J^{-1}(\ddot p - \dot J \dot q)$), and joint references
to the task space by [`TaskFromJoint`][] (forward kinematics).
"""

from __future__ import annotations

import abc
from typing import NamedTuple, final

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._checks import as_float, as_vector, concrete_or_none
from .kinematics import forward_kinematics, inverse_kinematics, jacobian, jacobian_dot
from .params import ArmParams


class JointSample(NamedTuple):
    q: Float[Array, "2"]
    qd: Float[Array, "2"]
    qdd: Float[Array, "2"]


class TaskSample(NamedTuple):
    p: Float[Array, "2"]
    pd: Float[Array, "2"]
    pdd: Float[Array, "2"]


class JointReference(eqx.Module):
    """Abstract base: `ref(t) -> JointSample(q, qd, qdd)` (rad, rad/s, rad/s^2)."""

    @abc.abstractmethod
    def __call__(self, t: ArrayLike) -> JointSample:
        """The reference and its exact derivatives at time `t` (s)."""


class TaskReference(eqx.Module):
    """Abstract base: `ref(t) -> TaskSample(p, pd, pdd)` of the tip (m, m/s, m/s^2)."""

    @abc.abstractmethod
    def __call__(self, t: ArrayLike) -> TaskSample:
        """The tip reference and its exact derivatives at time `t` (s)."""


@final
class SetPoint(JointReference):
    """A constant joint target `q_d` (point-to-point regulation)."""

    q_d: Float[Array, "2"] = eqx.field(converter=as_float)

    def __check_init__(self):
        as_vector(self.q_d, 2, "q_d", "SetPoint")

    def __call__(self, t):
        z = jnp.zeros_like(self.q_d)
        return JointSample(self.q_d + 0 * jnp.asarray(t, self.q_d.dtype), z, z)


def _quintic_scaling(t, t0, T):
    """s(t) = 10 u^3 - 15 u^4 + 6 u^5, u = (t - t0)/T clipped to [0, 1]; returns s, sd, sdd."""
    u = jnp.clip((t - t0) / T, 0.0, 1.0)
    inside = ((t - t0) > 0) & ((t - t0) < T)
    s = u**3 * (10 - 15 * u + 6 * u**2)
    sd = jnp.where(inside, 30 * u**2 * (1 - u) ** 2 / T, 0.0)
    sdd = jnp.where(inside, 60 * u * (1 - u) * (1 - 2 * u) / T**2, 0.0)
    return s, sd, sdd


@final
class Quintic(JointReference):
    r"""Quintic point-to-point motion from `q0` to `q1` over `[t0, t0 + T]`, zero velocity and
    acceleration at both ends, held at `q1` afterwards."""

    q0: Float[Array, "2"] = eqx.field(converter=as_float)
    q1: Float[Array, "2"] = eqx.field(converter=as_float)
    T: Float[Array, ""] = eqx.field(converter=as_float)
    t0: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)

    def __check_init__(self):
        as_vector(self.q0, 2, "q0", "Quintic")
        as_vector(self.q1, 2, "q1", "Quintic")
        T = concrete_or_none(self.T)
        if T is not None and not T > 0:
            raise ValueError(f"Quintic: T must be positive; got T={float(T)!r}")

    def __call__(self, t):
        s, sd, sdd = _quintic_scaling(jnp.asarray(t, self.q0.dtype), self.t0, self.T)
        dq = self.q1 - self.q0
        return JointSample(self.q0 + s * dq, sd * dq, sdd * dq)


@final
class FourierSeries(JointReference):
    r"""A finite Fourier series per joint,

    $$q(t) = q_0 + \sum_{k=1}^{K} a_k \sin(k\omega t) + b_k \cos(k\omega t),$$

    with `a, b` of shape `(2, K)` and fundamental frequency `omega` (rad/s). Periodic
    excitation for identification; a single harmonic is a sinusoid (see [`sinusoid`][]).
    """

    q0: Float[Array, "2"] = eqx.field(converter=as_float)
    a: Float[Array, "2 K"] = eqx.field(converter=as_float)
    b: Float[Array, "2 K"] = eqx.field(converter=as_float)
    omega: Float[Array, ""] = eqx.field(converter=as_float)

    def __check_init__(self):
        as_vector(self.q0, 2, "q0", "FourierSeries")
        if self.a.ndim != 2 or self.a.shape[0] != 2 or self.a.shape != self.b.shape:
            raise ValueError(f"FourierSeries: a and b must both have shape (2, K); got {self.a.shape}, {self.b.shape}")

    def __call__(self, t):
        K = self.a.shape[1]
        w = self.omega * jnp.arange(1, K + 1, dtype=self.a.dtype)
        wt = w * jnp.asarray(t, self.a.dtype)
        s, c = jnp.sin(wt), jnp.cos(wt)
        q = self.q0 + self.a @ s + self.b @ c
        qd = self.a @ (w * c) - self.b @ (w * s)
        qdd = -(self.a @ (w**2 * s)) - self.b @ (w**2 * c)
        return JointSample(q, qd, qdd)


def sinusoid(
    offset: Float[ArrayLike, "2"],
    amplitude: Float[ArrayLike, "2"],
    omega: ArrayLike,
    phase: Float[ArrayLike, "2"] = (0.0, 0.0),
) -> FourierSeries:
    r"""$q(t) = q_{off} + A \sin(\omega t + \varphi)$ per joint, as a one-harmonic Fourier series."""
    A, ph = as_float(amplitude), as_float(phase)
    return FourierSeries(q0=offset, a=(A * jnp.cos(ph))[:, None], b=(A * jnp.sin(ph))[:, None], omega=omega)


@final
class TaskLine(TaskReference):
    """Straight tip motion from `p0` to `p1` over `[t0, t0 + T]` with quintic time scaling."""

    p0: Float[Array, "2"] = eqx.field(converter=as_float)
    p1: Float[Array, "2"] = eqx.field(converter=as_float)
    T: Float[Array, ""] = eqx.field(converter=as_float)
    t0: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)

    def __check_init__(self):
        as_vector(self.p0, 2, "p0", "TaskLine")
        as_vector(self.p1, 2, "p1", "TaskLine")
        T = concrete_or_none(self.T)
        if T is not None and not T > 0:
            raise ValueError(f"TaskLine: T must be positive; got T={float(T)!r}")

    def __call__(self, t):
        s, sd, sdd = _quintic_scaling(jnp.asarray(t, self.p0.dtype), self.t0, self.T)
        dp = self.p1 - self.p0
        return TaskSample(self.p0 + s * dp, sd * dp, sdd * dp)


@final
class TaskCircle(TaskReference):
    r"""Tip on a circle: $p = c + r[\cos(\omega t + \varphi), \sin(\omega t + \varphi)]$."""

    center: Float[Array, "2"] = eqx.field(converter=as_float)
    radius: Float[Array, ""] = eqx.field(converter=as_float)
    omega: Float[Array, ""] = eqx.field(converter=as_float)
    phase: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)

    def __check_init__(self):
        as_vector(self.center, 2, "center", "TaskCircle")
        r = concrete_or_none(self.radius)
        if r is not None and not r > 0:
            raise ValueError(f"TaskCircle: radius must be positive; got radius={float(r)!r}")

    def __call__(self, t):
        ph = self.omega * jnp.asarray(t, self.center.dtype) + self.phase
        u = jnp.stack([jnp.cos(ph), jnp.sin(ph)])
        v = jnp.stack([-jnp.sin(ph), jnp.cos(ph)])
        return TaskSample(self.center + self.radius * u, self.radius * self.omega * v, -self.radius * self.omega**2 * u)


@final
class JointFromTask(JointReference):
    r"""A task-space reference seen in joint space through closed-form inverse kinematics.

    $q = \mathrm{IK}(p)$ on the chosen elbow branch, $\dot q = J^{-1}\dot p$,
    $\ddot q = J^{-1}(\ddot p - \dot J\dot q)$ (2x2 solves). The path must stay inside the
    workspace and away from the singular lines, where $J^{-1}$ does not exist.
    """

    task: TaskReference
    arm: ArmParams
    elbow: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)

    def __call__(self, t):
        from .dynamics import solve2

        s = self.task(t)
        q, _ = inverse_kinematics(self.arm, s.p, self.elbow)
        J = jacobian(self.arm, q)
        qd = solve2(J, s.pd)
        qdd = solve2(J, s.pdd - jacobian_dot(self.arm, q, qd) @ qd)
        return JointSample(q, qd, qdd)


@final
class TaskFromJoint(TaskReference):
    r"""A joint-space reference seen at the tip: $p = f(q)$, $\dot p = J\dot q$,
    $\ddot p = J\ddot q + \dot J\dot q$."""

    joint: JointReference
    arm: ArmParams

    def __call__(self, t):
        s = self.joint(t)
        J = jacobian(self.arm, s.q)
        return TaskSample(
            forward_kinematics(self.arm, s.q), J @ s.qd, J @ s.qdd + jacobian_dot(self.arm, s.q, s.qd) @ s.qd
        )


def as_joint_reference(ref, *, arm: ArmParams | None = None, name: str = "reference") -> JointReference:
    """Accept a `JointReference`, a constant target of shape `(2,)` (a set point), or a
    `TaskReference` (mapped through IK on the `elbow=+1` branch; needs `arm`)."""
    if isinstance(ref, JointReference):
        return ref
    if isinstance(ref, TaskReference):
        if arm is None:
            raise ValueError(f"{name}: a task-space reference needs the arm's kinematics to map to joints")
        return JointFromTask(ref, arm)
    try:
        return SetPoint(ref)
    except (ValueError, TypeError) as err:
        raise ValueError(
            f"{name} must be a JointReference, a TaskReference or a joint target of shape (2,); got {ref!r}"
        ) from err
