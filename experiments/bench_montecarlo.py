"""Monte Carlo throughput and memory: computed torque on perturbed arms.

    python experiments/bench_montecarlo.py [--quick] [--out DIR] [--mjx | --no-mjx] [--million] [--memory-scaling]

The case: the default arm with 20 % uniform uncertainty on each of l1 l2 d1 d2 m1 m2 I1 I2 D1 D2,
computed torque with the nominal model (critically damped at 20 rad/s) tracking a quintic move
of 1.5 s, over t1 = 2 s at dt = 1 ms (2000 RK4 steps per sample), float64.

- (a) `scarajax.monte_carlo`, n = 10^4 in chunks of 1024: samples per second of the
  second, cached call (the compilation is timed apart), with XLA's memory analysis of the chunk;
  and, for the overhead of the draws and metrics, `jax.vmap(simulate)` of one chunk of plants.
- (b) memory: n = 10^5 in a fresh process: its peak RSS (`VmHWM`; `ru_maxrss` too, which in a
  child process starts at the parent's peak) after import, after a one-chunk warm-up and after
  the full run; n = 10^6 is estimated from it (or run with `--million`). With `--memory-scaling`:
  the same for n = 10^3, 10^4, 10^5 and 10^6, each in a fresh process (`memory_scaling.png`).
- (c) MJX: the same closed loop, the computed-torque law in JAX on `mjx.Data` (`ctrl` held over
  each step), `jax.vmap` of `mjx.step` in a `lax.scan` over B perturbed models; and scarajax's
  sampled-data mode (exact sensor, the same zero-order hold) on the same plants, which must
  agree with it to rounding.
- (d) `mujoco.rollout`, open loop (zero torque), B = 1000 models x 2000 steps (a tenth of the
  sample-steps of (a), at a rate that does not depend on the count): sample-steps per second.

Rates are best of a few repeats (two in the full run); the machine is shared, so compare
engines by the ratios of one run. quick=True: t1 = 0.2 s, n = 512 (chunks of 256), memory run n = 2048,
MJX left out (pass mjx=True / --mjx to include it), rollout B = 256.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _bench import CPU, jax_defaults_option, mjx_batch, mujoco_rollout, peak_rss_mib, run_jax  # noqa: E402
from _common import cli, option, out_dir, write_json  # noqa: E402

import scarajax as sj  # noqa: E402

DT = 1e-3
REL = 0.2  # 20 % on every uncertain field
SEED = 0


def _hwm_mib() -> float | None:
    """Peak RSS of this process's own address space (MiB): `VmHWM` of /proc/self/status.

    In a process started from a large one, `ru_maxrss` starts at the parent's peak (Linux keeps
    the larger of the two across fork and exec), so the memory run reports this one too.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def case(t1: float):
    """Nominal arm, controller, uncertainty and key of the benchmark."""
    nom = sj.default_arm()
    ref = sj.Quintic(np.zeros(2), np.array([0.8, -0.6]), 0.75 * t1)
    Kp, Kd = sj.ComputedTorque.critically_damped(20.0)
    ct = sj.ComputedTorque(ref, nom, Kp=Kp, Kd=Kd)
    return nom, ct, sj.Uncertainty.all(REL), jax.random.key(SEED)


def _child(n: int, t1: float, chunk: int) -> dict:
    """The memory run (in its own process): a one-chunk warm-up (compiles), then n samples."""
    nom, ct, unc, key = case(t1)
    rss_import, hwm_import = peak_rss_mib(), _hwm_mib()
    warm = sj.monte_carlo(
        ct, nom, unc, chunk, key, t1=t1, dt=DT, chunk_size=chunk, progress=False, memory_analysis=True
    )
    rss_warm, hwm_warm = peak_rss_mib(), _hwm_mib()
    res = sj.monte_carlo(ct, nom, unc, n, key, t1=t1, dt=DT, chunk_size=chunk, progress=False)
    return dict(
        n=n,
        t1=t1,
        chunk_size=res.resources["chunk_size"],
        n_chunks=res.config["n_chunks"],
        seconds=res.timing["total_s"],
        samples_per_s=res.timing["samples_per_s"],
        compile_s=warm.timing.get("compile_s"),
        ru_maxrss_after_import_mib=rss_import,
        ru_maxrss_after_warmup_mib=rss_warm,
        ru_maxrss_mib=peak_rss_mib(),
        peak_rss_after_import_mib=hwm_import,
        peak_rss_after_warmup_mib=hwm_warm,
        peak_rss_mib=_hwm_mib(),
        per_sample_host_bytes=res.resources["per_sample_host_bytes"],
        xla_chunk_memory=warm.resources["xla_chunk_memory"],
        success_rate=res.summary["success_rate"],
        n_diverged=res.summary["n_diverged"],
    )


