"""Options of the iterative identification methods are refused where they do not apply, never
silently ignored (`identify(..., "least_squares", physical=True)` used to return an estimate
that was not kept physically consistent, without a word)."""

import numpy as np
import pytest

import scarajax as sj
from scarajax.cli import main


@pytest.fixture(scope="module")
def log():
    t = np.arange(1500) * 1e-3
    q = np.stack([np.sin(3 * t), np.cos(2 * t)], 1)
    return sj.Dataset(t=t, q=q, tau=np.stack([np.sin(t), np.cos(t)], 1), torque_hold="zoh")


@pytest.mark.parametrize(
    "method, option, value",
    [
        ("least_squares", "physical", True),
        ("least_squares", "steps", 5),
        ("least_squares", "a0", np.ones(7)),
        ("least_squares", "segment", 40),
        ("least_squares", "residual_model", "white"),
        ("gradient", "segment", 40),
        ("gradient", "residual_model", "white"),
    ],
)
def test_an_option_the_method_does_not_use_is_refused(log, method, option, value):
    with pytest.raises(ValueError, match=rf"identify: {option} applies to .* only, not to method='{method}'"):
        sj.identify(log, method, **{option: value})


@pytest.mark.parametrize(
    "args, flag",
    [
        (["--method", "least_squares", "--physical"], "--physical"),
        (["--method", "least_squares", "--steps", "5"], "--steps"),
        (["--segment", "40"], "--segment"),
        (["--method", "gradient", "--segment", "40"], "--segment"),
    ],
)
def test_the_cli_names_the_unused_flag(args, flag, capsys):
    assert main(["identify", "--quick", *args]) == 2
    err = capsys.readouterr().err
    assert f"{flag}: not used by --method" in err, err
