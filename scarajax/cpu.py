r"""Running on every core of a CPU: one JAX device per core, and XLA's wider vectors.

Why: by default JAX gives the CPU one device, and XLA splits each loop of a program over the
cores with a synchronization at every loop, so a batched rollout (tens of small loops per RK4
step, a thousand steps) keeps a second core only partly busy. With one device per core a batch
sharded over the devices runs as independent programs, one per core. And XLA's CPU backend
emits 256-bit vectors by default where the CPU has 512-bit ones (`xla_cpu_prefer_vector_width`).
And LLVM, which compiles XLA's loops, leaves a loop unvectorized when proving that its buffers
do not overlap would take more than 128 run-time checks, which a loop over more than about 40
arrays does: this sets the bound higher (`-vectorize-memory-check-threshold`, passed through
`xla_backend_extra_options`), so that the loops computing the cotangents of a vector field's
inputs together in reverse mode are vectorized (see [`vectorizes_wide_loops`][]).
Measured here (2 cores with AVX-512, `python experiments/bench_limits.py`, B = 8192 x 1000
RK4 steps, float64): the passive `simulate_batch` ran at 23 M sample-steps/s with JAX's
defaults and at 50-51 with both, 1.4x of it from the vectors and the rest from the devices.

Both are process-wide settings that JAX reads once, when it first runs a computation, so this
is a call to make first (the library never changes them on its own): the command line makes it
by default (`SCARAJAX_CPU=off` turns it off); library users call [`configure_cpu`][] right
after importing. [`simulate_batch`][] then shards its batch over the devices (see
[`batch_devices`][]), as [`monte_carlo`][] does with any devices; everything else runs on the
first device as before. Sharding changes no result
beyond rounding: the rollouts are elementwise over the batch, and a shard's compiled loops
can differ from the whole batch's only in their last bits (measured: equal, or within 4e-15
of the unsharded run, as eager and jitted runs of the same batch already differ).
"""

from __future__ import annotations

import os
import re

ENV = "SCARAJAX_CPU"
"""The environment variable: `off` (also `0`, `no`, `false`) leaves JAX's defaults."""

_OFF = ("off", "0", "no", "false")
_WIDTH_FLAG = "--xla_cpu_prefer_vector_width"
_COUNT_FLAG = "--xla_force_host_platform_device_count"
_PRESET_FLAG = "--xla_cpu_opt_preset"
_FAST_COMPILE = f"{_PRESET_FLAG}=CPU_OPT_PRESET_FAST_COMPILE"
_EXTRA_FLAG = "--xla_backend_extra_options"
_CHECKS_OPTION = "-vectorize-memory-check-threshold"
WIDE_LOOP_CHECKS = 100_000
"""The bound on LLVM's run-time overlap checks per loop that [`configure_cpu`][] sets (LLVM's default: 128)."""


def cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity on this platform
        return max(1, os.cpu_count() or 1)