def _run_child(n: int, t1: float, chunk: int, timeout: float) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(n), str(t1), str(chunk)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"memory run failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------------
# MJX and MuJoCo


def _mjx_closed_loop(models, ct, q0, n_steps: int, repeats: int) -> tuple[dict, dict]:
    """Computed torque on mjx.Data, ctrl held over each step, over B models; per-run metrics."""
    from mujoco import mjx

    fields, model_of, d0 = mjx_batch(models)
    B = len(models)

    def roll(fields, q0):
        def one(f, q):
            m = model_of(f)
            d = d0.replace(qpos=q, qvel=jnp.zeros_like(q))

            def step(d, k):
                t = k * DT
                tau, _ = ct(t, d.qpos, d.qvel, None)
                e = d.qpos - ct.reference(t).q
                d = mjx.step(m, d.replace(ctrl=tau))
                return d, (jnp.sum(e**2), jnp.max(jnp.abs(tau)))

            d, (e2, peak) = jax.lax.scan(step, d, jnp.arange(n_steps))
            e_end = d.qpos - ct.reference(n_steps * DT).q
            e2 = jnp.concatenate([e2, jnp.sum(e_end**2)[None]])
            return dict(
                rms_error=jnp.sqrt(jnp.mean(e2)),
                final_error=jnp.sqrt(e2[-1]),
                peak_torque=jnp.max(peak),
                finite=jnp.all(jnp.isfinite(d.qpos)),
            )

        return jax.vmap(one)(fields, jnp.broadcast_to(q0, (B, 2)))

    tmp: dict = {}
    out = run_jax("mjx", roll, (fields, q0), B * n_steps, repeats, tmp, dtype=str(d0.qpos.dtype))
    rate = dict(engine="mjx closed loop (computed torque on mjx.Data)", batch=B, steps=n_steps, **tmp["mjx"])
    rate["samples_per_s"] = B / rate["seconds"]
    return rate, {k: np.asarray(v) for k, v in out.items()}


def _rollout(plants, q0, n_steps: int, repeats: int) -> dict:
    B = plants.batch_shape[0]
    results: dict = {}
    mujoco_rollout(plants, np.broadcast_to(q0, (B, 2)), np.zeros((B, 2)), n_steps, repeats, results, dt=DT)
    r = results["mujoco.rollout"]
    r.update(engine="mujoco.rollout open loop (zero torque)", batch=B, steps=n_steps, samples_per_s=B / r["seconds"])
    return r


# --------------------------------------------------------------------------------------------


