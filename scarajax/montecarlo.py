r"""Monte Carlo robustness: run a controller on many perturbed plants and summarize how it fares.

A draw perturbs the nominal arm's physical parameters by relative amounts, adds a payload at
the tip, and gives the sampled-data sensor its own noise. [`monte_carlo`][] simulates the
drawn plants in closed loop as one jit-compiled, vmapped batch per chunk, reduces every run
inside the chunk to a few numbers (RMS, maximum and final tracking error, peak torque, a
divergence flag and time), and keeps only those and their summary, so `n = 10^6` runs in
bounded memory.

The draws are those of [`scarajax.uncertainty`][], the metrics those of [`scarajax.metrics`][].

**Devices.** The batch axis of every chunk is sharded over a `jax.sharding.Mesh` (by default
over `jax.devices()`) with `NamedSharding(mesh, PartitionSpec(<all mesh axes>))`, the chunk
padded to a multiple of the device count. The same call therefore runs on one CPU, on several
GPUs, and on several hosts: call `jax.distributed.initialize()` on every host first and then
the same `monte_carlo(...)` on every host (SPMD). Every chunk's inputs are built with
`jax.make_array_from_callback`, which asks each process only for the shards its own devices
hold (the draw indices are a function of the chunk, so every process can produce them), and
the per-sample results are replicated at the end of the chunk, so every host ends with all of
them. One jitted function is compiled per chunk shape and reused for every chunk. (On CPU
hosts, JAX needs `jax.config.update("jax_cpu_collectives_implementation", "gloo")` before
`jax.distributed.initialize()` for the cross-process collectives; the tests run the call in
two such processes of two devices each and get the single-process results.)
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import ArrayLike, Float, PRNGKeyArray

from ._checks import check_count, check_key
from .control.base import Controller
from .files import jsonable
from .metrics import QUANTILES, summarize, trajectory_metrics
from .params import ArmParams
from .simulation import RunConfig, as_run, simulate
from .tracking import initial_state
from .uncertainty import Uncertainty, check_nominal, draw_keys, draw_plant

# --------------------------------------------------------------------------------------------
# Sharding helpers


def _global(tree, sharding: NamedSharding):
    """Every array leaf of `tree` as a global `jax.Array` with `sharding`.

    Built with `jax.make_array_from_callback`, which asks this process only for the shards its
    own devices hold: right on one device, on several, and across hosts (every process holds
    the same host values, so any shard can be cut from them). PRNG keys travel as key data.
    """

    def put(x):
        if not eqx.is_array(x):
            return x
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            impl = jax.random.key_impl(x)
            return jax.random.wrap_key_data(put(jax.random.key_data(x)), impl=impl)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(put, tree)


def _mesh(devices, mesh) -> Mesh:
    if mesh is not None and devices is not None:
        raise ValueError("monte_carlo: pass devices or mesh, not both")
    if mesh is not None:
        if not isinstance(mesh, Mesh):
            raise ValueError(f"monte_carlo: mesh must be a jax.sharding.Mesh; got {type(mesh).__name__}")
        return mesh
    devs = jax.devices() if devices is None else list(devices)
    if not devs:
        raise ValueError("monte_carlo: devices must be a non-empty sequence of jax devices")
    return Mesh(np.array(devs), ("batch",))


# --------------------------------------------------------------------------------------------
# The jitted chunk


class _Static(eqx.Module):
    replicated: NamedSharding = eqx.field(static=True)


def _chunk_impl(groups, nominal, uncertainty, bases, indices, plants, run: RunConfig, static: _Static):
    """Per-sample metrics of one chunk of draws (traced once per chunk shape).

    `groups`: `(names, controller, (q0, qd0))` per group of controllers of one structure; a
    group of several has its controllers and initial states stacked and is vmapped over them,
    so it is traced (and compiled) once, not once per controller.
    """
    drawn, noise_keys, info = jax.vmap(lambda i: draw_plant(nominal, uncertainty, bases, i))(indices)
    plants = drawn if plants is None else plants
    out = {"_draw": dict(payload=info.payload, resampled=info.resampled, clipped=info.clipped)}

    def run_group(c, q0, qd0):
        def one(p, k_noise):
            sensor = uncertainty.sensor
            if sensor is not None:
                sensor = eqx.tree_at(lambda s: s.key, sensor, k_noise)
            traj = simulate(p, c, q0, qd0, dataclasses.replace(run, sensor=sensor))
            return trajectory_metrics(traj, max_state=run.max_state)

        return jax.vmap(one)(plants, noise_keys)

    for names, c, (q0, qd0) in groups:
        if len(names) == 1:
            out[names[0]] = run_group(c, q0, qd0)
            continue
        res = jax.vmap(run_group)(c, q0, qd0)
        for j, name in enumerate(names):
            out[name] = jax.tree.map(lambda x, j=j: x[j], res)
    # replicate the (small) per-sample results: every process can then read all of them
    return jax.lax.with_sharding_constraint(out, static.replicated)


def _group(controllers: dict[str, Controller], starts: dict) -> tuple:
    """Controllers of one structure (pytree and leaf shapes) stacked into one group each."""
    by_kind: dict[Any, list[str]] = {}
    for name, c in controllers.items():
        leaves, treedef = jax.tree.flatten(c)
        kind = (treedef, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves))
        by_kind.setdefault(kind, []).append(name)
    groups = []
    for names in by_kind.values():
        if len(names) == 1:
            groups.append(((names[0],), controllers[names[0]], starts[names[0]]))
            continue

        def stack(*xs):
            return jnp.stack([jnp.asarray(x) for x in xs])

        c = jax.tree.map(stack, *(controllers[k] for k in names))
        q0 = tuple(stack(*(starts[k][i] for k in names)) for i in range(2))
        groups.append((tuple(names), c, q0))
    return tuple(groups)


@eqx.filter_jit
def _run_chunk(*args):
    # `_chunk_impl` is looked up when traced, so a test can wrap it to count the traces
    return _chunk_impl(*args)


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """The outcome of [`monte_carlo`][] for one controller.

    **Fields:**
    - `samples`: name -> `(n,)` NumPy array: the [`METRICS`][] (NaN for a run that diverged
      or whose solver failed), `diverged`, `t_diverged` (s, NaN where none), `solver_ok`,
      `success`, and for drawn plants `payload` (kg), `resampled`, `clipped`.
    - `summary`: a plain dict (see [`summarize`][]): success rate (a diverged run is a
      failure), divergence and solver-failure counts, per-metric mean, standard deviation,
      quantiles and maximum over the runs that did not fail.
    - `config`: the run's settings; `timing`: wall times (s), `first_chunk_s` including the
      compilation (when not cached from an earlier call, nor done ahead by `memory_analysis`).
    - `resources`: `per_sample_host_bytes` (the per-sample arrays of all controllers kept on
      the host), `chunk_size`, and with `memory_analysis=True` `xla_chunk_memory`, XLA's
      account of the compiled chunk in bytes.
    """

    samples: dict[str, np.ndarray]
    summary: dict[str, Any]
    config: dict[str, Any]
    timing: dict[str, Any]
    resources: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.summary["n"])

    def as_dict(self, *, samples: bool = False) -> dict[str, Any]:
        """JSON-ready (non-finite numbers become `None`); the per-sample arrays only if `samples`."""
        d = dict(summary=self.summary, config=self.config, timing=self.timing, resources=self.resources)
        if samples:
            d["samples"] = self.samples
        return jsonable(d)


def _memory_stats(compiled) -> dict[str, int] | None:
    """XLA's memory analysis of a compiled function (bytes), where the backend provides it."""
    compiled = getattr(compiled, "compiled", compiled)  # equinox's wrapper around jax's Compiled
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    if m is None:
        return None
    keys = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "generated_code_size_in_bytes")
    return {k: int(getattr(m, k)) for k in keys if hasattr(m, k)}


