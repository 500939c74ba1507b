"""The `scarajax` command line.

Subcommands: `demo` (the whole pipeline on the built-in default arm), `info`, `simulate`,
`identify`, `tune`, `montecarlo`, `sweep`. Each takes flags or a TOML file (`--config FILE`,
keys named as the flags with underscores, e.g. `t1 = 0.5`, `move_time = 0.4`, at the top level
or in a table named after the command, `[tune]`; flags given on the command line override the
file), prints a summary, reports progress of long stages on stderr, and writes its results as
JSON with `--out`. `--quick` runs a small version of any of them.

**Inputs are checked before anything runs.** Every flag and config value is checked for its
type (a config's booleans must be booleans, its numbers must not be), finiteness and range;
vectors such as `--target` take exactly two numbers; numbers are written without underscores;
the files read (`--model`, `--gains`, `--data`, `--config`) are validated by
`scarajax.files`, naming the file, key or line and the value. A run whose saved arrays would
exceed `MAX_BATCH_BYTES` (2 GiB, estimated as runs x steps x 16 numbers x 8 bytes) is refused,
naming the flag (`--param`, `--chunk`, `--models`, `--t1`, `--seconds`).

**Outputs never replace inputs.** An output path that resolves to an input (the config file
included) or to another output is refused, as is an existing file that is not of the kind that
would be written there; every file written by `info`, `simulate`, `identify`, `tune`,
`montecarlo` and `sweep` is written to a temporary file and moved into place, so an
interrupted run leaves no half-written file.

**Exit status.** 0: done, results finite. 1 (`EXIT_DIVERGED`): the command ran but its result
failed: `simulate`'s run diverged or its solver failed (when and why is printed; the metrics
are NaN, `null` in the JSON, and no log is written), `tune` ended with a non-finite loss or
gains, `identify` with a non-finite estimate, or every run of `montecarlo` or `sweep` failed
(runs that fail among others are counted and flagged per sample or cell in the JSON, and the
exit status is 0). 2 (`EXIT_USAGE`): invalid arguments or input files, reported on one line
naming the flag, file, key or line and the value, never a traceback; nothing is written.

The command line chooses the precision (float64 by default, `--float32` to opt out); the
library itself never flips JAX's global switches.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Sequence


def _enable_precision(args: argparse.Namespace) -> None:
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))


def _enable_cache(args: argparse.Namespace) -> None:
    """The persistent compilation cache (`scarajax.cache`), unless `--no-cache`,
    `SCARAJAX_CACHE=off`, or a cache is already configured (JAX's own setting is kept). A cache
    directory that cannot be made is a note, not a failure: the run compiles as usual."""
    import jax

    from .cache import enable_compilation_cache

    if getattr(args, "no_cache", False) or jax.config.jax_compilation_cache_dir:
        return
    try:
        enable_compilation_cache()
    except OSError as err:
        print(f"scarajax: note: no compilation cache ({err})", file=sys.stderr)


def _configure_cpu() -> None:
    """One JAX device per CPU core, XLA's wider vectors and its fast-compile preset
    (`scarajax.cpu`), unless `SCARAJAX_CPU=off`. Skipped where JAX has already computed: those
    settings only take effect before the first computation."""
    from .cpu import configure_cpu

    try:
        configure_cpu(fast_compile=True)
    except RuntimeError:
        pass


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

    _guard(args, inputs={}, outputs={"--mjcf": (args.mjcf, "mjcf"), "--urdf": (args.urdf, "urdf")})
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
        from .files import write_atomic

        write_atomic(args.mjcf, to_mjcf(p))
        print(f"\nMJCF model written to {args.mjcf}", file=sys.stderr if args.json else sys.stdout)
    if args.urdf:
        from .files import write_atomic
        from .urdf import to_urdf

        write_atomic(args.urdf, to_urdf(p))
        print(
            f"\nURDF model written to {args.urdf} (z up; set the simulator's gravity to (0, 0, {0.0 - float(p.g):g}))",
            file=sys.stderr if args.json else sys.stdout,
        )
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from .files import read_log
    from .identification import identify
    from .params import BASE_PARAMETER_NAMES

    _guard(args, inputs={"--data": args.data}, outputs={"--out": (args.out, "json")})
    if args.data is None and (args.topic is not None or args.joints is not None):
        raise ValueError("--topic and --joints choose what to read from a ROS bag: give the bag with --data")
    # options of the iterative methods are refused where they do not apply, never ignored
    uses = {"--physical": ("gradient", "output_error"), "--steps": ("gradient", "output_error")}
    uses["--segment"] = ("output_error",)
    given = {"--physical": args.physical or None, "--steps": args.steps, "--segment": args.segment}
    unused = [flag for flag, v in given.items() if v is not None and args.method not in uses[flag]]
    if unused:
        need = " or ".join(uses[unused[0]])
        raise ValueError(f"{', '.join(unused)}: not used by --method {args.method} (only by --method {need})")
    if args.data is None:
        seconds = 2.0 if args.quick else args.seconds
        _check_size("--seconds", 1, int(seconds / 1e-3))
        print(f"no --data: simulating a {seconds:g} s excitation log of the default arm", file=sys.stderr)
        ds = _excitation_log(seconds, args.seed)
        path = Path("<simulated default arm>")
    else:
        path = Path(args.data)
        ds = read_log(path, flag="--data", topic=args.topic, joints=_joint_names(args.joints))
    if args.quick and args.steps is None and args.method != "least_squares":
        args.steps = 20
    kw = dict(window=args.window, order=args.order, physical=args.physical, torque_hold=args.torque_hold)
    if args.cutoff is not None:
        kw["cutoff"] = args.cutoff
    if args.method == "output_error" and args.segment is not None:
        kw["segment"] = args.segment
    if args.steps is not None:
        kw["steps"] = args.steps
    print(f"identifying from {path} ({ds.n} samples, dt = {float(ds.dt):.6g} s) by {args.method} ...", file=sys.stderr)
    import warnings
    from contextlib import nullcontext

    from .identification import IdentificationWarning
    from .output_error import reporting_progress

    if args.method != "least_squares":
        _note(args, f"compiling the {args.method.replace('_', '-')} fit (once, before its iterations) ...")
    # the iterative fits (output error's iterations take seconds each on a long log) report on stderr
    iterations = args.method != "least_squares" and not getattr(args, "quiet", False)
    report = reporting_progress(_IterationLines(args.method.replace("_", " "))) if iterations else nullcontext()
    with warnings.catch_warnings(), report:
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
    finite = bool(np.all(np.isfinite(a)))
    if not finite:
        print("the estimate is not finite: the fit failed", file=sys.stderr)
    if args.out:
        out = r.as_dict()
        out.update(data=str(path), samples=ds.n, finite=finite)
        data = {"--data": args.data}
        if args.data is not None and path.is_dir():  # a ROS 2 bag directory: the hash of each of its files
            data = {f"--data {f.name}": f for f in sorted(path.iterdir()) if f.is_file()}
        out["provenance"] = _provenance(args, data, method=args.method, options=kw)
        _write_json(args.out, out)
    return 0 if finite else EXIT_DIVERGED


# --- shared pieces --------------------------------------------------------------------------------

EXCITATION_SECONDS = 10.0
CONTROLLERS = ("none", "gravity_pd", "ff", "ffpd", "fbpd", "computed_torque", "sliding_mode", "adaptive", "mrac")
TUNABLE = ("gravity_pd", "computed_torque", "sliding_mode", "adaptive", "mrac")
EXIT_DIVERGED = 1  # the run finished but diverged, or its results are not finite
EXIT_USAGE = 2  # invalid arguments or input files; nothing was run or written
MAX_SEED = 2**32 - 1
# Refuse a run whose saved arrays would exceed this: cells (or samples) x saved steps x
# _FLOATS_PER_STEP numbers x 8 bytes. A sweep of 81 cells over 1000 steps needs ~10 MB.
MAX_BATCH_BYTES = 2 * 2**30
_FLOATS_PER_STEP = 16  # q, qd, tau, the reference and the controller's diagnostics, per saved step
_VECTORS = ("start", "target", "tau_max")
_PATHS = ("out", "data", "model", "gains", "log", "plot", "mjcf", "urdf", "animate")


class _UsageError(Exception):
    """An argparse error, reported on one line with a hint."""

    def __init__(self, prog: str, message: str):
        super().__init__(f"{prog}: error: {message}; see `{prog} --help`")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        raise _UsageError(self.prog, message)


def _real_arg(text: str) -> float:
    from .files import parse_number

    try:
        v = parse_number(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return v


def _int_arg(text: str) -> int:
    if not re.fullmatch(r"[+-]?[0-9]+", text.strip()):
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}")
    return int(text)


def _flag(name: str) -> str:
    return f"--{name.replace('_', '-')}"


# dest -> (test, what it must be); applied to every option a command has (None: not given).
_RULES = {
    "seed": (lambda v: 0 <= v <= MAX_SEED, f"an integer in [0, {MAX_SEED}]"),
    "t1": (lambda v: v > 0, "positive"),
    "dt": (lambda v: v > 0, "positive"),
    "move_time": (lambda v: v > 0, "positive"),
    "omega": (lambda v: 0 < v <= 1e150, "positive and at most 1e150 (Kp = omega^2 must be a finite number)"),
    "k": (lambda v: v > 0, "positive"),
    "gamma": (lambda v: v > 0, "positive"),
    "boundary_layer": (lambda v: v >= 0, "non-negative"),
    "reference_omega": (lambda v: 0 < v <= 1e150, "positive and at most 1e150 (its square is a gain)"),
    "reference_zeta": (lambda v: v > 0, "positive"),
    "model_error": (lambda v: v > -1, "greater than -1 (the model is a (1 + this))"),
    "save_every": (lambda v: v >= 1, "a positive integer"),
    "counts": (lambda v: v >= 0, "a non-negative integer"),
    "log_counts": (lambda v: v >= 0, "a non-negative integer"),
    "angle_noise": (lambda v: v >= 0, "non-negative"),
    "torque_noise": (lambda v: v >= 0, "non-negative"),
    "seconds": (lambda v: v >= 1, "at least 1 s"),
    "window": (lambda v: v >= 1 and v % 2 == 1, "a positive odd integer"),
    "order": (lambda v: v >= 0, "a non-negative integer"),
    "cutoff": (lambda v: v > 0, "positive"),
    "segment": (lambda v: v >= 1, "a positive integer"),
    "steps": (lambda v: v >= 1, "a positive integer"),
    "lr": (lambda v: v > 0, "positive"),
    "models": (lambda v: v >= 1, "a positive integer"),
    "spread": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "alpha": (lambda v: 0 < v < 1, "in (0, 1)"),
    "effort": (lambda v: v >= 0, "non-negative"),
    "overshoot": (lambda v: v >= 0, "non-negative"),
    "truncate": (lambda v: v >= 1, "a positive integer"),
    "clip": (lambda v: v > 0, "positive"),
    "n": (lambda v: v >= 1, "a positive integer"),
    "uncertainty": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "payload": (lambda v: v >= 0, "non-negative"),
    "chunk": (lambda v: v >= 1, "a positive integer"),
    "tolerance": (lambda v: v > 0, "positive"),
}


def _check_args(args: argparse.Namespace) -> None:
    """The range of every numeric option the command has, before anything runs."""
    for dest, (ok, what) in _RULES.items():
        v = getattr(args, dest, None)
        if v is None:
            continue
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and ok(v)):
            raise ValueError(f"{_flag(dest)} must be {what}; got {v!r}")
    for dest in _VECTORS:
        if getattr(args, dest, None) is not None:
            v = _vector(getattr(args, dest), dest)
            if dest == "tau_max" and not all(x > 0 for x in v):
                raise ValueError(f"--tau-max must be 2 positive torque limits; got {getattr(args, dest)!r}")


def _check_size(flag: str, batch: int, steps: int) -> None:
    """Refuse a run whose saved arrays would exceed `MAX_BATCH_BYTES`, naming `flag`."""
    need = float(batch) * (float(steps) + 1) * _FLOATS_PER_STEP * 8
    if need > MAX_BATCH_BYTES:
        raise ValueError(
            f"{flag}: {batch} run(s) x {steps} step(s) would need about {need / 2**30:.3g} GiB, more than the "
            f"limit of {MAX_BATCH_BYTES / 2**30:g} GiB (scarajax.cli.MAX_BATCH_BYTES); use fewer points or a "
            "larger --dt"
        )


def _steps_of(args) -> int:
    return int(args.t1 / args.dt + 1e-9)


def _guard(args, *, inputs: dict, outputs: dict) -> None:
    """Refuse outputs that are inputs (the config file included) or each other's."""
    from .files import check_outputs

    check_outputs(inputs={"--config": getattr(args, "config", None), **inputs}, outputs=outputs)


def _write_json(path, data) -> None:
    from pathlib import Path

    from .files import jsonable, write_atomic

    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(jsonable(data), indent=2) + "\n")
    print(f"results written to {path}")


