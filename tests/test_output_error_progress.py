"""Progress of output error (`OutputErrorOptions.progress`, `reporting_progress`, the lines of
`scarajax identify --method output_error` on stderr): reported every iteration, in order, and
the fit's results are the same with and without it."""

import contextlib
import io
import json

import jax
import numpy as np
import pytest

import scarajax as sj
from scarajax.cli import PROGRESS_SECONDS, main
from scarajax.output_error import output_error_fit_jit, reporting_progress


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def test_progress_must_be_a_function():
    with pytest.raises(ValueError, match=r"OutputErrorOptions: progress must be a function or None; got 3"):
        sj.OutputErrorOptions(progress=3)
    with pytest.raises(ValueError, match=r"reporting_progress: progress must be a function; got 'x'"):
        with reporting_progress("x"):
            pass


def test_lines_are_throttled_but_first_and_last_shown(monkeypatch):
    """The command line's printer: the first and last iteration always, between them one line
    at most every PROGRESS_SECONDS of a (fake) clock."""
    from scarajax import cli

    now = [0.0]
    lines = cli._IterationLines("output error")
    lines.clock = lambda: now[0]
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        for k in range(1, 11):
            now[0] = 0.7 * PROGRESS_SECONDS * k  # an iteration every 0.7 PROGRESS_SECONDS
            lines(k, 10, 100.0 / k, 0.5**k)
    shown = [int(s.split("iteration")[1].split("/")[0]) for s in err.getvalue().splitlines()]
    assert shown == [1, 3, 5, 7, 9, 10], err.getvalue()
    assert "output error: iteration   1/10  cost 1.000000e+02  step 5.000e-01" in err.getvalue()
    # a second fit right after the first (the same call of identify): its first line shows
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        now[0] += 0.1 * PROGRESS_SECONDS
        lines(1, 4, 50.0, 0.1)
        now[0] += 0.1 * PROGRESS_SECONDS
        lines(2, 4, 40.0, 0.1)
    shown = [int(s.split("iteration")[1].split("/")[0]) for s in err.getvalue().splitlines()]
    assert shown == [1], err.getvalue()


@pytest.mark.slow  # two output-error fits compile (with and without the hook)
def test_hook_sees_every_iteration_and_changes_nothing():
    """On a random arm's noisy log (random excitation): the hook is called once per iteration, in order over both
    phases, with finite costs; the estimate, its covariance and the iteration history are
    bit-identical to the fit without the hook."""
    keys = jax.random.split(jax.random.key(4), 3)
    _, _, ds = sj.excitation_experiment(1.5, keys[0], keys[1], arm=sj.random_arm(keys[2]))
    plain = sj.identify(ds, "output_error", torque_hold="zoh", steps=6, on_unidentifiable="warn")
    calls = []
    with reporting_progress(lambda *args: calls.append(args)):
        hooked = sj.identify(ds, "output_error", torque_hold="zoh", steps=6, on_unidentifiable="warn")
    assert [c[:2] for c in calls] == [(k, 6) for k in range(1, 7)]
    assert all(np.isfinite(c[2]) and c[2] > 0 and c[3] >= 0 for c in calls), calls
    for name in ("a", "std", "cov", "residual_rms"):
        np.testing.assert_array_equal(getattr(hooked, name), getattr(plain, name), err_msg=name)
    np.testing.assert_array_equal(hooked.info["residual_rms_history"], plain.info["residual_rms_history"])
    # outside the block no hook is called; a hook of the options' own comes first
    sj.identify(ds, "output_error", torque_hold="zoh", steps=6, on_unidentifiable="warn")
    assert len(calls) == 6
    own = []
    options = sj.OutputErrorOptions(steps=2, torque_hold="zoh", progress=lambda *args: own.append(args))
    with reporting_progress(lambda *args: calls.append(args)):
        output_error_fit_jit(ds, plain.a, dt=float(ds.dt), options=options)
    assert [c[:2] for c in own] == [(1, 2), (2, 2)] and len(calls) == 6


@pytest.mark.slow  # identify --method output_error compiles twice
def test_cli_prints_progress_and_the_same_results(tmp_path):
    common = ["identify", "--method", "output_error", "--quick"]
    rc, out_q, err_q = _run([*common, "--quiet", "--out", str(tmp_path / "quiet.json")])
    assert rc == 0, err_q
    rc, out_p, err_p = _run([*common, "--out", str(tmp_path / "progress.json")])
    assert rc == 0, err_p
    lines = [s for s in err_p.splitlines() if "output error: iteration" in s]
    assert lines and "iteration   1/20" in lines[0] and "iteration  20/20" in lines[-1], err_p
    assert "iteration" not in err_q
    assert out_p.replace("progress.json", "quiet.json") == out_q
    quiet, progress = (json.loads((tmp_path / f"{k}.json").read_text()) for k in ("quiet", "progress"))
    for d in (quiet, progress):
        d.pop("provenance")
    _assert_same(progress, quiet)


# Two runs of the same command agree to rounding, not always to the bit: two --quiet runs of
# `scarajax identify --method output_error --quick`, each in its own process, differed by up to
# 3e-12 relative (a whiteness p-value; the estimate by 1e-15), hook or not. The bit-for-bit
# claim is the library test's above, one log fitted with and without the hook.
_RTOL_RUNS = 1e-9


def _assert_same(a, b, where="results"):
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=_RTOL_RUNS, abs=1e-300), where
    else:
        assert a == b, where
