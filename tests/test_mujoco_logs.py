"""Closed-loop identification logs made by MuJoCo (`scarajax.references.mujoco_log`), float64."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scarajax as sj
from scarajax.references import mujoco_log

# MuJoCo and scarajax evaluate the same closed form in float64 in different operation orders:
# a few ulps per evaluation, so 1e-10 relative leaves a wide margin yet catches any slip in the
# model, in the pairing of the logged torque with the state, or in the hold.
_RTOL = 1e-10
# The transient starts 0.5 rad off the reference under a 15 rad/s loop: accelerations of about
# 15^2 * 0.5 ~ 100 rad/s^2 against a few rad/s^2 on the slow multi-sine.
_TRANSIENT_RATIO = 10.0
# The sample standard deviation of n normal draws has relative standard error 1/sqrt(2 n);
# 5 such errors bound the test's false-failure rate below 1e-6.
_NOISE_SIGMAS = 5.0

EXACT = dict(counts_per_rev=None, torque_noise=0.0)


def _arm(k):
    return sj.random_arm(jax.random.key(k))


def _has_torque_hold():
    return "torque_hold" in {f.name for f in dataclasses.fields(sj.Dataset)}


def _rk4_interval(p, substeps):
    """One control interval of scarajax's own dynamics, RK4 in `substeps` steps, under the
    torque `tau0 + ramp * (tau1 - tau0) * s / T` (`ramp=0`: held; `ramp=1`: linear)."""

    def f(x, tau):
        return jnp.concatenate([x[2:], sj.forward_dynamics(p, x[:2], x[2:], tau)])

    @jax.jit
    @jax.vmap
    def interval(x, tau0, tau1, T, ramp):
        h = T / substeps

        def u(s):
            return tau0 + ramp * (tau1 - tau0) * s / T

        def step(i, x):
            s = i * h
            k1 = f(x, u(s))
            k2 = f(x + h / 2 * k1, u(s + h / 2))
            k3 = f(x + h / 2 * k2, u(s + h / 2))
            k4 = f(x + h * k3, u(s + h))
            return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

        return jax.lax.fori_loop(0, substeps, step, x)

    def run(truth, tau, ramp):
        n = len(truth["t"])
        x0 = jnp.concatenate([truth["q"][:-1], truth["qd"][:-1]], axis=1)
        T = jnp.full(n - 1, 1 / truth["settings"]["rate"])
        return interval(x0, tau[:-1], tau[1:], T, jnp.full(n - 1, float(ramp)))

    return run


@pytest.mark.parametrize("rate, controller", [(1000.0, "gravity_pd"), (100.0, "computed_torque")])
def test_held_log_obeys_scarajax_dynamics(rate, controller):
    p = _arm(3)
    ds, truth = mujoco_log(p, duration=1.0, rate=rate, controller=controller, transient=True, **EXACT)
    assert ds.q.dtype == ds.tau.dtype == ds.t.dtype == jnp.float64
    assert ds.q.shape == ds.tau.shape == (int(rate) + 1, 2)
    np.testing.assert_allclose(ds.t, np.arange(ds.n) / rate, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ds.q, truth["q"])  # no encoder: the exact angles
    np.testing.assert_array_equal(ds.tau, truth["tau"])  # no noise: the applied torque
    np.testing.assert_allclose(truth["a"], sj.base_parameters(p), rtol=0, atol=0)
    if _has_torque_hold():
        assert ds.torque_hold == "zoh"
    # the logged torque is what the dynamics need at the logged state and MuJoCo's acceleration
    tau_id = jax.vmap(lambda q, qd, qdd: sj.inverse_dynamics(p, q, qd, qdd))(truth["q"], truth["qd"], truth["qdd"])
    np.testing.assert_allclose(tau_id, ds.tau, rtol=0, atol=_RTOL * np.abs(ds.tau).max())
    # and, held over one control interval, it carries scarajax's arm from each sample to the next
    x1 = _rk4_interval(p, truth["settings"]["substeps"])(truth, ds.tau, ramp=0)
    np.testing.assert_allclose(x1[:, :2], ds.q[1:], rtol=0, atol=_RTOL * np.abs(ds.q).max())
    np.testing.assert_allclose(x1[:, 2:], truth["qd"][1:], rtol=0, atol=_RTOL * np.abs(truth["qd"]).max())


def test_sample_log_holds_the_instantaneous_torque():
    p = _arm(4)
    ds, truth = mujoco_log(p, duration=1.0, torque="sample", **EXACT)
    if _has_torque_hold():
        assert ds.torque_hold == "sample"
    tau_id = jax.vmap(lambda q, qd, qdd: sj.inverse_dynamics(p, q, qd, qdd))(truth["q"], truth["qd"], truth["qdd"])
    np.testing.assert_allclose(tau_id, ds.tau, rtol=0, atol=_RTOL * np.abs(ds.tau).max())
    # the torque varied between the samples: holding the logged value does not carry the arm
    # from one sample to the next, a linear ramp between the logged values does much better
    # (what is left is the hold over each 0.1 ms physics step)
    interval = _rk4_interval(p, truth["settings"]["substeps"])
    held = np.abs(interval(truth, ds.tau, ramp=0)[:, 2:] - truth["qd"][1:]).max()
    ramp = np.abs(interval(truth, ds.tau, ramp=1)[:, 2:] - truth["qd"][1:]).max()
    assert held > 1e3 * _RTOL * np.abs(truth["qd"]).max()
    assert ramp < 0.2 * held, (ramp, held)


def test_tracking_on_random_arms():
    for k, rate in ((10, 100.0), (11, 250.0), (12, 1000.0)):
        for controller in ("gravity_pd", "computed_torque"):
            _, truth = mujoco_log(_arm(k), duration=2.0, rate=rate, controller=controller, transient=True, seed=k)
            err = np.abs(truth["q"] - truth["q_d"])[int(rate) :]  # after the start-up transient
            assert err.max() < 0.2, (k, rate, controller, err.max())


def test_transient_has_large_accelerations():
    p = _arm(5)
    _, tr = mujoco_log(p, duration=3.0, transient=True)
    _, steady = mujoco_log(p, duration=3.0, transient=False)
    start = np.abs(tr["qdd"][:500]).max()
    later = np.abs(tr["qdd"][1000:]).max()
    assert start > _TRANSIENT_RATIO * later, (start, later)
    assert start > _TRANSIENT_RATIO * np.abs(steady["qdd"][:500]).max()
    assert np.abs(tr["q"][0] - tr["q_d"][0]).min() == pytest.approx(0.5)
    np.testing.assert_allclose(steady["q"][0], steady["q_d"][0], rtol=0, atol=1e-15)


@pytest.mark.parametrize("counts", [2**12, 2**16])
def test_angles_are_whole_encoder_counts(counts):
    ds, truth = mujoco_log(_arm(6), duration=1.0, counts_per_rev=counts)
    steps = np.asarray(ds.q) / (2 * np.pi / counts)
    np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-6)
    assert np.abs(ds.q - truth["q"]).max() <= np.pi / counts * (1 + 1e-9)  # rounded to the nearest count
    assert np.abs(ds.q - truth["q"]).max() > 0.1 * np.pi / counts


@pytest.mark.parametrize("level", [0.01, 0.05])
def test_torque_noise_level(level):
    ds, truth = mujoco_log(_arm(7), duration=10.0, torque_noise=level, seed=1)
    noise = np.asarray(ds.tau) - truth["tau"]
    rms = np.sqrt(np.mean(truth["tau"] ** 2, axis=0))
    np.testing.assert_allclose(truth["torque_std"], level * rms, rtol=1e-12)
    ratio = np.std(noise, axis=0) / (level * rms)
    assert np.all(np.abs(ratio - 1) < _NOISE_SIGMAS / np.sqrt(2 * ds.n)), ratio
    assert np.all(np.abs(np.mean(noise, axis=0)) < _NOISE_SIGMAS * level * rms / np.sqrt(ds.n))
    lag1 = np.sum(noise[1:] * noise[:-1], axis=0) / np.sum(noise**2, axis=0)  # white
    assert np.all(np.abs(lag1) < _NOISE_SIGMAS / np.sqrt(ds.n)), lag1


def test_seed_and_reference():
    p = _arm(8)
    a, _ = mujoco_log(p, duration=0.5, seed=3)
    b, _ = mujoco_log(p, duration=0.5, seed=3)
    c, _ = mujoco_log(p, duration=0.5, seed=4)
    np.testing.assert_array_equal(a.tau, b.tau)
    assert not np.allclose(a.q, c.q)
    ref = sj.FourierSeries(q0=[0.3, 0.8], a=[[0.4, 0.1], [0.3, -0.2]], b=[[0.0, 0.1], [0.2, 0.0]], omega=2.0)
    ds, truth = mujoco_log(p, duration=2.0, reference=ref, controller="computed_torque", **EXACT)
    np.testing.assert_allclose(truth["q_d"], jax.vmap(ref)(ds.t).q, rtol=0, atol=1e-12)
    assert np.abs(truth["q"] - truth["q_d"]).max() < 0.02  # computed torque, model 10 % off

    def plain(t):  # a callable returning (q_d, qd_d)
        return np.array([0.2 * np.sin(t), -0.3]), np.array([0.2 * np.cos(t), 0.0])

    _, truth = mujoco_log(p, duration=1.0, reference=plain)
    np.testing.assert_allclose(truth["q_d"][:, 1], -0.3)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(duration=0.0), "duration"),
        (dict(duration=float("nan")), "duration"),
        (dict(rate=-5.0), "rate"),
        (dict(rate=10.0), "rate=10.0"),
        (dict(physics_dt=3e-4), "physics_dt"),
        (dict(physics_dt=0.0), "physics_dt"),
        (dict(controller="lqr"), "controller"),
        (dict(torque="mean"), "torque"),
        (dict(counts_per_rev=0), "counts_per_rev"),
        (dict(counts_per_rev=1024.5), "counts_per_rev"),
        (dict(torque_noise=-0.01), "torque_noise"),
        (dict(omega=0.0), "omega"),
        (dict(bandwidth=-1.0), "bandwidth"),
        (dict(model_error=-1.0), "model_error"),
        (dict(seed=-1), "seed"),
        (dict(transient="yes"), "transient"),
        (dict(reference=3.0), "reference"),
        (dict(reference=lambda t: (np.zeros(2),)), "reference"),
        (dict(reference=lambda t: (np.zeros(2), np.zeros(2)), controller="computed_torque"), "qdd_d"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        mujoco_log(sj.default_arm(), **{"duration": 0.1, **kwargs})


def test_bad_arm_raises():
    with pytest.raises(ValueError, match="p must be ArmParams"):
        mujoco_log(sj.base_parameters(sj.default_arm()))
    with pytest.raises(ValueError, match="one arm"):
        mujoco_log(sj.random_arm(jax.random.key(0), (2,)))
    with pytest.raises(ValueError, match="m1"):
        mujoco_log(sj.default_arm().replace(m1=-1.0))