def configure_cpu(
    devices: int | None = None, *, vector_width: int | None = 512, fast_compile: bool = False, wide_loops: bool = True
) -> int:
    """Give JAX's CPU backend `devices` devices (default: one per core, [`cores`][]) and ask
    XLA for `vector_width`-bit vectors (`None` leaves XLA's choice; a CPU without such vectors
    keeps its own width). Returns the number of CPU devices JAX will have.

    `wide_loops`: let LLVM vectorize loops over many arrays (up to [`WIDE_LOOP_CHECKS`][] run-time
    overlap checks, `-vectorize-memory-check-threshold` in `--xla_backend_extra_options`; see the
    module). Measured here (2 cores, `python experiments/bench_limits.py`'s gradient case and the
    same with other laws, B = 1024 x 1000 steps): reverse mode through a batched run 1.4x faster
    for computed torque and the Slotine-Li adaptive law with it (with the simulator's one-loop
    cotangents), forward runs unchanged.

    `fast_compile`: XLA's fast-compile preset (`--xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_COMPILE`),
    which skips optimization passes that spend compile time to buy run time. The command line
    turns it on: its runs are mostly compilation. Measured here (2 cores), back to back:
    `scarajax --no-cache demo --quick` took 55.2 and 57.6 s with it against 61.9 and 60.7 s
    without, while 8192 arms x 1000 RK4 steps ran as fast with it as without (passive
    0.110-0.112 s against 0.115-0.116 s, computed torque 0.199-0.211 s against 0.226-0.236 s).
    Results may differ in their last bits.

    Call it before any JAX computation (right after the imports): JAX reads these settings once,
    when it first starts a backend; afterwards this raises `RuntimeError` and changes nothing.
    Settings already in `XLA_FLAGS` (`--xla_force_host_platform_device_count`,
    `--xla_cpu_prefer_vector_width`, `--xla_cpu_opt_preset`, LLVM's
    `-vectorize-memory-check-threshold`) are kept (a caller's other
    `--xla_backend_extra_options` too: the bound comes in a flag of its own), as is everything when
    `SCARAJAX_CPU=off` (then the return value is JAX's current device count setting)."""
    import jax

    if devices is not None and (isinstance(devices, bool) or not isinstance(devices, int) or devices < 1):
        raise ValueError(f"configure_cpu: devices must be a positive integer or None; got {devices!r}")
    if vector_width is not None and (isinstance(vector_width, bool) or vector_width not in (128, 256, 512)):
        raise ValueError(f"configure_cpu: vector_width must be 128, 256, 512 or None; got {vector_width!r}")
    if not isinstance(fast_compile, bool):
        raise ValueError(f"configure_cpu: fast_compile must be True or False; got {fast_compile!r}")
    if not isinstance(wide_loops, bool):
        raise ValueError(f"configure_cpu: wide_loops must be True or False; got {wide_loops!r}")
    flags = os.environ.get("XLA_FLAGS", "")
    forced = re.search(_COUNT_FLAG + r"=(\d+)", flags)
    if os.environ.get(ENV, "").strip().lower() in _OFF:
        return int(forced.group(1)) if forced else max(int(jax.config.jax_num_cpu_devices), 1)
    if _backend_started(jax):
        raise RuntimeError(
            "configure_cpu: JAX has already run a computation; call configure_cpu before the first one "
            "(right after importing jax and scarajax)"
        )
    global _configured
    if forced:
        n = int(forced.group(1))
    else:
        n = cores() if devices is None else devices
        jax.config.update("jax_num_cpu_devices", n)
    if vector_width is not None and _WIDTH_FLAG not in flags:
        flags = f"{flags} {_WIDTH_FLAG}={vector_width}".strip()
    if fast_compile and _PRESET_FLAG not in flags:
        flags = f"{flags} {_FAST_COMPILE}".strip()
    if wide_loops and _CHECKS_OPTION not in flags:
        # a flag of its own: XLA adds every `--xla_backend_extra_options` to the same set
        # (checked: two flags of unknown options both reported), so a caller's stay as they are
        flags = f"{flags} {_EXTRA_FLAG}={_CHECKS_OPTION}={WIDE_LOOP_CHECKS}".strip()
    if flags != os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = flags
    _configured = n
    return n


_configured = 0  # the CPU device count configure_cpu set in this process (0: not called)


def vectorizes_wide_loops() -> bool:
    """Whether this process's `XLA_FLAGS` let LLVM vectorize loops over many arrays (a bound of at
    least [`WIDE_LOOP_CHECKS`][] on its run-time overlap checks, as [`configure_cpu`][] sets). The
    simulator computes the cotangents of a vector field with a controller state in few loops
    only then: without it those loops run unvectorized, slower than XLA's own many loops
    (measured: the Slotine-Li adaptive law's gradient 1.7x slower). JAX reads the flags when it
    starts its backend, so this reads the variable as the process set it before."""
    m = re.search(_CHECKS_OPTION + r"=(\d+)", os.environ.get("XLA_FLAGS", ""))
    return bool(m) and int(m.group(1)) >= WIDE_LOOP_CHECKS


def has_512_bit_vectors(cpuinfo: str | None = None) -> bool:
    """Whether this CPU has 512-bit vectors (x86's AVX-512F flag in `/proc/cpuinfo`; `False`
    where that cannot be read, e.g. on another operating system). `cpuinfo`: that file's text,
    to judge another machine's. The simulator sizes the loops of a controller state's
    derivatives by it (`scarajax.simulation`)."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
                cpuinfo = f.read()
        except OSError:
            return False
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            return "avx512f" in line.split(":", 1)[-1].split()
    return False


def batch_devices() -> list | None:
    """The devices [`simulate_batch`][] shards a batch over by default: all CPU devices when
    [`configure_cpu`][] gave JAX several and the CPU is JAX's default backend; else `None` (no
    sharding unless asked for). Opt-in, because a sharding inside a jitted function must use
    one mesh for the whole program: a caller who shards their own arrays over another mesh
    passes `devices` to `simulate_batch` (or calls neither)."""
    import jax

    if _configured < 2 or jax.default_backend() != "cpu":
        return None
    return jax.devices()


def _backend_started(jax) -> bool:
    """Whether JAX has started its backends: it then refuses to change the device count (JAX
    has no public test for this, so the refusal is the probe; the setting is restored)."""
    old = jax.config.jax_num_cpu_devices
    try:
        jax.config.update("jax_num_cpu_devices", 8 if old != 8 else 9)
    except RuntimeError:
        return True
    jax.config.update("jax_num_cpu_devices", old)
    return False
