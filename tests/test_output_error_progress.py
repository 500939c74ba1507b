"""Progress of output error (`OutputErrorOptions.progress`, `reporting_progress`, the lines of
`scarajax identify --method output_error` on stderr): reported every iteration, in order; the
fit's results are the same with and without it, and the same (to rounding) as the pure fit's
one program; no program of a reporting fit escapes the persistent compilation cache."""

import contextlib
import io
import json
import os
import subprocess
import sys

import equinox as eqx
import jax
import numpy as np
import pytest

import scarajax as sj
from scarajax.cli import PROGRESS_SECONDS, main
from scarajax.output_error import output_error_fit, output_error_fit_jit, reporting_progress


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


# The fit driven from Python (its stages and chunks compiled apart) and the pure fit (one
# program) run the same arithmetic; XLA may fuse the two programs differently, so they are
# compared to rounding (on CPU they agreed to the bit on the logs tried).
_RTOL_PROGRAMS = 1e-10


@pytest.mark.slow  # four output-error fits compile (driven and pure, two settings)
@pytest.mark.parametrize(
    "settings",
    [dict(residual_model="input_noise"), dict(residual_model="white", optimizer="adam")],
    ids=["levenberg_marquardt_input_noise", "adam_white"],
)
def test_driven_fit_is_the_pure_fit(settings):
    """A random arm's noisy log: the fit `identify` runs (stages and chunks driven from Python,
    a hook watching) gives the pure, one-program fit's numbers, for the structured
    Levenberg-Marquardt and for an optax optimizer; the hook sees every iteration."""
    import optax

    keys = jax.random.split(jax.random.key(11), 3)
    _, _, ds = sj.excitation_experiment(1.0, keys[0], keys[1], arm=sj.random_arm(keys[2]))
    a0 = sj.identify(ds, "least_squares", on_unidentifiable="warn").a
    if settings.get("optimizer") == "adam":
        settings = dict(settings, optimizer=optax.adam(1e-3))
    options = sj.OutputErrorOptions(steps=5, torque_hold="zoh", segment=100, **settings)
    calls = []
    with reporting_progress(lambda *args: calls.append(args)):
        driven = output_error_fit_jit(ds, a0, dt=float(ds.dt), options=options)
    pure = eqx.filter_jit(output_error_fit)(ds, a0, dt=float(ds.dt), options=options)
    assert [c[:2] for c in calls] == [(k, 5) for k in range(1, 6)]
    for name, v in pure.items():
        np.testing.assert_allclose(driven[name], v, rtol=_RTOL_PROGRAMS, atol=1e-300, err_msg=name)


_CACHE_RUN = """
import json, sys
import jax
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
from scarajax.cli import main
rc = main(sys.argv[1:])
hits = events.count("/jax/compilation_cache/cache_hits")
compiled = events.count("/jax/compilation_cache/compile_requests_use_cache") - hits
print(json.dumps(dict(rc=rc, hits=hits, compiled=compiled)), file=sys.stderr)
"""


@pytest.mark.slow  # scarajax identify --method output_error twice, each in a fresh process
def test_a_second_run_loads_the_fit_from_the_cache(tmp_path):
    """`SCARAJAX_CACHE=DIR scarajax identify --data LOG --method output_error` (progress on)
    twice, each in a fresh process: the second compiles nothing, every program (the fit's
    stages and chunks among them) loads from the cache, and the progress lines still come."""
    keys = jax.random.split(jax.random.key(2), 3)
    _, _, ds = sj.excitation_experiment(0.6, keys[0], keys[1], arm=sj.random_arm(keys[2]))
    ds.to_csv(tmp_path / "log.csv")
    script = tmp_path / "run.py"
    script.write_text(_CACHE_RUN)
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}  # not the test suite's cache
    env["SCARAJAX_CACHE"] = str(tmp_path / "cache")
    argv = [sys.executable, str(script), "identify", "--data", str(tmp_path / "log.csv"), "--method", "output_error"]
    runs = []
    for _ in range(2):
        done = subprocess.run([*argv, "--steps", "4"], capture_output=True, text=True, env=env, timeout=900)
        assert done.returncode == 0, done.stderr
        assert "output error: iteration   4/4" in done.stderr, done.stderr
        runs.append(json.loads(done.stderr.strip().splitlines()[-1]))
    assert runs[0]["compiled"] > 0, runs
    assert runs[1]["compiled"] == 0 and runs[1]["hits"] >= runs[0]["compiled"], runs
