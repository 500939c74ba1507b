"""`scarajax.identify` on measured logs, most of them made by an engine no one here wrote.

    python experiments/identification_cases.py [--quick] [--out DIR]

Each case is one log; each is identified by `identify(ds)` (least squares) and
`identify(ds, "output_error")`, both with their defaults. Reported per case and method: the
relative error of each base parameter, the error in standard errors `(a_hat - a) / std`, the
warnings raised (recorded with `warnings.catch_warnings`) and any exception (its text).

- `a_readme_chain`: the README's `scarajax simulate --controller computed_torque --target 0.8,-0.6
  --log run.csv` (a 1 s quintic move of the default arm), read back with `Dataset.from_csv`;
- `b_scarajax_100hz`: the README's Fourier reference on the default arm under computed torque,
  `simulate(..., t1=4, dt=1e-3, save_every=10)`, `measure(..., counts_per_rev=2**16,
  torque_noise=0.01)`: a 100 Hz log from scarajax's own simulator;
- `c_mujoco_transient`: [`mujoco_log`][] on a random arm, 1 kHz, 10 s, 2^16 counts, 1 % torque
  noise, starting 0.5 rad off the reference (a start-up transient);
- `d_mujoco_steady`: the same arm and reference, started on the reference;
- `e_joint2_locked`: MuJoCo's inverse dynamics (`mj_inverse`) of the arm moving joint 1 on a
  multi-sine with joint 2 fixed, same encoder and noise; `e_at_rest`: the arm holding still;
- `f_absurd_cell`: the steady log written as CSV with one torque cell set to 1e300, read back;
  `f_absurd_cell_in_memory`: the same cell set in the `Dataset` itself (`replace`);
  `f_large_cell`: one cell at 1e6 N m instead;
- `g_steady_250hz`, `g_steady_100hz`: the steady MuJoCo log at 250 Hz and 100 Hz;
- `h_ct_clean`: MuJoCo, random arm 1 under a digital computed-torque loop that reads the
  logged encoder, tracking an optimized excitation, 1 kHz; then the same log with a model
  error that no standard error can cover: `h_ct_gain_2pct` (joint 1's torque sensor 2 % high),
  `h_ct_delay_1_sample` (the torque logged one sample late), `h_ct_coulomb_2pct` (Coulomb
  friction of 2 % of each joint's RMS torque, which the model has no term for). Each must carry
  a warning.

`--cases PREFIX[,PREFIX]` runs only the cases whose names start so (`--cases h`).

`--quick` (a smoke test) runs only `c`, `e_at_rest` and `f_absurd_cell`, with 2 s logs; each
`identify` call compiles anew, about 10 s for least squares and 30 s for output error.
"""

from __future__ import annotations

import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from _common import cli, option, out_dir, periodic_reference, write_json  # noqa: E402

import scarajax as sj  # noqa: E402
import scarajax.cli  # noqa: E402
from scarajax.references import mujoco_log, mujoco_model  # noqa: E402

NAMES = sj.BASE_PARAMETER_NAMES
METHODS = ("least_squares", "output_error")
COUNTS = 2**16
TORQUE_NOISE = 0.01
ARM_KEY = 0  # the MuJoCo cases' random arm: the first key whose friction is not negligible (D1, D2 >= 0.2)
SEED = 0
QUICK_CASES = ("c_mujoco_transient", "e_at_rest", "f_absurd_cell")


def _dataset(t, q, tau, torque_hold):
    """A Dataset, with its `torque_hold` where this version of `Dataset` has that field."""
    fields = dict(t=t, q=q, tau=tau)
    if "torque_hold" in getattr(sj.Dataset, "__dataclass_fields__", {}):
        fields["torque_hold"] = torque_hold
    return sj.Dataset(**fields)


