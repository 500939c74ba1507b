"""The `scarajax` command line.

Subcommands: `demo` (the whole pipeline on the built-in default arm), `info`, `simulate`,
`identify`, `tune`, `montecarlo`, `sweep`. Each takes flags or a TOML file (`--config FILE`,
keys named as the flags with underscores, e.g. `t1 = 0.5`, `move_time = 0.4`; flags given on
the command line override the file), prints a summary, reports progress of long stages on
stderr, and writes its results as JSON with `--out`. `--quick` runs a small version of any of
them. Invalid arguments give a one-line message and exit status 2, never a traceback.

The command line chooses the precision (float64 by default, `--float32` to opt out); the
library itself never flips JAX's global switches.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence


def _enable_precision(args: argparse.Namespace) -> None:
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))


def _cmd_info(args: argparse.Namespace) -> int:
    import numpy as np

    from .mjcf import to_mjcf
    from .params import (
        BASE_PARAMETER_NAMES,
        PHYSICAL_FIELDS,
        base_parameters,
        default_arm,
        is_physically_consistent,
    )

    p = default_arm()
    if args.horizontal:
        p = p.replace(g=0.0)
    a = np.asarray(base_parameters(p))
    M12, m11, m22 = a[:3]
    margin = float(m22 * (m11 - m22) - M12**2)
    consistent = bool(is_physically_consistent(a))
    phys = {k: float(v) for k, v in p.as_dict().items()}
    base = dict(zip(BASE_PARAMETER_NAMES, map(float, a), strict=True))
    if args.json:
        print(json.dumps(dict(physical=phys, base=base, consistent=consistent, det_margin=margin), indent=2))
    else:
        units = dict(
            l1="m",
            l2="m",
            d1="m",
            d2="m",
            m1="kg",
            m2="kg",
            I1="kg m^2",
            I2="kg m^2",
            D1="N m s/rad",
            D2="N m s/rad",
            g="m/s^2",
        )
        kind = "horizontal SCARA (g = 0)" if args.horizontal else "vertical plane, gravity along -y"
        print(f"scarajax default arm: two revolute joints, {kind}\n")
        print("physical parameters")
        for k in PHYSICAL_FIELDS:
            print(f"  {k:<3} = {phys[k]:<12.6g} {units[k]}")
        print("\nbase parameters a = [M12, m11, m22, D1, D2, g1, g2]")
        for k in BASE_PARAMETER_NAMES:
            print(f"  {k:<4}= {base[k]:.9g}")
        print("\nconsistency: M(q) positive definite for all q  <=>  m22 > 0 and m22 (m11 - m22) > M12^2")
        print(f"  m22 (m11 - m22) - M12^2 = {margin:.6g}  ->  {'consistent' if consistent else 'NOT consistent'}")
    if args.mjcf:
        with open(args.mjcf, "w") as f:
            f.write(to_mjcf(p))
        print(f"\nMJCF model written to {args.mjcf}", file=sys.stderr if args.json else sys.stdout)
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from .dataset import Dataset
    from .identification import identify
    from .params import BASE_PARAMETER_NAMES

    if args.data is None:
        seconds = 2.0 if args.quick else args.seconds
        print(f"no --data: simulating a {seconds:g} s excitation log of the default arm", file=sys.stderr)
        ds = _excitation_log(seconds, args.seed)
        path = Path("<simulated default arm>")
    else:
        path = Path(args.data)
        if not path.exists():
            raise ValueError(f"--data {args.data}: no such file")
        suffix = path.suffix.lower()
        if suffix == ".csv":
            ds = Dataset.from_csv(path)
        elif suffix == ".npz":
            ds = Dataset.from_npz(path)
        else:
            raise ValueError(f"--data {args.data}: expected a .csv or .npz file")
    if args.quick and args.steps is None and args.method != "least_squares":
        args.steps = 20
    for name in ("window", "segment", "steps"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise ValueError(f"--{name} must be a positive integer; got {v}")
    if args.window is not None and args.window % 2 == 0:
        raise ValueError(f"--window must be odd; got {args.window}")
    kw = dict(window=args.window, order=args.order, physical=args.physical, torque_hold=args.torque_hold)
    if args.cutoff is not None:
        kw["cutoff"] = args.cutoff
    if args.method == "output_error" and args.segment is not None:
        kw["segment"] = args.segment
    if args.steps is not None:
        kw["steps"] = args.steps
    print(f"identifying from {path} ({ds.n} samples, dt = {float(ds.dt):.6g} s) by {args.method} ...", file=sys.stderr)
    import warnings

    from .identification import IdentificationWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        r = identify(ds, args.method, **kw)
    a, std = np.asarray(r.a), np.asarray(r.std)
    print(f"base parameters ({args.method}), estimate +- standard error")
    for k, v, s in zip(BASE_PARAMETER_NAMES, a, std, strict=True):
        print(f"  {k:<4} = {v: .9g}  +- {s:.3g}")
    print(f"condition number of the (column-scaled) regressor: {float(r.condition_number):.4g}")
    print(f"residual RMS per joint: {', '.join(f'{x:.3g}' for x in np.asarray(r.residual_rms))}")
    print(f"physically consistent: {'yes' if bool(r.consistent) else 'NO'}")
    band = r.info.get("band", {})
    print(
        f"torque convention: {r.info.get('torque_hold')}{' (assumed)' if r.info.get('torque_hold_assumed') else ''};"
        f" differentiation window {band.get('window')}, parallel filter {band.get('cutoff_hz') or 0:.3g} Hz"
    )
    if r.trusted:
        print("verdict: no check found a problem; every parameter identified")
    else:
        print(f"verdict: DO NOT TRUST as is ({len(r.warnings)} warning(s)):")
        for msg in r.warnings:
            print(f"  - {msg}")
    if args.out:
        out = r.as_dict()
        out.update(data=str(path), samples=ds.n)
        _write_json(args.out, out)
    return 0


# --- shared pieces --------------------------------------------------------------------------------

EXCITATION_SECONDS = 10.0
CONTROLLERS = ("none", "gravity_pd", "ff", "ffpd", "fbpd", "computed_torque", "sliding_mode", "adaptive")
TUNABLE = ("gravity_pd", "computed_torque", "sliding_mode", "adaptive")


def _write_json(path, data) -> None:
    from pathlib import Path

    from .files import jsonable

    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(jsonable(data), indent=2))
    print(f"results written to {path}")


def _vector(text: str, name: str, n: int = 2) -> list[float]:
    """`"0.8,-0.6"` -> [0.8, -0.6] (a single number is repeated)."""
    if isinstance(text, (int, float)):
        return [float(text)] * n
    if isinstance(text, (list, tuple)):
        parts = list(text)
    else:
        parts = [x for x in str(text).replace(" ", "").split(",") if x]
    try:
        v = [float(x) for x in parts]
    except ValueError:
        raise ValueError(f"--{name.replace('_', '-')} must be {n} comma-separated numbers; got {text!r}") from None
    if len(v) == 1:
        v = v * n
    if len(v) != n:
        raise ValueError(f"--{name.replace('_', '-')} must be {n} comma-separated numbers; got {text!r}")
    return v


def _positive(args, *names) -> None:
    import math

    for name in names:
        v = getattr(args, name)
        if v is None:
            continue
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be positive; got {v!r}")


def _model_a(args):
    """The controller's model: `--model FILE.json` (an `identify --out` result) or the default
    arm's base parameters scaled by `1 + --model-error`."""
    import jax.numpy as jnp
    import numpy as np

    from .params import BASE_PARAMETER_NAMES, base_parameters, default_arm

    if getattr(args, "model", None):
        from pathlib import Path

        path = Path(args.model)
        if not path.exists():
            raise ValueError(f"--model {args.model}: no such file")
        try:
            d = json.loads(path.read_text())
            a = [float(d["a"][k]) for k in BASE_PARAMETER_NAMES]
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise ValueError(f"--model {args.model}: expected the JSON of `scarajax identify --out` ({err})") from None
        return jnp.asarray(np.array(a))
    return base_parameters(default_arm()) * (1.0 + getattr(args, "model_error", 0.0))