def _memory_figure(runs: list[dict], path: Path) -> None:
    import matplotlib.pyplot as plt

    n = [r["n"] for r in runs]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ax[0].semilogx(n, [r["peak_rss_mib"] or r["ru_maxrss_mib"] for r in runs], "o-", label="peak RSS (whole process)")
    ax[0].semilogx(
        n,
        [r["peak_rss_after_warmup_mib"] or r["ru_maxrss_after_warmup_mib"] for r in runs],
        "s--",
        label="after a one-chunk warm-up",
    )
    ax[0].set(xlabel="samples n", ylabel="MiB", title=f"Monte Carlo memory, chunks of {runs[0]['chunk_size']}")
    ax[0].legend()
    ax[1].loglog(n, [r["seconds"] for r in runs], "o-")
    ax[1].set(xlabel="samples n", ylabel="seconds (after the warm-up)", title=f"time, {runs[0]['t1']:g} s horizon")
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(
    quick: bool = False,
    out: str | None = None,
    mjx: bool | None = None,
    million: bool = False,
    memory_scaling: bool = False,
    jax_defaults: bool = False,
) -> dict:
    """`mjx`: include MJX (default: not in quick mode, where its CPU compile would take most of
    the time the quick run is meant to fit in). `million`: run n = 10^6 instead of estimating it.
    `memory_scaling`: peak memory and time against n (10^3 to 10^6; quick: one and four chunks),
    each n in a fresh process, as a table and `memory_scaling.png` (n = 10^6 is then measured)."""
    mjx = not quick if mjx is None else mjx
    path = out_dir("bench_montecarlo", out)
    if quick:
        t1, n_rate, chunk, n_mem, b_mjx, b_roll, repeats = 0.2, 512, 256, 2048, 32, 256, 1
    else:
        t1, n_rate, chunk, n_mem, b_mjx, b_roll, repeats = 2.0, 10_000, 1024, 100_000, 256, 1000, 2
    n_steps = int(round(t1 / DT))
    nom, ct, unc, key = case(t1)
    kw = dict(t1=t1, dt=DT, chunk_size=chunk, progress=False)
    rows: dict[str, dict] = {}

    # (a) Monte Carlo rate: the first call compiles (ahead, timed apart), the next are cached
    first = sj.monte_carlo(ct, nom, unc, n_rate, key, memory_analysis=True, **kw)
    res = min(
        (sj.monte_carlo(ct, nom, unc, n_rate, key, **kw) for _ in range(repeats)), key=lambda r: r.timing["total_s"]
    )
    rows["scarajax.monte_carlo"] = dict(
        engine="scarajax.monte_carlo (draws, closed loop, metrics, summary)",
        batch=n_rate,
        steps=n_steps,
        sample_steps_per_s=n_rate * n_steps / res.timing["total_s"],
        samples_per_s=res.timing["samples_per_s"],
        seconds=res.timing["total_s"],
        compile_s=first.timing["compile_s"],
        xla_memory=first.resources["xla_chunk_memory"],
        chunk_size=res.resources["chunk_size"],
        n_chunks=res.config["n_chunks"],
    )
    # (t_diverged is NaN for the runs that did not diverge)
    same = all(np.array_equal(first.samples[k], res.samples[k], equal_nan=True) for k in res.samples)

    # the same closed loop without the Monte Carlo machinery: vmap(simulate) of one chunk
    if not quick:
        P = sj.sample_plants(nom, unc, key, chunk)
        q0 = ct.reference(0.0).q

        def plain(P):
            tr = jax.vmap(lambda p: sj.simulate(p, ct, q0, jnp.zeros(2), t1=t1, dt=DT))(P)
            return jax.vmap(sj.trajectory_metrics)(tr)

        tmp: dict = {}
        run_jax("plain", plain, (P,), chunk * n_steps, repeats, tmp)
        tmp["plain"].update(
            engine="jax.vmap(scarajax.simulate) + metrics, one chunk", batch=chunk, steps=n_steps, samples_per_s=None
        )
        tmp["plain"]["samples_per_s"] = chunk / tmp["plain"]["seconds"]
        rows["jax.vmap(simulate)"] = tmp["plain"]

    # (b) memory, in a fresh process
    mem = _run_child(n_mem, t1, chunk, timeout=3600)
    per_sample = mem["per_sample_host_bytes"] / mem["n"]
    estimate = dict(
        n=1_000_000,
        seconds=1_000_000 / mem["samples_per_s"],
        peak_rss_mib=(mem["peak_rss_mib"] or mem["ru_maxrss_mib"]) + (1_000_000 - mem["n"]) * per_sample / 2**20,
        note=(
            f"estimated from the n = {mem['n']} run: time at its rate; memory its peak RSS plus "
            f"{per_sample:.0f} bytes per further sample (the per-sample arrays; chunk buffers do not grow with n)"
        ),
    )
    scaling = None
    if memory_scaling:
        ns = (chunk, 4 * chunk) if quick else (1_000, 10_000, 100_000, 1_000_000)
        scaling = [_run_child(n, t1, chunk, timeout=36_000) for n in ns]
        _memory_figure(scaling, path / "memory_scaling.png")
    if scaling is not None and scaling[-1]["n"] == 1_000_000:
        million_run = scaling[-1]
    elif million:
        million_run = _run_child(1_000_000, t1, chunk, timeout=36_000)
    else:
        million_run = None

    # (c) MJX closed loop and scarajax's sampled-data mode on the same plants
    agreement = None
    q0 = np.asarray(ct.reference(0.0).q)
    if mjx:
        from scarajax.references import mujoco_model

        P = sj.sample_plants(nom, unc, key, b_mjx)
        models = [mujoco_model(p, timestep=DT, integrator="RK4") for p in sj.unstack_params(P)]
        rows["mjx"], m_mjx = _mjx_closed_loop(models, ct, jnp.asarray(q0), n_steps, repeats)
        zoh = sj.Uncertainty(sensor=sj.Sensor(velocity="exact"))  # exact measurements, torque held per step
        sampled = sj.monte_carlo(ct, nom, zoh, b_mjx, key, plants=P, **dict(kw, chunk_size=b_mjx))
        rel = {
            k: float(np.max(np.abs(sampled.samples[k] - m_mjx[k]) / np.abs(m_mjx[k])))
            for k in ("rms_error", "final_error", "peak_torque")
        }
        agreement = dict(
            max_rel_diff_scarajax_sampled_vs_mjx=rel,
            mjx_all_finite=bool(m_mjx["finite"].all()),
            scarajax_diverged=int(sampled.samples["diverged"].sum()),
        )
    else:
        rows["mjx"] = dict(engine="mjx", sample_steps_per_s=None, skipped="not run (quick mode; --mjx runs it)")

    # (d) mujoco.rollout, open loop, on perturbed plants
    P = sj.sample_plants(nom, unc, key, b_roll)
    rows["mujoco.rollout"] = _rollout(P, q0, n_steps, 1)  # one timed call: no compilation, steady rate

    ours = rows["scarajax.monte_carlo"]["sample_steps_per_s"]
    ratios = {
        f"monte_carlo_over_{k}": ours / v["sample_steps_per_s"]
        for k, v in rows.items()
        if k != "scarajax.monte_carlo" and v.get("sample_steps_per_s")
    }
    result = dict(
        config=dict(
            quick=quick,
            cpu=CPU,
            t1=t1,
            dt=DT,
            steps=n_steps,
            uncertainty=unc.as_dict(),
            controller="ComputedTorque, nominal model, critically damped at 20 rad/s, quintic 0 -> (0.8, -0.6) rad",
            n_rate=n_rate,
            chunk_size=chunk,
            n_memory=n_mem,
            dtype="float64",
            jax=jax.__version__,
            backend=jax.default_backend(),
            devices=len(jax.devices()),
            machine=platform.processor() or platform.machine(),
        ),
        rates=rows,
        ratios=ratios,
        memory=mem,
        million=million_run if million_run is not None else estimate,
        million_is_estimate=million_run is None,
        memory_scaling=scaling,
        summary=res.summary,
        repeat_calls_identical=same,
        agreement=agreement,
        peak_rss_mib_this_process=peak_rss_mib(),
    )
    write_json(path / "bench_montecarlo.json", result)

    print(f"computed torque, {n_steps} steps of {DT * 1e3:g} ms per sample, 20 % uncertainty, float64")
    print(f"{'engine':62s} {'samples':>8s} {'samples/s':>10s} {'M steps/s':>10s} {'time s':>8s} {'compile s':>9s}")
    for v in rows.values():
        if v.get("sample_steps_per_s") is None:
            print(f"{v['engine']:62s} {v.get('skipped', '')}")
            continue
        comp = v.get("compile_s", v.get("model_creation_s", float("nan")))
        print(
            f"{v['engine']:62s} {v['batch']:8d} {v['samples_per_s']:10.1f} {v['sample_steps_per_s'] / 1e6:10.3f} "
            f"{v['seconds']:8.2f} {comp:9.2f}"
        )
    print("(mujoco.rollout: the compile column is model creation, excluded from its rate)")
    for k, v in ratios.items():
        print(f"  {k:48s} {v:8.2f}")
    xm = mem["xla_chunk_memory"] or {}
    print(
        f"memory, n = {mem['n']} (own process): peak RSS {mem['peak_rss_mib']:.0f} MiB (after a one-chunk warm-up "
        f"{mem['peak_rss_after_warmup_mib']:.0f} MiB, after import {mem['peak_rss_after_import_mib']:.0f} MiB; "
        f"ru_maxrss {mem['ru_maxrss_mib']:.0f} MiB, which counts the parent), {mem['samples_per_s']:.0f} samples/s; "
        f"XLA chunk temp {xm.get('temp_size_in_bytes', 0) / 2**20:.1f} MiB for {mem['chunk_size']} samples"
    )
    if scaling is not None:
        rows_n = (
            f"n = {r['n']}: peak RSS {r['peak_rss_mib'] or r['ru_maxrss_mib']:.0f} MiB, {r['seconds']:.1f} s"
            for r in scaling
        )
        print("memory against n (each in a fresh process): " + "; ".join(rows_n))
    m = result["million"]
    tag = "estimated" if million_run is None else "measured"
    print(f"n = 10^6 ({tag}): {m['seconds']:.0f} s, peak RSS {m['peak_rss_mib']:.0f} MiB")
    if agreement:
        print(f"scarajax sampled-data vs MJX, same plants: {agreement}")
    print(f"success rate {res.summary['success_rate']:.3f}, diverged {res.summary['n_diverged']}; results in {path}")
    return result


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":  # the memory run, started by _run_child
        print(json.dumps(_child(int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])), default=float))
        sys.exit(0)
    cli(
        main,
        option("--mjx", action=argparse.BooleanOptionalAction, default=None, help="include MJX"),
        option("--million", action="store_true", help="run n = 10^6 (otherwise estimated)"),
        option("--memory-scaling", action="store_true", help="peak memory and time against n, 10^3 to 10^6"),
        jax_defaults_option(),
    )
