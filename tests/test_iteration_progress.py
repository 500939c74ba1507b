"""Iterations driven from Python in compiled chunks (`scarajax.output_error.iterate`,
`minimize(..., chunk=)`): the same iterations as one `lax.scan`, progress reported between
chunks without a host callback in any compiled program (so the persistent compilation cache
keeps them), and `scarajax identify --method gradient` printing its progress on stderr."""

import contextlib
import io
import json
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import scarajax as sj
from scarajax.cli import main
from scarajax.files import read_log
from scarajax.output_error import current_progress, iterate, minimize, output_error_fit, reporting_progress

# A chunked run and one `lax.scan` are the same iterations compiled as different programs:
# they agree to rounding (the bit-for-bit claim is hook against no hook, both chunked).
_RTOL_SCAN = 1e-12


def _least_squares_problem(seed: int, m: int = 40, n: int = 5):
    """A random, noisy linear least-squares problem `loss(x) = mean((A x - y)^2)` (a closure
    over its arrays) and its solution."""
    rng = np.random.default_rng(seed)
    A = jnp.asarray(rng.normal(size=(m, n)) * rng.uniform(0.2, 3.0, n))
    y = A @ jnp.asarray(rng.normal(size=n)) + 0.1 * jnp.asarray(rng.normal(size=m))
    return (lambda x: jnp.mean((A @ x - y) ** 2)), np.linalg.lstsq(np.asarray(A), np.asarray(y), rcond=None)[0]


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)])
@pytest.mark.parametrize("optimizer", ["lbfgs", "adam"])
def test_chunked_minimize_is_the_scan_and_the_hook_changes_nothing(seed, optimizer):
    """Random problems, a line-search optimizer (L-BFGS) and a plain one (Adam): the hook sees
    every iteration once, in order, with the loss before it (the loss history's own value)
    and a finite step norm; hook or not, the chunked results are bit-identical; they are the
    one-scan results to rounding; L-BFGS reaches numpy's least-squares solution."""
    loss, x_ref = _least_squares_problem(seed)
    opt = optax.lbfgs() if optimizer == "lbfgs" else optax.adam(0.05)
    steps = 30 if optimizer == "lbfgs" else 60
    x0 = jnp.zeros(x_ref.shape)
    seen = []
    x_h, loss_h = minimize(loss, x0, opt, steps, chunk=7, progress=lambda *a: seen.append(a))
    x_p, loss_p = minimize(loss, x0, opt, steps, chunk=7)
    x_s, loss_s = jax.jit(lambda x0: minimize(loss, x0, opt, steps))(x0)
    assert [k for k, _, _ in seen] == list(range(1, steps + 1))
    np.testing.assert_array_equal(np.array([v for _, v, _ in seen]), np.asarray(loss_h))
    assert all(np.isfinite(s) and s >= 0 for _, _, s in seen), seen
    np.testing.assert_array_equal(x_h, x_p)
    np.testing.assert_array_equal(loss_h, loss_p)
    np.testing.assert_allclose(x_h, x_s, rtol=_RTOL_SCAN, atol=1e-14)
    np.testing.assert_allclose(loss_h, loss_s, rtol=_RTOL_SCAN, atol=1e-14)
    if optimizer == "lbfgs":
        np.testing.assert_allclose(x_h, x_ref, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("steps, chunk, programs", [(12, 5, 1), (311, 25, 2)])
def test_chunks_share_their_programs_and_cover_every_iteration(caplog, steps, chunk, programs):
    """`steps` not a multiple of `chunk`: chunks of the largest divisor below it (4 of 12 for
    5), all one compiled program (traced once); where that divisor is below half the chunk (311,
    a prime, at 25), chunks of 25 and one of 11: two programs, 13 dispatches, not 311. Every
    iteration runs exactly once, in order; the results are those of one `lax.scan`. The carry
    may hold Python numbers."""
    rate = jnp.asarray(0.5)

    def body(c):  # a closure over an array
        x, k = c
        return (rate * x + 1.0, k + 1), (x, jnp.abs(x - 2.0), k)

    seen = []
    with jax.log_compiles(True), caplog.at_level("DEBUG"):
        (x, k), (costs, moves, ks) = iterate(body, (0.0, 0), steps, chunk=chunk, progress=lambda *a: seen.append(a))
    traced = [r for r in caplog.records if "Finished tracing" in r.getMessage() and "_run_chunk" in r.getMessage()]
    assert len(traced) == programs, [r.getMessage() for r in traced]
    assert int(k) == steps and np.asarray(ks).tolist() == list(range(steps))
    assert [a[0] for a in seen] == list(range(1, steps + 1))
    np.testing.assert_array_equal([a[1] for a in seen], costs)
    (x_s, _), (costs_s, moves_s, _) = jax.lax.scan(lambda c, _: body(c), (0.0, 0), length=steps)
    np.testing.assert_array_equal(costs, costs_s)
    np.testing.assert_array_equal(moves, moves_s)
    assert float(x) == float(x_s)


def test_bad_settings_name_the_argument():
    body = lambda c: (c, (c, c, None))  # noqa: E731
    with pytest.raises(ValueError, match=r"iterate: chunk must be an integer >= 1 or None; got chunk=0"):
        iterate(body, jnp.asarray(1.0), 3, chunk=0)
    with pytest.raises(ValueError, match=r"iterate: steps must be an integer >= 1; got steps=0"):
        iterate(body, jnp.asarray(1.0), 0, chunk=2)
    with pytest.raises(ValueError, match=r"iterate: progress is called between chunks: give chunk"):
        iterate(body, jnp.asarray(1.0), 3, progress=print)
    with pytest.raises(ValueError, match=r"iterate: progress must be a function or None; got progress=3"):
        iterate(body, jnp.asarray(1.0), 3, chunk=2, progress=3)
    options = sj.OutputErrorOptions(steps=2, torque_hold="zoh", progress=print)
    with pytest.raises(ValueError, match=r"output_error_fit: a pure fit reports no progress"):
        output_error_fit(None, jnp.ones(7), dt=1e-3, options=options)


_CACHE_SCRIPT = """
import json, sys
import jax, jax.numpy as jnp, numpy as np, optax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
from scarajax.output_error import minimize

events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
rng = np.random.default_rng(0)
A, y = jnp.asarray(rng.normal(size=(30, 4))), jnp.asarray(rng.normal(size=30))
seen = []

def fit():
    loss = lambda x: jnp.mean((A @ x - y) ** 2)
    return minimize(loss, jnp.zeros(4), optax.lbfgs(), 12, chunk=4, progress=lambda *a: seen.append(a))[0]

x1 = fit()
jax.clear_caches()
events.clear()
x2 = fit()
hits = events.count("/jax/compilation_cache/cache_hits")
compiled = events.count("/jax/compilation_cache/compile_requests_use_cache") - hits  # not loaded: compiled
print(json.dumps(dict(hits=hits, compiled=compiled, calls=len(seen), same=bool(np.array_equal(x1, x2)))))
"""


def test_progress_keeps_the_persistent_cache(tmp_path):
    """A fit that reports progress, run again after the in-memory caches are cleared: every
    program of the second run comes from the persistent cache (a program holding a host
    callback would never be stored there and would compile again)."""
    script = tmp_path / "fit.py"
    script.write_text(textwrap.dedent(_CACHE_SCRIPT))
    done = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "cache")], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got["calls"] == 24 and got["same"], got
    assert got["compiled"] == 0 and got["hits"] >= 1, got


