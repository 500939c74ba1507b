"""Gain tuning by gradient through rollouts against random search over the same gain box.

    python experiments/gain_tuning.py [--quick] [--out DIR]

Robust tuning of computed torque (and, in the full run, sliding mode with a boundary layer)
on the default arm: the controller's model is 10 % off, the loss (ISE + 1e-6 effort + 10
overshoot^2 over a quintic move and its settling, torque limits applied) is averaged over a
batch of B plants with +-20 % on every physical parameter and up to 0.5 kg of payload.

- gradient: Adam on the log-gains, `steps` steps; each step simulates the B plants once
  (forward + backward through diffrax);
- random search: log-uniform draws in the same box as the gradient's reachable range
  (`BOX`), evaluated on the same B plants; as many candidates as the gradient took steps + 1,
  so both use the same number of closed-loop rollouts.

Reported: the loss reached against rollouts used for both (a figure and the JSON), wall times,
and the gradient-norm-vs-horizon diagnostic with and without truncated backpropagation.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from _common import cli, out_dir, write_json  # noqa: E402

import scarajax as sj  # noqa: E402
from scarajax.tuning import default_gains, gains_of, population_loss  # noqa: E402

MOVE = dict(q0=(0.0, 0.0), q1=(0.8, -0.6), T=0.5)
HORIZON = 1.0
TAU_MAX = (80.0, 40.0)
LOSS = sj.TrackingError() + 1e-6 * sj.Effort() + 10.0 * sj.Overshoot()
BOXES = {
    "computed_torque": {"Kp": (4.0, 2500.0), "Kd": (1.0, 150.0)},
    "sliding_mode": {"Lambda": (1.0, 50.0), "K": (0.5, 50.0)},
}


def controllers(a_hat):
    ref = sj.Quintic(jnp.asarray(MOVE["q0"]), jnp.asarray(MOVE["q1"]), MOVE["T"])
    Kp, Kd = sj.ComputedTorque.critically_damped(4.0)
    return {
        "computed_torque": sj.ComputedTorque(ref, a_hat, Kp=Kp, Kd=Kd),
        "sliding_mode": sj.SlidingMode(
            ref, a_hat, Lambda=jnp.array([2.0, 2.0]), K=jnp.array([1.0, 1.0]), boundary_layer=0.05
        ),
    }


def main(quick: bool = False, out: str | None = None) -> dict:
    path = out_dir("gain_tuning", out)
    B, steps, dt = (4, 8, 5e-3) if quick else (16, 60, 1e-3)
    names = ["computed_torque"] if quick else ["computed_torque", "sliding_mode"]
    p = sj.default_arm()
    a_hat = sj.base_parameters(p) * 1.10
    plants = sj.sample_plants(p, sj.Uncertainty.all(0.2, payload_max=0.5), jax.random.key(1), B)
    kw = dict(t1=HORIZON, dt=dt, save_every=5, tau_max=jnp.asarray(TAU_MAX))
    q0 = jnp.asarray(MOVE["q0"])
    results = dict(config=dict(B=B, steps=steps, dt=dt, horizon=HORIZON, loss="ISE + 1e-6 effort + 10 overshoot^2"))
    fig, axes = plt.subplots(1, len(names), figsize=(6 * len(names), 4), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        c = controllers(a_hat)[name]
        t0 = time.perf_counter()
        g = sj.tune(c, plants, LOSS, optax.adam(0.25), steps=steps, q0=q0, **kw)
        g_wall = time.perf_counter() - t0
        t0 = time.perf_counter()
        rs = sj.random_search(
            c, plants, LOSS, BOXES[name], steps + 1, jax.random.key(2), q0=q0, batch_size=min(16, steps + 1), **kw
        )
        rs_wall = time.perf_counter() - t0
        best_g = np.minimum.accumulate(g.loss_history)
        # the gradient's tuned gains checked on fresh plants (not those tuned on)
        fresh = sj.sample_plants(p, sj.Uncertainty.all(0.2, payload_max=0.5), jax.random.key(99), 4 * B)
        # one batched evaluation of the three gain sets, compiled once (a plain batch_loss per
        # controller outside jit compiled the rollout anew for each)
        ctrls = {"initial": c, "gradient": g.controller, "random_search": rs.controller}
        values = {n: jnp.stack([gains_of(k, (n,))[n] for k in ctrls.values()]) for n in default_gains(c)}
        held = population_loss(c, fresh, LOSS, values, q0=q0, **kw)
        held_out = {k: float(v) for k, v in zip(ctrls, held, strict=True)}
        results[name] = dict(
            initial_loss=g.initial_loss,
            gradient=dict(
                final_loss=g.final_loss,
                gains={k: np.asarray(v).tolist() for k, v in g.gains.items()},
                rollouts=g.rollouts,
                wall_s=g_wall,
                compile_s=g.compile_seconds,
                steps_per_s=steps / g.seconds,
                loss_history=best_g.tolist(),
                rollouts_history=g.rollouts_history.tolist(),
            ),
            random_search=dict(
                final_loss=rs.final_loss,
                gains={k: np.asarray(v).tolist() for k, v in rs.gains.items()},
                rollouts=rs.rollouts,
                wall_s=rs_wall,
                compile_s=rs.compile_seconds,
                loss_history=rs.loss_history.tolist(),
                rollouts_history=rs.rollouts_history.tolist(),
            ),
            held_out_loss=held_out,
            gradient_over_random_search=g.final_loss / rs.final_loss,
        )
        ax.semilogy(g.rollouts_history, best_g, "o-", ms=3, label="gradient (Adam)")
        ax.semilogy(rs.rollouts_history, rs.loss_history, "s-", ms=3, label="random search")
        ax.set_xlabel("closed-loop rollouts")
        ax.set_ylabel(f"best loss (mean over {B} perturbed arms)")
        ax.set_title(name.replace("_", " "))
        ax.legend()
    fig.tight_layout()
    fig.savefig(path / "gain_tuning.png", dpi=120)
    plt.close(fig)

    # gradient norm against the horizon, full and truncated backpropagation
    c = controllers(a_hat)["computed_torque"]
    horizons = [0.5, 1.0] if quick else [0.25, 0.5, 1.0, 2.0, 4.0]
    diag_kw = dict(dt=dt, q0=q0, save_every=5, tau_max=jnp.asarray(TAU_MAX), verbose=False)
    full = sj.gradient_norm_vs_horizon(c, p, LOSS, horizons, **diag_kw)
    trunc = sj.gradient_norm_vs_horizon(c, p, LOSS, horizons, truncate=int(round(0.25 / dt)), **diag_kw)
    results["gradient_norm_vs_horizon"] = dict(full=full, truncated_0_25_s=trunc)
    write_json(path / "gain_tuning.json", results)

    print(f"robust tuning over B = {B} perturbed arms, {steps} gradient steps vs {steps + 1} random candidates")
    print(
        f"{'controller':16s} {'initial':>10s} {'gradient':>10s} {'random':>10s} {'rollouts':>9s} {'grad s':>7s} "
        f"{'random s':>8s} {'held-out grad':>13s} {'held-out rand':>13s}"
    )
    for name in names:
        r = results[name]
        print(
            f"{name:16s} {r['initial_loss']:10.4g} {r['gradient']['final_loss']:10.4g} "
            f"{r['random_search']['final_loss']:10.4g} {r['gradient']['rollouts']:9d} {r['gradient']['wall_s']:7.1f} "
            f"{r['random_search']['wall_s']:8.1f} {r['held_out_loss']['gradient']:13.4g} "
            f"{r['held_out_loss']['random_search']:13.4g}"
        )
    print("gradient norm vs horizon (computed torque, nominal arm):")
    print(f"{'T s':>6s} {'loss':>11s} {'|grad| full':>12s} {'|grad| truncated 0.25 s':>24s}")
    for T, v, n1, n2 in zip(full["horizon"], full["loss"], full["grad_norm"], trunc["grad_norm"], strict=True):
        print(f"{T:6.2f} {v:11.4g} {n1:12.4g} {n2:24.4g}")
    print(f"results in {path}")
    return results


if __name__ == "__main__":
    cli(main)
