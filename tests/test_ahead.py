"""Programs compiled ahead in background threads: a later call of the same program compiles
nothing, what cannot be compiled ahead is skipped without a trace of it, and identify's
stages compiled ahead (least squares' noise responses and score adjoints, output error's noise
model, second phase and finish) are each compiled once, not once ahead and again at the call."""

import collections
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scarajax import _programs
from scarajax.identification import IdentificationWarning, identify
from scarajax.pipeline import excitation_experiment


class _Compiles:
    """XLA compilations by function name while open (from every thread)."""

    def __enter__(self):
        self.names = collections.Counter()
        self._on = True

        def listen(event, duration, fun_name=None, **_):
            if self._on and event == "/jax/core/compile/backend_compile_duration":
                self.names[fun_name] += 1

        jax.monitoring.register_event_duration_secs_listener(listen)
        return self

    def __exit__(self, *exc):
        self._on = False


def test_a_program_compiled_ahead_is_not_compiled_again():
    @jax.jit
    def f(x, y):
        return jnp.sin(x) @ y + 0.123456

    @eqx.filter_jit
    def g(x, n):
        return jnp.cumsum(x) * n

    x = jnp.arange(12.0).reshape(3, 4) / 7
    y = jnp.ones((4, 5))
    ahead = _programs.compile_ahead(
        lambda: _programs.lower_and_compile(f, jnp.zeros_like(x), jnp.zeros_like(y)),
        lambda: _programs.lower_and_compile(g, jnp.zeros(9), 3),
    )
    ahead.wait()
    z = jnp.arange(9.0)
    with _Compiles() as c:
        out_f, out_g = f(x, y), g(z, 3)
    assert not c.names, c.names
    np.testing.assert_allclose(out_f, np.sin(np.asarray(x)) @ np.ones((4, 5)) + 0.123456, rtol=1e-6)
    np.testing.assert_allclose(out_g, np.cumsum(np.arange(9.0)) * 3)


def test_placeholders_keep_shape_dtype_and_weak_type():
    tree = dict(
        a=jax.ShapeDtypeStruct((2, 3), jnp.float32),
        b=jax.ShapeDtypeStruct((), jnp.float32, weak_type=True),
        c="static",
    )
    p = _programs.placeholders(tree)
    assert p["c"] == "static"
    for k in ("a", "b"):
        t = jax.typeof(p[k])
        assert (t.shape, t.dtype, t.weak_type) == (tree[k].shape, tree[k].dtype, tree[k].weak_type)
        assert not np.any(np.asarray(p[k]))


def test_work_that_fails_or_cannot_run_ahead_is_dropped():
    ran = []
    _programs.compile_ahead(lambda: 1 / 0, lambda: ran.append("after")).wait()  # an error is dropped
    assert ran == ["after"]

    @jax.jit
    def traced(x):  # inside a trace: nothing is compiled ahead (the tracer is not a value)
        _programs.compile_ahead(lambda: ran.append("in a trace")).wait()
        return x + 1

    traced(jnp.ones(2))
    assert ran == ["after"]
    with jax.numpy_rank_promotion("raise"):  # a setting of this thread only: the work would trace otherwise
        _programs.compile_ahead(lambda: ran.append("other settings")).wait()
    assert ran == ["after"]
    _programs.compile_ahead(lambda: ran.append("again")).wait()
    assert ran == ["after", "again"]


AHEAD = ("jit(_noise_response)", "jit(_score_adjoints)", "jit(_noise_model)", "jit(_finish_input_noise)")


@pytest.mark.slow  # ~30 s, all of it compiling (least squares and output error on a log shape of its own)
def test_identify_compiles_each_stage_once():
    # a log length no other test uses, and no program kept from the tests before it in this
    # process (some of output error's programs depend only on the segments' shapes, which
    # another log can share: in a worker that had run such a test, the noise model compiled 0
    # times here): every program of this test is compiled here
    jax.clear_caches()
    _programs.clear_programs()
    _, _, ds = excitation_experiment(1.733, jax.random.key(5), jax.random.key(6))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        with _Compiles() as c:
            ls = identify(ds, "least_squares")
            oe = identify(ds, "output_error")
        with _Compiles() as again:  # the same log again: everything compiled already
            oe2 = identify(ds, "output_error")
    for name in AHEAD:
        assert c.names[name] == 1, (name, dict(c.names))
    assert c.names["jit(_run_chunk)"] == 2, dict(c.names)  # the two phases' iterations
    assert not again.names, dict(again.names)
    np.testing.assert_array_equal(oe2.a, oe.a)
    assert np.all(np.isfinite(ls.std)) and np.all(np.isfinite(oe.std))
