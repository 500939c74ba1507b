"""What the benchmark scripts share: timing a compiled function, XLA's memory analysis, the
process's peak memory, `mujoco.rollout` over a batch of arms and MJX models batched by `vmap`.

Rates are sample-steps per second (batch size x steps / wall time), the best of a few timed
calls after a warm-up, with `block_until_ready`.
"""

from __future__ import annotations

import os
import resource
import sys
import time
from pathlib import Path

import _common  # noqa: F401 - first: float64 before scarajax is imported
import jax
import jax.numpy as jnp
import numpy as np

import scarajax as sj

JAX_DEFAULTS = "--jax-defaults"
"""The benchmarks' flag for JAX's own CPU settings (one device, XLA's vector width) instead of
[`configure_cpu`][]'s (one device per core, 512-bit vectors), which the command line uses."""


def _configure() -> dict:
    """`sj.configure_cpu()` when this module is first imported by a benchmark script run as a
    program, unless `--jax-defaults` is on its command line; what was set, for each
    benchmark's JSON. Imported by anything else (the tests run the scripts' `main` in-process)
    it changes nothing and says so."""
    main = Path(getattr(sys.modules.get("__main__"), "__file__", None) or "").name
    if not main.startswith("bench_"):  # imported by the tests (or another program): theirs to set
        return dict(configure_cpu=False, reason=f"not run as a benchmark script ({main or 'no script'})")
    if JAX_DEFAULTS in sys.argv:
        return dict(configure_cpu=False, reason=JAX_DEFAULTS)
    try:
        n = sj.configure_cpu()
    except RuntimeError:
        return dict(configure_cpu=False, reason="JAX had computed before the benchmark was imported")
    return dict(configure_cpu=True, cpu_devices=n, xla_flags=os.environ.get("XLA_FLAGS", ""))


CPU = _configure()


def jax_defaults_option():
    """The `--jax-defaults` option of a benchmark's command line (read at import, above)."""
    return (JAX_DEFAULTS,), dict(
        action="store_true", dest="jax_defaults", help="JAX's own CPU settings instead of scarajax.configure_cpu()'s"
    )


# mjx.Model fields that differ between two arms (found by comparing compiled MjModels); the
# static (NumPy) ones among them are display-only sizes and are left as in the base model.
MJX_FIELDS = (
    "body_pos",
    "body_ipos",
    "body_mass",
    "body_subtreemass",
    "body_inertia",
    "body_invweight0",
    "dof_damping",
    "dof_invweight0",
    "dof_M0",
    "geom_size",
    "geom_aabb",
    "geom_rbound",
    "geom_pos",
    "site_pos",
    "actuator_acc0",
)


def threads() -> int:
    """The cores this process may run on (`os.cpu_count()` counts the host's)."""
    return sj.cpu.cores()


def peak_rss_mib() -> float:
    """Peak RSS of this process so far (MiB): `ru_maxrss` (KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def best_time(fn, repeats: int) -> float:
    """The shortest wall time (s) of `repeats` calls of `fn()`, each waited for."""
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def xla_memory(compiled) -> dict | None:
    """XLA's memory analysis of a compiled function (bytes), where the backend provides it."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend/version implements it
        return None
    if m is None:
        return None
    keys = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "generated_code_size_in_bytes")
    return {k: int(getattr(m, k)) for k in keys if hasattr(m, k)}


def run_jax(name: str, fn, args: tuple, n: int, repeats: int, results: dict, **extra):
    """Compile `fn` for `args` (timed), warm up, time; record in `results[name]` the rate of
    `n` sample-steps per call, the seconds, the compile time, XLA's memory analysis and
    `extra`. Returns the warm-up call's output."""
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t
    out = jax.block_until_ready(compiled(*args))  # warm-up
    sec = best_time(lambda: compiled(*args), repeats)
    results[name] = dict(
        sample_steps_per_s=n / sec, seconds=sec, compile_s=compile_s, xla_memory=xla_memory(compiled), **extra
    )
    return out


def mujoco_rollout(P: sj.ArmParams, q0, qd0, n_steps: int, repeats: int, results: dict, *, dt: float):
    """`mujoco.rollout` of the arms `P` (a batch) from `q0, qd0` `(B, 2)`, zero torque, RK4 at
    `dt`: all threads, one `MjData` per thread reused, the state output preallocated, model
    creation timed apart and excluded from the rate (`results["mujoco.rollout"]`).

    Returns the final `q`, `qd` `(B, 2)` and the MuJoCo models.
    """
    import mujoco
    from mujoco import rollout

    from scarajax.references import mujoco_model

    arms = sj.unstack_params(P)
    t = time.perf_counter()
    models = [mujoco_model(p, timestep=dt, integrator="RK4") for p in arms]
    create_s = time.perf_counter() - t
    nthread = threads()
    datas = [mujoco.MjData(models[0]) for _ in range(nthread)]  # one per thread, reused
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(models[0], spec)
    state0 = np.zeros((len(models), nstate))
    for i, m in enumerate(models):
        d = datas[0]
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = q0[i], qd0[i]
        mujoco.mj_getState(m, d, state0[i], spec)
    state = np.empty((len(models), n_steps, nstate))  # output buffer, allocated once
    with rollout.Rollout(nthread=nthread) as pool:

        def run():
            pool.rollout(models, datas, state0, None, nstep=n_steps, state=state)
            return ()

        k = min(len(models), 4 * nthread)
        pool.rollout(models[:k], datas, state0[:k], None, nstep=2)  # warm-up: start the threads
        # mujoco has no compile step and costs the same each call: two repeats are plenty
        sec = best_time(run, min(repeats, 2))
    results["mujoco.rollout"] = dict(
        sample_steps_per_s=len(models) * n_steps / sec,
        seconds=sec,
        model_creation_s=create_s,
        threads=nthread,
        note="state output (B, steps, nstate) preallocated; model creation excluded from the rate",
    )
    # FULLPHYSICS layout: time, qpos, qvel, ...
    return state[:, -1, 1:3].copy(), state[:, -1, 3:5].copy(), models


def mjx_batch(models):
    """MJX models of several arms batched for `jax.vmap`: `(fields, model_of, d0)`.

    `fields` stacks, over the arms, the `mjx.Model` fields that vary between them
    ([`MJX_FIELDS`][] and the gravity); `model_of(f)` is the `mjx.Model` of one arm's slice of
    `fields`; `d0` is a fresh `mjx.Data`.
    """
    from mujoco import mjx

    base = mjx.put_model(models[0])
    fields = {
        k: jnp.asarray(np.stack([np.asarray(getattr(m, k)) for m in models]))
        for k in MJX_FIELDS
        if isinstance(getattr(base, k), jax.Array)
    }
    fields["opt.gravity"] = jnp.asarray(np.stack([m.opt.gravity for m in models]))

    def model_of(f):
        f = dict(f)
        return base.replace(opt=base.opt.replace(gravity=f.pop("opt.gravity")), **f)

    return fields, model_of, mjx.make_data(base)
