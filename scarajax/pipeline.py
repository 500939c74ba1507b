r"""The demo pipeline behind `scarajax demo`: the toolkit's main job on the built-in default arm.

1. **Excitation experiment.** The default arm tracks a Fourier excitation under computed
   torque whose model is 10 % off, as digital control at 1 kHz with the torque held over each
   sample; the log is measured with 2^16-count encoders and 1 % torque noise.
2. **Identification.** The base parameters by least squares (derivatives from the
   Savitzky-Golay filter) and by output-error fitting through diffrax rollouts.
3. **Gain tuning.** Computed-torque gains for a point-to-point move, tuned by gradient
   descent through rollouts *of the identified model* (the true arm is not used), starting
   from slow critically damped gains. A controller whose model equals the simulated plant
   makes the error dynamics exactly linear and, from a zero initial error, identically zero
   whatever the gains, so there is nothing to tune on the identified model alone: the
   gains are tuned for the model error, over a batch of models drawn around the identified
   one (every base parameter within +-20 %, physically consistent draws only).
4. **Monte Carlo robustness.** The untuned and the tuned controller (both with the identified
   model) on the same draws of perturbed true arms (relative uncertainty on every physical
   parameter and a payload at the tip).

Everything lands in one directory: `report.md` (tables), `results.json` (every number of the
report, and more), and PNG figures. The numbers of the report are formatted from the same
dictionary that is written as `results.json`.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array

from .control import ComputedTorque
from .excitation import excitation_experiment as _excitation
from .excitation import regressor_condition
from .files import atomic_path, write_atomic
from .files import jsonable as _jsonable
from .identification import identify
from .losses import Effort, Overshoot, TrackingError
from .montecarlo import monte_carlo
from .params import BASE_PARAMETER_NAMES, base_parameters, default_arm
from .provenance import provenance
from .simulation import simulate
from .tracking import tracking_error
from .trajectories import Quintic
from .tuning import batch_loss, tune
from .uncertainty import Uncertainty, models_around, with_payload

# Settings of the two sizes of the demo. Quick: about a minute on a 2-core CPU.
SETTINGS: dict[str, dict[str, Any]] = {
    "quick": dict(
        log_seconds=4.0,
        oe_steps=None,  # the library default (a few Levenberg-Marquardt iterations from LS)
        tune_steps=25,
        tune_models=8,
        tune_dt=2e-3,
        tune_save_every=5,
        mc_n=256,
        mc_dt=2e-3,
        mc_chunk=256,
    ),
    "full": dict(
        log_seconds=10.0,
        oe_steps=None,
        tune_steps=80,
        tune_models=32,
        tune_dt=1e-3,
        tune_save_every=5,
        mc_n=10_000,
        mc_dt=1e-3,
        mc_chunk=2048,
    ),
}
LOG_DT = 1e-3  # 1 kHz control and logging
COUNTS = 2**16  # encoder counts per revolution
TORQUE_NOISE = 0.01  # relative torque noise
MODEL_ERROR = 0.10  # the excitation controller's model: every base parameter 10 % high
EXCITATION_OMEGA = 20.0  # computed-torque bandwidth during the excitation (rad/s)
MOVE = dict(q0=(0.0, 0.0), q1=(0.8, -0.6), T=0.5)  # the tuned point-to-point move (rad, s)
HORIZON = 1.0  # tuning and Monte Carlo horizon (s): the move and half a second of settling
UNTUNED_OMEGA = 4.0  # the untuned controller: critically damped at 4 rad/s
TAU_MAX = (80.0, 40.0)  # torque limits of the actuators (N m)
EFFORT_WEIGHT = 1e-6  # loss = ISE + 1e-6 * effort + 10 * overshoot^2
OVERSHOOT_WEIGHT = 10.0
LEARNING_RATE = 0.15  # Adam on the log-gains
UNCERTAINTY = 0.2  # +-20 % on every physical parameter in the Monte Carlo
MODEL_SPREAD = 0.2  # tuning: models drawn with every base parameter within +-20 % of the estimate
PAYLOAD_MAX = 0.5  # kg at the tip
SUCCESS_TOLERANCE = 0.01  # rad: final error below this counts as success


def _log(msg: str, quiet: bool) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def _save(fig, path: Path) -> None:
    """A figure written atomically (a temporary file, then renamed), as every output."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)


def _timed(fn: Callable, *args, **kwargs):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    return out, time.perf_counter() - t0


