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

Everything lands in one directory: `report.md` (the report, showing each figure with a caption
saying what to look at), `report.html` (the same, self-contained: figures embedded), `results.json`
(every number of the report, and more, with the run's provenance), the PNG figures, an animation
of the tuned controller on the true arm (`arm.gif`) and the excitation log. The numbers of the
report are formatted from the same dictionary that is written as `results.json`, by the same
formatters ([`percent`][], [`number`][]) that the command line and the figure legends use.
"""

from __future__ import annotations

import base64
import contextlib
import html
import json
import math
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array

from .animation import animate
from .control import ComputedTorque
from .excitation import excitation_experiment as _excitation
from .excitation import regressor_condition
from .files import atomic_path, write_atomic
from .files import jsonable as _jsonable
from .identification import identify
from .losses import Effort, Overshoot, TrackingError
from .montecarlo import monte_carlo
from .output_error import progress_line, reporting_progress
from .params import BASE_PARAMETER_NAMES, base_parameters, default_arm
from .provenance import provenance
from .simulation import RunConfig, simulate
from .tracking import tracking_error
from .trajectories import Quintic
from .tuning import tune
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
ANIMATION_FPS = 20.0  # the GIF: 21 frames over the 1 s run, 4.5 in at 80 dpi: 80 KB (`scarajax demo --quick`)


def _log(msg: str, quiet: bool) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def _save(fig, path: Path) -> None:
    """A figure written atomically (a temporary file, then renamed), as every output."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)


# The events in which JAX reports the time it spends turning a function into a program: tracing
# to a jaxpr, lowering it to MLIR, and XLA's compilation (a persistent-cache hit skips the last).
COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)


class StageClock:
    """Wall time and compile time of each stage of the demo. Compile time is the time covered by
    JAX's `COMPILE_EVENTS` (from `jax.monitoring`) while the stage ran, so it is measured wherever
    the compilation happens (inside `tune`, `identify` or `monte_carlo`), not estimated. Events
    nest (tracing a function traces the functions it calls, each reported), so the time is the
    length of the union of the events' intervals, never their sum."""

    def __init__(self):
        self.rows: list[dict[str, Any]] = []
        self.intervals: list[tuple[float, float]] = []
        self.active = False

    def _listen(self, event: str, duration: float, **_) -> None:
        if self.active and event in COMPILE_EVENTS:
            end = time.perf_counter()  # an event is reported when it ends
            self.intervals.append((end - duration, end))

    def compile_s(self, lo: float = -math.inf, hi: float = math.inf) -> float:
        """Seconds within `[lo, hi]` covered by at least one compile event."""
        total, reach = 0.0, -math.inf
        for a, b in sorted((max(a, lo), min(b, hi)) for a, b in self.intervals):
            if b <= a:
                continue
            if a > reach:
                total, reach = total + (b - a), b
            elif b > reach:
                total, reach = total + (b - reach), b
        return total

    @contextlib.contextmanager
    def listening(self):
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        self.active = True
        try:
            yield self
        finally:
            self.active = False  # a JAX without the public unregister keeps calling; it is ignored
            unregister = getattr(jax.monitoring, "unregister_event_duration_listener", None)
            if unregister is not None:
                unregister(self._listen)

    @contextlib.contextmanager
    def stage(self, name: str):
        t0 = time.perf_counter()
        yield
        t1 = time.perf_counter()
        self.rows.append(dict(stage=name, seconds=t1 - t0, span=(t0, t1)))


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


# The tuning loss and its three terms, as evaluated on the true arm and on the models.
LOSS_TERMS = ("tracking", "effort", "overshoot")


def _loss_terms(traj) -> dict[str, Array]:
    """The three weighted terms of the demo's loss for one run (their sum is the loss); NaN
    for a run that diverged or whose solver failed (its frozen state would give a number)."""
    failed = traj.diverged | ~traj.solver_ok
    terms = dict(
        tracking=TrackingError()(traj),
        effort=EFFORT_WEIGHT * Effort()(traj),
        overshoot=OVERSHOOT_WEIGHT * Overshoot()(traj),
    )
    return {k: jnp.where(failed, jnp.nan, v) for k, v in terms.items()}


def run_demo(
    out: str | Path,
    *,
    quick: bool = False,
    seed: int = 0,
    quiet: bool = False,
    command: Sequence[str] | None = None,
    started: float | None = None,
) -> dict:
    """Run the pipeline and write `report.md`, `report.html`, `results.json`, the figures and
    the animation into `out`.

    Needs float64 (`jax.config.update("jax_enable_x64", True)`, as the command line sets).
    `command`: the command line recorded in the provenance (default `sys.argv`); `started`:
    the `time.perf_counter()` at which the program started (the command line passes it), so
    that the timing table has a start-up row and its total is the program's.
    Returns the results dictionary (the content of `results.json`).
    """
    if not jax.config.jax_enable_x64:
        raise ValueError("run_demo: needs float64; call jax.config.update('jax_enable_x64', True) first")
    stages = StageClock()
    with stages.listening():
        return _run(Path(out), quick, seed, quiet, command, started, stages)


