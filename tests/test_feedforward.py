"""The Fourier feedforward controller: its torque is the series (checked against NumPy), with
no coefficients it is the inner controller, it batches and differentiates, tuning its
coefficients through rollouts lowers the tracking error of a repeated task on a wrong model,
and bad input is named."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.test_util import check_grads

import scarajax as sj
from scarajax import tuning

RTOL = 1e-12  # float64 sums of a few terms


def _periodic_ct(a_hat):
    ref = sj.FourierSeries(
        q0=jnp.array([0.3, 0.8]), a=jnp.array([[0.4, 0.1], [0.3, -0.2]]), b=jnp.zeros((2, 2)), omega=2.0
    )
    Kp, Kd = sj.ComputedTorque.critically_damped(8.0)
    return sj.ComputedTorque(ref, a_hat, Kp=Kp, Kd=Kd)


def _random_ff(key, inner, n=4):
    k1, k2, k3 = jax.random.split(key, 3)
    return sj.FourierFeedforward(
        inner, jax.random.normal(k1, (2,)), jax.random.normal(k2, (2, n)), jax.random.normal(k3, (2, n)), 1.7
    )


def test_torque_is_the_fourier_series():
    inner = _periodic_ct(sj.base_parameters(sj.default_arm()))
    for seed in range(5):
        ff = _random_ff(jax.random.key(seed), inner, n=3 + seed)
        c, a, b = (np.asarray(x) for x in (ff.c, ff.a, ff.b))
        for t in np.random.default_rng(seed).uniform(0, 10, 4):
            k = np.arange(1, a.shape[1] + 1)
            want = c + a @ np.cos(k * 1.7 * t) + b @ np.sin(k * 1.7 * t)
            np.testing.assert_allclose(ff.torque(t), want, rtol=RTOL, atol=RTOL)


def test_zero_feedforward_is_the_inner_controller_and_adds_its_torque():
    a = sj.base_parameters(sj.random_arm(jax.random.key(3)))
    inner = _periodic_ct(0.8 * a)
    zero = sj.FourierFeedforward.zeros(inner, 5, 2.0)
    ff = _random_ff(jax.random.key(4), inner)
    rng = np.random.default_rng(0)
    for _ in range(5):
        t, q, qd = rng.uniform(0, 3), jnp.asarray(rng.normal(size=2)), jnp.asarray(rng.normal(size=2))
        z = inner.init_state(q, qd)
        tau, dz = inner(t, q, qd, z)
        np.testing.assert_array_equal(zero(t, q, qd, z)[0], tau)
        np.testing.assert_allclose(ff(t, q, qd, z)[0], tau + ff.torque(t), rtol=RTOL)
        np.testing.assert_array_equal(ff(t, q, qd, z)[1], dz)
        np.testing.assert_array_equal(ff.target(t).q, inner.target(t).q)
        assert set(ff.diagnostics(t, q, qd, z)) == set(inner.diagnostics(t, q, qd, z)) | {"tau_ff"}


def test_batched_and_differentiable():
    inner = _periodic_ct(sj.base_parameters(sj.default_arm()))
    ffs = [_random_ff(jax.random.key(s), inner) for s in range(3)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *ffs)
    t = jnp.array([0.1, 0.7, 2.3])
    batched = jax.vmap(lambda f, tt: f.torque(tt))(stacked, t)
    for i, f in enumerate(ffs):
        np.testing.assert_allclose(batched[i], f.torque(t[i]), rtol=RTOL)
    q, qd = jnp.array([0.2, 0.5]), jnp.array([0.1, -0.3])

    def tau(c, a, b, omega):
        f = sj.FourierFeedforward(inner, c, a, b, omega)
        return f(0.9, q, qd, f.init_state(q, qd))[0]

    check_grads(tau, (ffs[0].c, ffs[0].a, ffs[0].b, ffs[0].omega), order=2, modes=["fwd", "rev"])


@pytest.mark.slow  # compiles a tuning step over a long horizon
def test_tuning_the_feedforward_lowers_the_error_of_a_repeated_task():
    p = sj.default_arm()
    ff = sj.FourierFeedforward.zeros(_periodic_ct(0.8 * sj.base_parameters(p)), 4, 2.0)
    kw = dict(t1=float(np.pi), dt=5e-3, save_every=2, q0=jnp.array([0.3, 0.8]) + jnp.array([0.4, 0.3]))
    r = tuning.tune(ff, p, sj.TrackingError(), optax.adam(0.5), steps=15, **kw)
    assert set(r.gains) == {"c", "a", "b"}
    assert np.any(np.asarray(r.gains["c"]) < 0) or np.any(np.asarray(r.gains["a"]) < 0)  # signed, not log-space
    assert r.final_loss < 0.5 * r.initial_loss, r.loss_history


def test_bad_input():
    inner = _periodic_ct(sj.base_parameters(sj.default_arm()))
    with pytest.raises(ValueError, match="controller"):
        sj.FourierFeedforward("ct", np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3)), 1.0)
    with pytest.raises(ValueError, match="same shape"):
        sj.FourierFeedforward(inner, np.zeros(2), np.zeros((2, 3)), np.zeros((2, 4)), 1.0)
    with pytest.raises(ValueError, match="c must"):
        sj.FourierFeedforward(inner, np.zeros(3), np.zeros((2, 3)), np.zeros((2, 3)), 1.0)
    with pytest.raises(ValueError, match="omega"):
        sj.FourierFeedforward(inner, np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3)), -1.0)
    with pytest.raises(ValueError, match="finite"):
        sj.FourierFeedforward(inner, np.array([np.nan, 0.0]), np.zeros((2, 3)), np.zeros((2, 3)), 1.0)
    with pytest.raises(ValueError, match="n must"):
        sj.FourierFeedforward.zeros(inner, 0, 1.0)