def _write_short_log(path, seed: int):
    """A 0.4 s, 1 kHz log of a random arm on a random Fourier motion: the torque from the
    closed-form inverse dynamics (no simulation to compile), angles and torque with noise."""
    rng = np.random.default_rng(seed)
    p = sj.random_arm(jax.random.key(seed))
    t = np.arange(400) * 1e-3
    w = 2 * np.pi * rng.uniform(0.8, 3.0, (3, 1, 1))
    c, s = rng.normal(size=(2, 3, 1, 2))
    q = np.sum(c * np.sin(w * t[:, None]) + s * np.cos(w * t[:, None]), axis=0)
    qd = np.sum(w * (c * np.cos(w * t[:, None]) - s * np.sin(w * t[:, None])), axis=0)
    qdd = -np.sum(w**2 * (c * np.sin(w * t[:, None]) + s * np.cos(w * t[:, None])), axis=0)
    tau = np.asarray(jax.vmap(sj.inverse_dynamics, in_axes=(None, 0, 0, 0))(p, q, qd, qdd))
    q = q + 1e-5 * rng.normal(size=q.shape)
    tau = tau + 1e-3 * np.max(np.abs(tau)) * rng.normal(size=tau.shape)
    sj.Dataset(t=t, q=q, tau=tau).to_csv(path)


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


class _StopHere(ValueError):
    pass


def _fake_identify(calls):
    """An `identify` that reports three iterations to the hook of its `reporting_progress`
    block (as the iterative fits do) and then stops the command (exit 2)."""

    def identify(ds, method, **kw):
        hook = current_progress()
        calls.append((method, hook))
        if method != "least_squares" and hook is not None:
            for k in (1, 2, 3):
                hook(k, 3, 10.0 / k, 0.1 / k)
        raise _StopHere("stopped after the fit's iterations")

    return identify