def _run(out: Path, quick, seed, quiet, command, started, stages: StageClock) -> dict:
    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    mode = "quick" if quick else "full"
    cfg = SETTINGS[mode]
    k_exc, k_meas, k_mc, k_models = jax.random.split(jax.random.key(seed), 4)
    p = default_arm()
    ds, excitation = _excitation_stage(out, cfg, k_exc, k_meas, stages, quiet)
    ident, a_hat = _identification_stage(ds, base_parameters(p), cfg, stages, quiet)
    ct0, tr, runs, tuning = _tuning_stage(p, a_hat, cfg, k_models, stages, quiet)
    mc, robustness = _monte_carlo_stage(p, {"untuned": ct0, "tuned": tr.controller}, cfg, k_mc, stages, quiet)

    _log("figures and the animation ...", quiet)
    with stages.stage("figures and animation"):
        one = {name: jax.tree.map(lambda x: x[0], r) for name, r in runs.items()}  # the true arm
        on_heavy = {name: jax.tree.map(lambda x: x[1], r) for name, r in runs.items()}
        figures = _figures(out, ds, ident, tr, on_heavy, mc)
        animate(
            one["tuned"],
            p,
            out / "arm.gif",
            fps=ANIMATION_FPS,
            title="tuned computed torque on the true arm",
            size=4.5,
            dpi=80,
        )
        figures.append("arm.gif")
    timing = _timing(stages, started, t_start, time.perf_counter())

    results = dict(
        mode=mode,
        seed=seed,
        arm=dict(physical={k: float(v) for k, v in p.as_dict().items()}, base=_params(base_parameters(p))),
        excitation=excitation,
        identification=ident,
        tuning=tuning,
        monte_carlo=robustness,
        timing=timing,
        figures=figures,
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
    write_atomic(out / "results.json", json.dumps(_jsonable(results), indent=2))
    text = report(results)
    write_atomic(out / "report.md", text)
    write_atomic(out / "report.html", markdown_html(text, out, title=f"scarajax demo report ({mode} run)"))
    _log(
        f"done in {timing['total_s']:.1f} s: {out / 'report.md'}, {out / 'report.html'}, {out / 'results.json'}, "
        f"{len(figures)} figures",
        quiet,
    )
    return results


def _excitation_stage(out: Path, cfg: dict, k_exc, k_meas, stages: StageClock, quiet: bool):
    """Stage 1: the excitation experiment, its log written to `excitation_log.csv`."""
    T = cfg["log_seconds"]
    _log(f"[1/4] excitation experiment: {T:g} s at 1 kHz on the default arm", quiet)
    with stages.stage("excitation experiment"):
        exc, traj, ds = jax.block_until_ready(excitation_experiment(T, k_exc, k_meas))
        cond = float(regressor_condition(exc, traj.t))
        with atomic_path(out / "excitation_log.csv") as tmp:
            ds.to_csv(tmp)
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
    return ds, excitation


def _identification_stage(ds, a_true, cfg: dict, stages: StageClock, quiet: bool):
    """Stage 2: least squares, then output error from its estimate; the model tuning uses
    (output error's when it passes every check and is physically consistent and finite, else
    least squares' when it does; if neither does, output error's when consistent, flagged)."""
    _log("[2/4] identification: least squares, then output error from the LS estimate", quiet)
    with stages.stage("least squares"):
        ls = jax.block_until_ready(identify(ds, "least_squares"))
    _log("      compiling the output-error fit (first run only) ...", quiet)

    def progress(k, steps, cost, step):  # each iteration, as it ends
        _log("      " + progress_line("output error", k, steps, cost, step), quiet)

    with stages.stage("output error"), contextlib.nullcontext() if quiet else reporting_progress(progress):
        oe = jax.block_until_ready(identify(ds, "output_error", steps=cfg["oe_steps"]))  # starts at LS
    ident = dict(truth=_params(a_true))
    for name, r in (("least_squares", ls), ("output_error", oe)):
        ident[name] = dict(
            a=_params(r.a),
            std=_params(r.std),
            rel_error=_params(_rel(r.a, a_true)),
            max_rel_error=float(_rel(r.a, a_true).max()),
            consistent=bool(r.consistent),
            condition_number=float(r.condition_number),
            trusted=bool(r.trusted),
            # what stands against it: the checks' findings, and any parameter not identified
            warnings=list(r.warnings)
            + [
                f"{k} not identified by the log"
                for k, ok in zip(BASE_PARAMETER_NAMES, np.asarray(r.identifiable), strict=True)
                if not ok
            ],
        )

    def usable(r):  # a trusted, physically consistent, finite estimate
        return bool(r.trusted) and bool(r.consistent) and bool(np.all(np.isfinite(np.asarray(r.a))))

    # output error's when it passes every check, else least squares' when it does; if neither
    # does, output error's when consistent, and the report says that no estimate was trusted
    if usable(oe) or not usable(ls) and bool(oe.consistent) and np.all(np.isfinite(np.asarray(oe.a))):
        a_hat, ident["model_used"] = oe.a, "output_error"
    else:
        a_hat, ident["model_used"] = ls.a, "least_squares"
    ident["model_trusted"] = usable(oe) if ident["model_used"] == "output_error" else usable(ls)
    return ident, a_hat


def _tuning_stage(p, a_hat, cfg: dict, k_models, stages: StageClock, quiet: bool):
    """Stage 3: computed-torque gains tuned over models around the estimate, then both
    controllers evaluated on the true arm, a heavier arm and each model (one batch each)."""
    _log(
        f"[3/4] tuning computed-torque gains through rollouts of the identified model ({cfg['tune_steps']} steps)",
        quiet,
    )
    a_true = base_parameters(p)
    move = Quintic(jnp.asarray(MOVE["q0"]), jnp.asarray(MOVE["q1"]), MOVE["T"])
    Kp0, Kd0 = ComputedTorque.critically_damped(UNTUNED_OMEGA)
    ct0 = ComputedTorque(move, a_hat, Kp=Kp0, Kd=Kd0)
    loss = TrackingError() + EFFORT_WEIGHT * Effort() + OVERSHOOT_WEIGHT * Overshoot()
    run = RunConfig(t1=HORIZON, dt=cfg["tune_dt"], save_every=cfg["tune_save_every"], tau_max=jnp.asarray(TAU_MAX))

    def progress(k, value, gnorm):
        if not quiet and (k % 5 == 0 or k == cfg["tune_steps"]):
            print(f"      step {k:3d}  loss {number(value)}  |grad| {gnorm:.3e}", file=sys.stderr, flush=True)

    q_start = jnp.asarray(MOVE["q0"])
    _log("      compiling the tuning step (first run only) ...", quiet)
    with stages.stage("tuning"):
        models = models_around(a_hat, MODEL_SPREAD, cfg["tune_models"], k_models)
        adam = optax.adam(LEARNING_RATE)
        tr = tune(ct0, models, loss, adam, steps=cfg["tune_steps"], q0=q_start, progress=progress, run=run)
    ct1 = tr.controller

    # the loss and its terms on the true arm (which tuning never saw), on the heavier arm of the
    # tuning figure, and on each model tuning saw: both controllers in one compiled batch of runs
    # (one program: the tuned controller's gains come out of tuning strongly typed, the untuned
    # one's weakly, and two calls compiled two programs, 3-4 s each, measured)
    @eqx.filter_jit
    def evaluate(cs):
        def one(c, a):
            traj = simulate(a, c, q_start, jnp.zeros(2), run)
            return traj, _loss_terms(traj)

        return jax.vmap(lambda c: jax.vmap(lambda a: one(c, a))(plants))(cs)

    _log("      compiling the evaluation on the true arm and the models ...", quiet)
    with stages.stage("evaluation of the tuned gains"):
        heavy = with_payload(p.replace(m1=p.m1 * 1.2, m2=p.m2 * 1.2, I1=p.I1 * 1.2, I2=p.I2 * 1.2), PAYLOAD_MAX)
        plants = jnp.concatenate([a_true[None], base_parameters(heavy)[None], models])
        both = jax.block_until_ready(evaluate(jax.tree.map(lambda x, y: jnp.stack([x, y]), ct0, ct1)))
        runs, terms = {}, {}
        for i, name in enumerate(("untuned", "tuned")):
            runs[name], terms[name] = jax.tree.map(lambda x, i=i: x[i], both)
    evaluation = {}
    for name in ("untuned", "tuned"):
        t = {k: np.asarray(v, np.float64) for k, v in terms[name].items()}
        evaluation[name] = dict(
            true_arm={k: float(v[0]) for k, v in t.items()},
            models_mean={k: float(v[2:].mean()) for k, v in t.items()},
            true_arm_max_error_rad=float(np.max(np.abs(np.asarray(tracking_error(runs[name]))[0]))),
        )
        for where in ("true_arm", "models_mean"):
            evaluation[name][where]["total"] = sum(evaluation[name][where][k] for k in LOSS_TERMS)
    tuning = dict(
        loss="ISE + 1e-6 effort + 10 overshoot^2",
        models=f"{cfg['tune_models']} models, every base parameter within +-{percent(MODEL_SPREAD)} of the estimate",
        n_models=cfg["tune_models"],
        horizon_s=HORIZON,
        dt=cfg["tune_dt"],
        steps=cfg["tune_steps"],
        optimizer=f"adam({LEARNING_RATE}) on log-gains",
        untuned_gains=dict(Kp=np.asarray(Kp0).tolist(), Kd=np.asarray(Kd0).tolist()),
        tuned_gains={k: np.asarray(v).tolist() for k, v in tr.gains.items()},
        initial_loss_models=float(tr.initial_loss),
        final_loss_models=float(tr.final_loss),
        loss_on_true_arm={name: evaluation[name]["true_arm"]["total"] for name in evaluation},
        loss_terms=evaluation,
        model_error_of_estimate=float(_rel(a_hat, a_true).max()),
        loss_history=[float(x) for x in tr.loss_history],
        grad_norm_history=[float(x) for x in tr.grad_norm_history],
        compile_s=float(tr.compile_seconds),
        seconds=float(tr.seconds),
    )
    return ct0, tr, runs, tuning


def _monte_carlo_stage(p, controllers: dict, cfg: dict, k_mc, stages: StageClock, quiet: bool):
    """Stage 4: Monte Carlo of the untuned and the tuned controller on perturbed true arms."""
    _log(
        f"[4/4] Monte Carlo: {cfg['mc_n']} perturbed arms (+-{percent(UNCERTAINTY)}, payload up to {PAYLOAD_MAX} kg)",
        quiet,
    )
    unc = Uncertainty.all(UNCERTAINTY, payload_max=PAYLOAD_MAX)
    _log("      compiling the Monte Carlo batch (first chunk only) ...", quiet)
    with stages.stage("Monte Carlo"):
        mc = monte_carlo(
            controllers,
            p,
            unc,
            cfg["mc_n"],
            k_mc,
            RunConfig(t1=HORIZON, dt=cfg["mc_dt"], tau_max=jnp.asarray(TAU_MAX)),
            q0=jnp.asarray(MOVE["q0"]),
            chunk_size=cfg["mc_chunk"],
            tolerance=SUCCESS_TOLERANCE,
            progress=not quiet,
        )
    robustness = dict(
        n=cfg["mc_n"],
        uncertainty=f"+-{percent(UNCERTAINTY)} uniform on l1 l2 d1 d2 m1 m2 I1 I2 D1 D2, "
        f"payload U[0, {PAYLOAD_MAX}] kg",
        horizon_s=HORIZON,
        dt=cfg["mc_dt"],
        tolerance_rad=SUCCESS_TOLERANCE,
        **{name: r.as_dict()["summary"] for name, r in mc.items()},
    )
    return mc, robustness


def _timing(stages: StageClock, started, t_start: float, t_end: float) -> dict:
    """The timing table: each stage's wall and compile seconds, a start-up row (from the
    program's start, when known) and an "other" row, so that the rows add up to the total."""
    rows = [dict(stage=r["stage"], seconds=r["seconds"], compile_s=stages.compile_s(*r["span"])) for r in stages.rows]
    if started is not None:
        up = dict(stage="start-up (JAX and the package imported, arguments checked)", seconds=t_start - started)
        rows.insert(0, dict(up, compile_s=stages.compile_s(hi=t_start)))
    total = t_end - (t_start if started is None else started)
    compile_total = stages.compile_s(hi=t_end)
    rest = dict(
        seconds=total - sum(r["seconds"] for r in rows), compile_s=compile_total - sum(r["compile_s"] for r in rows)
    )
    rows.append(dict(stage="other (small computations between the stages)", **rest))
    return dict(
        stages=rows,
        total_s=total,
        compile_s=compile_total,
        note="compile_s: time JAX spent tracing, lowering and compiling (jax.monitoring's compile events) "
        "within each stage's seconds; writing report.md, report.html and results.json follows the total",
    )


# --- formats: one per kind of number, used by the report, the figures and the command line ---------


def percent(x: float | None) -> str:
    """A fraction as a percentage with at least two significant digits below 10 %: 0.0006 ->
    "0.06 %", 0.0123 -> "1.23 %", 0.75 -> "75.0 %", 0 -> "0 %" (`None` or NaN: "n/a")."""
    if x is None or not math.isfinite(x):
        return "n/a"
    v = 100.0 * x
    if v == 0:
        return "0 %"
    if abs(v) >= 10:
        text = f"{v:.1f}"
        d = 1
        while abs(x) < 1 and abs(float(text)) >= 100 and d < 12:  # 2559/2560 is not "100.0 %"
            d += 1
            text = f"{v:.{d}f}"
        return f"{text} %"
    if abs(v) >= 0.1:
        return f"{v:.2f} %"
    text = f"{v:.2g}"
    if abs(float(text)) >= 0.1:  # 0.000999 rounds up into the next decade: keep two digits there
        text = f"{v:.2f}"
    return f"{text} %"


def number(x: float | None, spec: str = ".4g") -> str:
    """A measured quantity (a loss, an error in rad, a torque), four significant digits."""
    return "n/a" if x is None or not math.isfinite(x) else format(x, spec)


def rate(summary: dict) -> str:
    """A success rate with its count: "0.39 % (1/256)"."""
    return f"{percent(summary['success_rate'])} ({summary['n_success']}/{summary['n']})"


# --- the report ------------------------------------------------------------------------------------


def report(results: dict) -> str:
    """`report.md` from the results dictionary (every number comes from it)."""
    ex, idn, tu, mc, tm = (results[k] for k in ("excitation", "identification", "tuning", "monte_carlo", "timing"))
    figs = set(results.get("figures", []))

    def figure(name: str, alt: str, caption: str) -> list[str]:
        if name not in figs:
            return []
        return [f"![{alt}]({name})", "", f"*Figure: {caption}*", ""]

    qlo, qhi = ex["q_range"]
    lines = [
        f"# scarajax demo report ({results['mode']} run, seed {results['seed']})",
        "",
        "The built-in default arm (vertical plane, gravity), from an excitation experiment to a",
        "robustness test of tuned computed-torque control. Every number here is in `results.json`,",
        "with the run's provenance (command line, versions, time).",
        "",
        "## 1. Excitation experiment",
        "",
        f"- {ex['seconds']:g} s at {ex['rate_hz']:g} Hz ({ex['samples']} samples), Fourier excitation under computed",
        "  torque with a model 10 % off, torque held over each sample",
        f"- measured with {ex['encoder_counts']}-count encoders and {percent(ex['torque_noise'])} torque noise",
        f"- condition number of the column-scaled regressor: {number(ex['regressor_condition'])}",
        "- the log: `excitation_log.csv` (columns t,q1,q2,tau1,tau2; reload with `Dataset.from_csv`)",
        "",
        *figure(
            "excitation.png",
            "the excitation log",
            f"the measured log. Top: the joints sweep q1 over [{qlo[0]:.2f}, {qhi[0]:.2f}] rad and q2 over "
            f"[{qlo[1]:.2f}, {qhi[1]:.2f}] rad at several frequencies at once, so that every base parameter "
            "changes the torque. Bottom: the measured torques; the fuzz on them is the "
            f"{percent(ex['torque_noise'])} torque noise, which identification has to average out.",
        ),
        "## 2. Identification of a = [M12, m11, m22, D1, D2, g1, g2]",
        "",
        "| parameter | truth | least squares | rel. error | output error | rel. error |",
        "|---|---|---|---|---|---|",
    ]
    ls, oe = idn["least_squares"], idn["output_error"]
    for k in BASE_PARAMETER_NAMES:
        lines.append(
            f"| {k} | {idn['truth'][k]:.6g} | {ls['a'][k]:.6g} +- {number(ls['std'][k], '.2g')} | "
            f"{percent(ls['rel_error'][k])} | {oe['a'][k]:.6g} +- {number(oe['std'][k], '.2g')} | "
            f"{percent(oe['rel_error'][k])} |"
        )
    covered = {
        name: sum(
            1
            for k in BASE_PARAMETER_NAMES
            if r["std"][k] is not None and abs(r["a"][k] - idn["truth"][k]) <= 2 * r["std"][k]
        )
        for name, r in (("least squares", ls), ("output error", oe))
    }
    spread = {k: ls["std"][k] / abs(idn["truth"][k]) for k in BASE_PARAMETER_NAMES if ls["std"][k] is not None}
    best, worst = (min(spread, key=spread.get), max(spread, key=spread.get)) if spread else ("n/a", "n/a")
    lines += [
        "",
        f"Worst relative error: least squares {percent(ls['max_rel_error'])}, output error "
        f"{percent(oe['max_rel_error'])}. Physically consistent: LS {'yes' if ls['consistent'] else 'NO'}, "
        f"OE {'yes' if oe['consistent'] else 'NO'}. The controller below uses the "
        f"{idn['model_used'].replace('_', ' ')} estimate"
        + ("." if idn.get("model_trusted", True) else ", although no estimate passed every check (see the verdicts)."),
        "",
        *[  # the checks' verdict (results files written before it was recorded have none)
            f"Verdict, {name}: "
            + ("no check found a problem." if r["trusted"] else "DO NOT TRUST AS IT IS: " + "; ".join(r["warnings"]))
            for name, r in (("least squares", ls), ("output error", oe))
            if "trusted" in r
        ],
        "",
        *figure(
            "identification.png",
            "identified base parameters",
            "each estimate divided by the truth (1 is exact), with +-2 standard errors. Look at whether the "
            "bars cover the line at 1: they do for "
            + ", ".join(f"{n} of 7 parameters by {name}" for name, n in covered.items())
            + f". The best determined (smallest standard error relative to the value) is {best}, the least "
            f"{worst} (least squares).",
        ),
        "## 3. Gain tuning through rollouts of the identified model",
        "",
        f"Loss: {tu['loss']} over {tu['horizon_s']:g} s (a quintic move from (0, 0) to (0.8, -0.6) rad in 0.5 s, "
        f"torque limits applied), averaged over {tu['models']}; {tu['steps']} steps of {tu['optimizer']}. "
        "The controller's model is the identified estimate throughout; the true arm is used only to evaluate.",
        "",
        "| | Kp | Kd | loss over the identified models | loss on the true arm |",
        "|---|---|---|---|---|",
        f"| untuned | {_vec(tu['untuned_gains']['Kp'])} | {_vec(tu['untuned_gains']['Kd'])} | "
        f"{number(tu['initial_loss_models'])} | {number(tu['loss_on_true_arm']['untuned'])} |",
        f"| tuned | {_vec(tu['tuned_gains']['Kp'])} | {_vec(tu['tuned_gains']['Kd'])} | "
        f"{number(tu['final_loss_models'])} | {number(tu['loss_on_true_arm']['tuned'])} |",
        "",
        *_true_arm_explanation(tu),
        *figure(
            "tuning.png",
            "gain tuning",
            f"left: the loss over the identified models at each step, from {number(tu['initial_loss_models'])} "
            f"to {number(tu['final_loss_models'])}. Right: the tracking error of the move on an arm that is "
            f"heavier than the model (+20 % link mass and inertia, a {PAYLOAD_MAX:g} kg payload), where the "
            "gains matter: the tuned gains (solid) keep the error and its steady offset smaller than the "
            "slow untuned ones (dashed).",
        ),
        *figure(
            "arm.gif",
            "animation of the tuned controller on the true arm",
            "the tuned controller moving the true arm: the links (blue), the tip's path (orange), the desired "
            "tip (red circle) and the target (red x). On the true arm the identified model is nearly exact, so "
            "the tip stays on the desired tip all the way (largest joint error "
            f"{number(tu['loss_terms']['tuned']['true_arm_max_error_rad'])} rad).",
        ),
        "## 4. Monte Carlo robustness on perturbed arms",
        "",
        f"{mc['n']} draws of a perturbed true arm: {mc['uncertainty']}; success = not diverged and final error "
        f"< {mc['tolerance_rad']:g} rad after {mc['horizon_s']:g} s. Both controllers keep the identified model. "
        "Computed torque has no integral action: an error in the model's gravity terms leaves a steady-state "
        "error of about (g error) / (M Kp), so under this uncertainty few runs reach the tolerance, and the "
        "success rates are small; higher tuned gains shrink that error.",
        "",
        "| controller | success rate | diverged | RMS error median | RMS error 95 % | max error 95 % | "
        "final error 95 % | peak torque 95 % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in ("untuned", "tuned"):
        s = mc[name]
        m = s["metrics"]
        lines.append(
            f"| {name} | {rate(s)} | {s['n_diverged']} | {number(m['rms_error']['q50'])} rad | "
            f"{number(m['rms_error']['q95'])} rad | {number(m['max_error']['q95'])} rad | "
            f"{number(m['final_error']['q95'])} rad | {number(m['peak_torque']['q95'])} N m |"
        )
    u, t = mc["untuned"]["metrics"], mc["tuned"]["metrics"]
    lines += [
        "",
        *figure(
            "monte_carlo.png",
            "Monte Carlo",
            f"left: the final error of every draw; the red line is the success tolerance "
            f"({mc['tolerance_rad']:g} rad), and the runs left of it succeed ({rate(mc['untuned'])} untuned, "
            f"{rate(mc['tuned'])} tuned). Right: the RMS tracking error; the tuned distribution lies to the left "
            f"(median {number(t['rms_error']['q50'])} rad against {number(u['rms_error']['q50'])} rad).",
        ),
        "## Timing",
        "",
        "Wall time of each stage; *compiling* is the part of it JAX spent tracing, lowering and compiling "
        "(the time its compile events cover), the cost of a first call that later calls reuse.",
        "",
        "| stage | seconds | of which compiling |",
        "|---|---|---|",
        *[f"| {r['stage']} | {r['seconds']:.1f} | {r['compile_s']:.1f} |" for r in tm["stages"]],
        f"| **total** | **{tm['total_s']:.1f}** | **{tm['compile_s']:.1f}** |",
        "",
        "Writing `report.md`, `report.html` and `results.json` follows the total.",
        "",
    ]
    return "\n".join(lines)


def _true_arm_explanation(tu: dict) -> list[str]:
    """Why the loss on the true arm moved as it did, from the loss's terms."""
    ev = tu["loss_terms"]
    lt = tu["loss_on_true_arm"]
    rows = [
        "The loss's three terms, on the true arm and averaged over the identified models:",
        "",
        "| | tracking (ISE) | effort (1e-6 x) | overshoot (10 x) | total |",
        "|---|---|---|---|---|",
    ]
    for name in ("untuned", "tuned"):
        for where, label in (("true_arm", "true arm"), ("models_mean", "models")):
            e = ev[name][where]
            rows.append(
                f"| {name}, {label} | {number(e['tracking'])} | {number(e['effort'])} | "
                f"{number(e['overshoot'])} | {number(e['total'])} |"
            )
    u, t = ev["untuned"]["true_arm"], ev["tuned"]["true_arm"]
    change = {k: t[k] - u[k] for k in LOSS_TERMS}
    dominant = max(LOSS_TERMS, key=lambda k: u[k])
    text = (
        f"Tuning minimizes the mean loss over the {tu['n_models']} identified models (it fell from "
        f"{number(tu['initial_loss_models'])} to {number(tu['final_loss_models'])}), not the loss on the true arm, "
        "which tuning never sees. The estimate is within "
        f"{percent(tu['model_error_of_estimate'])} of the true arm, so on the true arm the model error, and with it "
        f"the tracking error, is small for both gain sets: the {dominant} term makes up "
        f"{percent(u[dominant] / u['total'])} of the untuned loss there. "
    )
    if lt["tuned"] > lt["untuned"]:
        worse = max(LOSS_TERMS, key=lambda k: change[k])
        text += (
            f"The loss on the true arm rose slightly after tuning ({number(lt['untuned'])} -> {number(lt['tuned'])}, "
            f"{percent(lt['tuned'] / lt['untuned'] - 1)}): its {worse} term grew by {number(change[worse])}, while "
            f"the tracking term changed by {number(change['tracking'])}. The gains were bought for the models "
            "that are far from the estimate (their mean tracking term fell from "
            f"{number(ev['untuned']['models_mean']['tracking'])} to {number(ev['tuned']['models_mean']['tracking'])})"
            ", and the Monte Carlo below shows what they buy on arms that differ from the model."
        )
    else:
        text += (
            f"The loss on the true arm fell from {number(lt['untuned'])} to {number(lt['tuned'])} "
            f"({percent(lt['tuned'] / lt['untuned'] - 1)})."
        )
    return [*rows, "", text, ""]


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:.3g}" for x in np.atleast_1d(v)) + ")"


