"""Tuning speed through the public API: compilation of the first and of a second `sj.tune`,
and optimizer steps per second.

    python experiments/bench_tuning.py [--quick] [--out DIR]

The case: computed torque (diagonal Kp, Kd; the model 10 % off) tuned by Adam over B = 16
perturbed arms (+-20 % on every physical parameter, up to 0.5 kg of payload), 1000 RK4 steps
of 1 ms saved every 5, torque saturation (80, 40) N m, loss ISE + 1e-6 effort + 10
overshoot^2, float64.

- first call: `sj.tune` in its default mode (`mode="auto"`: forward mode for these 4 gains)
  in a fresh cache (`scarajax.tuning.clear_cache()`; in a process that has not run the same
  structure before, so that JAX's own caches are cold too; no persistent compilation cache:
  the experiments never enable one): its compile seconds (`TuneResult.compile_seconds`, wall
  time), the call's wall and CPU seconds (process time: on a shared machine the CPU seconds
  change less with the load; the second call's, which compiles nothing, are the steps' part)
  and its steps per second;
- second call, the same structure with new data (other plants drawn with another key, other
  starting gains, a new `optax.adam` object): its compile seconds, the traces it made
  (`scarajax.tuning.TRACES`, expected 0), its steps per second;
- third call, the first call's inputs again: the loss history must equal the first's;
- the first call's inputs with `mode="reverse"` (backpropagation): its own first compilation
  (in the same process, after the forward one: what JAX caches of the shared pieces may help
  it) and steps per second, and its loss history against the first's;
- forward against reverse as the parameter count grows: a Fourier feedforward (`FourierFeedforward`,
  1 + n harmonics per joint: 2 (1 + 2 n) coefficients) on the same computed torque and run, each
  mode's first compilation and steps per second (`STEPS_BY_COUNT` Adam steps). Where reverse
  mode's steps become faster is the threshold of `mode="auto"`
  (`scarajax.tuning.FORWARD_MAX_PARAMETERS`).

Eager runs: `sj.simulate` called outside `jit` (computed torque, adaptive, gravity PD; 100
RK4 steps), its first call, a second of the same structure (other gains and start: the
program reused) and that second call with no program kept (compiled anew), each with XLA's
compile seconds (`jax.monitoring`).

Also reported: the controller's traces (calls of its `__call__` under `jit`) in the first call
and in tracing one rollout and then a batched one of the same structure under another `jit`
(the vector field is traced once per run, see `scarajax.simulation`), and how each
compilation splits into tracing and lowering against XLA's compilation
(`scarajax.tuning.COMPILE_SECONDS`), in wall and CPU seconds.

quick=True: B = 4 arms, 200 steps of 5 ms, 5 optimizer steps, one feedforward size. The machine
is shared: the figures are one run's, and the forward and reverse rows are measured in the
same run for that reason.
"""

from __future__ import annotations

import contextlib
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402 - first: float64 before scarajax is imported, and the CPU configured
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from _common import cli, out_dir, write_json  # noqa: E402

import scarajax as sj  # noqa: E402
from scarajax import tuning  # noqa: E402

LOSS = sj.TrackingError() + 1e-6 * sj.Effort() + 10.0 * sj.Overshoot()
TAU_MAX = (80.0, 40.0)
STEPS_BY_COUNT = 10


def case(B: int, key: int, omega: float):
    p = sj.default_arm()
    plants = sj.sample_plants(p, sj.Uncertainty.all(0.2, payload_max=0.5), jax.random.key(key), B)
    ref = sj.Quintic(jnp.zeros(2), jnp.array([0.8, -0.6]), 0.5)
    Kp, Kd = sj.ComputedTorque.critically_damped(omega)
    return sj.ComputedTorque(ref, 1.1 * sj.base_parameters(p), Kp=Kp, Kd=Kd), plants


@contextlib.contextmanager
def counting_calls(cls):
    """Counts the calls of `cls.__call__` while it is open (under `jit` every call is a trace of
    the controller), restored after: a measuring harness, not a way to use the class."""
    count, original = [0], cls.__call__

    def counted(self, *args, **kwargs):
        count[0] += 1
        return original(self, *args, **kwargs)

    cls.__call__ = counted
    try:
        yield count
    finally:
        cls.__call__ = original


def simulate_traces(c, plants, run) -> dict:
    """The controller's traces, and the CPU seconds, of tracing one rollout, then one batched
    rollout of the same structure under another `jit`."""
    out = {}
    for name, f in (
        ("one_rollout", lambda c: sj.simulate(sj.default_arm(), c, jnp.zeros(2), jnp.zeros(2), run).q),
        ("batched_again", lambda c: jax.vmap(lambda p: sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), run).q)(plants)),
    ):
        with counting_calls(type(c)) as count:
            cpu = time.process_time()
            jax.jit(f).trace(c)
            out[name] = dict(controller_traces=count[0], trace_cpu_s=time.process_time() - cpu)
    return out


