"""Throughput of batched rollouts: sample-steps per second (batch size x steps / wall time).

    python experiments/bench_throughput.py [--quick] [--out DIR] [--mjx | --no-mjx]

Engines, all float64, RK4 at dt = 1 ms, on the same B random arms and initial states:

- (a) passive: `sj.simulate_batch`, `jax.vmap(sj.simulate)`, a hand-written `vmap` + `lax.scan`
  RK4 with the textbook `jnp.sin`/`jnp.cos` dynamics (calibration against earlier
  measurements), the same written on per-component `(B,)` arrays with scarajax's vectorized
  `sincos` (what the library's batched path could at best reach), `mujoco.rollout` (all
  threads, one `MjData` per thread reused, model creation timed separately and excluded) and
  MJX (`jax.vmap` of `mjx.step` in a `lax.scan`, the models batched over the fields that vary
  between arms, MuJoCo's RK4 integrator);
- (b) closed loop: computed torque and Slotine-Li adaptive control on the same batch;
- (c) forward + backward: `jax.value_and_grad` of a tracking loss w.r.t. the CT gains, with
  simulate_batch's default adjoint (at B = 8192 over its every-step budget: diffrax's recursive
  checkpointing) and, in the full run, with a
  checkpoint at every step.

Each timing is the best of a few repeats after a warm-up call (compile time reported apart),
with `block_until_ready`. The machine is shared, so compare engines by the ratios of one run.
quick=True: B = 256, 200 steps, one repeat, MJX left out (pass mjx=True / --mjx to include it);
full: B = 8192, 1000 steps, three repeats.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _bench import CPU, jax_defaults_option, mjx_batch, mujoco_rollout, peak_rss_mib, run_jax, threads  # noqa: E402
from _common import cli, option, out_dir, write_json  # noqa: E402

import scarajax as sj  # noqa: E402

DT = 1e-3


# --------------------------------------------------------------------------------------------
# Hand-written references (independent of scarajax's simulation code).


def _hand_accel(a, q, qd):
    """Passive joint accelerations of one arm, the textbook way (jnp.sin/jnp.cos, 2-vectors)."""
    M12, m11, m22, D1, D2, g1, g2 = (a[i] for i in range(7))
    s2, c2 = jnp.sin(q[1]), jnp.cos(q[1])
    c1, c12 = jnp.cos(q[0]), jnp.cos(q[0] + q[1])
    M = jnp.array([[2 * M12 * c2 + m11, M12 * c2 + m22], [M12 * c2 + m22, m22]])
    h = jnp.stack([-M12 * s2 * (qd[1] ** 2 + 2 * qd[0] * qd[1]), M12 * s2 * qd[0] ** 2])
    b = -(h + jnp.stack([D1, D2]) * qd + jnp.stack([g1 * c1 + g2 * c12, g2 * c12]))
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    return jnp.stack([M[1, 1] * b[0] - M[0, 1] * b[1], M[0, 0] * b[1] - M[1, 0] * b[0]]) / det


def _hand_rk4(a, q0, qd0, n_steps: int):
    """vmap over arms of a lax.scan of classical RK4 steps."""
    h = DT

    def one(a, q, qd):
        def step(y, _):
            q, v = y
            k1q, k1v = v, _hand_accel(a, q, v)
            k2q, k2v = v + h / 2 * k1v, _hand_accel(a, q + h / 2 * k1q, v + h / 2 * k1v)
            k3q, k3v = v + h / 2 * k2v, _hand_accel(a, q + h / 2 * k2q, v + h / 2 * k2v)
            k4q, k4v = v + h * k3v, _hand_accel(a, q + h * k3q, v + h * k3v)
            q1 = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
            v1 = v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
            return (q1, v1), None

        return jax.lax.scan(step, (q, qd), None, length=n_steps)[0]

    return jax.vmap(one)(a, q0, qd0)


def _hand_rk4_soa(a, q0, qd0, n_steps: int):
    """The same RK4 on per-component (B,) arrays with scarajax's vectorized float64 sincos."""
    from scarajax._trig import sincos

    h = DT
    M12, m11, m22, D1, D2, g1, g2 = (a[:, i] for i in range(7))

    def f(y):
        q1, q2, v1, v2 = y
        s1, c1 = sincos(q1)
        s2, c2 = sincos(q2)
        c12 = c1 * c2 - s1 * s2
        b1 = M12 * s2 * (v2 * v2 + 2 * v1 * v2) - D1 * v1 - g1 * c1 - g2 * c12
        b2 = -M12 * s2 * v1 * v1 - D2 * v2 - g2 * c12
        A, Bm = 2 * M12 * c2 + m11, M12 * c2 + m22
        det = A * m22 - Bm * Bm
        return v1, v2, (m22 * b1 - Bm * b2) / det, (A * b2 - Bm * b1) / det

    def step(y, _):
        def shift(k, c):
            return tuple(x + c * d for x, d in zip(y, k, strict=True))

        k1 = f(y)
        k2 = f(shift(k1, h / 2))
        k3 = f(shift(k2, h / 2))
        k4 = f(shift(k3, h))
        return tuple(x + h / 6 * (p + 2 * q + 2 * r + s) for x, p, q, r, s in zip(y, k1, k2, k3, k4, strict=True)), None

    y = jax.lax.scan(step, (q0[:, 0], q0[:, 1], qd0[:, 0], qd0[:, 1]), None, length=n_steps)[0]
    return jnp.stack(y[:2], 1), jnp.stack(y[2:], 1)


