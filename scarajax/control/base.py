r"""The controller interface shared by every controller, and gain handling.

A controller is an `eqx.Module` (gains and model estimates are array leaves) with

- `init_state(q0, qd0) -> z0`: its internal state (observer estimate, adaptive parameter
  estimate, filters); an empty array for static controllers;
- `__call__(t, q, qd, z) -> (tau, z_dot)`: the torque from the *measured* `q, qd` and the
  rate of its internal state, integrated by the simulator together with the plant;
- `target(t) -> Target`: what it tracks at time `t`, a joint target `q` (rad) or a tip
  target `p` (m); the simulator records it along a run (`Trajectory.target`), and the one
  tracking-error definition ([`tracking_error`][scarajax.tracking.tracking_error]) reads it;
- `diagnostics(t, q, qd, z) -> dict`: further quantities recorded along a simulated trajectory
  (sliding variables, whether damped least squares was active, ...).

`Controller` is abstract (`__call__` must be defined); the concrete controllers are final:
compose them (as fields of a new controller) rather than subclass them.

A controller never sees the true plant: model-based controllers hold their own estimate
`a_hat` of the base parameters $a = [M_{12}, m_{11}, m_{22}, D_1, D_2, g_1, g_2]$ (an
`ArmParams` is converted with `base_parameters`), so model error is explicit.
"""

from __future__ import annotations

import abc
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._checks import as_float, concrete_or_none
from ..params import ArmParams, as_base_parameters


class Target(NamedTuple):
    """What a controller tracks at one time: a joint target `q` (rad, `(2,)`) or a tip target
    `p` (m, `(2,)`); the other is `None`. Both `None` for a controller that tracks nothing
    (a test input, zero torque). Along a run each field has a leading time axis."""

    q: Float[Array, "*n 2"] | None = None
    p: Float[Array, "*n 2"] | None = None


class Controller(eqx.Module):
    """Abstract controller; see the module docstring for the interface."""

    def init_state(self, q0: Float[Array, "2"], qd0: Float[Array, "2"]):
        """The controller's initial internal state (an empty array for a static controller)."""
        return jnp.zeros((0,), jnp.result_type(q0))

    @abc.abstractmethod
    def __call__(self, t, q, qd, z) -> tuple[Float[Array, "2"], object]:
        """`(tau, z_dot)`: the torque (N m) from the measured `q, qd` and the state's rate."""

    def target(self, t) -> Target:
        """The target at time `t`; `Target()` (none) unless the controller tracks one."""
        return Target()

    @property
    def kinematics(self) -> ArmParams | None:
        """The controller's own kinematic model (link lengths) for a tip target, `None` if it
        has none: the tip error of a run on a base-parameter plant, which has no link lengths,
        is measured with it."""
        return None

    def diagnostics(self, t, q, qd, z) -> dict[str, Array]:
        """Quantities recorded along a run (none by default)."""
        return {}


def gain(x: ArrayLike) -> Array:
    """Converter for gain fields: a float array (a vector is a diagonal gain)."""
    return as_float(x)


def model(x: ArmParams | ArrayLike) -> Array:
    """Converter for model fields: base parameters `(7,)` from `ArmParams` or a vector."""
    return as_base_parameters(x, name="a_hat")


def as_matrix(K: Array, n: int = 2) -> Array:
    """A gain as an `(n, n)` matrix: a vector is the diagonal, a scalar a multiple of I."""
    if K.ndim == 0:
        return K * jnp.eye(n, dtype=K.dtype)
    if K.ndim == 1:
        return jnp.diag(K)
    return K


def check_gain(K: Array, name: str, owner: str, n: int = 2, *, semidefinite: bool = False) -> None:
    """`ValueError` naming the gain unless it is a valid symmetric positive-definite gain.

    Accepts a scalar, a vector of `n` diagonal entries, or an `(n, n)` matrix. Checks values
    only when they are concrete (under `jit` the structure is still checked).
    """
    if K.shape not in ((), (n,), (n, n)):
        raise ValueError(f"{owner}: {name} must be a scalar, shape ({n},) or ({n}, {n}); got {K.shape}")
    k = concrete_or_none(K)
    if k is None:
        return
    M = np.asarray(as_matrix(jnp.asarray(k), n))
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{owner}: {name} must be finite; got {k.tolist()}")
    if not np.allclose(M, M.T, rtol=1e-12, atol=0):
        raise ValueError(f"{owner}: {name} must be symmetric; got {k.tolist()}")
    eig = np.linalg.eigvalsh(M)
    if (semidefinite and eig.min() < 0) or (not semidefinite and eig.min() <= 0):
        kind = "positive semidefinite" if semidefinite else "positive definite"
        raise ValueError(f"{owner}: {name} must be {kind}; got {k.tolist()} (eigenvalues {eig.tolist()})")


def apply(K: Array, x: Array) -> Array:
    """`K @ x` for a scalar, diagonal (vector) or full matrix gain."""
    return K @ x if K.ndim == 2 else K * x