def timed_tune(c, plants, run, steps, mode="auto", lr=0.25):
    traces = dict(tuning.TRACES)
    split = dict(tuning.COMPILE_SECONDS)
    t, cpu = time.perf_counter(), time.process_time()
    with counting_calls(type(c)) as count:
        r = sj.tune(c, plants, LOSS, optax.adam(lr), steps=steps, q0=jnp.zeros(2), run=run, mode=mode)
    wall, cpu = time.perf_counter() - t, time.process_time() - cpu
    traced = {k: v - traces.get(k, 0) for k, v in tuning.TRACES.items() if v != traces.get(k, 0)}
    return r, dict(
        controller_traces=count[0],
        compile_split={k: v - split.get(k, 0.0) for k, v in tuning.COMPILE_SECONDS.items()},
        compile_s=r.compile_seconds,
        wall_s=wall,
        cpu_s=cpu,
        steps_per_s=steps / r.seconds,
        traces=traced,
        final_loss=r.final_loss,
        mode=r.mode,
        parameters=tuning.parameter_count(r.controller),
    )


def by_count(c, plants, run, harmonics, steps):
    """Forward against reverse mode for Fourier feedforwards of `harmonics` harmonics."""
    rows = []
    for n in harmonics:
        ff = sj.FourierFeedforward.zeros(c, n, 2 * np.pi)
        row = dict(harmonics=n, parameters=tuning.parameter_count(ff))
        for mode in ("forward", "reverse"):
            _, row[mode] = timed_tune(ff, plants, run, steps, mode=mode, lr=0.05)
            # again, compiled: the CPU seconds of the steps alone
            _, again = timed_tune(ff, plants, run, steps, mode=mode, lr=0.05)
            row[mode]["step_cpu_s"] = again["cpu_s"] / steps
        rows.append(row)
        f, r = row["forward"], row["reverse"]
        print(
            f"  {row['parameters']:3d} parameters: forward {f['compile_s']:6.2f} s compile"
            f" {f['steps_per_s']:6.1f} steps/s {f['step_cpu_s']:6.3f} CPU s/step | reverse {r['compile_s']:6.2f} s"
            f" compile {r['steps_per_s']:6.1f} steps/s {r['step_cpu_s']:6.3f} CPU s/step",
            flush=True,
        )
    return rows


