"""Losses on trajectories: the integrals against closed forms, the smooth overshoot and
settling measures against their hard counterparts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scarajax as sj
from scarajax import losses

T = np.linspace(0.0, 2.0, 2001)  # fine sampling: the trapezoid rule is then accurate to ~1e-7
TRAPEZOID = 1e-6  # relative accuracy of the trapezoid rule on these smooth integrands


def traj_of(q, q_d, tau=None):
    n = q.shape[0]
    tau = np.zeros((n, 2)) if tau is None else tau
    return sj.Trajectory(
        t=jnp.asarray(T[:n]),
        q=jnp.asarray(q),
        qd=jnp.zeros((n, 2)),
        tau=jnp.asarray(tau),
        z=jnp.zeros((n, 0)),
        info={},
        diverged=jnp.asarray(False),
        solver_ok=jnp.asarray(True),
        target=sj.Target(q=jnp.asarray(q_d)),
        e=jnp.asarray(q - q_d),
        e_measured=jnp.asarray(q - q_d),
    )


def test_integrals_match_closed_forms():
    e = np.stack([np.exp(-T), 0.5 * np.sin(3 * T)], -1)
    tau = np.stack([np.cos(T), 2 * np.ones_like(T)], -1)
    tr = traj_of(e, np.zeros_like(e), tau)
    ise = (1 - np.exp(-4.0)) / 2 + 0.25 * (1.0 - np.sin(12.0) / 12.0)
    assert float(losses.TrackingError()(tr)) == pytest.approx(ise, rel=TRAPEZOID)
    effort = (2.0 + np.sin(4.0) / 2) / 2 + 4 * 2.0
    assert float(losses.Effort()(tr)) == pytest.approx(effort, rel=TRAPEZOID)
    assert float(losses.FinalError()(tr)) == pytest.approx(np.exp(-4.0) + 0.25 * np.sin(6.0) ** 2, rel=1e-12)


def test_combinations():
    e = np.stack([np.exp(-T), np.zeros_like(T)], -1)
    tr = traj_of(e, np.zeros_like(e), np.ones((T.size, 2)))
    total = losses.TrackingError() + 3.0 * losses.Effort()
    want = float(losses.TrackingError()(tr)) + 3.0 * float(losses.Effort()(tr))
    assert float(total(tr)) == pytest.approx(want, rel=1e-14)
    assert float((2 * total + losses.FinalError())(tr)) == pytest.approx(2 * want + np.exp(-4.0), rel=1e-14)
    with pytest.raises(TypeError):
        _ = total + 1.0


def test_overshoot_tracks_the_hard_maximum():
    target = np.array([1.0, -0.5])
    # joint 1: a second-order step response with overshoot; joint 2 travels down without passing
    zeta, w = 0.3, 8.0
    wd = w * np.sqrt(1 - zeta**2)
    step = 1 - np.exp(-zeta * w * T) * (np.cos(wd * T) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * T))
    q = np.stack([target[0] * step, target[1] * (1 - np.exp(-5 * T))], -1)
    tr = traj_of(q, np.broadcast_to(target, q.shape))
    hard = float(np.max(q[:, 0] - target[0]))
    o = losses.Overshoot(epsilon=1e-4)(tr)
    assert np.sqrt(float(o)) == pytest.approx(hard, rel=0.02)
    # no overshoot at all: only the smooth floor, far below the overshoot's square
    q_mono = np.stack([target[0] * (1 - np.exp(-5 * T)), q[:, 1]], -1)
    tr_mono = traj_of(q_mono, np.broadcast_to(target, q.shape))
    assert float(losses.Overshoot(epsilon=1e-4)(tr_mono)) < 1e-6 * hard**2
    # a joint that does not move contributes nothing
    q_still = np.stack([q[:, 0], np.zeros_like(T) + 1e-6], -1)
    tr_still = traj_of(q_still, np.broadcast_to([target[0], 0.0], q.shape))
    assert float(losses.Overshoot(epsilon=1e-4)(tr_still)) == pytest.approx(float(o) - 0.0, rel=0.05)
    # the gradient is finite and points to less overshoot
    g = jax.grad(lambda s: losses.Overshoot(epsilon=1e-3)(traj_of(s * q, np.broadcast_to(target, q.shape))))(1.0)
    assert np.isfinite(g) and g > 0


def test_settling_time_is_the_time_outside_the_band():
    e1 = 0.5 * np.exp(-3 * T)
    tr = traj_of(np.stack([e1, 0 * T], -1), np.zeros((T.size, 2)))
    band = 0.01
    exact = np.log(0.5 / band) / 3  # the error leaves the band once, never returns
    s = losses.SettlingTime(band=band, width=band / 50)(tr)
    assert float(s) == pytest.approx(exact, rel=1e-3)
    # finite gradient even where the error is exactly zero
    tr0 = traj_of(np.zeros((T.size, 2)), np.zeros((T.size, 2)))
    g = jax.grad(lambda s: losses.SettlingTime()(traj_of(s * np.zeros((T.size, 2)), np.zeros((T.size, 2)))))(1.0)
    assert np.isfinite(g)
    assert float(losses.SettlingTime()(tr0)) < 1e-3


def test_bad_input():
    e = np.zeros((T.size, 2))
    tr = traj_of(e, e)
    batch = jax.tree.map(lambda a: jnp.stack([a, a]) if a.ndim else a, tr)
    with pytest.raises(ValueError, match="one run"):
        losses.TrackingError()(batch)
    passive = sj.Trajectory(tr.t, tr.q, tr.qd, tr.tau, tr.z, {}, tr.diverged, tr.solver_ok)
    with pytest.raises(ValueError, match="TrackingError: .*tracks no target"):
        losses.TrackingError()(passive)
    with pytest.raises(ValueError, match="Overshoot: .*no joint target"):
        losses.Overshoot()(passive)
    with pytest.raises(ValueError, match="Trajectory"):
        losses.Effort()(np.zeros(3))


@pytest.mark.slow  # 11 s
def test_true_and_measured_errors_are_an_explicit_choice():
    """With a sensor the losses and the metrics read the same error: the true one by default,
    the measured one on request; without a sensor they are the same."""
    from scarajax.metrics import trajectory_metrics

    p = sj.default_arm()
    c = sj.ComputedTorque(sj.SetPoint(jnp.array([0.5, 0.1])), p, Kp=[100.0, 100.0], Kd=[20.0, 20.0])
    sensor = sj.Sensor(counts_per_rev=1000.0, noise_std=2e-3, key=jax.random.key(3))
    tr = sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), t1=0.4, dt=1e-3, sensor=sensor)
    true_e = np.asarray(tr.q - tr.target.q)
    np.testing.assert_allclose(tr.e, true_e, rtol=0, atol=1e-15)
    # the measured error is what the controller itself saw at each control sample
    np.testing.assert_allclose(tr.e_measured[:-1], tr.info["e"][:-1], rtol=0, atol=1e-15)
    assert float(np.max(np.abs(tr.e_measured - tr.e))) > 1e-3  # the sensor's noise and quantization
    ise_true, ise_meas = losses.TrackingError()(tr), losses.TrackingError(measured=True)(tr)
    assert float(ise_true) == pytest.approx(float(np.trapezoid(np.sum(true_e**2, -1), tr.t)), rel=1e-12)
    assert abs(float(ise_meas) - float(ise_true)) > 1e-6
    rms = float(trajectory_metrics(tr)["rms_error"])
    assert rms == pytest.approx(float(np.sqrt(np.mean(np.sum(true_e**2, -1)))), rel=1e-12)
    rms_m = float(trajectory_metrics(tr, measured=True)["rms_error"])
    e_m = np.asarray(tr.e_measured)
    assert rms_m == pytest.approx(float(np.sqrt(np.mean(np.sum(e_m**2, -1)))), rel=1e-12) and rms_m != rms
    ideal = sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), t1=0.4, dt=1e-3)
    np.testing.assert_array_equal(ideal.e, ideal.e_measured)