@pytest.mark.parametrize("method", ["gradient", "output_error"])
def test_identify_sets_the_hook_and_quiet_removes_it(tmp_path, monkeypatch, method):
    """`scarajax identify --method gradient|output_error`: the fit's iterations reach stderr
    as `_IterationLines` (first and last at least); `--quiet` leaves no hook at all."""
    import scarajax.identification

    log = tmp_path / "log.csv"
    _write_short_log(log, 7)
    calls = []
    monkeypatch.setattr(scarajax.identification, "identify", _fake_identify(calls))
    rc, _, err = _run(["identify", "--data", str(log), "--method", method])
    assert rc == 2 and "stopped after the fit's iterations" in err, err
    what = method.replace("_", " ")
    lines = [s for s in err.splitlines() if f"{what}: iteration" in s]
    assert lines[0] == f"  {what}: iteration   1/3  cost 1.000000e+01  step 1.000e-01", err
    assert lines[-1].startswith(f"  {what}: iteration   3/3"), err
    rc, _, err = _run(["identify", "--data", str(log), "--method", method, "--quiet"])
    assert rc == 2 and ": iteration" not in err, err
    assert [c[0] for c in calls] == [method, method] and calls[1][1] is None


@pytest.mark.parametrize("quiet", [False, True])
def test_demo_output_error_stage_prints_its_iterations(monkeypatch, capsys, quiet):
    """The demo's identification stage: output error's iterations on stderr in the stage's
    indentation, none under `quiet` (where it sets no hook); least squares reports none."""
    import types

    from scarajax import pipeline

    calls = []

    def identify(ds, method, **kw):
        hook = current_progress()
        calls.append((method, hook is not None))
        if hook is not None:
            for k in (1, 2):
                hook(k, 2, 5.0 / k, 0.5 / k)
        a = np.asarray(sj.base_parameters(sj.default_arm()))
        return types.SimpleNamespace(
            a=a,
            std=0.01 * a,
            consistent=True,
            condition_number=3.0,
            trusted=True,
            warnings=(),
            identifiable=np.ones(7, bool),
        )

    monkeypatch.setattr(pipeline, "identify", identify)
    ident, _ = pipeline._identification_stage(
        None, sj.base_parameters(sj.default_arm()), {"oe_steps": 2}, pipeline.StageClock(), quiet
    )
    err = capsys.readouterr().err
    assert calls == [("least_squares", False), ("output_error", not quiet)]
    lines = [s for s in err.splitlines() if "iteration" in s]
    if quiet:
        assert err == "" and lines == []
    else:
        assert lines == [
            "      output error: iteration   1/2  cost 5.000000e+00  step 5.000e-01",
            "      output error: iteration   2/2  cost 2.500000e+00  step 2.500e-01",
        ], err
    assert ident["model_used"] == "output_error"


@pytest.mark.slow  # identify compiles twice on a new log (about 30 s on 2 cores, cold)
def test_identify_gradient_prints_progress_and_quiet_silences_it(tmp_path):
    log = tmp_path / "log.csv"
    _write_short_log(log, 3)
    common = ["identify", "--data", str(log), "--method", "gradient", "--steps", "40"]
    rc, out_p, err_p = _run([*common, "--out", str(tmp_path / "progress.json")])
    assert rc == 0, err_p
    lines = [s for s in err_p.splitlines() if "gradient: iteration" in s]
    assert lines and "iteration   1/40" in lines[0] and "iteration  40/40" in lines[-1], err_p
    first, last = (float(s.split("cost")[1].split()[0]) for s in (lines[0], lines[-1]))
    assert np.isfinite(first) and 0 <= last < first, lines
    rc, out_q, err_q = _run([*common, "--quiet", "--out", str(tmp_path / "quiet.json")])
    assert rc == 0, err_q
    assert "iteration" not in err_q and "compiling" not in err_q, err_q
    assert out_p.replace("progress.json", "quiet.json") == out_q
    quiet, progress = (json.loads((tmp_path / f"{k}.json").read_text()) for k in ("quiet", "progress"))
    assert quiet["a"] == progress["a"] and quiet["std"] == progress["std"]


@pytest.mark.slow  # identify compiles on a new log (about 25 s on 2 cores, cold)
def test_identify_gradient_hook_sees_every_iteration_and_changes_nothing(tmp_path):
    """The library's side of the lines above: the hook of `reporting_progress` gets every
    iteration of the gradient method with the loss history's values, and the estimate is
    bit-identical to the one without it."""
    log = tmp_path / "log.csv"
    _write_short_log(log, 5)
    ds = read_log(log)
    plain = sj.identify(ds, "gradient", steps=30, on_unidentifiable="warn")
    calls = []
    with reporting_progress(lambda *a: calls.append(a)):
        hooked = sj.identify(ds, "gradient", steps=30, on_unidentifiable="warn")
    assert [c[:2] for c in calls] == [(k, 30) for k in range(1, 31)]
    np.testing.assert_array_equal(np.array([c[2] for c in calls]), hooked.info["loss"])
    for name in ("a", "std", "cov"):
        np.testing.assert_array_equal(getattr(hooked, name), getattr(plain, name), err_msg=name)