def _inverse_dynamics_log(p, t, q, qd, qdd, seed):
    """The torques MuJoCo's `mj_inverse` gives for a prescribed motion, logged through the
    encoder and the torque sensor (instantaneous torques: `torque_hold="sample"`)."""
    m = mujoco_model(p)
    d = mujoco.MjData(m)
    tau = np.empty_like(q)
    for k in range(len(t)):
        d.qpos[:], d.qvel[:], d.qacc[:] = q[k], qd[k], qdd[k]
        mujoco.mj_inverse(m, d)
        tau[k] = d.qfrc_inverse
    rng = np.random.default_rng(seed)
    sigma = TORQUE_NOISE * np.sqrt(np.mean(tau**2, axis=0))
    delta = 2 * np.pi / COUNTS
    q_m = delta * np.round(q / delta)
    return _dataset(t, q_m, tau + sigma * rng.standard_normal(tau.shape), "sample")


def _locked_joint2(p, duration, seed):
    t = np.arange(int(round(duration * 1000)) + 1) / 1000.0
    w = np.array([1.0, 2.0, 3.0])
    amp, phase = np.array([0.3, 0.15, 0.1]), np.array([0.3, 1.9, 4.0])
    q1 = 0.2 + np.sum(amp * np.sin(np.outer(t, w) + phase), axis=1)
    qd1 = np.sum(amp * w * np.cos(np.outer(t, w) + phase), axis=1)
    qdd1 = -np.sum(amp * w**2 * np.sin(np.outer(t, w) + phase), axis=1)
    z = np.zeros_like(t)
    q = np.stack([q1, z + 0.7], axis=1)
    return _inverse_dynamics_log(p, t, q, np.stack([qd1, z], 1), np.stack([qdd1, z], 1), seed)


def _at_rest(p, duration, seed):
    t = np.arange(int(round(duration * 1000)) + 1) / 1000.0
    q = np.broadcast_to(np.array([0.4, -0.9]), (len(t), 2)).copy()
    z = np.zeros_like(q)
    return _inverse_dynamics_log(p, t, q, z, z, seed)


def _readme_chain(tmp: Path):
    log = tmp / "run.csv"
    rc = scarajax.cli.main(["simulate", "--controller", "computed_torque", "--target", "0.8,-0.6", "--log", str(log)])
    if rc != 0:
        raise RuntimeError(f"scarajax simulate exited with {rc}")
    return sj.Dataset.from_csv(log)


def _scarajax_100hz():
    p = sj.default_arm()
    ref = periodic_reference()
    Kp, Kd = sj.ComputedTorque.critically_damped(10.0)
    ctrl = sj.ComputedTorque(ref, sj.base_parameters(p), Kp=Kp, Kd=Kd)
    tr = sj.simulate(p, ctrl, ref(0.0).q, ref(0.0).qd, t1=4.0, dt=1e-3, save_every=10)
    return sj.measure(tr, jax.random.key(0), counts_per_rev=COUNTS, torque_noise=TORQUE_NOISE)


def _absurd_cell(ds: sj.Dataset, tmp: Path, value: str = "1e300"):
    path = tmp / f"cell_{value}.csv"
    ds.to_csv(path)
    lines = path.read_text().splitlines()
    head = next(i for i, line in enumerate(lines) if line and not line.startswith("#"))
    col = [c.strip() for c in lines[head].split(",")].index("tau1")
    row = head + 1 + (len(lines) - head - 1) // 2
    cells = lines[row].split(",")
    cells[col] = value
    lines[row] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    return sj.Dataset.from_csv(path), dict(line=row + 1, column="tau1", value=value)


def _absurd_in_memory(ds: sj.Dataset):
    k = ds.n // 2
    tau = np.array(ds.tau)
    tau[k, 0] = 1e300
    return ds.replace(tau=tau), dict(row=k, column="tau1", value="1e300")


