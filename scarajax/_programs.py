"""Eager calls of a traced function, compiled once per program.

[`compiled_call`][] runs `fn(*args)` as one XLA program: traced and lowered anew on every
call, so the program is always what `fn` does now (a controller whose behaviour changed while
its static part compares equal, a function reading a setting that changed: each gives its own
program), and compiled only when no earlier call lowered the same program text for the same
argument types, shapes and placements. A cache keyed by the function and its static arguments,
as `jax.jit`'s, would skip the trace and hand back an earlier program for such a change; a
fresh `jax.jit` per call (what an eager `simulate` did before) compiles every time, about 2 s
for a 100-step computed-torque run on the 2-core CPU this was measured on, while its trace and
lowering took about 0.4 s.

Why by hand: JAX's own persistent compilation cache keys compiled programs by their text too,
but only on disk (turned on by `scarajax.cache` where a user wants it); no library keeps
them in memory by program text.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax

PROGRAMS_KEPT = 32
"""How many compiled programs [`compiled_call`][] keeps (least recently used dropped first)."""

_programs: OrderedDict[tuple, Any] = OrderedDict()
_stats = {"compiled": 0, "reused": 0}


def _signature(x) -> tuple:
    aval = jax.typeof(x)
    return aval.shape, str(aval.dtype), bool(getattr(aval, "weak_type", False)), getattr(x, "sharding", None)


def _top_level(leaves) -> bool:
    """No trace is open (not inside `jit`, `vmap`, `grad`, ...) and no argument is a tracer."""
    try:  # JAX's own test; a closed-over tracer is not among the arguments
        from jax._src import core

        clean = core.trace_state_clean()
    except (ImportError, AttributeError):  # pragma: no cover - another JAX: the arguments only
        clean = True
    return clean and not any(isinstance(x, jax.core.Tracer) for x in leaves)


def _reusable(lowered, text: str) -> bool:
    """Whether the program is all in its text. A host callback (`jax.pure_callback`,
    `io_callback`, `jax.debug.print`) appears there only as an index, the Python function
    being held by the compiled program, and hoisted constants (JAX's
    `jax_use_simplified_jaxpr_constants`) are bound to it: such a program is compiled for its
    own call only."""
    if "python_cpu_callback" in text or "python_gpu_callback" in text:
        return False
    if jax.config.jax_use_simplified_jaxpr_constants:
        return False
    args = getattr(getattr(lowered, "_lowering", None), "compile_args", None)
    if not isinstance(args, dict):  # pragma: no cover - another JAX: what the text says
        return True
    return not args.get("host_callbacks") and not getattr(lowered._lowering, "const_args", None)


def compiled_call(fn: Callable, *args: Any) -> Any:
    """`fn(*args)`, its array arguments and outputs passed through one compiled program (the
    module docstring); inside a trace (`jit`, `vmap`, `grad`) or with `jax.disable_jit`, simply
    `fn(*args)`. The non-array part of the output is the one this call's trace returned."""
    leaves = jax.tree.leaves(args)
    if jax.config.jax_disable_jit or not _top_level(leaves):
        return fn(*args)
    dynamic, static = eqx.partition(args, eqx.is_array)
    out_static = []

    def staged(dynamic):
        out = fn(*eqx.combine(dynamic, static))
        out_dynamic, rest = eqx.partition(out, eqx.is_array)
        out_static.append(rest)
        return out_dynamic

    lowered = jax.jit(staged).trace(dynamic).lower()
    text = lowered.as_text()
    if not _reusable(lowered, text):
        return eqx.combine(lowered.compile()(dynamic), out_static[-1])
    key = (
        hashlib.sha256(text.encode()).hexdigest(),
        jax.tree.structure(dynamic),
        tuple(_signature(x) for x in jax.tree.leaves(dynamic)),
        str(jax.config.jax_default_device),  # where inputs that are not yet on a device go
    )
    program = _programs.get(key)
    if program is None:
        program = lowered.compile()
        _programs[key] = program
        _stats["compiled"] += 1
        while len(_programs) > PROGRAMS_KEPT:
            _programs.popitem(last=False)
    else:
        _programs.move_to_end(key)
        _stats["reused"] += 1
    return eqx.combine(program(dynamic), out_static[-1])


def clear_programs() -> None:
    """Drop every compiled program [`compiled_call`][] keeps (the next call of each compiles),
    and forget which programs were compiled ahead (after `jax.clear_caches()` they are
    compiled ahead again)."""
    _programs.clear()
    _compiled_ahead.clear()


def program_counts() -> dict[str, int]:
    """How many programs [`compiled_call`][] compiled and how many calls reused one, so far in
    this process."""
    return dict(_stats)


