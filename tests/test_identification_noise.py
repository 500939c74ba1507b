"""The least-squares standard errors stand on the right noise levels: the log's own torque-noise
estimate (second differences) also counts the controller's high-frequency torque, which moves the
arm and leaves no residual, and the fit spreads each joint's noise over both joints' residuals.
On closed-loop MuJoCo logs of random arms, the torque noise the covariance uses must be the
noise that was drawn, joint by joint, and the errors in units of the reported std must spread
as a unit normal does."""

import warnings

import jax
import numpy as np
import pytest

import scarajax as sj
from scarajax.identification import IdentificationWarning, identify
from scarajax.references import mujoco_log

DELTA = 2 * np.pi / 2**16  # the encoder step of a 2^16-count encoder
# the fitted residual of one 6 s log measures a joint's noise level to about 10-15 % in std (its
# 2 f_p T is some 35 degrees of freedom) and what model error the residual holds adds to it; the
# median of 3 seeds within 30 % of the drawn std. Scaling each joint by its own residual ratio
# took joint 2's noise 4.5 times low on arm 11 (0.005 against 0.022 N m)
LEVEL_RTOL = 0.3


def _truth(key: int, duration: float):
    """A closed-loop MuJoCo run of `random_arm(key)` under computed torque (model 10 % off),
    tracking an optimized excitation of its own, with exact angles and torque."""
    p = sj.random_arm(jax.random.key(key))
    exc = sj.random_excitation(jax.random.key(key + 100), q_center=(0.3, 0.6), scale=0.35)
    ref, _ = sj.optimize_excitation(exc, duration=duration)
    _, truth = mujoco_log(
        p,
        duration=duration,
        controller="computed_torque",
        reference=ref,
        seed=key,
        counts_per_rev=2**16,
        torque_noise=0.0,
    )
    return p, truth


def _measure(truth, rng, fraction):
    """The run measured anew: an encoder with a random zero offset, white torque noise of
    `fraction` of each joint's RMS torque."""
    off = rng.uniform(0, DELTA, 2)
    q = DELTA * np.round((truth["q"] + off) / DELTA) - off
    std = fraction * np.sqrt(np.mean(truth["tau"] ** 2, axis=0))
    tau = truth["tau"] + std * rng.standard_normal(truth["tau"].shape)
    return sj.Dataset(t=truth["t"], q=q, tau=tau, torque_hold="zoh"), std


def _quiet(ds):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        return identify(ds)


@pytest.mark.parametrize("key", [11, pytest.param(3, marks=pytest.mark.slow), pytest.param(29, marks=pytest.mark.slow)])
def test_covariance_uses_the_drawn_torque_noise_on_each_joint(key):
    _, truth = _truth(key, duration=6.0)
    rng = np.random.default_rng(key)
    fraction = rng.uniform(0.002, 0.02, 2)  # each joint its own torque noise, 0.2-2 % of its RMS
    second, used, drawn = [], [], None
    for _ in range(3):
        ds, drawn = _measure(truth, rng, fraction)
        r = _quiet(ds)
        sigma_e = np.asarray(r.info["noise"]["sigma_e"])
        second.append(sigma_e)
        used.append(sigma_e * np.asarray(r.info["noise_scale"]))
    second, used = np.median(second, axis=0), np.median(used, axis=0)
    # the premise: the second differences overstate the noise (the controller's torque counts)
    assert np.all(second > 2 * drawn), (second, drawn)
    np.testing.assert_allclose(used, drawn, rtol=LEVEL_RTOL)


# many seeds of one run: the errors in units of the reported std spread as a unit normal's; the
# sample std of 80 draws is known to about 1/sqrt(160) = 8 %, so [0.75, 1.3] is a 3-sigma band
N_SEEDS = 80
Z_SPREAD = (0.75, 1.3)


@pytest.mark.slow  # 80 fits
def test_errors_in_units_of_the_std_spread_as_a_unit_normal():
    p, truth = _truth(11, duration=6.0)
    a_true = np.asarray(sj.base_parameters(p))
    rng = np.random.default_rng(1)
    z = []
    for _ in range(N_SEEDS):
        ds, _ = _measure(truth, rng, np.array([0.01, 0.01]))
        r = _quiet(ds)
        z.append((np.asarray(r.a) - a_true) / np.asarray(r.std))
    spread = np.std(z, axis=0, ddof=1)
    assert np.all((spread >= Z_SPREAD[0]) & (spread <= Z_SPREAD[1])), dict(
        zip(sj.BASE_PARAMETER_NAMES, spread, strict=True)
    )


@pytest.mark.slow  # 12 s; the covariance test above checks what it feeds
def test_both_joints_noise_response_is_the_sum_of_each_joints():
    """identify takes the checks' noise response (both joints' noises, the first NOISE_DRAWS
    draws) as the sum of the per-joint responses it draws for the covariance's split: that
    holds only because the response is linear in the noises and the draws share their keys."""
    from scarajax.diagnostics import NOISE_DRAWS, noise_floor, noise_response
    from scarajax.equation_error import choose_band

    _, truth = mujoco_log(
        sj.random_arm(jax.random.key(3)), duration=2.0, seed=3, counts_per_rev=2**16, torque_noise=0.0
    )
    ds, _ = _measure(truth, np.random.default_rng(3), 0.02)
    band = choose_band(ds)
    floor = noise_floor(ds)
    assert np.all(floor.sigma_q > 0) and np.all(floor.sigma_e > 0)
    both = noise_response(ds, band, "zoh", floor)
    parts = [
        noise_response(
            ds,
            band,
            "zoh",
            floor._replace(sigma_q=floor.sigma_q * (np.arange(2) == j), sigma_e=floor.sigma_e * (np.arange(2) == j)),
        )
        for j in range(2)
    ]  # (as many draws as `both`: one compiled program for the three)
    for k in range(2):  # the regressor's rows, then the torque's
        summed = np.asarray(parts[0][k] + parts[1][k])
        direct = np.asarray(both[k])
        assert summed.shape == direct.shape and np.max(np.abs(direct)) > 0
        np.testing.assert_allclose(summed, direct, rtol=0, atol=1e-12 * np.max(np.abs(direct)))
    # identify's per-joint responses have more draws, the first NOISE_DRAWS of them these
    more = noise_response(ds, band, "zoh", floor, draws=64)
    for k in range(2):
        direct = np.asarray(both[k])  # the same draws (another program: rounding apart)
        np.testing.assert_allclose(np.asarray(more[k][:NOISE_DRAWS]), direct, rtol=0, atol=1e-12 * np.abs(direct).max())
