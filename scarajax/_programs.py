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

import hashlib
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
    """Drop every compiled program [`compiled_call`][] keeps (the next call of each compiles)."""
    _programs.clear()


def program_counts() -> dict[str, int]:
    """How many programs [`compiled_call`][] compiled and how many calls reused one, so far in
    this process."""
    return dict(_stats)


__all__ = ["PROGRAMS_KEPT", "clear_programs", "compiled_call", "program_counts"]