def _note(args, message: str) -> None:
    """A line on stderr before a long wait (a compilation), unless `--quiet`."""
    if not getattr(args, "quiet", False):
        print(message, file=sys.stderr, flush=True)


PROGRESS_SECONDS = 2.0  # an iterative fit prints a progress line at most this often (and its first and last)


class _IterationLines:
    """Progress of an iterative fit on stderr, `progress(iteration, steps, cost, step)` (the hook
    of `scarajax.output_error.reporting_progress`): the first and the last iteration, and one
    line at most every `PROGRESS_SECONDS` between them; a new fit (iteration 1) always shows."""

    def __init__(self, what: str, every: float = PROGRESS_SECONDS):
        import time

        self.what, self.every, self.clock = what, every, time.monotonic
        self.last = None

    def __call__(self, k: int, steps: int, cost: float, step: float) -> None:
        now = self.clock()
        if self.last is None or k <= 1 or k >= steps or now - self.last >= self.every:  # each fit's first line
            self.last = now
            from .output_error import progress_line

            print("  " + progress_line(self.what, k, steps, cost, step), file=sys.stderr, flush=True)


def _provenance(args, inputs: dict, **used) -> dict:
    """The `provenance` object of a results file (`scarajax.provenance.provenance`): the command
    line, the seed, the versions, the input files (the config file included) with their SHA-256,
    and what the run `used`."""
    from .provenance import provenance

    return provenance(
        command=getattr(args, "command_line", None),
        seed=getattr(args, "seed", None),
        inputs={"--config": getattr(args, "config", None), **inputs},
        used=used,
    )