# --- compiling ahead ------------------------------------------------------------------------------
#
# XLA compiles one program on about 1.4 of this machine's 2 cores (measured: 32.6 s of CPU time
# in 22.7 s for output error's four programs one after the other, 18.4 s for the same four in two
# threads). A fit whose later stages' argument shapes are known at its start (output error:
# the noise model, the second phase's iteration, the finish) compiles them in background threads
# while its first stage compiles and runs on the caller's. By hand: JAX compiles a program where
# it is first called, and offers no queue of programs to compile ahead.

_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def _executor() -> concurrent.futures.ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            from .cpu import cores

            _pool = concurrent.futures.ThreadPoolExecutor(max_workers=cores(), thread_name_prefix="scarajax-compile")
        return _pool


def _trace_context():
    try:  # the settings a trace depends on that can differ between threads (`jax.enable_x64` as a context...)
        from jax._src import config

        return config.trace_context()
    except (ImportError, AttributeError):  # pragma: no cover - another JAX: compile nothing ahead
        return None


class Ahead:
    """Programs being compiled in a background thread ([`compile_ahead`][]). `wait()` returns
    when they are compiled (or their compilation failed, or was skipped: the caller's own call
    then compiles, as it would have without them); `cancel()` drops what has not started."""

    def __init__(self, futures: list[concurrent.futures.Future]):
        self._futures = futures

    def wait(self) -> None:
        for f in self._futures:
            if not f.cancelled():
                concurrent.futures.wait([f])

    def cancel(self) -> None:
        for f in self._futures:
            f.cancel()


NO_AHEAD = Ahead([])


def compile_ahead(*work: Callable[[], Any]) -> Ahead:
    """Run each `work()` (lowering and compiling programs, [`lower_and_compile`][]) in a
    background thread, unless a trace is open or `jax.disable_jit` is on (then nothing is
    compiled ahead). Their programs enter the same caches as a call's: a later call of the
    same jitted function with arguments of the same structure, shapes, dtypes and weak types
    uses them. A caller waits for them ([`Ahead.wait`][]) before its own call: a call while its
    program is still compiling would compile it a second time. A `work` runs only under the
    JAX settings of the thread that asked for it, and its errors are dropped (the call then
    compiles, and raises, as it would have)."""
    if jax.config.jax_disable_jit or not _top_level([]):
        return NO_AHEAD
    context = _trace_context()
    if context is None:
        return NO_AHEAD

    def run(w):
        if _trace_context() != context:
            return
        try:
            w()
        except Exception:  # noqa: BLE001 - the caller's own call compiles and reports
            pass

    pool = _executor()
    return Ahead([pool.submit(run, w) for w in work])


_compiled_ahead: set = set()
_AHEAD_KEPT = 1024  # keys remembered (then forgotten at once: at worst a program is traced again)


def _ahead_key(fn: Callable, args: tuple):
    dynamic, static = eqx.partition(args, eqx.is_array)
    leaves, treedef = jax.tree.flatten(dynamic)
    key = (fn, treedef, tuple(_signature(x) for x in leaves), tuple(jax.tree.leaves(static)), _trace_context())
    try:
        hash(key)
    except TypeError:  # an unhashable static leaf: not remembered
        return None
    return key


def lower_and_compile(fn: Callable, *args: Any) -> None:
    """Compile the jitted `fn` (`jax.jit` or `eqx.filter_jit`) for `args` (concrete arrays, or
    placeholders of their shape from [`placeholders`][]) without running it; not again for
    arguments of a structure it compiled before in this process (a fit called again on a log
    of the same shape traces nothing ahead)."""
    key = _ahead_key(fn, args)
    if key is not None and key in _compiled_ahead:
        return
    fn.lower(*args).compile()
    if key is not None:
        if len(_compiled_ahead) >= _AHEAD_KEPT:
            _compiled_ahead.clear()
        _compiled_ahead.add(key)


def placeholders(tree: Any) -> Any:
    """Zeros in place of each `jax.ShapeDtypeStruct` of `tree` (from `eqx.filter_eval_shape`),
    of its shape, dtype and weak type (the compiled program a call finds depends on all three)."""

    def zeros(s):
        if not isinstance(s, jax.ShapeDtypeStruct):
            return s
        x = jax.numpy.zeros(s.shape, s.dtype)
        return jax.lax.convert_element_type(x, s.dtype) if not s.weak_type else _weak(x)

    return jax.tree.map(zeros, tree)


def _weak(x):
    from jax._src import lax as _lax

    return _lax.lax._convert_element_type(x, x.dtype, weak_type=True)


__all__ = [
    "NO_AHEAD",
    "PROGRAMS_KEPT",
    "Ahead",
    "clear_programs",
    "compile_ahead",
    "compiled_call",
    "lower_and_compile",
    "placeholders",
    "program_counts",
]