def excitation_experiment(seconds: float, k_exc: Array, k_meas: Array):
    """Stage 1 with the demo's settings (see [`scarajax.excitation.excitation_experiment`][])."""
    return _excitation(
        seconds,
        k_exc,
        k_meas,
        model_error=MODEL_ERROR,
        omega_c=EXCITATION_OMEGA,
        dt=LOG_DT,
        counts_per_rev=COUNTS,
        torque_noise=TORQUE_NOISE,
    )


def _rel(est, truth) -> np.ndarray:
    est, truth = np.asarray(est), np.asarray(truth)
    return np.abs(est - truth) / np.abs(truth)


def _params(a) -> dict[str, float]:
    return {k: float(v) for k, v in zip(BASE_PARAMETER_NAMES, np.asarray(a), strict=True)}


def run_demo(
    out: str | Path, *, quick: bool = False, seed: int = 0, quiet: bool = False, command: Sequence[str] | None = None
) -> dict:
    """Run the pipeline and write `report.md`, `results.json` and the figures into `out`.

    Needs float64 (`jax.config.update("jax_enable_x64", True)`, as the command line sets).
    `command`: the command line recorded in the provenance (default `sys.argv`).
    Returns the results dictionary (the content of `results.json`).
    """
    if not jax.config.jax_enable_x64:
        raise ValueError("run_demo: needs float64; call jax.config.update('jax_enable_x64', True) first")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mode = "quick" if quick else "full"
    cfg = SETTINGS[mode]
    key = jax.random.key(seed)
    k_exc, k_meas, k_mc, k_models = jax.random.split(key, 4)
    t_total = time.perf_counter()
    timing: dict[str, float] = {}
    p = default_arm()
    a_true = base_parameters(p)

    # 1. excitation experiment ------------------------------------------------------------------
    _log(f"[1/4] excitation experiment: {cfg['log_seconds']:g} s at 1 kHz on the default arm", quiet)
    T = cfg["log_seconds"]
    (exc, traj, ds), timing["excitation_s"] = _timed(excitation_experiment, T, k_exc, k_meas)
    cond = float(regressor_condition(exc, traj.t))
    excitation = dict(
        seconds=T,
        samples=int(ds.n),
        rate_hz=1 / LOG_DT,
        encoder_counts=COUNTS,
        torque_noise=TORQUE_NOISE,
        regressor_condition=cond,
        q_range=[[float(x) for x in np.asarray(traj.q).min(0)], [float(x) for x in np.asarray(traj.q).max(0)]],
        tau_rms=[float(x) for x in np.sqrt(np.mean(np.asarray(traj.tau) ** 2, 0))],
    )
    with atomic_path(out / "excitation_log.csv") as tmp:
        ds.to_csv(tmp)

    # 2. identification ----------------------------------------------------------------------------
    _log("[2/4] identification: least squares, then output error from the LS estimate", quiet)
    ls, timing["least_squares_s"] = _timed(identify, ds, "least_squares")
    oe, timing["output_error_s"] = _timed(identify, ds, "output_error", steps=cfg["oe_steps"])  # starts at LS
    ident = dict(truth=_params(a_true))
    for name, r in (("least_squares", ls), ("output_error", oe)):
        ident[name] = dict(
            a=_params(r.a),
            std=_params(r.std),
            rel_error=_params(_rel(r.a, a_true)),
            max_rel_error=float(_rel(r.a, a_true).max()),
            consistent=bool(r.consistent),
            condition_number=float(r.condition_number),
        )
    a_hat = oe.a if bool(oe.consistent) and np.all(np.isfinite(np.asarray(oe.a))) else ls.a
    ident["model_used"] = "output_error" if a_hat is oe.a else "least_squares"

    # 3. tuning on the identified model ---------------------------------------------------------------
    _log(
        f"[3/4] tuning computed-torque gains through rollouts of the identified model ({cfg['tune_steps']} steps)",
        quiet,
    )
    move = Quintic(jnp.asarray(MOVE["q0"]), jnp.asarray(MOVE["q1"]), MOVE["T"])
    Kp0, Kd0 = ComputedTorque.critically_damped(UNTUNED_OMEGA)
    ct0 = ComputedTorque(move, a_hat, Kp=Kp0, Kd=Kd0)
    loss = TrackingError() + EFFORT_WEIGHT * Effort() + OVERSHOOT_WEIGHT * Overshoot()
    sim_kw = dict(t1=HORIZON, dt=cfg["tune_dt"], save_every=cfg["tune_save_every"], tau_max=jnp.asarray(TAU_MAX))
    history = []

    def progress(k, value, gnorm):
        history.append(value)
        if not quiet and (k % 5 == 0 or k == cfg["tune_steps"]):
            print(f"      step {k:3d}  loss {value:.4e}  |grad| {gnorm:.3e}", file=sys.stderr, flush=True)

    q_start = jnp.asarray(MOVE["q0"])
    models = models_around(a_hat, MODEL_SPREAD, cfg["tune_models"], k_models)
    tr = tune(
        ct0,
        models,
        loss,
        optax.adam(LEARNING_RATE),
        steps=cfg["tune_steps"],
        q0=q_start,
        progress=progress,
        **sim_kw,
    )
    ct1 = tr.controller
    # the same loss on the true arm (which tuning never saw)
    on_true_arm = eqx.filter_jit(lambda c: batch_loss(c, p, loss, q_start, jnp.zeros(2), **sim_kw))  # one compile
    true_loss = {name: float(on_true_arm(c)) for name, c in (("untuned", ct0), ("tuned", ct1))}
    tuning = dict(
        loss="ISE + 1e-6 effort + 10 overshoot^2",
        models=f"{cfg['tune_models']} models, every base parameter within +-{MODEL_SPREAD:.0%} of the estimate",
        horizon_s=HORIZON,
        dt=cfg["tune_dt"],
        steps=cfg["tune_steps"],
        optimizer=f"adam({LEARNING_RATE}) on log-gains",
        untuned_gains=dict(Kp=np.asarray(Kp0).tolist(), Kd=np.asarray(Kd0).tolist()),
        tuned_gains={k: np.asarray(v).tolist() for k, v in tr.gains.items()},
        initial_loss_models=float(tr.initial_loss),
        final_loss_models=float(tr.final_loss),
        loss_on_true_arm=true_loss,
        loss_history=[float(x) for x in tr.loss_history],
        grad_norm_history=[float(x) for x in tr.grad_norm_history],
        compile_s=float(tr.compile_seconds),
        seconds=float(tr.seconds),
    )
    timing["tuning_s"] = tr.compile_seconds + tr.seconds

    # 4. Monte Carlo -------------------------------------------------------------------------------------
    _log(
        f"[4/4] Monte Carlo: {cfg['mc_n']} perturbed arms (+-{UNCERTAINTY:.0%}, payload up to {PAYLOAD_MAX} kg)", quiet
    )
    unc = Uncertainty.all(UNCERTAINTY, payload_max=PAYLOAD_MAX)
    t0 = time.perf_counter()
    mc = monte_carlo(
        {"untuned": ct0, "tuned": ct1},
        p,
        unc,
        cfg["mc_n"],
        k_mc,
        t1=HORIZON,
        dt=cfg["mc_dt"],
        q0=q_start,
        chunk_size=cfg["mc_chunk"],
        tau_max=jnp.asarray(TAU_MAX),
        tolerance=SUCCESS_TOLERANCE,
        progress=not quiet,
    )
    timing["monte_carlo_s"] = time.perf_counter() - t0
    robustness = dict(
        n=cfg["mc_n"],
        uncertainty=f"+-{UNCERTAINTY:.0%} uniform on l1 l2 d1 d2 m1 m2 I1 I2 D1 D2, payload U[0, {PAYLOAD_MAX}] kg",
        horizon_s=HORIZON,
        dt=cfg["mc_dt"],
        tolerance_rad=SUCCESS_TOLERANCE,
        **{name: r.as_dict()["summary"] for name, r in mc.items()},
    )
    timing["total_s"] = time.perf_counter() - t_total

    results = dict(
        mode=mode,
        seed=seed,
        arm=dict(physical={k: float(v) for k, v in p.as_dict().items()}, base=_params(a_true)),
        excitation=excitation,
        identification=ident,
        tuning=tuning,
        monte_carlo=robustness,
        timing=timing,
        jax=dict(version=jax.__version__, backend=jax.default_backend(), devices=len(jax.devices())),
        provenance=provenance(
            command=command,
            seed=seed,
            used=dict(
                controller="computed_torque",
                gains=tuning["tuned_gains"],
                model=dict(source=f"identified by {ident['model_used']}", a=_params(a_hat)),
            ),
        ),
    )
    figures = _figures(out, traj, ds, ident, tr, ct0, ct1, p, sim_kw, q_start, mc)
    results["figures"] = figures
    write_atomic(out / "results.json", json.dumps(_jsonable(results), indent=2))
    write_atomic(out / "report.md", report(results))
    _log(
        f"done in {timing['total_s']:.1f} s: {out / 'report.md'}, {out / 'results.json'}, {len(figures)} figures", quiet
    )
    return results