def _used(args, controller, a_hat) -> dict:
    """The controller, its gains and the model (with where it came from) that a run used."""
    import numpy as np

    from .params import BASE_PARAMETER_NAMES
    from .tuning import default_gains

    try:
        names = default_gains(controller) if controller is not None else ()
    except ValueError:  # a controller without gains (feedforward only)
        names = ()
    source = getattr(args, "model", None) or f"the default arm's base parameters x (1 + {args.model_error:g})"
    return dict(
        controller=getattr(args, "controller", None),
        gains={k: np.asarray(getattr(controller, k)) for k in names},
        gains_file=getattr(args, "gains", None),
        model=dict(source=source, a=dict(zip(BASE_PARAMETER_NAMES, np.asarray(a_hat).tolist(), strict=True))),
    )


def _vector(text, name: str, n: int = 2) -> list[float]:
    """`"0.8,-0.6"` -> [0.8, -0.6]: exactly `n` finite numbers."""
    from .files import parse_number

    if isinstance(text, (list, tuple)):
        parts = [str(x) for x in text]
    else:
        parts = [x for x in str(text).split(",")]
    try:
        v = [parse_number(x) for x in parts]
    except ValueError:
        v = []
    if len(v) != n or not all(math.isfinite(x) for x in v):
        raise ValueError(f"{_flag(name)} must be {n} comma-separated finite numbers (e.g. 0.8,-0.6); got {text!r}")
    return v


def _joint_names(text: str | None) -> tuple[str, str] | None:
    """`--joints "j1,j2"` -> ("j1", "j2"): two different, non-empty names."""
    if text is None:
        return None
    names = tuple(x.strip() for x in str(text).split(","))
    if len(names) != 2 or not all(names) or names[0] == names[1]:
        raise ValueError(f"--joints must be two different comma-separated joint names (e.g. j1,j2); got {text!r}")
    return names


def _model_a(args):
    """The controller's model: `--model FILE.json` (an `identify --out` result, validated by
    `scarajax.files.read_model`) or the default arm's base parameters scaled by
    `1 + --model-error`."""
    import jax.numpy as jnp

    from .files import read_model
    from .params import base_parameters, default_arm

    if getattr(args, "model", None):
        return jnp.asarray(read_model(args.model, flag="--model"))
    return base_parameters(default_arm()) * (1.0 + getattr(args, "model_error", 0.0))


def _reference(args):
    import jax.numpy as jnp

    from .trajectories import Quintic

    q0 = _vector(args.start, "start")
    q1 = _vector(args.target, "target")
    return Quintic(jnp.asarray(q0), jnp.asarray(q1), args.move_time)