# --------------------------------------------------------------------------------------------
# MuJoCo and MJX.


def _mjx(models, q0, qd0, n_steps: int, repeats: int, results: dict):
    from mujoco import mjx

    fields, model_of, d0 = mjx_batch(models)

    def roll(fields, q0, qd0):
        d = jax.vmap(lambda q, v: d0.replace(qpos=q, qvel=v))(q0, qd0)
        step = jax.vmap(lambda f, d: mjx.step(model_of(f), d))
        d = jax.lax.scan(lambda d, _: (step(fields, d), None), d, None, length=n_steps)[0]
        return d.qpos, d.qvel

    out = run_jax(
        "mjx",
        roll,
        (fields, q0, qd0),
        len(models) * n_steps,
        1,  # one timed call after the warm-up: on CPU a full-size call takes minutes
        results,
        batching=f"models batched by jax.vmap over the mjx.Model fields that vary: {sorted(fields)}",
        dtype=str(d0.qpos.dtype),
    )
    return out


# --------------------------------------------------------------------------------------------


def main(quick: bool = False, out: str | None = None, mjx: bool | None = None, jax_defaults: bool = False) -> dict:
    """`mjx`: include MJX (default: not in quick mode, where its ~20 s CPU compile alone would
    take a third of the minute the quick run is meant to fit in)."""
    mjx = not quick if mjx is None else mjx
    path = out_dir("bench_throughput", out)
    B, n_steps, repeats = (256, 200, 1) if quick else (8192, 1000, 3)
    t1 = n_steps * DT
    n = B * n_steps
    P = sj.random_arm(jax.random.key(0), (B,))
    a = sj.base_parameters(P)
    rng = np.random.default_rng(0)
    q0 = rng.uniform(-np.pi, np.pi, (B, 2))
    qd0 = rng.uniform(-1.0, 1.0, (B, 2))
    passive, closed, grad = {}, {}, {}

    # (a) passive
    def ours(P, q0, qd0):
        tr = sj.simulate_batch(P, None, q0, qd0, t1=t1, dt=DT, save_every=n_steps, in_axes=(0, None, 0, 0))
        return tr.q[:, -1], tr.qd[:, -1], tr.diverged

    def vmapped(P, q0, qd0):
        tr = jax.vmap(lambda p, x, v: sj.simulate(p, None, x, v, t1=t1, dt=DT, save_every=n_steps))(P, q0, qd0)
        return tr.q[:, -1], tr.qd[:, -1], tr.diverged

    q_ours, qd_ours, div = run_jax("scarajax.simulate_batch", ours, (P, q0, qd0), n, repeats, passive)
    q_vm, _, _ = run_jax("jax.vmap(scarajax.simulate)", vmapped, (P, q0, qd0), n, repeats, passive)
    q_hand, _ = run_jax(
        "hand_rk4_vmap_scan", lambda a, x, v: _hand_rk4(a, x, v, n_steps), (a, q0, qd0), n, repeats, passive
    )
    q_soa, _ = run_jax(
        "hand_rk4_soa_sincos", lambda a, x, v: _hand_rk4_soa(a, x, v, n_steps), (a, q0, qd0), n, repeats, passive
    )
    q_mj, qd_mj, models = mujoco_rollout(P, q0, qd0, n_steps, repeats, passive, dt=DT)
    if mjx:
        q_mjx, _ = _mjx(models, q0, qd0, n_steps, repeats, passive)
    else:
        passive["mjx"] = dict(sample_steps_per_s=None, skipped="not run (quick mode; main(..., mjx=True) runs it)")
    agreement = {
        "max_abs_dq_ours_vs_mujoco": float(np.abs(np.asarray(q_ours) - q_mj).max()),
        "max_abs_dqd_ours_vs_mujoco": float(np.abs(np.asarray(qd_ours) - qd_mj).max()),
        "max_abs_dq_vmap_vs_ours": float(np.abs(np.asarray(q_vm) - np.asarray(q_ours)).max()),
        "max_abs_dq_hand_vs_mujoco": float(np.abs(np.asarray(q_hand) - q_mj).max()),
        "max_abs_dq_hand_soa_vs_mujoco": float(np.abs(np.asarray(q_soa) - q_mj).max()),
        "max_abs_dq_mjx_vs_mujoco": float(np.abs(np.asarray(q_mjx) - q_mj).max()) if mjx else None,
        "diverged": int(np.sum(np.asarray(div))),
    }

    # (b) closed loop: a quintic move from the start pose; each arm's model estimate has its
    # masses, inertias and friction up to 10 % off (a physically consistent estimate)
    u = jnp.asarray(1 + 0.1 * rng.uniform(-1, 1, (6, B)))
    P_hat = P.replace(m1=P.m1 * u[0], m2=P.m2 * u[1], I1=P.I1 * u[2], I2=P.I2 * u[3], D1=P.D1 * u[4], D2=P.D2 * u[5])
    a_hat = sj.base_parameters(P_hat)
    qc0 = np.zeros((B, 2)) + rng.uniform(-0.05, 0.05, (B, 2))
    qdc0 = np.zeros((B, 2))
    ref = sj.Quintic(np.zeros(2), np.array([0.8, -0.6]), 0.8 * t1)
    Kp, Kd = sj.ComputedTorque.critically_damped(20.0)
    ct = sj.ComputedTorque(ref, a_hat, Kp=Kp, Kd=Kd)
    ad = sj.Adaptive(ref, a_hat, Lambda=10.0, K_D=5.0, Gamma=0.1)

    def axes_of(c, field):
        axes = jax.tree.map(lambda _: None, c)
        return eqx.tree_at(lambda x: getattr(x, field), axes, 0, is_leaf=lambda x: x is None)

    ct_axes, ad_axes = axes_of(ct, "a_hat"), axes_of(ad, "a_hat0")

    def closed_loop(c, axes):
        def run(P, c, q0, qd0):
            tr = sj.simulate_batch(P, c, q0, qd0, t1=t1, dt=DT, save_every=n_steps, in_axes=(0, axes, 0, 0))
            return tr.q[:, -1], tr.e[:, -1], tr.diverged

        return run

    for name, c, axes in (("computed_torque", ct, ct_axes), ("adaptive", ad, ad_axes)):
        _, e_end, dv = run_jax(name, closed_loop(c, axes), (P, c, qc0, qdc0), n, repeats, closed)
        closed[name].update(final_error_max=float(jnp.abs(e_end).max()), diverged=int(jnp.sum(dv)))

    # (c) gradient of a tracking loss w.r.t. the CT gains (saved every 10 steps for the loss)
    save = 10

    def make_loss(adjoint=None):
        def loss(Kp, Kd, P, q0, qd0):
            c = eqx.tree_at(lambda c: (c.Kp, c.Kd), ct, (Kp, Kd))
            tr = sj.simulate_batch(
                P, c, q0, qd0, t1=t1, dt=DT, save_every=save, in_axes=(0, ct_axes, 0, 0), adjoint=adjoint
            )
            return jnp.mean(jnp.sum(tr.e**2, axis=(-1, -2)))

        return loss

    loss = make_loss()  # diffrax's default recursive checkpointing (simulate's default)
    largs = (Kp, Kd, P, qc0, qdc0)
    run_jax("forward", loss, largs, n, repeats, grad, save_every=save)
    _, (g_kp, g_kd) = run_jax("forward_backward", jax.value_and_grad(loss, argnums=(0, 1)), largs, n, repeats, grad)
    grad["forward_backward"]["grad_finite"] = bool(np.all(np.isfinite(np.asarray(g_kp))) and np.all(np.isfinite(g_kd)))
    # a check of the gradient: central difference in Kp[0]
    f_loss, eps = jax.jit(loss), 1e-3
    fd = (f_loss(Kp.at[0].add(eps), *largs[1:]) - f_loss(Kp.at[0].add(-eps), *largs[1:])) / (2 * eps)
    grad["forward_backward"]["dloss_dKp0"] = float(g_kp[0])
    grad["forward_backward"]["dloss_dKp0_central_difference"] = float(fd)
    if not quick:
        # the same gradient with a checkpoint at every step of a save interval: no recomputation
        # beyond one forward pass, for memory ~ all the steps' states (B x steps x 4 floats)
        every = diffrax.RecursiveCheckpointAdjoint(checkpoints=save + 1)
        run_jax(
            "forward_backward_every_step_checkpointed",
            jax.value_and_grad(make_loss(every), argnums=(0, 1)),
            largs,
            n,
            repeats,
            grad,
            adjoint=f"diffrax.RecursiveCheckpointAdjoint(checkpoints={save + 1})",
        )

    # ratios and goals
    r = {k: v["sample_steps_per_s"] for k, v in passive.items()}
    ours_rate = r["scarajax.simulate_batch"]
    ratios = {
        "ours_over_mujoco_rollout": ours_rate / r["mujoco.rollout"],
        "ours_over_mjx": ours_rate / r["mjx"] if mjx else None,
        "vmap_simulate_over_mujoco_rollout": r["jax.vmap(scarajax.simulate)"] / r["mujoco.rollout"],
        "hand_rk4_over_mujoco_rollout": r["hand_rk4_vmap_scan"] / r["mujoco.rollout"],
        "hand_rk4_soa_over_mujoco_rollout": r["hand_rk4_soa_sincos"] / r["mujoco.rollout"],
        "ours_over_hand_rk4": ours_rate / r["hand_rk4_vmap_scan"],
        "ours_over_hand_rk4_soa": ours_rate / r["hand_rk4_soa_sincos"],
        "ours_over_vmap_simulate": ours_rate / r["jax.vmap(scarajax.simulate)"],
        "computed_torque_over_passive": closed["computed_torque"]["sample_steps_per_s"] / ours_rate,
        "adaptive_over_passive": closed["adaptive"]["sample_steps_per_s"] / ours_rate,
        "gradient_over_forward": grad["forward_backward"]["sample_steps_per_s"] / grad["forward"]["sample_steps_per_s"],
    }
    if "forward_backward_every_step_checkpointed" in grad:
        ratios["gradient_every_step_checkpointed_over_forward"] = (
            grad["forward_backward_every_step_checkpointed"]["sample_steps_per_s"]
            / grad["forward"]["sample_steps_per_s"]
        )
    goals = {
        "ours_over_mujoco_rollout >= 25": ratios["ours_over_mujoco_rollout"] >= 25,
        "closed_loop_over_passive >= 0.5 (computed torque)": ratios["computed_torque_over_passive"] >= 0.5,
        "closed_loop_over_passive >= 0.5 (adaptive)": ratios["adaptive_over_passive"] >= 0.5,
        "gradient_over_forward >= 0.2": ratios["gradient_over_forward"] >= 0.2,
    }
    rss = peak_rss_mib()
    result = dict(
        config=dict(
            quick=quick,
            batch=B,
            steps=n_steps,
            dt=DT,
            dtype="float64",
            repeats=repeats,
            threads=threads(),
            cpu=CPU,
            devices=len(jax.devices()),
            os_cpu_count=os.cpu_count(),
            jax=jax.__version__,
            backend=jax.default_backend(),
            machine=platform.processor() or platform.machine(),
        ),
        passive=passive,
        closed_loop=closed,
        gradient=grad,
        agreement=agreement,
        ratios=ratios,
        goals=goals,
        memory=dict(peak_rss_mib=rss),
    )
    write_json(path / "bench_throughput.json", result)

    print(f"B = {B}, {n_steps} steps of {DT * 1e3:g} ms, float64, {threads()} threads (best of {repeats})")
    print(f"{'engine':40s} {'M sample-steps/s':>17s} {'time s':>8s} {'compile s':>9s} {'XLA temp MiB':>12s}")
    for group in (passive, closed, grad):
        for k, v in group.items():
            if v["sample_steps_per_s"] is None:
                print(f"{k:40s} {v['skipped']}")
                continue
            comp = v.get("compile_s", v.get("model_creation_s", float("nan")))
            temp = (v.get("xla_memory") or {}).get("temp_size_in_bytes")
            temp = "-" if temp is None else f"{temp / 2**20:.1f}"
            print(f"{k:40s} {v['sample_steps_per_s'] / 1e6:17.3f} {v['seconds']:8.3f} {comp:9.2f} {temp:>12s}")
    print("(mujoco.rollout: the last column is model creation, excluded from its rate)")
    for k, v in ratios.items():
        print(f"  {k:48s} {'-' if v is None else f'{v:8.2f}':>8s}")
    for k, v in goals.items():
        print(f"  goal {k:52s} {'met' if v else 'NOT met'}")
    print(f"agreement with mujoco: {agreement}")
    print(f"peak RSS {rss:.0f} MiB; results in {path}")
    return result


if __name__ == "__main__":
    cli(
        main,
        option(
            "--mjx", action=argparse.BooleanOptionalAction, default=None, help="include MJX (default: not with --quick)"
        ),
        jax_defaults_option(),
    )
