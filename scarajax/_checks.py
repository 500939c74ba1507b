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


def as_float(x: ArrayLike, *, strong: bool = False) -> Array:
    """`x` as a JAX array of a floating dtype: floats keep theirs, integers and booleans become
    the default float (float64 with x64 enabled, else float32). `strong=True` also drops JAX's
    weak typing of a Python scalar, so the value keeps its dtype in arithmetic with others."""
    x = jnp.asarray(x)
    x = x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))
    return jnp.asarray(x, x.dtype) if strong else x


def check_key(key, func: str) -> None:
    """`ValueError` naming `func` unless `key` is one PRNG key (new-style or a raw `uint32[2]`)."""
    if isinstance(key, jax.Array) and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"{func}: key must be a single PRNG key; got a key array of shape {key.shape}")
        return
    shape, dtype = jnp.shape(key), jnp.result_type(key)
    if shape != (2,) or dtype != jnp.uint32:
        raise ValueError(f"{func}: key must be a PRNG key (jax.random.key(seed)); got shape {shape}, dtype {dtype}")


def check_count(x, name: str, func: str, *, minimum: int = 1) -> int:
    """`x` as an `int`, or a `ValueError` naming the argument unless it is an integer >= `minimum`."""
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < minimum:
        raise ValueError(f"{func}: {name} must be an integer >= {minimum}; got {name}={x!r}")
    return int(x)


def given_settings(cls: type, obj, keywords: dict, func: str, *, arg: str, allowed, what: str):
    """The pattern "a settings object, or its fields as keywords" (`simulate(run=...)` or
    `simulate(t1=..., dt=...)`): unknown keywords are a `TypeError`; `obj` given is checked to
    be a `cls` and returned (giving keywords too is an error); `None` means: build one from
    `keywords`. `arg` names the argument, `what` the settings in the messages."""
    unknown = sorted(set(keywords) - set(allowed))
    if unknown:
        raise TypeError(f"{func}: unexpected keyword argument(s) {unknown}; {what} are {list(allowed)}")
    if obj is None:
        return None
    if not isinstance(obj, cls):
        article = "an" if cls.__name__[0] in "AEIOU" else "a"
        raise ValueError(f"{func}: {arg} must be {article} {cls.__name__}; got {type(obj).__name__}")
    if keywords:
        raise ValueError(
            f"{func}: give the {what} as {arg}={cls.__name__}(...) or as keywords, not both; got {sorted(keywords)}"
        )
    return obj