# --- the HTML twin -------------------------------------------------------------------------------------

_MIME = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".svg": "image/svg+xml"}


def markdown_html(text: str, folder: str | Path, *, title: str = "report") -> str:
    """The markdown of [`report`][] as one self-contained HTML page: every image a `data:` URI
    read from `folder`, no external file, style or script.

    Hand-written (about forty lines) for the subset `report` emits: `#`/`##` headings,
    paragraphs, `- ` lists (with indented continuation lines), pipe tables, images on a line of
    their own, `*emphasis*`, `**strong**` and `` `code` ``; the `markdown` package would be a
    dependency for that. Everything else is escaped, so text is never read as HTML.
    """
    folder = Path(folder)

    def inline(s: str) -> str:
        s = html.escape(s, quote=False)
        s = re.sub(r"`([^`]+)`", r"<code>\1</code>", s)
        s = re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", s)
        return re.sub(r"(?<![\w*])\*([^*]+)\*(?![\w*])", r"<em>\1</em>", s)

    def image(alt: str, name: str) -> str:
        path = folder / name
        mime = _MIME.get(path.suffix.lower())
        if mime is None:
            raise ValueError(f"markdown_html: image {name!r}: not one of {sorted(_MIME)}")
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        return f'<p><img alt="{html.escape(alt)}" src="data:{mime};base64,{data}"></p>'

    body, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        line = lines[i]
        if not line.strip():
            i += 1
        elif m := re.fullmatch(r"(#{1,6}) (.*)", line):
            n = len(m.group(1))
            body.append(f"<h{n}>{inline(m.group(2))}</h{n}>")
            i += 1
        elif m := re.fullmatch(r"!\[([^\]]*)\]\(([^)]+)\)", line.strip()):
            body.append(image(m.group(1), m.group(2)))
            i += 1
        elif line.startswith("|"):
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                rows.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
                i += 1
            head, rest = rows[0], [r for r in rows[1:] if not all(re.fullmatch(r":?-+:?", c) for c in r)]
            head_html = "".join(f"<th>{inline(c)}</th>" for c in head)
            rows_html = "".join("<tr>" + "".join(f"<td>{inline(c)}</td>" for c in r) + "</tr>" for r in rest)
            body.append(f"<table><thead><tr>{head_html}</tr></thead><tbody>{rows_html}</tbody></table>")
        elif line.startswith("- "):
            items = []
            while i < len(lines) and (lines[i].startswith("- ") or (items and lines[i].startswith("  "))):
                if lines[i].startswith("- "):
                    items.append(lines[i][2:])
                else:
                    items[-1] += " " + lines[i].strip()
                i += 1
            body.append("<ul>" + "".join(f"<li>{inline(x)}</li>" for x in items) + "</ul>")
        else:
            para = []
            while i < len(lines) and lines[i].strip() and not re.match(r"(#{1,6} |\||- |!\[)", lines[i]):
                para.append(lines[i].strip())
                i += 1
            body.append(f"<p>{inline(' '.join(para))}</p>")
    style = (
        "body{font-family:sans-serif;max-width:60em;margin:2em auto;padding:0 1em;line-height:1.45}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:.25em .6em}"
        "th{background:#eee}img{max-width:100%}code{background:#f3f3f3;padding:0 .2em}"
    )
    return (
        f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n<title>{html.escape(title)}</title>\n'
        f"<style>{style}</style>\n</head>\n<body>\n" + "\n".join(body) + "\n</body>\n</html>\n"
    )