# --- the report ------------------------------------------------------------------------------------


def _f(x, spec=".4g") -> str:
    return "n/a" if x is None else format(x, spec)


def report(results: dict) -> str:
    """`report.md` from the results dictionary (every number comes from it)."""
    ex, idn, tu, mc, tm = (results[k] for k in ("excitation", "identification", "tuning", "monte_carlo", "timing"))
    lines = [
        f"# scarajax demo report ({results['mode']} run, seed {results['seed']})",
        "",
        "The built-in default arm (vertical plane, gravity), from an excitation experiment to a",
        "robustness test of tuned computed-torque control. Every number here is in `results.json`.",
        "",
        "## 1. Excitation experiment",
        "",
        f"- {ex['seconds']:g} s at {ex['rate_hz']:g} Hz ({ex['samples']} samples), Fourier excitation under computed",
        "  torque with a model 10 % off, torque held over each sample",
        f"- measured with {ex['encoder_counts']}-count encoders and {ex['torque_noise']:.0%} torque noise",
        f"- condition number of the column-scaled regressor: {_f(ex['regressor_condition'])}",
        "- the log: `excitation_log.csv` (columns t,q1,q2,tau1,tau2; reload with `Dataset.from_csv`)",
        "",
        "## 2. Identification of a = [M12, m11, m22, D1, D2, g1, g2]",
        "",
        "| parameter | truth | least squares | rel. error | output error | rel. error |",
        "|---|---|---|---|---|---|",
    ]
    ls, oe = idn["least_squares"], idn["output_error"]
    for k in BASE_PARAMETER_NAMES:
        lines.append(
            f"| {k} | {idn['truth'][k]:.6g} | {ls['a'][k]:.6g} +- {_f(ls['std'][k], '.2g')} | {ls['rel_error'][k]:.2%} "
            f"| {oe['a'][k]:.6g} +- {_f(oe['std'][k], '.2g')} | {oe['rel_error'][k]:.2%} |"
        )
    lines += [
        "",
        f"Worst relative error: least squares {ls['max_rel_error']:.2%}, output error {oe['max_rel_error']:.2%}. "
        f"Physically consistent: LS {'yes' if ls['consistent'] else 'NO'}, OE {'yes' if oe['consistent'] else 'NO'}. "
        f"The controller below uses the {idn['model_used'].replace('_', ' ')} estimate.",
        "",
        "## 3. Gain tuning through rollouts of the identified model",
        "",
        f"Loss: {tu['loss']} over {tu['horizon_s']:g} s (a quintic move from (0, 0) to (0.8, -0.6) rad in 0.5 s, "
        f"torque limits applied), averaged over {tu['models']}; {tu['steps']} steps of {tu['optimizer']}. "
        "The controller's model is the identified estimate throughout; the true arm is used only to evaluate.",
        "",
        "| | Kp | Kd | loss over the identified models | loss on the true arm |",
        "|---|---|---|---|---|",
        f"| untuned | {_vec(tu['untuned_gains']['Kp'])} | {_vec(tu['untuned_gains']['Kd'])} | "
        f"{_f(tu['initial_loss_models'])} | {_f(tu['loss_on_true_arm']['untuned'])} |",
        f"| tuned | {_vec(tu['tuned_gains']['Kp'])} | {_vec(tu['tuned_gains']['Kd'])} | "
        f"{_f(tu['final_loss_models'])} | {_f(tu['loss_on_true_arm']['tuned'])} |",
        "",
        "## 4. Monte Carlo robustness on the true arm",
        "",
        f"{mc['n']} draws: {mc['uncertainty']}; success = not diverged and final error < {mc['tolerance_rad']:g} rad "
        f"after {mc['horizon_s']:g} s. Computed torque has no integral action: an error in the model's gravity "
        "terms leaves a steady-state error of about (g error) / (M Kp), so under this uncertainty few runs reach "
        "the tolerance; higher tuned gains shrink that error.",
        "",
        "| controller | success rate | diverged | RMS error median | RMS error 95 % | max error 95 % | "
        "final error 95 % | peak torque 95 % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in ("untuned", "tuned"):
        s = mc[name]
        m = s["metrics"]
        lines.append(
            f"| {name} | {s['success_rate']:.1%} | {s['n_diverged']} | {_f(m['rms_error']['q50'])} rad | "
            f"{_f(m['rms_error']['q95'])} rad | {_f(m['max_error']['q95'])} rad | {_f(m['final_error']['q95'])} rad | "
            f"{_f(m['peak_torque']['q95'])} N m |"
        )
    lines += [
        "",
        "## Timing (s)",
        "",
        "| stage | seconds |",
        "|---|---|",
        *[f"| {k.removesuffix('_s').replace('_', ' ')} | {v:.1f} |" for k, v in tm.items()],
        "",
        "## Figures",
        "",
        *[f"- `{f}`" for f in results.get("figures", [])],
        "",
    ]
    return "\n".join(lines)


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:.3g}" for x in np.atleast_1d(v)) + ")"