def _reference(args):
    import jax.numpy as jnp

    from .trajectories import Quintic

    q0 = _vector(args.start, "start")
    q1 = _vector(args.target, "target")
    return Quintic(jnp.asarray(q0), jnp.asarray(q1), args.move_time)


def _controller(name: str, args, a_hat, ref):
    """A controller of the notes by name, with gains from `--omega` (critically damped: Kp =
    omega^2, Kd = 2 omega; sliding mode and adaptive: Lambda = omega, K_D or K from --k)."""
    import jax.numpy as jnp

    from .control import (
        Adaptive,
        ComputedTorque,
        GravityPD,
        InverseDynamicsFBPD,
        InverseDynamicsFF,
        InverseDynamicsFFPD,
        SlidingMode,
    )
    from .trajectories import SetPoint

    w = float(args.omega)
    Kp, Kd = jnp.full(2, w**2), jnp.full(2, 2 * w)
    if name == "none":
        return None
    if name == "gravity_pd":
        return GravityPD(SetPoint(ref.q1), a_hat, Kp=Kp, Kd=Kd)
    if name == "ff":
        return InverseDynamicsFF(ref, a_hat)
    if name == "ffpd":
        return InverseDynamicsFFPD(ref, a_hat, Kp=Kp, Kd=Kd)
    if name == "fbpd":
        return InverseDynamicsFBPD(ref, a_hat, Kp=Kp, Kd=Kd)
    if name == "computed_torque":
        return ComputedTorque(ref, a_hat, Kp=Kp, Kd=Kd)
    if name == "sliding_mode":
        return SlidingMode(ref, a_hat, Lambda=jnp.full(2, w), K=jnp.full(2, args.k), boundary_layer=args.boundary_layer)
    if name == "adaptive":
        return Adaptive(ref, a_hat, Lambda=jnp.full(2, w), K_D=jnp.full(2, args.k), Gamma=args.gamma)
    raise ValueError(f"--controller must be one of {CONTROLLERS}; got {name!r}")


