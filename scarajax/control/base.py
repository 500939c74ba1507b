r"""The controller interface shared by every controller, and gain handling.

A controller is an `eqx.Module` (gains and model estimates are array leaves) with

- `init_state(q0, qd0) -> z0`: its internal state (observer estimate, adaptive parameter
  estimate, filters); an empty array for static controllers;
- `__call__(t, q, qd, z) -> (tau, z_dot)`: the torque from the *measured* `q, qd` and the
  rate of its internal state, integrated by the simulator together with the plant;
- `diagnostics(t, q, qd, z) -> dict`: quantities recorded along a simulated trajectory
  (tracking errors, sliding variables, whether damped least squares was active, ...).

A controller never sees the true plant: model-based controllers hold their own estimate
`a_hat` of the base parameters $a = [M_{12}, m_{11}, m_{22}, D_1, D_2, g_1, g_2]$ (an
`ArmParams` is converted with `base_parameters`), so model error is explicit.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._checks import concrete_or_none
from ..params import ArmParams, as_base_parameters


class Controller(eqx.Module):
    """Abstract controller; see the module docstring for the interface."""

    def init_state(self, q0: Float[Array, "2"], qd0: Float[Array, "2"]):
        return jnp.zeros((0,), jnp.result_type(q0))

    def __call__(self, t, q, qd, z) -> tuple[Float[Array, "2"], object]:
        raise NotImplementedError

    def diagnostics(self, t, q, qd, z) -> dict[str, Array]:
        return {}


def _float(x) -> Array:
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def gain(x: ArrayLike) -> Array:
    """Converter for gain fields: a float array (a vector is a diagonal gain)."""
    return _float(x)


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