def _run(ds, a_true, method):
    """One identification: errors, warnings and any exception, never raising."""
    out = dict(method=method)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            r = sj.identify(ds) if method == "least_squares" else sj.identify(ds, "output_error")
        except Exception as err:  # recorded, not raised: the point is what identify does
            out["exception"] = f"{type(err).__name__}: {err}"
            out["traceback_tail"] = traceback.format_exc().splitlines()[-3:]
            r = None
    out["time_s"] = time.perf_counter() - t0
    out["warnings"] = [f"{w.category.__name__}: {w.message}" for w in caught]
    if r is not None:
        a, std = np.asarray(r.a, float), np.asarray(r.std, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            out["rel_error"] = dict(zip(NAMES, ((a - a_true) / np.abs(a_true)).tolist(), strict=True))
            out["error_in_std"] = dict(zip(NAMES, ((a - a_true) / std).tolist(), strict=True))
        out["a"] = dict(zip(NAMES, a.tolist(), strict=True))
        out["std"] = dict(zip(NAMES, std.tolist(), strict=True))
        out["identifiable"] = dict(zip(NAMES, np.asarray(r.identifiable).astype(bool).tolist(), strict=True))
        out["result_warnings"] = list(getattr(r, "warnings", ()))
        out["trusted"] = getattr(r, "trusted", None)
    return out


def _fmt(x, pct=False):
    if x is None or not np.isfinite(x):
        return f"{x!s:>9}"
    return f"{100 * x:9.2f}" if pct else f"{x:9.2f}"


def _print_case(name, case):
    print(f"\n== {name}: {case['description']}")
    if "error" in case:
        print(f"   no log to identify: {case['error']}")
        return
    print(f"   n = {case['n']}, dt = {case['dt']:.4g} s; truth a = " + ", ".join(f"{v:.4g}" for v in case["a_true"]))
    print("   " + " " * 22 + "".join(f"{k:>9}" for k in NAMES))
    for r in case["methods"]:
        tag = f"{r['method']} ({r['time_s']:.0f} s)"
        if "exception" in r:
            print(f"   {tag:<22} EXCEPTION {r['exception'][:300]}")
        else:
            print(f"   {tag:<22}" + "".join(_fmt(r["rel_error"][k], pct=True) for k in NAMES) + "   rel. error %")
            print(f"   {'':<22}" + "".join(_fmt(r["error_in_std"][k]) for k in NAMES) + "   error / std")
            print(f"   {'':<22}trusted: {r['trusted']}")
        for w in r["warnings"]:
            print(f"   {'':<22}warning: {w[:300]}")


def _computed_torque_log(seconds: float, seed: int):
    """`(dataset, truth)`: random arm 1 in MuJoCo under a digital computed-torque loop reading
    the logged encoder, tracking an optimized excitation."""
    exc = sj.random_excitation(jax.random.key(1), q_center=(0.3, 0.6), scale=0.35)
    ref, _ = sj.optimize_excitation(exc, duration=seconds)
    p = sj.random_arm(jax.random.key(1))
    return mujoco_log(
        p, duration=seconds, controller="computed_torque", reference=ref, counts_per_rev=COUNTS,
        torque_noise=TORQUE_NOISE, seed=seed,
    )  # fmt: skip


def _model_error(seconds: float, kind: str):
    ds, truth = _computed_torque_log(seconds, 11)
    tau = np.asarray(ds.tau)
    if kind == "gain":
        tau = tau * np.array([1.02, 1.0])
    elif kind == "delay":
        tau = np.concatenate([tau[:1], tau[:-1]])
    elif kind == "coulomb":
        tau = tau + 0.02 * np.sqrt(np.mean(tau**2, axis=0)) * np.sign(truth["qd"])
    return ds.replace(tau=tau), {}


def main(quick: bool = False, out: str | None = None, cases_only: str | None = None) -> dict:
    path = out_dir("identification_cases", out)
    seconds = 2.0 if quick else 10.0
    p_rand = sj.random_arm(jax.random.key(ARM_KEY))
    a_rand = np.asarray(sj.base_parameters(p_rand), float)
    a_default = np.asarray(sj.base_parameters(sj.default_arm()), float)
    a_ct = np.asarray(sj.base_parameters(sj.random_arm(jax.random.key(1))), float)
    mj = dict(duration=seconds, counts_per_rev=COUNTS, torque_noise=TORQUE_NOISE, seed=SEED)
    cases = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        steady = {}

        def steady_log(rate):
            if rate not in steady:
                steady[rate] = mujoco_log(p_rand, rate=rate, **mj)[0]
            return steady[rate]

        specs = [
            ("a_readme_chain", "scarajax simulate --controller computed_torque --target 0.8,-0.6 --log run.csv",
             a_default, lambda: (_readme_chain(tmp), {})),
            ("b_scarajax_100hz", "scarajax simulate + measure, computed torque on a Fourier reference, 100 Hz, 4 s",
             a_default, lambda: (_scarajax_100hz(), {})),
            ("c_mujoco_transient",
             f"MuJoCo, random arm {ARM_KEY}, gravity PD, 1 kHz, {seconds:g} s, with start-up transient",
             a_rand, lambda: (mujoco_log(p_rand, transient=True, **mj)[0], {})),
            ("d_mujoco_steady", f"MuJoCo, the same arm and reference started on the reference, 1 kHz, {seconds:g} s",
             a_rand, lambda: (steady_log(1000.0), {})),
            ("e_joint2_locked", f"MuJoCo inverse dynamics, joint 2 fixed at 0.7 rad, 1 kHz, {seconds:g} s",
             a_rand, lambda: (_locked_joint2(p_rand, seconds, SEED), {})),
            ("e_at_rest", f"MuJoCo inverse dynamics, the arm at rest at (0.4, -0.9) rad, 1 kHz, {seconds:g} s",
             a_rand, lambda: (_at_rest(p_rand, seconds, SEED), {})),
            ("f_absurd_cell", "the steady log as CSV with one tau1 cell set to 1e300",
             a_rand, lambda: _absurd_cell(steady_log(1000.0), tmp)),
            ("f_absurd_cell_in_memory", "the steady log with one tau1 value set to 1e300 by Dataset.replace",
             a_rand, lambda: _absurd_in_memory(steady_log(1000.0))),
            ("f_large_cell", "the steady log as CSV with one tau1 cell set to 1e6 N m",
             a_rand, lambda: _absurd_cell(steady_log(1000.0), tmp, "1e6")),
            ("g_steady_250hz", f"the steady MuJoCo log at 250 Hz, {seconds:g} s",
             a_rand, lambda: (steady_log(250.0), {})),
            ("g_steady_100hz", f"the steady MuJoCo log at 100 Hz, {seconds:g} s",
             a_rand, lambda: (steady_log(100.0), {})),
            ("h_ct_clean", f"MuJoCo, random arm 1, computed torque reading the logged encoder, 1 kHz, {seconds:g} s",
             a_ct, lambda: _model_error(seconds, "none")),
            ("h_ct_gain_2pct", "the same log, joint 1's torque 2 % high",
             a_ct, lambda: _model_error(seconds, "gain")),
            ("h_ct_delay_1_sample", "the same log, the torque logged one sample late",
             a_ct, lambda: _model_error(seconds, "delay")),
            ("h_ct_coulomb_2pct", "the same log plus Coulomb friction of 2 % of each joint's RMS torque",
             a_ct, lambda: _model_error(seconds, "coulomb")),
        ]  # fmt: skip
        prefixes = tuple(cases_only.split(",")) if cases_only else None
        names = [spec[0] for spec in specs if not quick or spec[0] in QUICK_CASES]
        unmatched = [x for x in prefixes or () if not any(n.startswith(x) for n in names)]
        if unmatched:
            raise SystemExit(f"--cases: no case starts with {unmatched} (the cases{' of --quick' * quick}: {names})")
        for name, description, a_true, make in specs:
            if quick and name not in QUICK_CASES or prefixes and not name.startswith(prefixes):
                continue
            case = dict(description=description, a_true=a_true.tolist())
            try:
                ds, extra = make()
            except Exception as err:  # e.g. the reader refusing a cell: recorded
                case["error"] = f"{type(err).__name__}: {err}"
            else:
                case.update(extra, n=int(ds.n), dt=float(ds.dt), torque_hold=getattr(ds, "torque_hold", None))
                case["methods"] = [_run(ds, a_true, m) for m in METHODS]
            cases[name] = case
            _print_case(name, case)
    result = dict(
        quick=quick,
        names=list(NAMES),
        random_arm={k: float(v) for k, v in p_rand.as_dict().items()},
        settings=dict(counts_per_rev=COUNTS, torque_noise=TORQUE_NOISE, seconds=seconds, arm_key=ARM_KEY, seed=SEED),
        cases=cases,
    )
    write_json(path / "identification_cases.json", result)
    print(f"\nJSON in {path}")
    return result


if __name__ == "__main__":
    cli(main, option("--cases", dest="cases_only", default=None, help="comma-separated name prefixes (default: all)"))