# --- figures ---------------------------------------------------------------------------------------


def _figures(out, traj, ds, ident, tr, ct0, ct1, p, sim_kw, q_start, mc) -> list[str]:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    names = []

    fig, ax = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    t = np.asarray(ds.t)
    ax[0].plot(t, np.asarray(ds.q))
    ax[0].set_ylabel("q (rad)")
    ax[0].legend(["q1", "q2"])
    ax[1].plot(t, np.asarray(ds.tau), lw=0.6)
    ax[1].set_ylabel("measured tau (N m)")
    ax[1].set_xlabel("t (s)")
    fig.suptitle("excitation log (2^16-count encoders, 1 % torque noise)")
    fig.tight_layout()
    _save(fig, out / "excitation.png")
    plt.close(fig)
    names.append("excitation.png")

    fig, ax = plt.subplots(figsize=(8, 4))
    x = np.arange(len(BASE_PARAMETER_NAMES))
    for off, name, color in ((-0.15, "least_squares", "C0"), (0.15, "output_error", "C1")):
        r = ident[name]
        truth = np.array([ident["truth"][k] for k in BASE_PARAMETER_NAMES])
        ratio = np.array([r["a"][k] for k in BASE_PARAMETER_NAMES]) / truth
        err = (
            2
            * np.array([r["std"][k] if r["std"][k] is not None else np.nan for k in BASE_PARAMETER_NAMES])
            / np.abs(truth)
        )
        ax.errorbar(
            x + off, ratio, yerr=err, fmt="o", color=color, capsize=3, label=f"{name.replace('_', ' ')} (+-2 std)"
        )
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xticks(x, BASE_PARAMETER_NAMES)
    ax.set_ylabel("estimate / truth")
    ax.legend()
    ax.set_title("identified base parameters")
    fig.tight_layout()
    _save(fig, out / "identification.png")
    plt.close(fig)
    names.append("identification.png")

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].semilogy(tr.loss_history, "o-", ms=3)
    ax[0].set_xlabel("step")
    ax[0].set_ylabel("loss (identified models)")
    ax[0].set_title("gain tuning")
    # the tracking error on one perturbed arm (heavier links, a payload), where the gains matter
    bad = with_payload(p.replace(m1=p.m1 * 1.2, m2=p.m2 * 1.2, I1=p.I1 * 1.2, I2=p.I2 * 1.2), PAYLOAD_MAX)
    move_on_bad = eqx.filter_jit(lambda c: simulate(bad, c, q_start, jnp.zeros(2), **sim_kw))  # one compile
    for c, style, label in ((ct0, "--", "untuned"), (ct1, "-", "tuned")):
        run = move_on_bad(c)
        e = np.asarray(tracking_error(run))
        ax[1].plot(np.asarray(run.t), e, style, label=[f"e1 {label}", f"e2 {label}"])
    ax[1].set_xlabel("t (s)")
    ax[1].set_ylabel("q - q_d (rad)")
    ax[1].legend(fontsize=7)
    ax[1].set_title(f"the move on an arm with +20 % link mass and a {PAYLOAD_MAX} kg payload")
    fig.tight_layout()
    _save(fig, out / "tuning.png")
    plt.close(fig)
    names.append("tuning.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    allv = np.concatenate([np.asarray(r.samples["rms_error"]) for r in mc.values()])
    allv = allv[np.isfinite(allv) & (allv > 0)]
    bins = np.geomspace(allv.min(), allv.max(), 40) if allv.size else 20
    for name, r in mc.items():
        v = np.asarray(r.samples["rms_error"])
        ax.hist(v[np.isfinite(v)], bins=bins, alpha=0.6, label=f"{name} (success {r.summary['success_rate']:.0%})")
    ax.set_xscale("log")
    ax.set_xlabel("RMS tracking error (rad)")
    ax.set_ylabel("draws")
    ax.set_title("Monte Carlo on perturbed true arms")
    ax.legend()
    fig.tight_layout()
    _save(fig, out / "monte_carlo.png")
    plt.close(fig)
    names.append("monte_carlo.png")
    return names