def _controller(name: str, args, a_hat, ref):
    """A controller of the notes by name, with gains from `--omega` (critically damped: Kp =
    omega^2, Kd = 2 omega; sliding mode and adaptive: Lambda = omega, K_D or K from --k; mrac:
    the adaptive gains, with the move as the command of a reference model of bandwidth
    --reference-omega and damping --reference-zeta)."""
    import jax.numpy as jnp

    from .control import (
        Adaptive,
        ComputedTorque,
        GravityPD,
        InverseDynamicsFBPD,
        InverseDynamicsFF,
        InverseDynamicsFFPD,
        ModelReferenceAdaptive,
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
    if name == "mrac":
        return ModelReferenceAdaptive(
            ref,
            a_hat,
            omega_m=jnp.full(2, args.reference_omega),
            zeta_m=jnp.full(2, args.reference_zeta),
            Lambda=jnp.full(2, w),
            K_D=jnp.full(2, args.k),
            Gamma=args.gamma,
        )
    raise ValueError(f"--controller must be one of {CONTROLLERS}; got {name!r}")


def _with_gains_file(controller, path, name: str):
    """Replace the controller's gains by those of a `scarajax tune --out` JSON (validated by
    `scarajax.files.read_gains`: finite, positive, of the controller's shapes) tuned for the
    controller `name` (`--controller`)."""
    import jax.numpy as jnp

    from .tuning import with_gains

    gains = _gains_for(controller, path, name)
    return with_gains(controller, {k: jnp.asarray(v) for k, v in gains.items()})


def _gains_for(controller, path, name: str):
    """The gains of `path` that `controller` (`--controller name`) has, each of the shape of its
    field; a file that says it was tuned for another controller is refused (adaptive and mrac,
    computed_torque and ffpd share field names, so the names alone do not tell)."""
    import numpy as np

    from .files import read_gains, read_json

    gains = read_gains(path, flag="--gains")
    made = read_json(path, flag="--gains", expected="the JSON object of `scarajax tune --out`").get("controller")
    if isinstance(made, str) and made != name:
        raise ValueError(
            f"--gains {path}: key 'controller' is {made!r}: these gains were tuned for {made}, not for "
            f"--controller {name}"
        )
    for k, v in gains.items():
        cur = getattr(controller, k, None)
        if not hasattr(cur, "shape"):
            raise ValueError(f"--gains {path}: key 'gains.{k}' is not a gain of {type(controller).__name__}")
        if np.shape(cur) != v.shape:
            raise ValueError(
                f"--gains {path}: key 'gains.{k}' has shape {v.shape}; {type(controller).__name__} needs "
                f"{np.shape(cur)} (value {v.tolist()})"
            )
    return gains


def _excitation_log(seconds: float, seed: int):
    """A measured excitation log of the default arm (stage 1 of the demo)."""
    import jax

    from .pipeline import excitation_experiment

    k_exc, k_meas = jax.random.split(jax.random.key(seed))
    return excitation_experiment(seconds, k_exc, k_meas)[2]


def _quick_horizon(args, t1: float = 0.5, dt: float = 2e-3) -> None:
    """`--quick`: at most `t1` seconds at a step of at least `dt` (after the values are checked)."""
    if args.quick:
        args.t1, args.dt = min(args.t1, t1), max(args.dt, dt)


# --- commands --------------------------------------------------------------------------------------


def _cmd_demo(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .pipeline import number, percent, rate, run_demo

    out = Path(args.out or ("scarajax_demo_quick" if args.quick else "scarajax_demo"))
    _guard(
        args,
        inputs={},
        outputs={
            "--out": (out, "dir"),
            "--out results.json": (out / "results.json", "json"),
            "--out report.md": (out / "report.md", "text"),
            "--out report.html": (out / "report.html", "text"),
            "--out arm.gif": (out / "arm.gif", "figure"),
        },
    )
    r = run_demo(
        out, quick=args.quick, seed=args.seed, quiet=args.quiet, command=args.command_line, started=args.started
    )
    mc = r["monte_carlo"]
    print(f"scarajax demo ({r['mode']}): {r['timing']['total_s']:.1f} s (compiling {r['timing']['compile_s']:.1f} s)")
    ident = r["identification"]
    print(
        f"  identification: worst relative error LS {percent(ident['least_squares']['max_rel_error'])}, "
        f"OE {percent(ident['output_error']['max_rel_error'])}"
    )
    tu = r["tuning"]
    print(
        f"  tuning: loss {number(tu['initial_loss_models'])} -> {number(tu['final_loss_models'])} over the "
        f"identified models; on the true arm {number(tu['loss_on_true_arm']['untuned'])} -> "
        f"{number(tu['loss_on_true_arm']['tuned'])} (see the report)"
    )
    print(f"  Monte Carlo ({mc['n']} arms): success untuned {rate(mc['untuned'])}, tuned {rate(mc['tuned'])}")
    print(f"report: {out / 'report.md'} (and {out / 'report.html'}, self-contained)\nresults: {out / 'results.json'}")
    print("figures: " + ", ".join(str(out / f) for f in r["figures"]))
    return 0


def _run_of(args: argparse.Namespace, sensor=None):
    """The run options of a command (`--t1`, `--dt`, `--save-every`, `--tau-max`) as one
    `RunConfig`, the same for simulate, tune, montecarlo and sweep."""
    import jax.numpy as jnp

    from .simulation import RunConfig

    tau_max = None if args.tau_max is None else jnp.asarray(_vector(args.tau_max, "tau_max"))
    return RunConfig(t1=args.t1, dt=args.dt, save_every=args.save_every, tau_max=tau_max, sensor=sensor)


def _cmd_simulate(args: argparse.Namespace) -> int:
    import jax.numpy as jnp
    import numpy as np

    from .metrics import failure_reason, trajectory_metrics
    from .params import default_arm
    from .simulation import Sensor, simulate

    if args.log is not None and not str(args.log).lower().endswith((".csv", ".npz", ".mcap")):
        raise ValueError(f"--log {args.log}: must end in .csv, .npz or .mcap (the formats identify reads)")
    if args.log is not None and str(args.log).lower().endswith(".mcap"):
        import importlib.util

        if importlib.util.find_spec("rosbags") is None:
            raise ValueError(
                f"--log {args.log}: writing a ROS 2 bag needs the optional package rosbags: pip install 'scarajax[ros]'"
            )
    if args.plot is not None:
        _check_figure_suffix("--plot", args.plot)
    if args.animate is not None and not str(args.animate).lower().endswith(".gif"):
        raise ValueError(f"--animate {args.animate}: must end in .gif (an animated GIF)")
    _guard(
        args,
        inputs={"--model": args.model, "--gains": args.gains},
        outputs={
            "--out": (args.out, "json"),
            "--log": (args.log, "log"),
            "--plot": (args.plot, "figure"),
            "--animate": (args.animate, "figure"),
        },
    )
    _quick_horizon(args)
    _check_size("--t1", 1, _steps_of(args))
    p = default_arm()
    ref = _reference(args)
    a_hat = _model_a(args)
    c = _controller(args.controller, args, a_hat, ref)
    if c is not None and args.gains:
        c = _with_gains_file(c, args.gains, args.controller)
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
        tr = simulate(p, c, q0, jnp.zeros(2), _run_of(args, sensor))
    failure = failure_reason(tr)
    result = dict(
        controller=args.controller,
        t1=args.t1,
        dt=args.dt,
        final_q=np.asarray(tr.q[-1]).tolist(),
        final_qd=np.asarray(tr.qd[-1]).tolist(),
        diverged=bool(tr.diverged),
        solver_ok=bool(tr.solver_ok),
        failure=failure,
    )
    if c is not None and tr.e is not None:
        m = {k: float(v) for k, v in trajectory_metrics(tr).items() if k not in ("diverged", "solver_ok")}
        # a failed run has no tracking error: NaN here, null in the JSON, never a number that looks fine
        result["metrics"] = {k: math.nan for k in m} if failure else m
    print(f"final q = {result['final_q']}, qd = {result['final_qd']}, diverged: {result['diverged']}")
    if failure:
        print(f"RUN FAILED: {failure}; no tracking error is reported (metrics NaN)")
    elif "metrics" in result:
        m = result["metrics"]
        print(
            f"tracking error: RMS {m['rms_error']:.4g} rad, max {m['max_error']:.4g} rad, final {m['final_error']:.4g}"
            f" rad; peak torque {m['peak_torque']:.4g} N m"
        )
    if args.log and failure:
        print(f"log not written to {args.log}: the run failed", file=sys.stderr)
    elif args.log:
        from .dataset import Dataset
        from .files import atomic_path
        from .measurement import measure

        if args.torque_noise > 0 or args.log_counts:
            import jax

            ds = measure(
                tr, jax.random.key(args.seed), counts_per_rev=args.log_counts or None, torque_noise=args.torque_noise
            )
        else:
            ds = Dataset.from_trajectory(tr)
        with atomic_path(args.log) as tmp:
            if str(args.log).lower().endswith(".npz"):
                ds.to_npz(tmp)
            elif str(args.log).lower().endswith(".mcap"):
                ds.to_rosbag(tmp)  # a JointState bag: no torque convention (identify --torque-hold)
            else:
                ds.to_csv(tmp)
        result["log"] = str(args.log)
        print(f"log written to {args.log}")
    if args.plot:
        _plot_run(tr, args.plot, f"{args.controller} on the default arm")
        result["plot"] = str(args.plot)
    if args.animate and failure:
        print(f"animation not written to {args.animate}: the run failed", file=sys.stderr)
    elif args.animate:
        from .animation import animate

        animate(tr, p, args.animate, title=f"{args.controller} on the default arm")
        result["animation"] = str(args.animate)
        print(f"animation written to {args.animate}")
    if args.out:
        inputs = {"--model": args.model, "--gains": args.gains}
        result["provenance"] = _provenance(args, inputs, **_used(args, c, a_hat))
        _write_json(args.out, result)
    return EXIT_DIVERGED if failure else 0


def _check_figure_suffix(flag: str, path) -> None:
    from pathlib import Path

    formats = (".png", ".pdf", ".svg", ".jpg", ".jpeg")
    if Path(path).suffix.lower() not in formats:
        raise ValueError(f"{flag} {path}: a figure must end in one of {', '.join(formats)}")


def _plot_run(tr, path, title) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].plot(np.asarray(tr.t), np.asarray(tr.q), label=["q1", "q2"])
    if tr.target.q is not None:
        ax[0].plot(np.asarray(tr.t), np.asarray(tr.target.q), "k:", lw=0.8, label=["q_d", None])
    ax[0].set_ylabel("q (rad)")
    ax[0].legend()
    ax[1].plot(np.asarray(tr.t), np.asarray(tr.tau), label=["tau1", "tau2"])
    ax[1].set_ylabel("tau (N m)")
    ax[1].set_xlabel("t (s)")
    ax[1].legend()
    fig.suptitle(title)
    fig.tight_layout()
    from .files import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    print(f"figure written to {path}")


def _bounds_of(items: list[str] | None) -> dict[str, tuple[float, float]] | None:
    """`--bound GAIN=LOW:HIGH` (repeated) as `tune`'s `bounds`; a `ValueError` naming the flag."""
    from .files import parse_number

    if not items:
        return None
    out = {}
    for text in items:
        name, eq, span = text.partition("=")
        lo, colon, hi = span.partition(":")
        try:
            pair = (parse_number(lo), parse_number(hi))
        except ValueError:
            pair = None
        if not (eq and colon and name.strip()) or pair is None:
            raise ValueError(f"--bound must be GAIN=LOW:HIGH with numbers (e.g. Kd=1:500); got {text!r}")
        if not all(math.isfinite(v) for v in pair):
            raise ValueError(f"--bound needs finite LOW and HIGH (e.g. Kd=1:500); got {text!r}")
        if name.strip() in out:
            raise ValueError(f"--bound names {name.strip()} twice")
        out[name.strip()] = pair
    return out


def _cmd_tune(args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp
    import optax

    from .losses import Effort, Overshoot, TrackingError
    from .tuning import tune
    from .uncertainty import models_around

    if args.controller not in TUNABLE:
        raise ValueError(f"--controller must be one of {TUNABLE} for tune; got {args.controller!r}")
    _guard(args, inputs={"--model": args.model}, outputs={"--out": (args.out, "json")})
    bounds = _bounds_of(args.bound)
    if args.quick:
        _quick_horizon(args)
        args.steps = min(args.steps, 5)
        args.models = min(args.models, 4)
    _check_size("--models", args.models, _steps_of(args))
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
    nb = 1 if plants.ndim == 1 else plants.shape[0]
    print(
        f"tuning {args.controller} over {nb} model(s) for {args.steps} steps "
        f"(horizon {args.t1:g} s, dt {args.dt:g} s) ...",
        file=sys.stderr,
    )
    _note(args, "compiling the tuning step (once, before step 1) ...")

    def progress(k, value, gnorm):
        if k == 1 or k % max(1, args.steps // 10) == 0 or k == args.steps:
            print(f"  step {k:4d}/{args.steps}  loss {value:.5e}  |grad| {gnorm:.3e}", file=sys.stderr, flush=True)

    r = tune(
        c,
        plants,
        loss,
        optax.adam(args.lr),
        run=_run_of(args),
        steps=args.steps,
        q0=q0,
        risk=args.risk,
        alpha=args.alpha,
        truncate=args.truncate,
        clip_norm=args.clip,
        bounds=bounds,
        progress=progress,
    )
    print(f"loss {r.initial_loss:.5g} -> {r.final_loss:.5g} in {r.seconds:.1f} s (+ {r.compile_seconds:.1f} s compile)")
    for k, v in r.gains.items():
        print(f"  {k} = {jnp.asarray(v).tolist()}")
    finite = math.isfinite(float(r.final_loss)) and all(bool(jnp.all(jnp.isfinite(v))) for v in r.gains.values())
    if not finite:
        print("TUNING FAILED: the loss or the gains are not finite (a rollout diverged)")
    if args.out:
        used = _used(args, c, a_hat)
        used["initial_gains"] = used.pop("gains")
        d = dict(controller=args.controller, finite=finite, bounds=bounds, **r.as_dict())
        d["provenance"] = _provenance(args, {"--model": args.model}, **used)
        _write_json(args.out, d)
    return 0 if finite else EXIT_DIVERGED


def _cmd_montecarlo(args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from .montecarlo import monte_carlo
    from .params import default_arm
    from .uncertainty import Uncertainty

    if args.controller == "none":
        raise ValueError("--controller none has no tracking error to measure; pick a controller")
    _guard(args, inputs={"--model": args.model, "--gains": args.gains}, outputs={"--out": (args.out, "json")})
    if args.quick:
        _quick_horizon(args)
        args.n = min(args.n, 64)
    _check_size("--chunk", min(args.chunk, args.n), _steps_of(args))
    a_hat = _model_a(args)
    ref = _reference(args)
    c = _controller(args.controller, args, a_hat, ref)
    if args.gains:
        c = _with_gains_file(c, args.gains, args.controller)
    unc = Uncertainty.all(args.uncertainty, payload_max=args.payload)
    q0 = jnp.asarray(_vector(args.start, "start"))
    print(f"Monte Carlo: {args.controller} on {args.n} perturbed default arms ...", file=sys.stderr)
    _note(args, "compiling the Monte Carlo batch (once, on the first chunk) ...")
    r = monte_carlo(
        c,
        default_arm(),
        unc,
        args.n,
        jax.random.key(args.seed),
        _run_of(args),
        q0=q0,
        chunk_size=min(args.chunk, args.n),
        tolerance=args.tolerance,
        progress=not args.quiet,
    )
    s = r.summary
    from .pipeline import rate  # the demo's format of a success rate: 0.39 % (1/256)

    print(f"success {rate(s)}, diverged {s['n_diverged']}, solver failed {s.get('n_solver_failed', 0)}")
    for m, st in s["metrics"].items():
        if st["mean"] is not None:
            print(f"  {m:12s} median {st['q50']:.4g}  95 % {st['q95']:.4g}  max {st['max']:.4g}")
        else:
            print(f"  {m:12s} not measured: every run diverged or failed")
    if args.out:
        d = dict(controller=args.controller, **r.as_dict(samples=args.samples))
        ok = ~np.asarray(r.samples["diverged"], bool) & np.asarray(r.samples["solver_ok"], bool)
        d["failed_samples"] = np.flatnonzero(~ok).tolist()  # indices of the diverged or failed runs
        d["provenance"] = _provenance(args, {"--model": args.model, "--gains": args.gains}, **_used(args, c, a_hat))
        _write_json(args.out, d)
    return 0 if s["metrics_n"] > 0 else EXIT_DIVERGED


def _grid_axis(text: str):
    """`NAME=lo:hi:n` (linear) or `NAME=v1,v2,...` -> (name, number of values, a function that
    makes the values): the count is known before any array is allocated."""
    import numpy as np

    from .files import parse_number

    bad = f"--param must be NAME=lo:hi:n or NAME=v1,v2,... with finite numbers; got {text!r}"
    if "=" not in text:
        raise ValueError(bad)
    name, spec = (x.strip() for x in text.split("=", 1))
    if not name:
        raise ValueError(bad)
    try:
        if ":" in spec:
            lo, hi, n = spec.split(":")
            lo, hi = parse_number(lo), parse_number(hi)
            if not re.fullmatch(r"\s*[0-9]+\s*", n):
                raise ValueError(bad)
            n = int(n)
            values = [lo, hi]

            def make():
                return np.linspace(lo, hi, n)
        else:
            values = [parse_number(v) for v in spec.split(",")]
            n = len(values)

            def make():
                return np.array(values)
    except ValueError:
        raise ValueError(bad) from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(bad)
    if n < 1:
        raise ValueError(f"--param {text!r}: no values")
    return name, n, make


def _cmd_sweep(args: argparse.Namespace) -> int:
    from pathlib import Path

    import jax.numpy as jnp
    import numpy as np

    from .params import default_arm
    from .sweep import plot_heatmap, sweep

    params = args.param or (["m2=1:6:5", "Kp=25:400:5"] if args.quick else ["m2=1:6:9", "Kp=25:400:9"])
    if len(params) > 2:
        raise ValueError(f"--param may be given once or twice (one or two grid axes); got {len(params)}: {params}")
    axes = [_grid_axis(x) for x in params]
    if len(axes) == 2 and axes[0][0] == axes[1][0]:
        raise ValueError(f"--param {axes[0][0]!r} is given twice ({params[0]!r}, {params[1]!r}); name two axes")
    if args.controller == "none":
        raise ValueError("--controller none has no tracking error to sweep; pick a controller")
    out = Path(args.out or "scarajax_sweep")
    fig = out / "sweep.png"
    _guard(
        args,
        inputs={"--model": args.model},
        outputs={
            "--out": (out, "dir"),
            "--out sweep.json": (out / "sweep.json", "json"),
            "--out sweep.png": (fig, "figure"),
        },
    )
    _quick_horizon(args)
    _check_size("--param", math.prod(n for _, n, _ in axes), _steps_of(args))
    grid = {name: make() for name, _, make in axes}
    a_hat = _model_a(args)
    c = _controller(args.controller, args, a_hat, _reference(args))
    q0 = jnp.asarray(_vector(args.start, "start"))
    print(f"sweeping {' x '.join(f'{k} ({len(v)})' for k, v in grid.items())} as one batch ...", file=sys.stderr)
    _note(args, "compiling the sweep's batch (once, for the whole grid) ...")
    r = sweep(
        c,
        default_arm(),
        grid,
        _run_of(args),
        q0=q0,
        metric=args.metric,
    )
    out.mkdir(parents=True, exist_ok=True)
    from .files import atomic_path

    with atomic_path(fig) as tmp:
        plot_heatmap(r, tmp, metric=args.metric)
    failed = np.asarray(r.metrics["diverged"], bool) | ~np.asarray(r.metrics["solver_ok"], bool)
    vals = np.asarray(r.values, np.float64)
    measured = vals[~failed & np.isfinite(vals)]
    if measured.size:
        print(f"{args.metric}: min {measured.min():.4g}, max {measured.max():.4g} over {measured.size} cell(s)")
    if failed.any():
        print(
            f"{int(failed.sum())} of {failed.size} cell(s) DIVERGED or failed (flagged in sweep.json, x in the figure)"
        )
    print(f"figure {fig}")
    d = r.as_dict()
    d["failed_cells"] = np.argwhere(failed).tolist()  # grid indices of the diverged or failed runs
    used = _used(args, c, a_hat)
    used["swept"] = list(grid)  # these fields of the plant or gains take the grid's values in each cell
    d["provenance"] = _provenance(args, {"--model": args.model}, **used)
    _write_json(out / "sweep.json", d)
    return 0 if measured.size else EXIT_DIVERGED


# --- the parser -----------------------------------------------------------------------------------


def _common(p: argparse.ArgumentParser, *, out_help: str = "write the results as JSON to this file") -> None:
    p.add_argument("--config", metavar="FILE.toml", help="read options from a TOML file (flags override it)")
    p.add_argument("--out", metavar="PATH", help=out_help)
    p.add_argument("--quick", action="store_true", help="a small, fast version (about a minute or less)")
    p.add_argument("--seed", type=_int_arg, default=0, help="PRNG seed (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")


def _motion(p: argparse.ArgumentParser, *, t1: float = 1.0, dt: float = 1e-3) -> None:
    g = p.add_argument_group("motion and controller")
    g.add_argument("--controller", choices=CONTROLLERS, default="computed_torque")
    g.add_argument("--start", default="0,0", help="initial joint angles and start of the move, rad (default 0,0)")
    g.add_argument("--target", default="0.8,-0.6", help="target joint angles, rad (default 0.8,-0.6)")
    g.add_argument("--move-time", type=_real_arg, default=0.5, help="duration of the quintic move, s (default 0.5)")
    g.add_argument("--t1", type=_real_arg, default=t1, help=f"simulated time, s (default {t1:g})")
    g.add_argument("--dt", type=_real_arg, default=dt, help=f"RK4 step, s (default {dt:g})")
    g.add_argument("--save-every", type=_int_arg, default=1, help="keep every k-th step (default 1)")
    g.add_argument("--omega", type=_real_arg, default=10.0, help="gains: Kp = omega^2, Kd = 2 omega (Lambda = omega)")
    g.add_argument("--k", type=_real_arg, default=5.0, help="sliding mode K / adaptive K_D (default 5)")
    g.add_argument(
        "--boundary-layer", type=_real_arg, default=0.05, help="sliding-mode boundary layer phi (default 0.05)"
    )
    g.add_argument("--gamma", type=_real_arg, default=0.5, help="adaptive gain Gamma (default 0.5)")
    g.add_argument(
        "--reference-omega", type=_real_arg, default=20.0, help="mrac: reference-model bandwidth, rad/s (default 20)"
    )
    g.add_argument("--reference-zeta", type=_real_arg, default=1.0, help="mrac: reference-model damping (default 1)")
    g.add_argument("--tau-max", default=None, help="torque limits, N m, e.g. 80,40 (default none)")
    g.add_argument("--model", metavar="FILE.json", help="controller model from `scarajax identify --out`")
    g.add_argument("--model-error", type=_real_arg, default=0.0, help="without --model: the model is a (1 + this)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="scarajax",
        description="Differentiable JAX toolkit for the 2-DOF planar (SCARA-type) arm.",
        epilog="exit status: 0 done; 1 the run diverged or its result is not finite (reported, metrics NaN); "
        "2 invalid arguments or input files (one line naming the flag, file, key or line; nothing written)",
    )
    parser.add_argument(
        "--no-cache",
        action="store_true",
        help="do not keep compiled programs in the persistent cache (default: on, in ~/.cache/scarajax/jax; "
        "SCARAJAX_CACHE=off also turns it off, SCARAJAX_CACHE=DIR moves it)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    demo = sub.add_parser(
        "demo",
        help="the whole pipeline on the built-in default arm: simulate, identify, tune, Monte Carlo, report",
        description="Simulate an excitation experiment with sensor noise, identify the base parameters (least "
        "squares and output error), tune computed-torque gains on the identified model, run Monte Carlo "
        "robustness of the tuned and the untuned controller, and write DIR/report.md (the report, showing its "
        "figures), DIR/report.html (the same in one self-contained file), DIR/results.json (with the run's "
        "provenance), PNG figures and DIR/arm.gif (the tuned controller on the true arm).",
    )
    _common(demo, out_help="output directory (default scarajax_demo or scarajax_demo_quick)")
    demo.set_defaults(func=_cmd_demo)

    info = sub.add_parser("info", help="print the built-in default arm and its base parameters")
    info.add_argument("--horizontal", action="store_true", help="the g = 0 (horizontal SCARA) variant")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")
    info.add_argument("--mjcf", metavar="FILE", help="also write the arm as a MuJoCo MJCF model")
    info.add_argument("--urdf", metavar="FILE", help="also write the arm as a URDF robot description")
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
        "--counts", type=_int_arg, default=0, help="sampled-data control through an encoder of this many counts"
    )
    sim.add_argument("--angle-noise", type=_real_arg, default=0.0, help="sampled-data control: angle noise std, rad")
    sim.add_argument(
        "--log",
        metavar="FILE.csv|.npz|.mcap",
        help="write the run as a log (t,q1,q2,tau1,tau2,...; .mcap: a ROS 2 bag of sensor_msgs/JointState)",
    )
    sim.add_argument("--log-counts", type=_int_arg, default=0, help="quantize the logged angles to this many counts")
    sim.add_argument("--torque-noise", type=_real_arg, default=0.0, help="relative noise on the logged torque")
    sim.add_argument("--plot", metavar="FILE.png", help="write a figure of q and tau")
    sim.add_argument("--animate", metavar="FILE.gif", help="write an animation of the arm (GIF, 20 frames per s)")
    sim.add_argument(
        "--excitation",
        action="store_true",
        help=f"instead of the move: computed torque tracking an optimized Fourier excitation for "
        f"{EXCITATION_SECONDS:g} s (2 s with --quick), the log to identify from",
    )
    sim.set_defaults(func=_cmd_simulate)

    ident = sub.add_parser(
        "identify",
        help="estimate the base parameters from a measured log (CSV, NPZ, ROS 2 or ROS 1 bag)",
        description="Estimate a = [M12, m11, m22, D1, D2, g1, g2] from a log with columns "
        "t,q1,q2,tau1,tau2 (optional qd1,qd2,qdd1,qdd2), as CSV or NPZ, or from the "
        "sensor_msgs/msg/JointState messages of a ROS 2 bag (a bag directory, .mcap or .db3) or a ROS 1 .bag. "
        "Without --data, a simulated excitation log of the default arm is used.",
    )
    _common(ident, out_help="write the estimate and its uncertainty as JSON")
    ident.add_argument(
        "--data",
        metavar="FILE",
        help="the log (.csv, .npz, a ROS 2 bag: .mcap, .db3, a bag directory, or a ROS 1 .bag); default: simulated",
    )
    ident.add_argument("--topic", metavar="NAME", help="ROS bag: the JointState topic (default: the only one)")
    ident.add_argument(
        "--joints", metavar="J1,J2", help="ROS bag: the two joints' names (default: the first message's first two)"
    )
    ident.add_argument("--seconds", type=_real_arg, default=10.0, help="length of the simulated log without --data")
    ident.add_argument("--method", choices=["least_squares", "gradient", "output_error"], default="least_squares")
    ident.add_argument(
        "--window", type=_int_arg, default=None, help="Savitzky-Golay window (odd; default: from the log)"
    )
    ident.add_argument("--order", type=_int_arg, default=None, help="Savitzky-Golay polynomial order (default 4)")
    ident.add_argument(
        "--cutoff", type=_real_arg, default=None, help="parallel filter cutoff, Hz (default: from the log)"
    )
    ident.add_argument(
        "--torque-hold", choices=["zoh", "sample"], default=None, help="torque convention (default: the log's own)"
    )
    ident.add_argument(
        "--segment", type=_int_arg, default=None, help="output error: samples per shooting segment (default: 0.2 s)"
    )
    ident.add_argument("--steps", type=_int_arg, default=None, help="optimizer iterations (gradient methods)")
    ident.add_argument("--physical", action="store_true", help="keep the estimate physically consistent")
    ident.set_defaults(func=_cmd_identify)

    tun = sub.add_parser(
        "tune",
        help="tune a controller's gains by gradient descent through rollouts",
        description="Tune the gains (kept positive) of gravity PD, computed torque, sliding mode (boundary "
        "layer), adaptive or model reference adaptive (mrac) control on a quintic move, by Adam through "
        "diffrax rollouts of the model, optionally over a batch of models around it (robust tuning).",
    )
    _common(tun)
    _motion(tun, dt=2e-3)
    tun.add_argument("--steps", type=_int_arg, default=50, help="optimizer steps (default 50)")
    tun.add_argument("--lr", type=_real_arg, default=0.2, help="Adam learning rate on the log-gains (default 0.2)")
    tun.add_argument("--models", type=_int_arg, default=8, help="models drawn around the model for robust tuning")
    tun.add_argument("--spread", type=_real_arg, default=0.2, help="relative spread of those models (default 0.2)")
    tun.add_argument("--risk", choices=["mean", "max", "cvar"], default="mean", help="reduction over the models")
    tun.add_argument("--alpha", type=_real_arg, default=0.9, help="CVaR level (default 0.9)")
    tun.add_argument("--effort", type=_real_arg, default=1e-6, help="weight of the torque effort (default 1e-6)")
    tun.add_argument("--overshoot", type=_real_arg, default=10.0, help="weight of the overshoot penalty (default 10)")
    tun.add_argument("--truncate", type=_int_arg, default=None, help="truncated backpropagation: steps per segment")
    tun.add_argument("--clip", type=_real_arg, default=None, help="clip the gradient to this norm")
    tun.add_argument(
        "--bound",
        action="append",
        default=None,
        metavar="GAIN=LOW:HIGH",
        help="keep a tuned gain (a matrix gain's eigenvalues) inside LOW..HIGH, e.g. Kd=1:500 (repeatable)",
    )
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
    mc.add_argument("--n", type=_int_arg, default=1000, help="number of perturbed arms (default 1000)")
    mc.add_argument("--uncertainty", type=_real_arg, default=0.2, help="relative uncertainty of every parameter")
    mc.add_argument("--payload", type=_real_arg, default=0.5, help="maximum payload at the tip, kg (default 0.5)")
    mc.add_argument("--chunk", type=_int_arg, default=1024, help="samples per compiled batch (default 1024)")
    mc.add_argument("--tolerance", type=_real_arg, default=0.01, help="success: final error below this, rad")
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


def _option_kinds(sub: argparse.ArgumentParser) -> dict:
    """Each option of a subcommand -> the kind of value a config file may give it."""
    kinds = {}
    for a in sub._actions:
        if not a.option_strings or a.dest in ("help", "config"):
            continue
        if isinstance(a, argparse._StoreTrueAction):
            kinds[a.dest] = "bool"
        elif isinstance(a, argparse._AppendAction):
            kinds[a.dest] = "strings"
        elif a.choices is not None:
            kinds[a.dest] = tuple(a.choices)
        elif a.type is _real_arg:
            kinds[a.dest] = "float"
        elif a.type is _int_arg:
            kinds[a.dest] = "int"
        elif a.dest in _VECTORS:
            kinds[a.dest] = "vector"
        elif a.dest in _PATHS:
            kinds[a.dest] = "path"
        else:
            kinds[a.dest] = "str"
    return kinds


def _subparser(parser: argparse.ArgumentParser, command: str) -> argparse.ArgumentParser:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]


def _apply_config(parser: argparse.ArgumentParser, argv: Sequence[str] | None, args: argparse.Namespace):
    """Re-parse with the TOML file's values (checked by `scarajax.files.read_config`) as
    defaults, so that flags still override them (a `--param` flag replaces the file's axes)."""
    from .files import read_config

    sub = _subparser(parser, args.command)
    commands = tuple(next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices)
    cfg = read_config(args.config, flag="--config", command=args.command, commands=commands, options=_option_kinds(sub))
    lists = {k: v for k, v in cfg.items() if isinstance(v, list)}
    sub.set_defaults(**{k: v for k, v in cfg.items() if k not in lists})
    args = _parse(parser, argv)
    for k, v in lists.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    return args


def _parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    args, extra = parser.parse_known_args(argv)
    if extra:
        raise _UsageError(f"scarajax {args.command}", f"unrecognized arguments: {' '.join(extra)}")
    return args


def _process_start() -> float:
    """The `time.perf_counter()` value at which this process started, read from Linux's /proc
    (the start time in clock ticks since boot, against the uptime); elsewhere, now."""
    import os
    import time

    now = time.perf_counter()
    try:
        with open("/proc/self/stat") as f:
            ticks = float(f.read().rsplit(")", 1)[1].split()[19])  # field 22, starttime
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        age = uptime - ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return now
    return now - max(age, 0.0)


def main(argv: Sequence[str] | None = None) -> int:
    """Run `scarajax ARGS`; returns the exit status (0 done, 1 a run diverged, 2 invalid input)."""
    import time

    started = time.perf_counter()  # the demo's timing table counts the start-up from here
    parser = build_parser()
    import jax

    if argv is None:  # the program itself; main(argv) in a caller's process leaves its JAX settings alone
        _configure_cpu()

    x64 = jax.config.jax_enable_x64  # restored on return: main() may be called in-process
    command = "scarajax"
    try:
        args = _parse(parser, argv)
        command = f"scarajax {args.command}"
        if getattr(args, "config", None):
            args = _apply_config(parser, argv, args)
        _check_args(args)
        args.command_line = list(sys.argv) if argv is None else ["scarajax", *argv]  # for the provenance
        args.started = _process_start() if argv is None else started  # the program's start, or this call's
        _enable_precision(args)
        _enable_cache(args)
        return int(args.func(args) or 0)
    except _UsageError as err:
        print(err, file=sys.stderr)
        return EXIT_USAGE
    except (ValueError, OSError, KeyError) as err:
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        if isinstance(err, OSError) and err.filename is not None:
            msg = f"{err.filename}: {err.strerror or err}"
        text = " ".join(str(msg).splitlines())  # one line
        print(f"{command}: error: {text}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        jax.config.update("jax_enable_x64", x64)


if __name__ == "__main__":
    sys.exit(main())