def _with_gains_file(controller, path):
    """Replace the controller's gains by those of a `scarajax tune --out` JSON."""
    from pathlib import Path

    import jax.numpy as jnp

    from .tuning import with_gains

    p = Path(path)
    if not p.exists():
        raise ValueError(f"--gains {path}: no such file")
    try:
        gains = json.loads(p.read_text())["gains"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"--gains {path}: expected the JSON of `scarajax tune --out` ({err})") from None
    for k, v in gains.items():
        cur = getattr(controller, k, None)
        if cur is None or jnp.shape(cur) != jnp.shape(jnp.asarray(v)):
            raise ValueError(f"--gains {path}: gain {k!r} does not fit {type(controller).__name__}")
    return with_gains(controller, gains)


def _excitation_log(seconds: float, seed: int):
    """A measured excitation log of the default arm (stage 1 of the demo)."""
    import jax

    from .pipeline import excitation_experiment

    k_exc, k_meas = jax.random.split(jax.random.key(seed))
    return excitation_experiment(seconds, k_exc, k_meas)[2]


def _quick_horizon(args, t1: float = 0.5, dt: float = 2e-3) -> None:
    if args.quick:
        args.t1, args.dt = min(args.t1, t1), max(args.dt, dt)


# --- commands --------------------------------------------------------------------------------------


