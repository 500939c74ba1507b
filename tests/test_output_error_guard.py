"""Output error's guard: where the input-noise phase moves the simulation away from the log,
the fit falls back on the white model's estimate of its first phase, with that estimate's own
uncertainty: the same numbers as a white-model fit of the first phase's iterations."""

import dataclasses
import warnings

import jax
import numpy as np
import pytest

from scarajax import output_error
from scarajax.identification import IdentificationWarning, identify
from scarajax.output_error import OutputErrorOptions, output_error_fit_jit
from scarajax.pipeline import excitation_experiment


@pytest.mark.slow  # ~20 s, all of it compiling the fit for a log shape of its own
def test_the_fallback_is_the_white_models_first_phase(monkeypatch):
    # a log length no other test uses: its programs are compiled here, with the guard below
    _, _, ds = excitation_experiment(1.611, jax.random.key(7), jax.random.key(8))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        a0 = identify(ds, "least_squares").a
    monkeypatch.setattr(output_error, "_INPUT_NOISE_GUARD", 0.0)  # every input-noise phase is refused
    o = OutputErrorOptions(torque_hold="zoh", steps=6)
    fell_back = output_error_fit_jit(ds, a0, dt=1e-3, options=o)
    white = output_error_fit_jit(ds, a0, dt=1e-3, options=dataclasses.replace(o, residual_model="white", steps=3))
    assert not bool(fell_back["input_noise_kept"])
    np.testing.assert_allclose(fell_back["a"], white["a"], rtol=1e-12)
    np.testing.assert_allclose(fell_back["cov"], white["cov"], rtol=1e-8, atol=1e-8 * np.abs(white["cov"]).max())
    np.testing.assert_allclose(fell_back["residual_rms"], white["residual_rms"], rtol=1e-10)
    np.testing.assert_array_equal(fell_back["noise_bias"], np.zeros(7))
    np.testing.assert_allclose(fell_back["rms_history"][:3], white["rms_history"], rtol=1e-12)