class _Progress:
    """A one-line progress bar over chunks, on stderr."""

    def __init__(self, total: int, n: int, enabled: bool, width: int = 30):
        self.total, self.n, self.width = total, n, width
        self.enabled = enabled and jax.process_index() == 0
        self.t0 = time.perf_counter()

    def update(self, done: int, samples: int) -> None:
        if not self.enabled:
            return
        fill = int(self.width * done / self.total)
        dt = time.perf_counter() - self.t0
        rate = f"{samples / dt:,.0f} samples/s" if dt > 0 else ""
        bar = "#" * fill + "-" * (self.width - fill)
        sys.stderr.write(f"\rmonte_carlo [{bar}] {done}/{self.total} chunks, {samples}/{self.n} samples, {rate}  ")
        if done == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def monte_carlo(
    controller: Controller | Mapping[str, Controller],
    nominal: ArmParams,
    uncertainty: Uncertainty | None,
    n: int,
    key: PRNGKeyArray,
    run: RunConfig | None = None,
    *,
    q0: Float[ArrayLike, "2"] | None = None,
    qd0: Float[ArrayLike, "2"] | None = None,
    plants: ArmParams | None = None,
    chunk_size: int = 1024,
    tolerance: float = 1e-2,
    quantiles: Sequence[float] = QUANTILES,
    progress: bool = True,
    devices: Sequence[jax.Device] | None = None,
    mesh: Mesh | None = None,
    memory_analysis: bool = False,
    **options,
) -> MonteCarloResult | dict[str, MonteCarloResult]:
    r"""Simulate `controller` on `n` plants drawn around `nominal` and summarize the outcome.

    Each run is [`simulate`][] of one drawn plant (see [`sample_plants`][]) from `(q0, qd0)`
    over `[0, t1]`, reduced to per-sample metrics by [`trajectory_metrics`][]. The runs go
    `chunk_size` at a time through one jit-compiled `vmap` (compiled once, reused for every
    chunk: the last chunk is padded, never smaller), sharded over the devices of `mesh`.
    The draws do not depend on `chunk_size`, the devices or `n` (sample `i` is the same plant
    in every run); the per-sample results are then the same up to rounding (XLA's code for a
    batch of another size may round an operation differently, and the closed loop carries the
    last bit along: measured within 1e-13 relative, most samples bit for bit).

    **Arguments:**
    - `controller`: a [`Controller`][], or a dict name -> controller: all are run on the same
      draws (in one compiled chunk) and the result is a dict with one entry per name.
      Controllers of the same structure (class and field shapes, e.g. one law with several
      gain sets) are stacked and vmapped over, so they cost one compilation, not one each.
    - `nominal`: the nominal arm; `uncertainty`: an [`Uncertainty`][] (`None`: none).
    - `n`: number of samples (>= 1); `key`: PRNG key of the draws.
    - `run`: a [`RunConfig`][scarajax.simulation.RunConfig], or its fields as keywords
      (`t1=..., dt=...`), as for [`simulate`][]. The metrics are taken at the saved times
      (every `save_every` steps; default every step). A `sensor` may come from here or from
      `uncertainty.sensor` (not both); each sample gets its own noise key.
      Memory per chunk is about `chunk_size * t1 / (dt * save_every)` saved states (some
      100 bytes each in float64).
    - `q0, qd0`: the initial state, shape `(2,)`; default the controller's joint reference at
      `t = 0` (per controller), with zero velocity if it has no reference velocity.
    - `plants`: run these plants (an `ArmParams` batch of shape `(n,)`) instead of drawing
      them; `uncertainty` then only contributes its sensor.
    - `chunk_size`: samples per compiled batch (rounded up to a multiple of the device count).
    - `tolerance`: a run succeeds if it neither diverged nor failed and `final_error < tolerance`.
    - `quantiles`: of the summary, default 5, 50, 95 and 99 %.
    - `progress`: a progress bar over the chunks on stderr.
    - `devices` (default `jax.devices()`) or `mesh` (a `jax.sharding.Mesh`; the batch is
      sharded over all its axes): where the chunks run. For several hosts, call
      `jax.distributed.initialize()` on each, then this same call on each.
    - `memory_analysis`: compile the chunk ahead of the run (JAX reuses that compilation for
      the run) and report XLA's memory analysis of it (argument, output and temporary bytes,
      per device) in `result.resources`, to size `chunk_size`; the compilation time is then
      `timing["compile_s"]`, apart from the run's.

    **Returns:** a [`MonteCarloResult`][], or a dict of them for a dict of controllers.
    A diverging sample is flagged in `samples["diverged"]` (with `samples["t_diverged"]`), its
    metrics are NaN, and it leaves the others untouched.
    """
    func = "monte_carlo"
    single = not isinstance(controller, Mapping)
    controllers = {"controller": controller} if single else dict(controller)
    uncertainty = Uncertainty() if uncertainty is None else uncertainty
    run = as_run(run, options, func)
    if run.sensor is not None and isinstance(uncertainty, Uncertainty):
        if uncertainty.sensor is not None:
            raise ValueError(f"{func}: give the sensor in run or in uncertainty, not both")
        uncertainty = dataclasses.replace(uncertainty, sensor=run.sensor)
    run = dataclasses.replace(run, sensor=None)  # the sensor travels in the uncertainty (per-sample keys)
    t1, dt, save_every, tau_max = run.t1, run.dt, run.save_every, run.tau_max
    n, chunk_size, quantiles = _validate(
        controllers, nominal, uncertainty, n, key, chunk_size, tolerance, quantiles, plants
    )
    starts = {name: initial_state(c, q0, qd0, func, None if single else name) for name, c in controllers.items()}

    mesh = _mesh(devices, mesh)
    n_dev = mesh.size
    c = -(-min(chunk_size, n) // n_dev) * n_dev  # the chunk: padded to a multiple of the devices
    static = _Static(replicated=NamedSharding(mesh, PartitionSpec()))
    out, timing, xla_memory = _run_chunks(
        _group(controllers, starts),
        nominal,
        uncertainty,
        key,
        plants,
        run,
        static,
        mesh,
        n,
        c,
        progress=progress,
        memory_analysis=memory_analysis,
    )
    draws = out.pop("_draw")
    config = dict(
        n=n,
        t1=float(t1),
        dt=float(dt),
        save_every=save_every,
        tau_max=None if tau_max is None else np.asarray(tau_max).tolist(),
        q0=None,
        qd0=None,
        tolerance=float(tolerance),
        chunk_size=c,
        n_chunks=-(-n // c),
        devices=n_dev,
        processes=jax.process_count(),
        plants="given" if plants is not None else "drawn",
        uncertainty=uncertainty.as_dict(),
        dtype=str(nominal.m2.dtype),
    )
    host_bytes = sum(v.nbytes for group in out.values() for v in group.values()) + sum(v.nbytes for v in draws.values())
    resources = dict(xla_chunk_memory=xla_memory, per_sample_host_bytes=host_bytes, chunk_size=c)
    results = {}
    for name in controllers:
        s = dict(out[name])
        if plants is None:
            s.update(draws)
        s["success"] = ~s["diverged"] & s["solver_ok"] & (np.nan_to_num(s["final_error"], nan=np.inf) < tolerance)
        cfg = dict(config, controller=type(controllers[name]).__name__)
        cfg["q0"], cfg["qd0"] = (np.asarray(x).tolist() for x in starts[name])
        results[name] = MonteCarloResult(
            samples=s,
            summary=summarize(s, tolerance=tolerance, quantiles=quantiles),
            config=cfg,
            timing=timing,
            resources=resources,
        )
    return results["controller"] if single else results


def _validate(controllers, nominal, uncertainty, n, key, chunk_size, tolerance, quantiles, plants):
    """The arguments of `monte_carlo` checked before anything is compiled (the run options are
    checked by `RunConfig`); returns the counts as ints and the quantiles as floats."""
    func = "monte_carlo"
    if not controllers:
        raise ValueError(f"{func}: controller must be a Controller or a non-empty dict of them")
    for name, c in controllers.items():
        if not isinstance(name, str):
            raise ValueError(f"{func}: controller names must be strings; got {name!r}")
        if not isinstance(c, Controller):
            raise ValueError(f"{func}: controller {name!r} must be a scarajax Controller; got {type(c).__name__}")
    check_nominal(nominal, func)
    if not isinstance(uncertainty, Uncertainty):
        raise ValueError(f"{func}: uncertainty must be an Uncertainty or None; got {type(uncertainty).__name__}")
    n = check_count(n, "n", func)
    if n >= np.iinfo(np.int32).max:
        raise ValueError(f"{func}: n must be below 2**31; got n={n}")
    check_key(key, func)
    chunk_size = check_count(chunk_size, "chunk_size", func)
    if not (isinstance(tolerance, (int, float, np.floating)) and tolerance > 0):
        raise ValueError(f"{func}: tolerance must be a positive number; got tolerance={tolerance!r}")
    quantiles = tuple(float(q) for q in quantiles)
    if not all(0 <= q <= 1 for q in quantiles):
        raise ValueError(f"{func}: quantiles must lie in [0, 1]; got {quantiles}")
    if plants is not None:
        if not isinstance(plants, ArmParams) or plants.batch_shape != (n,):
            shape = getattr(plants, "batch_shape", type(plants).__name__)
            raise ValueError(f"{func}: plants must be an ArmParams batch of shape (n,) = ({n},); got {shape}")
    return n, chunk_size, quantiles


def _run_chunks(groups, nominal, uncertainty, key, plants, run, static, mesh, n, c, *, progress, memory_analysis):
    """Run the `n` samples `c` at a time through the compiled chunk, fetching each chunk's
    results while the next one runs. Returns the per-sample arrays (group -> name -> `(n,)`),
    the timings and XLA's memory analysis of the chunk (or `None`)."""
    batch = NamedSharding(mesh, PartitionSpec(tuple(mesh.axis_names)))
    n_chunks = -(-n // c)
    shared = _global((groups, nominal, uncertainty, draw_keys(key), run), static.replicated)
    g_groups, g_nominal, g_unc, g_key, g_run = shared
    host_plants = None if plants is None else jax.tree.map(np.asarray, plants)

    out: dict[str, dict[str, np.ndarray]] = {}
    bar = _Progress(n_chunks, n, progress)
    t_start = time.perf_counter()
    first_chunk_s = None

    def inputs(k):
        lo = k * c
        idx = np.arange(lo, lo + c, dtype=np.int32)
        chunk_plants = None
        if host_plants is not None:  # pad the last chunk by repeating its last plant
            take = np.minimum(idx, n - 1)
            chunk_plants = _global(jax.tree.map(lambda x: x[take], host_plants), batch)
        return _global(idx, batch), chunk_plants

    def collect(k, res):
        lo = k * c
        m = min(c, n - lo)
        res = jax.tree.map(np.asarray, res)
        for group, values in res.items():
            dest = out.setdefault(group, {})
            for name, v in values.items():
                if name not in dest:
                    dest[name] = np.empty((n,), v.dtype)
                dest[name][lo : lo + m] = v[:m]

    xla_memory = compile_s = None
    if memory_analysis:  # compiled ahead of the run, for XLA's account of the chunk's memory
        idx0, plants0 = inputs(0)
        lowered = _run_chunk.lower(g_groups, g_nominal, g_unc, g_key, idx0, plants0, g_run, static)
        xla_memory = _memory_stats(lowered.compile())
        compile_s = time.perf_counter() - t_start
        t_start = time.perf_counter()

    pending = None
    for k in range(n_chunks):
        idx, chunk_plants = inputs(k)
        res = _run_chunk(g_groups, g_nominal, g_unc, g_key, idx, chunk_plants, g_run, static)
        if pending is not None:  # fetch the previous chunk while this one runs
            collect(*pending)
            bar.update(pending[0] + 1, min((pending[0] + 1) * c, n))
        if first_chunk_s is None:
            jax.block_until_ready(res)
            first_chunk_s = time.perf_counter() - t_start
        pending = (k, res)
    collect(*pending)
    bar.update(n_chunks, n)
    total_s = time.perf_counter() - t_start
    timing = dict(total_s=total_s, first_chunk_s=first_chunk_s, samples_per_s=n / total_s)
    if compile_s is not None:
        timing["compile_s"] = compile_s
    return out, timing, xla_memory