# --- figures ---------------------------------------------------------------------------------------


def _figures(out, ds, ident, tr, on_heavy, mc) -> list[str]:
    """The four PNG figures (each on its own Agg canvas: no pyplot, no global backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    def new(**kw):
        fig = Figure(constrained_layout=True, **kw)
        FigureCanvasAgg(fig)
        return fig

    names = []

    fig = new(figsize=(8, 5))
    ax = fig.subplots(2, 1, sharex=True)
    t = np.asarray(ds.t)
    ax[0].plot(t, np.asarray(ds.q), label=["q1", "q2"])
    ax[0].set_ylabel("q (rad)")
    ax[0].legend(loc="best", ncols=2)
    ax[1].plot(t, np.asarray(ds.tau), lw=0.6, label=["tau1", "tau2"])
    ax[1].set_ylabel("measured tau (N m)")
    ax[1].set_xlabel("t (s)")
    ax[1].legend(loc="best", ncols=2)
    fig.suptitle("excitation log (2^16-count encoders, 1 % torque noise)")
    _save(fig, out / "excitation.png")
    names.append("excitation.png")

    fig = new(figsize=(8, 4))
    ax = fig.subplots()
    x = np.arange(len(BASE_PARAMETER_NAMES))
    truth = np.array([ident["truth"][k] for k in BASE_PARAMETER_NAMES])
    for off, name, color in ((-0.15, "least_squares", "C0"), (0.15, "output_error", "C1")):
        r = ident[name]
        ratio = np.array([r["a"][k] for k in BASE_PARAMETER_NAMES]) / truth
        std = np.array([np.nan if r["std"][k] is None else r["std"][k] for k in BASE_PARAMETER_NAMES])
        ax.errorbar(
            x + off,
            ratio,
            yerr=2 * std / np.abs(truth),
            fmt="o",
            color=color,
            capsize=3,
            label=f"{name.replace('_', ' ')} (+-2 std)",
        )
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xticks(x, BASE_PARAMETER_NAMES)
    ax.set_ylabel("estimate / truth")
    ax.legend()
    ax.set_title("identified base parameters")
    _save(fig, out / "identification.png")
    names.append("identification.png")

    fig = new(figsize=(11, 4.2))
    ax = fig.subplots(1, 2)
    ax[0].semilogy(tr.loss_history, "o-", ms=3)
    ax[0].set_xlabel("step")
    ax[0].set_ylabel("loss (mean over the identified models)")
    ax[0].set_title("gain tuning")
    for name, style in (("untuned", "--"), ("tuned", "-")):
        run = on_heavy[name]
        ax[1].plot(np.asarray(run.t), np.asarray(tracking_error(run)), style, label=[f"e1 {name}", f"e2 {name}"])
    ax[1].axhline(0.0, color="k", lw=0.5)
    ax[1].set_xlabel("t (s)")
    ax[1].set_ylabel("q - q_d (rad)")
    ax[1].legend(fontsize=7)
    ax[1].set_title(
        f"the move on a heavier arm\n(+20 % link mass and inertia, {PAYLOAD_MAX:g} kg payload)", fontsize=10
    )
    _save(fig, out / "tuning.png")
    names.append("tuning.png")

    fig = new(figsize=(11, 4.2))
    ax = fig.subplots(1, 2)
    for a, metric, xlabel in (
        (ax[0], "final_error", "final tracking error (rad)"),
        (ax[1], "rms_error", "RMS tracking error (rad)"),
    ):
        allv = np.concatenate([np.asarray(r.samples[metric]) for r in mc.values()])
        allv = allv[np.isfinite(allv) & (allv > 0)]
        lo, hi = (allv.min(), allv.max()) if allv.size else (1e-6, 1.0)
        if metric == "final_error":
            lo, hi = min(lo, SUCCESS_TOLERANCE / 2), max(hi, 2 * SUCCESS_TOLERANCE)
        bins = np.geomspace(lo, hi, 40)
        for name, r in mc.items():
            v = np.asarray(r.samples[metric])
            a.hist(v[np.isfinite(v)], bins=bins, alpha=0.6, label=f"{name}: success {rate(r.summary)}")
        if metric == "final_error":
            a.axvline(SUCCESS_TOLERANCE, color="C3", lw=1.5, label=f"success tolerance {SUCCESS_TOLERANCE:g} rad")
            a.axvspan(lo, SUCCESS_TOLERANCE, color="C2", alpha=0.08)
        a.set_xscale("log")
        a.set_xlabel(xlabel)
        a.set_ylabel("draws")
        a.legend(fontsize=8)
    fig.suptitle(f"Monte Carlo on {mc['tuned'].summary['n']} perturbed arms")
    _save(fig, out / "monte_carlo.png")
    names.append("monte_carlo.png")
    return names