def _cmd_demo(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .pipeline import run_demo

    out = Path(args.out or ("scarajax_demo_quick" if args.quick else "scarajax_demo"))
    r = run_demo(out, quick=args.quick, seed=args.seed, quiet=args.quiet)
    mc = r["monte_carlo"]
    print(f"scarajax demo ({r['mode']}): {r['timing']['total_s']:.1f} s")
    ident = r["identification"]
    print(
        f"  identification: worst relative error LS {ident['least_squares']['max_rel_error']:.2%}, "
        f"OE {ident['output_error']['max_rel_error']:.2%}"
    )
    tu = r["tuning"]
    print(f"  tuning: loss {tu['initial_loss_models']:.4g} -> {tu['final_loss_models']:.4g} over the identified models")
    print(
        f"  Monte Carlo ({mc['n']} arms): success untuned {mc['untuned']['success_rate']:.1%}, "
        f"tuned {mc['tuned']['success_rate']:.1%}"
    )
    print(f"report: {out / 'report.md'}\nresults: {out / 'results.json'}")
    print("figures: " + ", ".join(str(out / f) for f in r["figures"]))
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    import jax.numpy as jnp
    import numpy as np

    from .params import default_arm
    from .robustness import trajectory_metrics
    from .simulation import Sensor, simulate

    _quick_horizon(args)
    _positive(args, "t1", "dt", "move_time", "omega")
    p = default_arm()
    ref = _reference(args)
    c = _controller(args.controller, args, _model_a(args), ref)
    if c is not None and args.gains:
        c = _with_gains_file(c, args.gains)
    tau_max = None if args.tau_max is None else jnp.asarray(_vector(args.tau_max, "tau_max"))
    sensor = None
    if args.counts or args.angle_noise:
        import jax

        sensor = Sensor(counts_per_rev=float(args.counts), noise_std=args.angle_noise, key=jax.random.key(args.seed))
    q0 = jnp.asarray(_vector(args.start, "start"))
    if args.excitation:
        import jax

        from .pipeline import excitation_experiment

        seconds = 2.0 if args.quick else EXCITATION_SECONDS
        print(
            f"simulating an optimized-excitation run of the default arm for {seconds:g} s (computed torque, "
            "digital control at 1 kHz, torque held) ...",
            file=sys.stderr,
        )
        k_exc, k_meas = jax.random.split(jax.random.key(args.seed))
        _, tr, _ = excitation_experiment(seconds, k_exc, k_meas)
        args.controller, args.t1, args.dt = "computed_torque", seconds, float(tr.t[1] - tr.t[0])
    else:
        print(
            f"simulating {args.controller} on the default arm for {args.t1:g} s (dt = {args.dt:g} s) ...",
            file=sys.stderr,
        )
        tr = simulate(
            p, c, q0, jnp.zeros(2), t1=args.t1, dt=args.dt, save_every=args.save_every, tau_max=tau_max, sensor=sensor
        )
    result = dict(
        controller=args.controller,
        t1=args.t1,
        dt=args.dt,
        final_q=np.asarray(tr.q[-1]).tolist(),
        final_qd=np.asarray(tr.qd[-1]).tolist(),
        diverged=bool(tr.diverged),
        solver_ok=bool(tr.solver_ok),
    )
    if c is not None and ("q_d" in tr.info or "e" in tr.info):
        result["metrics"] = {k: float(v) for k, v in trajectory_metrics(tr, p).items()}
    print(f"final q = {result['final_q']}, qd = {result['final_qd']}, diverged: {result['diverged']}")
    if "metrics" in result:
        m = result["metrics"]
        print(
            f"tracking error: RMS {m['rms_error']:.4g} rad, max {m['max_error']:.4g} rad, final {m['final_error']:.4g}"
            f" rad; peak torque {m['peak_torque']:.4g} N m"
        )
    if args.log:
        from .dataset import Dataset
        from .measurement import measure

        if args.torque_noise > 0 or args.log_counts:
            import jax

            ds = measure(
                tr, jax.random.key(args.seed), counts_per_rev=args.log_counts or None, torque_noise=args.torque_noise
            )
        else:
            ds = Dataset.from_trajectory(tr)
        if str(args.log).lower().endswith(".npz"):
            ds.to_npz(args.log)
        else:
            ds.to_csv(args.log)
        result["log"] = str(args.log)
        print(f"log written to {args.log}")
    if args.plot:
        _plot_run(tr, args.plot, f"{args.controller} on the default arm")
        result["plot"] = str(args.plot)
    if args.out:
        _write_json(args.out, result)
    return 0


def _plot_run(tr, path, title) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].plot(np.asarray(tr.t), np.asarray(tr.q), label=["q1", "q2"])
    if "q_d" in tr.info:
        ax[0].plot(np.asarray(tr.t), np.asarray(tr.info["q_d"]), "k:", lw=0.8, label=["q_d", None])
    ax[0].set_ylabel("q (rad)")
    ax[0].legend()
    ax[1].plot(np.asarray(tr.t), np.asarray(tr.tau), label=["tau1", "tau2"])
    ax[1].set_ylabel("tau (N m)")
    ax[1].set_xlabel("t (s)")
    ax[1].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"figure written to {path}")