def eager_runs(t1: float, dt: float) -> dict:
    """Eager `sj.simulate` on the default arm (computed torque, the Slotine-Li adaptive law,
    gravity compensation + PD): the first call's wall seconds, a second call of the same
    structure with other gains and another start state (the program compiled by the first is
    reused: `scarajax._programs`), and the same second call with no program kept (compiled
    anew, as each eager call was before), with XLA's compile seconds of each."""
    from jax._src import monitoring

    from scarajax import _programs

    xla = [0.0]

    def listen(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            xla[0] += duration

    p = sj.default_arm()
    a = sj.base_parameters(p)
    ref = sj.Quintic(jnp.zeros(2), jnp.array([0.6, -0.4]), 0.5 * t1)

    def controllers(k: float):
        return dict(
            computed_torque=sj.ComputedTorque(ref, 1.1 * a, Kp=k * jnp.array([90.0, 70.0]), Kd=jnp.array([18.0, 15.0])),
            adaptive=sj.Adaptive(ref, 0.8 * a, Lambda=5.0 * k, K_D=20.0, Gamma=1.0),
            gravity_pd=sj.GravityPD(sj.SetPoint(jnp.array([0.3, 0.2])), a, Kp=10.0 * k, Kd=2.0),
        )

    def timed(c, q0):
        x0, t = xla[0], time.perf_counter()
        jax.block_until_ready(sj.simulate(p, c, q0, jnp.zeros(2), t1=t1, dt=dt).q)
        return dict(wall_s=time.perf_counter() - t, xla_compile_s=xla[0] - x0)

    first, second = controllers(1.0), controllers(1.5)
    q0, q1 = jnp.zeros(2), jnp.array([0.1, -0.2])
    jax.block_until_ready((first, second, q0, q1))
    out = {}
    monitoring.register_event_duration_secs_listener(listen)
    kept = _programs.PROGRAMS_KEPT
    try:
        for name in first:
            row = dict(first_call=timed(first[name], q0), same_structure=timed(second[name], q1))
            _programs.clear_programs()
            _programs.PROGRAMS_KEPT = 0
            row["same_structure_compiled_anew"] = timed(second[name], q1)
            _programs.PROGRAMS_KEPT = kept
            out[name] = row
    finally:
        _programs.PROGRAMS_KEPT = kept
        monitoring.unregister_event_duration_listener(listen)
    return out


def main(quick: bool = False, out: str | None = None, jax_defaults: bool = False) -> dict:
    path = out_dir("bench_tuning", out)
    B, t1, dt, steps = (4, 1.0, 5e-3, 5) if quick else (16, 1.0, 1e-3, 30)
    run = sj.RunConfig(t1=t1, dt=dt, save_every=5, tau_max=jnp.asarray(TAU_MAX))
    tuning.clear_cache()
    c1, plants1 = case(B, 1, 4.0)
    r1, first = timed_tune(c1, plants1, run, steps)
    rollout_traces = simulate_traces(c1, plants1, run)
    c2, plants2 = case(B, 2, 6.0)
    _, second = timed_tune(c2, plants2, run, steps)
    r3, third = timed_tune(c1, plants1, run, steps)
    same = bool(np.array_equal(r1.loss_history, r3.loss_history))
    r4, reverse = timed_tune(c1, plants1, run, steps, mode="reverse")
    reverse_rel = float(np.max(np.abs(r4.loss_history - r1.loss_history) / np.abs(r1.loss_history)))
    print("forward against reverse by parameter count (Fourier feedforward on the same run):", flush=True)
    _, reverse_again = timed_tune(c1, plants1, run, steps, mode="reverse")
    reverse["step_cpu_s"] = reverse_again["cpu_s"] / steps
    second["step_cpu_s"] = second["cpu_s"] / steps  # the second call compiles nothing
    counts = by_count(c1, plants1, run, (1,) if quick else (1, 2, 4, 8), 3 if quick else STEPS_BY_COUNT)
    eager = eager_runs(0.1, 1e-3)
    results = dict(
        config=dict(
            B=B, t1=t1, dt=dt, save_every=5, steps=steps, tau_max=TAU_MAX, optimizer="adam(0.25)", cpu=_bench.CPU
        ),
        first_call=first,
        second_call=second,
        third_call_same_inputs=third,
        repeat_identical=same,
        first_call_reverse_mode=reverse,
        forward_vs_reverse_loss_max_rel=reverse_rel,  # the first call ran in forward mode
        by_parameter_count=counts,
        rollout_traces=rollout_traces,
        eager_simulate=eager,
        forward_max_parameters=tuning.FORWARD_MAX_PARAMETERS,
        machine=dict(platform=platform.platform(), threads=_bench.threads(), jax=jax.__version__),
    )
    write_json(path / "bench_tuning.json", results)
    print(f"sj.tune, computed torque, B = {B} arms x {int(round(t1 / dt))} RK4 steps of {dt * 1e3:g} ms, float64")
    print(f"{'call':28s} {'compile s':>10s} {'wall s':>8s} {'CPU s':>8s} {'steps/s':>8s}  traces")
    calls = (
        ("first (empty cache)", first),
        ("second (new data)", second),
        ("third (first's inputs)", third),
        ("mode='reverse' (first's)", reverse),
    )
    for name, r in calls:
        print(
            f"{name:28s} {r['compile_s']:10.2f} {r['wall_s']:8.2f} {r['cpu_s']:8.2f} {r['steps_per_s']:8.1f}"
            f"  {r['traces']}"
        )
    print(f"third call's loss history equals the first's: {same}")
    print("eager sj.simulate, 100 RK4 steps of 1 ms (wall s / XLA compile s):")
    for name, r in eager.items():
        print(
            f"  {name:16s} first {r['first_call']['wall_s']:5.2f} / {r['first_call']['xla_compile_s']:5.2f}"
            f"  same structure {r['same_structure']['wall_s']:5.2f} / {r['same_structure']['xla_compile_s']:5.2f}"
            f"  compiled anew {r['same_structure_compiled_anew']['wall_s']:5.2f}"
            f" / {r['same_structure_compiled_anew']['xla_compile_s']:5.2f}"
        )
    print(f"first call's mode: {first['mode']} ({first['parameters']} parameters)")
    print(
        f"CPU s per step: {first['mode']} {second['step_cpu_s']:.3f} (the second call's), reverse"
        f" {reverse['step_cpu_s']:.3f}; compile CPU s (first call's CPU less its steps'): {first['mode']}"
        f" {first['cpu_s'] - second['cpu_s']:.1f}, reverse {reverse['cpu_s'] - reverse_again['cpu_s']:.1f}"
    )
    print(f"reverse mode's loss history against the first's: max relative difference {reverse_rel:.1e}")
    for name, r in (("first", first), ("mode='reverse'", reverse)):
        sp = {k: r["compile_split"].get(k, 0.0) for k in ("trace", "trace_cpu", "xla", "xla_cpu")}
        print(
            f"{name} call's compilation: trace and lowering {sp['trace']:.2f} s ({sp['trace_cpu']:.2f} CPU),"
            f" XLA {sp['xla']:.2f} s ({sp['xla_cpu']:.2f} CPU); controller traced {r['controller_traces']}x"
        )
    for name, r in rollout_traces.items():
        print(f"tracing {name}: controller traced {r['controller_traces']}x, {r['trace_cpu_s']:.2f} CPU s")
    print(f"results in {path}")
    return results


if __name__ == "__main__":
    cli(main, _bench.jax_defaults_option())
