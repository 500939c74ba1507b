"""The vectorizable float64 sincos used by the dynamics agrees with libm to 1 ulp."""

import jax
import jax.numpy as jnp
import numpy as np

from scarajax._trig import sincos

_f = jax.jit(sincos)


def _ulps(a, b):
    return np.abs(a - b) / np.spacing(np.maximum(np.abs(a), np.abs(b)))


def test_sincos_within_one_ulp_of_libm():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-lim, lim, 100_000) for lim in (1e-6, 1.0, 10.0, 1e4, 8e5)])
    k = np.arange(-20_000, 20_000)
    near = k * (np.pi / 2)  # the doubles nearest the multiples of pi/2: the worst cancellation
    x = np.concatenate([x, near, np.nextafter(near, np.inf), np.nextafter(near, -np.inf)])
    s, c = (np.asarray(v) for v in _f(x))
    assert _ulps(s, np.sin(x)).max() <= 1.0
    assert _ulps(c, np.cos(x)).max() <= 1.0


def test_sincos_far_arguments_and_non_finite():
    x = np.random.default_rng(1).uniform(-1e12, 1e12, 10_000)
    s, c = (np.asarray(v) for v in _f(x))
    # beyond the Cody-Waite range the error stays far below the rounding of x itself
    assert np.abs(s - np.sin(x)).max() < 1e-3 * np.spacing(1e12)
    assert np.abs(c - np.cos(x)).max() < 1e-3 * np.spacing(1e12)
    s, c = _f(np.array([np.inf, -np.inf, np.nan]))
    assert bool(jnp.all(jnp.isnan(s))) and bool(jnp.all(jnp.isnan(c)))


def test_sincos_derivatives_and_other_dtypes():
    x = jnp.linspace(-7.0, 7.0, 101)
    ds = jax.vmap(jax.grad(lambda v: sincos(v)[0]))(x)
    dc = jax.vmap(jax.grad(lambda v: sincos(v)[1]))(x)
    np.testing.assert_allclose(ds, np.cos(x), rtol=0, atol=1e-15)
    np.testing.assert_allclose(dc, -np.sin(x), rtol=0, atol=1e-15)
    d2 = jax.vmap(jax.grad(jax.grad(lambda v: sincos(v)[0])))(x)
    np.testing.assert_allclose(d2, -np.sin(x), rtol=0, atol=1e-15)
    s32, c32 = sincos(jnp.float32(0.5))
    assert s32.dtype == jnp.float32 and c32.dtype == jnp.float32
    np.testing.assert_allclose([s32, c32], [np.sin(0.5), np.cos(0.5)], rtol=1e-6)


def test_sincos_float32_within_three_ulp():
    """The float32 path (its own reduction and kernels) against float64 libm, on random
    arguments up to 1.2e4 and on the float32 values nearest the multiples of pi/2."""
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-lim, lim, 100_000) for lim in (1e-3, 1.0, 10.0, 1e3, 1.2e4)])
    near = (np.arange(-7_000, 7_000) * (np.pi / 2)).astype(np.float32)
    x = np.concatenate([x.astype(np.float32), near, np.nextafter(near, np.float32(np.inf))])
    s, c = (np.asarray(v) for v in _f(jnp.asarray(x, jnp.float32)))
    assert s.dtype == np.float32 and c.dtype == np.float32
    exact = x.astype(np.float64)
    for got, want in ((s, np.sin(exact)), (c, np.cos(exact))):
        ulp = np.spacing(np.abs(want).astype(np.float32)).astype(np.float64)
        assert (np.abs(got - want) / ulp).max() <= 3.0
    s, c = _f(jnp.asarray([np.inf, np.nan], jnp.float32))
    assert bool(jnp.all(jnp.isnan(s))) and bool(jnp.all(jnp.isnan(c)))


def test_sincos_bounded_up_to_its_limit_and_nan_beyond():
    """Up to 1e7 (float32) and 1e16 (float64) the values stay in [-1, 1] and within the
    argument's own rounding of the exact ones; beyond, NaN rather than a wrong number."""
    rng = np.random.default_rng(4)
    for dtype, lim in ((np.float32, 1e7), (np.float64, 1e16)):
        x = np.concatenate([rng.uniform(-lim, lim, 20_000), [lim, -lim]]).astype(dtype)
        s, c = (np.asarray(v, np.float64) for v in _f(jnp.asarray(x)))
        exact = x.astype(np.float64)
        assert np.all(np.abs(s) <= 1) and np.all(np.abs(c) <= 1)
        assert np.abs(s - np.sin(exact)).max() < 1e-3 * np.spacing(dtype(lim))
        assert np.abs(c - np.cos(exact)).max() < 1e-3 * np.spacing(dtype(lim))
        far = jnp.asarray([2 * lim, -3e30, np.finfo(dtype).max], dtype)
        s, c = _f(far)
        assert bool(jnp.all(jnp.isnan(s))) and bool(jnp.all(jnp.isnan(c)))