def _cmd_tune(args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp
    import optax

    from .losses import Effort, Overshoot, TrackingError
    from .pipeline import models_around
    from .tuning import tune

    if args.quick:
        _quick_horizon(args)
        args.steps = min(args.steps, 5)
        args.models = min(args.models, 4)
    _positive(args, "t1", "dt", "move_time", "omega", "lr", "clip")
    if args.controller not in TUNABLE:
        raise ValueError(f"--controller must be one of {TUNABLE} for tune; got {args.controller!r}")
    if args.steps < 1 or args.models < 1:
        raise ValueError(f"--steps and --models must be positive integers; got {args.steps}, {args.models}")
    if not 0 <= args.spread < 1:
        raise ValueError(f"--spread must be in [0, 1); got {args.spread}")
    a_hat = _model_a(args)
    ref = _reference(args)
    c = _controller(args.controller, args, a_hat, ref)
    plants = (
        a_hat
        if args.models == 1 or args.spread == 0
        else models_around(a_hat, args.spread, args.models, jax.random.key(args.seed))
    )
    loss = TrackingError() + args.effort * Effort() + args.overshoot * Overshoot()
    q0 = jnp.asarray(_vector(args.start, "start"))
    tau_max = None if args.tau_max is None else jnp.asarray(_vector(args.tau_max, "tau_max"))
    nb = 1 if plants.ndim == 1 else plants.shape[0]
    print(
        f"tuning {args.controller} over {nb} model(s) for {args.steps} steps "
        f"(horizon {args.t1:g} s, dt {args.dt:g} s; compiling first) ...",
        file=sys.stderr,
    )

    def progress(k, value, gnorm):
        if k == 1 or k % max(1, args.steps // 10) == 0 or k == args.steps:
            print(f"  step {k:4d}/{args.steps}  loss {value:.5e}  |grad| {gnorm:.3e}", file=sys.stderr, flush=True)

    r = tune(
        c,
        plants,
        loss,
        optax.adam(args.lr),
        steps=args.steps,
        t1=args.t1,
        dt=args.dt,
        q0=q0,
        save_every=args.save_every,
        tau_max=tau_max,
        risk=args.risk,
        alpha=args.alpha,
        truncate=args.truncate,
        clip_norm=args.clip,
        progress=progress,
    )
    print(f"loss {r.initial_loss:.5g} -> {r.final_loss:.5g} in {r.seconds:.1f} s (+ {r.compile_seconds:.1f} s compile)")
    for k, v in r.gains.items():
        print(f"  {k} = {jnp.asarray(v).tolist()}")
    if args.out:
        _write_json(args.out, dict(controller=args.controller, **r.as_dict()))
    return 0


def _cmd_montecarlo(args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp

    from .params import default_arm
    from .robustness import Uncertainty, monte_carlo

    if args.quick:
        _quick_horizon(args)
        args.n = min(args.n, 64)
    _positive(args, "t1", "dt", "move_time", "omega", "tolerance")
    if args.n < 1 or args.chunk < 1:
        raise ValueError(f"--n and --chunk must be positive integers; got {args.n}, {args.chunk}")
    if args.controller == "none":
        raise ValueError("--controller none has no tracking error to measure; pick a controller")
    a_hat = _model_a(args)
    ref = _reference(args)
    c = _controller(args.controller, args, a_hat, ref)
    if args.gains:
        c = _with_gains_file(c, args.gains)
    unc = Uncertainty.all(args.uncertainty, payload_max=args.payload)
    tau_max = None if args.tau_max is None else jnp.asarray(_vector(args.tau_max, "tau_max"))
    q0 = jnp.asarray(_vector(args.start, "start"))
    print(f"Monte Carlo: {args.controller} on {args.n} perturbed default arms ...", file=sys.stderr)
    r = monte_carlo(
        c,
        default_arm(),
        unc,
        args.n,
        jax.random.key(args.seed),
        t1=args.t1,
        dt=args.dt,
        q0=q0,
        chunk_size=min(args.chunk, args.n),
        tau_max=tau_max,
        tolerance=args.tolerance,
        progress=not args.quiet,
    )
    s = r.summary
    print(f"success {s['success_rate']:.1%} ({s['n_success']}/{s['n']}), diverged {s['n_diverged']}")
    for m, st in s["metrics"].items():
        if st["mean"] is not None:
            print(f"  {m:12s} median {st['q50']:.4g}  95 % {st['q95']:.4g}  max {st['max']:.4g}")
    if args.out:
        _write_json(args.out, dict(controller=args.controller, **r.as_dict(samples=args.samples)))
    return 0


def _grid_axis(text: str):
    """`NAME=lo:hi:n` (linear) or `NAME=v1,v2,...` -> (name, values)."""
    import numpy as np

    if "=" not in text:
        raise ValueError(f"--param must be NAME=lo:hi:n or NAME=v1,v2,...; got {text!r}")
    name, spec = text.split("=", 1)
    try:
        if ":" in spec:
            lo, hi, n = spec.split(":")
            values = np.linspace(float(lo), float(hi), int(n))
        else:
            values = np.array([float(v) for v in spec.split(",") if v])
    except ValueError:
        raise ValueError(f"--param {text!r}: values must be lo:hi:n or a comma-separated list of numbers") from None
    if values.size < 1:
        raise ValueError(f"--param {text!r}: no values")
    return name.strip(), values


def _cmd_sweep(args: argparse.Namespace) -> int:
    from pathlib import Path

    import jax.numpy as jnp

    from .params import default_arm
    from .sweep import plot_heatmap, sweep

    _quick_horizon(args)
    _positive(args, "t1", "dt", "move_time", "omega")
    params = args.param or (["m2=1:6:5", "Kp=25:400:5"] if args.quick else ["m2=1:6:9", "Kp=25:400:9"])
    if len(params) > 2:
        raise ValueError(f"--param may be given once or twice; got {len(params)}")
    grid = dict(_grid_axis(x) for x in params)
    c = _controller(args.controller, args, _model_a(args), _reference(args))
    if c is None:
        raise ValueError("--controller none has no tracking error to sweep; pick a controller")
    tau_max = None if args.tau_max is None else jnp.asarray(_vector(args.tau_max, "tau_max"))
    q0 = jnp.asarray(_vector(args.start, "start"))
    print(f"sweeping {' x '.join(f'{k} ({len(v)})' for k, v in grid.items())} as one batch ...", file=sys.stderr)
    r = sweep(c, default_arm(), grid, t1=args.t1, dt=args.dt, q0=q0, metric=args.metric, tau_max=tau_max)
    out = Path(args.out or "scarajax_sweep")
    out.mkdir(parents=True, exist_ok=True)
    fig = out / "sweep.png"
    plot_heatmap(r, fig, metric=args.metric)
    vals = r.values
    print(f"{args.metric}: min {float(jnp.nanmin(vals)):.4g}, max {float(jnp.nanmax(vals)):.4g}; figure {fig}")
    _write_json(out / "sweep.json", r.as_dict())
    return 0


# --- the parser -----------------------------------------------------------------------------------


def _common(p: argparse.ArgumentParser, *, out_help: str = "write the results as JSON to this file") -> None:
    p.add_argument("--config", metavar="FILE.toml", help="read options from a TOML file (flags override it)")
    p.add_argument("--out", metavar="PATH", help=out_help)
    p.add_argument("--quick", action="store_true", help="a small, fast version (about a minute or less)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")


def _motion(p: argparse.ArgumentParser, *, t1: float = 1.0, dt: float = 1e-3) -> None:
    g = p.add_argument_group("motion and controller")
    g.add_argument("--controller", choices=CONTROLLERS, default="computed_torque")
    g.add_argument("--start", default="0,0", help="initial joint angles and start of the move, rad (default 0,0)")
    g.add_argument("--target", default="0.8,-0.6", help="target joint angles, rad (default 0.8,-0.6)")
    g.add_argument("--move-time", type=float, default=0.5, help="duration of the quintic move, s (default 0.5)")
    g.add_argument("--t1", type=float, default=t1, help=f"simulated time, s (default {t1:g})")
    g.add_argument("--dt", type=float, default=dt, help=f"RK4 step, s (default {dt:g})")
    g.add_argument("--save-every", type=int, default=1, help="keep every k-th step (default 1)")
    g.add_argument("--omega", type=float, default=10.0, help="gains: Kp = omega^2, Kd = 2 omega (Lambda = omega)")
    g.add_argument("--k", type=float, default=5.0, help="sliding mode K / adaptive K_D (default 5)")
    g.add_argument("--boundary-layer", type=float, default=0.05, help="sliding-mode boundary layer phi (default 0.05)")
    g.add_argument("--gamma", type=float, default=0.5, help="adaptive gain Gamma (default 0.5)")
    g.add_argument("--tau-max", default=None, help="torque limits, N m, e.g. 80,40 (default none)")
    g.add_argument("--model", metavar="FILE.json", help="controller model from `scarajax identify --out`")
    g.add_argument("--model-error", type=float, default=0.0, help="without --model: the model is a (1 + this)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scarajax",
        description="Differentiable JAX toolkit for the 2-DOF planar (SCARA-type) arm.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    demo = sub.add_parser(
        "demo",
        help="the whole pipeline on the built-in default arm: simulate, identify, tune, Monte Carlo, report",
        description="Simulate an excitation experiment with sensor noise, identify the base parameters (least "
        "squares and output error), tune computed-torque gains on the identified model, run Monte Carlo "
        "robustness of the tuned and the untuned controller, and write DIR/report.md, DIR/results.json and "
        "PNG figures.",
    )
    _common(demo, out_help="output directory (default scarajax_demo or scarajax_demo_quick)")
    demo.set_defaults(func=_cmd_demo)

    info = sub.add_parser("info", help="print the built-in default arm and its base parameters")
    info.add_argument("--horizontal", action="store_true", help="the g = 0 (horizontal SCARA) variant")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")
    info.add_argument("--mjcf", metavar="FILE", help="also write the arm as a MuJoCo MJCF model")
    info.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    info.set_defaults(func=_cmd_info)

    sim = sub.add_parser(
        "simulate",
        help="simulate the default arm in closed loop (summary, JSON, log as CSV/NPZ, figure)",
        description="Simulate the default arm under one of the notes' controllers on a quintic move.",
    )
    _common(sim)
    _motion(sim)
    sim.add_argument("--gains", metavar="FILE.json", help="gains from `scarajax tune --out`")
    sim.add_argument(
        "--counts", type=int, default=0, help="sampled-data control through an encoder of this many counts"
    )
    sim.add_argument("--angle-noise", type=float, default=0.0, help="sampled-data control: angle noise std, rad")
    sim.add_argument("--log", metavar="FILE.csv|.npz", help="write the run as a log (t,q1,q2,tau1,tau2,...)")
    sim.add_argument("--log-counts", type=int, default=0, help="quantize the logged angles to this many counts")
    sim.add_argument("--torque-noise", type=float, default=0.0, help="relative noise on the logged torque")
    sim.add_argument("--plot", metavar="FILE.png", help="write a figure of q and tau")
    sim.add_argument(
        "--excitation",
        action="store_true",
        help=f"instead of the move: computed torque tracking an optimized Fourier excitation for "
        f"{EXCITATION_SECONDS:g} s (2 s with --quick), the log to identify from",
    )
    sim.set_defaults(func=_cmd_simulate)

    ident = sub.add_parser(
        "identify",
        help="estimate the base parameters from a measured log (CSV or NPZ)",
        description="Estimate a = [M12, m11, m22, D1, D2, g1, g2] from a log with columns "
        "t,q1,q2,tau1,tau2 (optional qd1,qd2,qdd1,qdd2), as CSV or NPZ. Without --data, a simulated "
        "excitation log of the default arm is used.",
    )
    _common(ident, out_help="write the estimate and its uncertainty as JSON")
    ident.add_argument("--data", metavar="FILE", help="the log (.csv or .npz); default: a simulated log")
    ident.add_argument("--seconds", type=float, default=10.0, help="length of the simulated log without --data")
    ident.add_argument("--method", choices=["least_squares", "gradient", "output_error"], default="least_squares")
    ident.add_argument("--window", type=int, default=None, help="Savitzky-Golay window (odd; default: from the log)")
    ident.add_argument("--order", type=int, default=None, help="Savitzky-Golay polynomial order (default 4)")
    ident.add_argument("--cutoff", type=float, default=None, help="parallel filter cutoff, Hz (default: from the log)")
    ident.add_argument(
        "--torque-hold", choices=["zoh", "sample"], default=None, help="torque convention (default: the log's own)"
    )
    ident.add_argument(
        "--segment", type=int, default=None, help="output error: samples per shooting segment (default: 0.2 s)"
    )
    ident.add_argument("--steps", type=int, default=None, help="optimizer iterations (gradient methods)")
    ident.add_argument("--physical", action="store_true", help="keep the estimate physically consistent")
    ident.set_defaults(func=_cmd_identify)

    tun = sub.add_parser(
        "tune",
        help="tune a controller's gains by gradient descent through rollouts",
        description="Tune the gains (kept positive) of gravity PD, computed torque, sliding mode (boundary "
        "layer) or adaptive control on a quintic move, by Adam through diffrax rollouts of the model, "
        "optionally over a batch of models around it (robust tuning).",
    )
    _common(tun)
    _motion(tun, dt=2e-3)
    tun.add_argument("--steps", type=int, default=50, help="optimizer steps (default 50)")
    tun.add_argument("--lr", type=float, default=0.2, help="Adam learning rate on the log-gains (default 0.2)")
    tun.add_argument("--models", type=int, default=8, help="models drawn around the model for robust tuning")
    tun.add_argument("--spread", type=float, default=0.2, help="relative spread of those models (default 0.2)")
    tun.add_argument("--risk", choices=["mean", "max", "cvar"], default="mean", help="reduction over the models")
    tun.add_argument("--alpha", type=float, default=0.9, help="CVaR level (default 0.9)")
    tun.add_argument("--effort", type=float, default=1e-6, help="weight of the torque effort (default 1e-6)")
    tun.add_argument("--overshoot", type=float, default=10.0, help="weight of the overshoot penalty (default 10)")
    tun.add_argument("--truncate", type=int, default=None, help="truncated backpropagation: steps per segment")
    tun.add_argument("--clip", type=float, default=None, help="clip the gradient to this norm")
    tun.set_defaults(func=_cmd_tune, save_every=5)

    mc = sub.add_parser(
        "montecarlo",
        help="Monte Carlo robustness of a controller on perturbed default arms",
        description="Run a controller on n default arms with every physical parameter perturbed and a payload "
        "at the tip, as jit-compiled batches sharded over the available devices; summarize.",
    )
    _common(mc)
    _motion(mc)
    mc.add_argument("--gains", metavar="FILE.json", help="gains from `scarajax tune --out`")
    mc.add_argument("--n", type=int, default=1000, help="number of perturbed arms (default 1000)")
    mc.add_argument("--uncertainty", type=float, default=0.2, help="relative uncertainty of every parameter")
    mc.add_argument("--payload", type=float, default=0.5, help="maximum payload at the tip, kg (default 0.5)")
    mc.add_argument("--chunk", type=int, default=1024, help="samples per compiled batch (default 1024)")
    mc.add_argument("--tolerance", type=float, default=0.01, help="success: final error below this, rad")
    mc.add_argument("--samples", action="store_true", help="include the per-sample metrics in the JSON")
    mc.set_defaults(func=_cmd_montecarlo)

    sw = sub.add_parser(
        "sweep",
        help="a metric over a grid of one or two plant or gain parameters, with a heatmap",
        description="Run the controller at every point of a grid (one vmapped batch). Axes: --param "
        "NAME=lo:hi:n or NAME=v1,v2,... where NAME is a plant field (m2, D1, ...) or a gain (Kp, Kd, ...).",
    )
    _common(sw, out_help="output directory for sweep.json and sweep.png (default scarajax_sweep)")
    _motion(sw)
    sw.add_argument("--param", action="append", metavar="NAME=SPEC", help="a grid axis (once or twice)")
    sw.add_argument("--metric", default="rms_error", help="rms_error, max_error, final_error, peak_torque, success")
    sw.set_defaults(func=_cmd_sweep)
    return parser


def _apply_config(parser: argparse.ArgumentParser, argv: Sequence[str] | None, args: argparse.Namespace):
    """Re-parse with the TOML file's values as defaults (so flags still override them)."""
    import tomllib
    from pathlib import Path

    path = Path(args.config)
    if not path.exists():
        raise ValueError(f"--config {args.config}: no such file")
    try:
        cfg = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"--config {args.config}: not valid TOML ({err})") from None
    cfg = cfg.get(args.command, cfg)  # a [tune] table, or top-level keys
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[args.command]
    known = {a.dest for a in sub._actions} - {"help", "config"}
    cfg = {k.replace("-", "_"): v for k, v in cfg.items()}
    unknown = sorted(set(cfg) - known)
    if unknown:
        raise ValueError(f"--config {args.config}: unknown option(s) {unknown} for `scarajax {args.command}`")
    sub.set_defaults(**cfg)
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    import jax

    x64 = jax.config.jax_enable_x64  # restored on return: main() may be called in-process
    try:
        if getattr(args, "config", None):
            args = _apply_config(parser, argv, args)
        _enable_precision(args)
        return int(args.func(args) or 0)
    except (ValueError, OSError, KeyError) as err:
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"scarajax {args.command}: error: {msg}", file=sys.stderr)
        return 2
    finally:
        jax.config.update("jax_enable_x64", x64)


if __name__ == "__main__":
    sys.exit(main())
