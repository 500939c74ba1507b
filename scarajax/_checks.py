"""Small input-checking helpers shared by the modules (internal)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike


def concrete_or_none(x: ArrayLike) -> np.ndarray | None:
    """`x` as a NumPy array when its value is known now, `None` under tracing."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def as_vector(x: ArrayLike, n: int, name: str, func: str) -> Array:
    """`x` as a float array of shape `(n,)`, or a `ValueError` naming the argument."""
    x = jnp.asarray(x)
    if x.shape != (n,):
        raise ValueError(
            f"{func}: {name} must have shape ({n},) for one arm (use jax.vmap for a batch); got shape {x.shape}"
        )
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def require_single(p, func: str) -> None:
    """Functions are written for one arm: reject a batched `ArmParams` with a hint."""
    shape = getattr(p, "batch_shape", ())
    if shape != ():
        raise ValueError(
            f"{func}: p is a batch of arms with shape {shape}; functions take one arm, map over the batch with jax.vmap"
        )


def as_float(x: ArrayLike) -> Array:
    """`x` as a JAX array of a floating dtype: floats keep theirs, integers and booleans become
    the default float (float64 with x64 enabled, else float32)."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))
