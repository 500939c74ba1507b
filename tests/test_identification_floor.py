"""The residual checks judge a fit against the noise the log really holds.

A closed-loop controller's torque is rough at the sample rate (it reacts to every encoder step),
and that torque is real: the plain median second difference of the torque counted it as noise,
10 times the drawn noise on joint 1 of a computed-torque log, and so a model error up to ten
times the noise went unflagged (a 2 % torque-gain error moved g1 by 65 standard errors,
silently: `experiments/identification_cases.py`, case `h_ct_gain_2pct`). `torque_noise_std`
takes out of the torque's second differences what the logged angles explain; the checks
compare the residual with what the modelled noise leaves after the same fit."""

import warnings

import jax
import numpy as np
import pytest

import scarajax as sj
from scarajax.diagnostics import TORQUE_NOISE_WINDOW, torque_noise_std
from scarajax.identification import IdentificationWarning
from scarajax.references import mujoco_log


def _log(arm: int, seed: int, duration: float = 6.0, noise: float = 0.01, counts: int = 2**16):
    """A digital computed-torque loop in MuJoCo on `random_arm(arm)`, tracking an optimized
    excitation; the controller reads the encoder that is logged."""
    p = sj.random_arm(jax.random.key(arm))
    exc = sj.random_excitation(jax.random.key(arm + 500), q_center=(0.2, 0.7), scale=0.35)
    ref, _ = sj.optimize_excitation(exc, duration=duration)
    return mujoco_log(
        p,
        duration=duration,
        controller="computed_torque",
        reference=ref,
        seed=seed,
        counts_per_rev=counts,
        torque_noise=noise,
    )


def _quiet(ds):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        return sj.identify(ds)


@pytest.fixture(scope="module")
def log7():
    return _log(7, seed=2)


def test_torque_noise_is_the_drawn_noise_on_a_closed_loop_log(log7):
    ds, truth = log7
    tau, q = np.asarray(ds.tau), np.asarray(ds.q)
    drawn = np.asarray(truth["torque_std"])
    est = torque_noise_std(tau, q)
    plain = torque_noise_std(tau)
    # the controller's rough torque: the plain estimate is several times the drawn noise
    assert np.all(plain > 2.5 * drawn), (plain, drawn)
    np.testing.assert_allclose(est, drawn, rtol=0.25)


def test_torque_noise_estimate_on_synthetic_signals():
    rng = np.random.default_rng(5)
    n = 4000
    t = np.arange(n) * 1e-3
    q = np.stack([np.sin(2 * t), 0.5 * np.cos(3 * t)], axis=1)
    qm = 1e-4 * np.round(q / 1e-4)  # quantized: a rough signal
    # a "controller" rough in the angles' steps, plus white noise of known std
    d = qm - q
    tau = np.stack([50 * d[:, 0] - 20 * d[:, 1], 30 * d[:, 1]], axis=1) + np.sin(t)[:, None]
    sigma = np.array([2e-3, 5e-4])
    est = torque_noise_std(tau + sigma * rng.standard_normal((n, 2)), qm)
    np.testing.assert_allclose(est, sigma, rtol=0.1)
    # no noise: next to nothing is left (the smooth part of the quantization error's steps)
    assert np.all(torque_noise_std(tau, qm) < 1e-2 * sigma)
    # a log shorter than two windows: the plain robust second difference
    short = tau[:TORQUE_NOISE_WINDOW]
    np.testing.assert_array_equal(torque_noise_std(short, qm[:TORQUE_NOISE_WINDOW]), torque_noise_std(short))
    # exact smooth angles (nearly collinear lagged columns): the fit's degrees of freedom, not p
    e = sigma * rng.standard_normal((n, 2))
    np.testing.assert_allclose(torque_noise_std(np.sin(t)[:, None] + e, q), sigma, rtol=0.06)
    # non-finite input is refused, naming the row
    bad = tau.copy()
    bad[123, 1] = np.nan
    with pytest.raises(ValueError, match="tau has a non-finite value at row 123"):
        torque_noise_std(bad, qm)
    # a joint that never moves leaves zero columns, and a finite estimate
    still = qm.copy()
    still[:, 1] = 0.3
    assert np.all(np.isfinite(torque_noise_std(tau + sigma * rng.standard_normal((n, 2)), still)))


def test_a_clean_closed_loop_log_passes_the_checks(log7):
    ds, truth = log7
    r = _quiet(ds)
    assert not r.warnings, r.warnings
    ratio = np.asarray(r.info["residual_ratio"])
    # the floor is the noise's: the residual stands at about its level, not a tenth of it
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio


def test_a_torque_gain_error_is_flagged(log7):
    """A torque sensor 2 % off on joint 1: far outside the error bars; it was silent."""
    ds, truth = log7
    r = _quiet(ds.replace(tau=np.asarray(ds.tau) * np.array([1.02, 1.0])))
    assert any("what the log's noise leaves" in w for w in r.warnings), r.warnings


@pytest.mark.slow
def test_unmodelled_coulomb_friction_is_flagged(log7):
    """Coulomb friction of 2 % of each joint's RMS torque, which the model has no term for."""
    ds, truth = log7
    tau = np.asarray(ds.tau)
    coulomb = 0.02 * np.sqrt(np.mean(tau**2, axis=0)) * np.sign(truth["qd"])
    r = _quiet(ds.replace(tau=tau + coulomb))
    assert any("what the log's noise leaves" in w for w in r.warnings), r.warnings


@pytest.mark.slow
def test_a_one_sample_torque_delay_is_flagged(log7):
    ds, _ = log7
    tau = np.asarray(ds.tau)
    r = _quiet(ds.replace(tau=np.concatenate([tau[:1], tau[:-1]])))
    assert r.warnings, "a torque logged one sample late passed every check"


@pytest.mark.slow
@pytest.mark.parametrize("arm", [2, 4, 9])
def test_no_false_alarms_and_honest_floors_on_random_arms(arm):
    """Clean logs of other arms, seeds, encoders and noise levels: no warning, and the torque
    noise estimate within 30 % of the drawn noise."""
    for seed, noise, counts in ((0, 0.01, 2**16), (1, 0.005, 2**16), (2, 0.02, 2**14)):
        ds, truth = _log(arm, seed, duration=8.0, noise=noise, counts=counts)
        est = torque_noise_std(np.asarray(ds.tau), np.asarray(ds.q))
        np.testing.assert_allclose(est, truth["torque_std"], rtol=0.3, err_msg=f"arm {arm} seed {seed}")
        r = _quiet(ds)
        assert not r.warnings, (arm, seed, r.warnings)
