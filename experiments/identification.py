"""Identification of the base parameters a = [M12, m11, m22, D1, D2, g1, g2] from simulated logs.

    python experiments/identification.py [--quick] [--out DIR]

The arm (the default arm and a few random arms) tracks a Fourier excitation trajectory under
computed torque (a nominal model 10 % off the truth, critically damped gains at 20 rad/s),
sampled-data control at 1 kHz with the torque held over each sample (`Sensor(velocity=
"exact")`, so the logged torque is the one actually applied and output error with
`interpolation="zoh"` is the exact model). Reported:

1. noise free, exact qd and qdd (qdd from the forward dynamics at the saved states): the
   relative error of every base parameter (float64: expected < 1e-8);
2. 10 s at 1 kHz, 2^16-count encoders, 1 % torque noise, derivatives from the Savitzky-Golay
   filter: the median relative error over noise seeds, all seeds in one `jax.vmap` run, for
   least squares (LS) and output error (OE, L-BFGS started from the LS estimate of the same
   log). Two references: LS with the exact q, qd, qdd ("oracle": only the torque noise left,
   the floor that the torque noise sets), and LS on the "ZOH-aligned" torque
   (tau_k + tau_{k-1}) / 2: the filter's smooth qdd at t_k averages the half samples on either
   side of the torque step at t_k, so the logged tau_k leads the filtered motion by dt/2,
   which biases the friction (by about -m11 w^2 dt/2 for a harmonic at w); the average
   removes that;
3. the optimized excitation against the random one it starts from: condition numbers and
   the LS error;
4. the wall-clock time of each method (compiled ahead of time; the times exclude compilation);
5. the notes' sequential identification (static test + locked-joint tests) on the default arm;
6. a figure of the estimates / truth per parameter (median and 5-95 % over seeds).

Output error costs far more than least squares (one RK4 rollout of the whole log and its
gradient per L-BFGS evaluation); on a 2-core CPU the full run fits OE to fewer seeds than LS
(printed and in the JSON as `oe_seeds`, `oe_seed_note`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from _common import out_dir, write_json  # noqa: E402

import scarajax as sj  # noqa: E402
from scarajax.excitation import optimize_excitation, random_excitation, regressor_condition  # noqa: E402
from scarajax.identification import fit_least_squares, fit_output_error, identify  # noqa: E402
from scarajax.sequential import identify_sequential, sequential_tests  # noqa: E402

NAMES = sj.BASE_PARAMETER_NAMES
INERTIA = ("M12", "m11", "m22")
DT = 1e-3  # 1 kHz control and logging
COUNTS = 2**16
TORQUE_NOISE = 0.01
WINDOW, ORDER = 51, 3  # Savitzky-Golay differentiation (31 is too noisy for qdd; 51-101 agree)
SEGMENT = 200  # output-error shooting segment (samples); 100 and 500 were no better
GAIN_OMEGA = 20.0  # computed-torque closed-loop bandwidth (rad/s)
MODEL_ERROR = 0.10  # the controller's nominal model: every base parameter 10 % high
TARGET = 0.02  # 2 % median relative error


def simulate_log(ref, plant, t1):
    """The arm tracking `ref` under computed torque, sampled data with zero-order hold."""
    Kp, Kd = sj.ComputedTorque.critically_damped(GAIN_OMEGA)
    ctrl = sj.ComputedTorque(ref, sj.base_parameters(plant) * (1 + MODEL_ERROR), Kp=Kp, Kd=Kd)
    r0 = ref(0.0)
    return sj.simulate(plant, ctrl, r0.q, r0.qd, t1=t1, dt=DT, sensor=sj.Sensor(velocity="exact"))


def exact_qdd(plant, traj):
    return jax.vmap(lambda q, qd, tau: sj.forward_dynamics(plant, q, qd, tau))(traj.q, traj.qd, traj.tau)


def _measure(traj, key):
    return sj.measure(traj, key, counts_per_rev=COUNTS, torque_noise=TORQUE_NOISE)


def zoh_aligned(tau):
    """(tau_k + tau_{k-1}) / 2: the held torque centred on the sample (first sample kept)."""
    return jnp.concatenate([tau[:1], 0.5 * (tau[1:] + tau[:-1])])


def ls_one(traj, key):
    """Least squares on one noisy log, derivatives from the Savitzky-Golay filter."""
    return fit_least_squares(_measure(traj, key), window=WINDOW, order=ORDER)


def references_one(traj, plant, key):
    """The same log: LS on the ZOH-aligned torque, and LS with the exact q, qd, qdd (oracle)."""
    ds = _measure(traj, key)
    a_zoh = fit_least_squares(ds.replace(tau=zoh_aligned(ds.tau)), window=WINDOW, order=ORDER)
    a_oracle = fit_least_squares(ds.replace(q=traj.q, qd=traj.qd, qdd=exact_qdd(plant, traj)))
    return a_zoh, a_oracle


def make_oe_one(steps, optimizer):
    def oe_one(traj, key, a_start):
        """Output error on the log of `key`, from `a_start` (its LS estimate)."""
        return fit_output_error(
            _measure(traj, key),
            a_start,
            dt=DT,
            window=WINDOW,
            order=ORDER,
            segment=SEGMENT,
            optimizer=optimizer,
            steps=steps,
            interpolation="zoh",
        )

    return oe_one


def compiled(fn, in_axes, *args):
    """`jit(vmap(fn))` compiled ahead of time; returns (callable, compile seconds)."""
    t0 = time.perf_counter()
    c = jax.jit(jax.vmap(fn, in_axes=in_axes)).lower(*args).compile()
    return c, time.perf_counter() - t0


def timed(c, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(c(*args))
    return out, time.perf_counter() - t0


def rel_err(est, truth):
    return np.abs(np.asarray(est) / np.asarray(truth) - 1.0)


def summary(est, truth) -> dict:
    """Median |relative error| per parameter, the 5/50/95 % quantiles of est / truth, and the
    standard deviation over seeds relative to the truth."""
    r = np.asarray(est) / np.asarray(truth)
    return dict(
        median_rel_err=np.median(np.abs(r - 1), axis=0),
        ratio_q05=np.quantile(r, 0.05, axis=0),
        ratio_q50=np.quantile(r, 0.50, axis=0),
        ratio_q95=np.quantile(r, 0.95, axis=0),
        rel_std=np.std(r, axis=0, ddof=1),
    )


def _per_param(x) -> dict:
    return {k: float(v) for k, v in zip(NAMES, np.asarray(x), strict=True)}


def _pct(x) -> str:
    return f"{100 * x:9.4f}"


def _errorbars(ax, xx, s, **kw):
    med = 100 * (s["ratio_q50"] - 1)
    lo, hi = 100 * (s["ratio_q50"] - s["ratio_q05"]), 100 * (s["ratio_q95"] - s["ratio_q50"])
    ax.errorbar(xx, med, yerr=[lo, hi], capsize=3, **kw)


def main(quick: bool = False, out: str | None = None) -> dict:
    t_start = time.perf_counter()
    path = out_dir("identification", out)

    def log(msg):
        print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", flush=True)

    T = 2.0 if quick else 10.0
    n_seeds = 8 if quick else 100
    n_oe = 4 if quick else 20
    oe_steps = 3 if quick else 100
    # L-BFGS's zoom line search, traced through the rollouts and vmapped, takes ~25 s of CPU to
    # compile: too much for the 60 s quick run, which uses Adam (same vmapped output-error path).
    oe_optimizer, oe_opt_name = (optax.adam(1e-3), "Adam") if quick else (optax.lbfgs(), "L-BFGS")
    exc_steps = 20 if quick else 300
    n_random_arms = 1 if quick else 3
    oe_note = (
        f"output error fitted to the first {n_oe} of the {n_seeds} seeds (the same logs as LS's first {n_oe}): "
        f"100 seeds x {oe_steps} {oe_opt_name} steps would take about {100 / n_oe:.0f}x the OE time below on this "
        "2-core CPU, more than the ~10 min budget of the full run"
        if n_oe < n_seeds
        else f"output error fitted to all {n_seeds} seeds"
    )
    if quick:
        oe_note += " (quick mode: 2 s logs, 3 Adam steps instead of L-BFGS, not converged: a smoke test only)"
    timings: dict[str, float] = {}

    p = sj.default_arm()
    a_true = np.asarray(sj.base_parameters(p))
    arm_list = sj.unstack_params(sj.random_arm(jax.random.key(11), (n_random_arms,)))
    a_arms = [np.asarray(sj.base_parameters(pa)) for pa in arm_list]

    # --- excitation: a random Fourier series (one period = the log) and its optimized version
    log("optimizing the excitation")
    ref_rand = random_excitation(jax.random.key(1), harmonics=5, omega=2 * np.pi / T)
    t0 = time.perf_counter()
    ref_opt, cond_hist = optimize_excitation(ref_rand, duration=T, steps=exc_steps)
    timings["optimize_excitation_s (incl. compile)"] = time.perf_counter() - t0
    grid = jnp.linspace(0.0, T, 400)
    cond_design = dict(
        random=float(regressor_condition(ref_rand, grid)), optimized=float(regressor_condition(ref_opt, grid))
    )

    # --- logs: one jitted simulation, re-used for every arm and excitation (same shapes) -----
    log("simulating the logs")
    sim = jax.jit(simulate_log, static_argnums=2)
    t0 = time.perf_counter()
    traj = jax.block_until_ready(sim(ref_opt, p, T))
    timings["simulate_first_s (incl. compile)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj_rand = jax.block_until_ready(sim(ref_rand, p, T))
    timings["simulate_s"] = time.perf_counter() - t0
    trajs_arms = [sim(ref_opt, pa, T) for pa in arm_list]
    named = [("default/optimized", traj), ("default/random", traj_rand)]
    for name, tr in named + [(f"random arm {i}", tr) for i, tr in enumerate(trajs_arms)]:
        if bool(tr.diverged) or not bool(tr.solver_ok):
            raise RuntimeError(f"the simulation of {name} diverged")
    track_err = float(np.abs(np.asarray(traj.info["e"])).max())

    # --- 1. noise free, exact derivatives ----------------------------------------------------
    log("noise-free identification")
    noise_free = {}
    cases = [("default", p, traj, a_true)]
    cases += [
        (f"random_{i}", pa, tr, a) for i, (pa, tr, a) in enumerate(zip(arm_list, trajs_arms, a_arms, strict=True))
    ]
    for name, plant, tr, a in cases:
        res = identify(sj.Dataset.from_trajectory(tr, qdd=exact_qdd(plant, tr)))
        noise_free[name] = dict(rel_err=rel_err(res.a, a), condition_number=float(res.condition_number))
    nf_max = max(float(v["rel_err"].max()) for v in noise_free.values())

    # --- 2./3. noisy logs, all seeds in one vmapped run --------------------------------------
    log(f"least squares over {n_seeds} noise seeds")
    keys = jax.random.split(jax.random.key(2024), n_seeds)
    ls_c, timings["ls_compile_s"] = compiled(ls_one, (None, 0), traj, keys)
    est_ls, timings[f"ls_{n_seeds}_seeds_s"] = timed(ls_c, traj, keys)
    est_ls_rand, _ = timed(ls_c, traj_rand, keys)
    est_ls_arms = [timed(ls_c, tr, keys)[0] for tr in trajs_arms]
    ref_c, _ = compiled(references_one, (None, None, 0), traj, p, keys)
    (est_zoh, est_oracle), timings[f"ls_zoh_and_oracle_{n_seeds}_seeds_s"] = timed(ref_c, traj, p, keys)
    refs_arms = [timed(ref_c, tr, pa, keys)[0] for tr, pa in zip(trajs_arms, arm_list, strict=True)]

    # the uncertainty LS predicts from one log, against the spread over seeds
    one = identify(_measure(traj, keys[0]), window=WINDOW, order=ORDER)
    one_rand = identify(_measure(traj_rand, keys[0]), window=WINDOW, order=ORDER)
    cond_log = dict(random=float(one_rand.condition_number), optimized=float(one.condition_number))

    log(f"output error: compiling, then {n_oe} seeds x {oe_steps} {oe_opt_name} steps from the LS estimates")
    oe_c, timings["oe_compile_s"] = compiled(
        make_oe_one(oe_steps, oe_optimizer), (None, 0, 0), traj, keys[:n_oe], est_ls[:n_oe]
    )
    est_oe, timings[f"oe_{n_oe}_seeds_s"] = timed(oe_c, traj, keys[:n_oe], est_ls[:n_oe])
    timings["oe_per_seed_per_step_ms"] = 1e3 * timings[f"oe_{n_oe}_seeds_s"] / n_oe / oe_steps

    S = dict(
        ls=summary(est_ls, a_true),
        ls_zoh=summary(est_zoh, a_true),
        ls_random_excitation=summary(est_ls_rand, a_true),
        oracle_ls=summary(est_oracle, a_true),
        oe=summary(est_oe, a_true),
        ls_oe_seeds=summary(est_ls[:n_oe], a_true),
    )
    S_arms = [
        dict(ls=summary(e, a), ls_zoh=summary(r[0], a), oracle_ls=summary(r[1], a))
        for e, r, a in zip(est_ls_arms, refs_arms, a_arms, strict=True)
    ]

    # --- 5. sequential identification (full run only: its tests compile for ~40 s) ----------
    seq = None
    if not quick:
        log("sequential identification")
        t0 = time.perf_counter()
        tests = sequential_tests(p, jax.random.key(7), counts_per_rev=COUNTS, torque_noise=TORQUE_NOISE)
        a_seq, details = identify_sequential(tests, window=WINDOW, order=ORDER)
        timings["sequential_s (incl. compile)"] = time.perf_counter() - t0
        seq = dict(a=np.asarray(a_seq), rel_err=rel_err(a_seq, a_true), consistent=bool(details["consistent"]))
    timings["total_until_report_s"] = time.perf_counter() - t_start

    # --- targets ---------------------------------------------------------------------------
    idx = [NAMES.index(k) for k in INERTIA]

    def below(s):
        return bool(np.all(s["median_rel_err"] < TARGET))

    targets = dict(
        noise_free_below_1e_8=nf_max < 1e-8,
        ls_median_below_2pct=below(S["ls"]),
        oe_median_below_2pct=below(S["oe"]),
        oe_better_than_ls_on_inertia_same_seeds=bool(
            np.all(S["oe"]["median_rel_err"][idx] < S["ls_oe_seeds"]["median_rel_err"][idx])
        ),
        oe_better_than_ls_on_inertia_all_ls_seeds=bool(
            np.all(S["oe"]["median_rel_err"][idx] < S["ls"]["median_rel_err"][idx])
        ),
        optimized_excitation_better_conditioned=cond_design["optimized"] < cond_design["random"]
        and cond_log["optimized"] < cond_log["random"],
        optimized_excitation_lower_ls_error=bool(
            np.all(S["ls"]["median_rel_err"] <= S["ls_random_excitation"]["median_rel_err"])
        ),
        random_arms_ls_below_2pct=all(below(s["ls"]) for s in S_arms),
        random_arms_ls_zoh_below_2pct=all(below(s["ls_zoh"]) for s in S_arms),
    )

    # --- print -----------------------------------------------------------------------------
    print(
        f"\ndefault arm, {T:g} s at {1 / DT:g} Hz, {COUNTS}-count encoders, {100 * TORQUE_NOISE:g} % torque noise, "
        f"SG window {WINDOW} order {ORDER}; max tracking error {track_err:.2e} rad"
    )
    print(
        f"median |relative error| in % (LS columns over {n_seeds} seeds, OE over {n_oe} seeds with {oe_steps} "
        f"{oe_opt_name} steps, segment {SEGMENT}); noise free: absolute"
    )
    cols = ["noise free", "LS", "LS zoh", "LS rand", "oracle", "OE", "LS OEsd", "LS pred", "LS emp"]
    head = f"{'param':>5} {'truth':>9} " + " ".join(f"{c:>9}" for c in cols) + (f" {'sequent.':>9}" if seq else "")
    print(head)
    print("-" * len(head))
    for i, k in enumerate(NAMES):
        vals = [
            S["ls"]["median_rel_err"][i],
            S["ls_zoh"]["median_rel_err"][i],
            S["ls_random_excitation"]["median_rel_err"][i],
            S["oracle_ls"]["median_rel_err"][i],
            S["oe"]["median_rel_err"][i],
            S["ls_oe_seeds"]["median_rel_err"][i],
            float(one.std[i]) / a_true[i],
            S["ls"]["rel_std"][i],
        ] + ([seq["rel_err"][i]] if seq else [])
        print(f"{k:>5} {a_true[i]:9.5f} {noise_free['default']['rel_err'][i]:9.1e} " + " ".join(_pct(v) for v in vals))
    print(
        "  LS zoh: LS on (tau_k + tau_k-1)/2; LS rand: LS on the random (unoptimized) excitation; oracle: LS with\n"
        "  exact q, qd, qdd (torque noise only); LS OEsd: LS on the OE seeds; LS pred: the std LS predicts from one\n"
        "  log / truth; LS emp: the std over seeds / truth; sequent.: |relative error| of one sequential run"
    )
    print(f"  note: {oe_note}")
    print(
        f"condition number (column-scaled regressor): design grid random {cond_design['random']:.3f} -> optimized "
        f"{cond_design['optimized']:.3f}; measured log random {cond_log['random']:.3f} -> optimized "
        f"{cond_log['optimized']:.3f}"
    )
    print(f"\nrandom arms (optimized excitation): truth, then median |relative error| in % over {n_seeds} seeds")
    print(f"{'arm':>10} " + " ".join(f"{k:>8}" for k in NAMES) + f" {'nf max':>9}")
    for i, s in enumerate(S_arms):
        nf = noise_free[f"random_{i}"]["rel_err"].max()
        print(f"{f'{i} truth':>10} " + " ".join(f"{v:8.4f}" for v in a_arms[i]) + f" {nf:9.1e}")
        for key, label in (("ls", "LS"), ("ls_zoh", "LS zoh"), ("oracle_ls", "oracle")):
            print(f"{f'{i} {label}':>10} " + " ".join(f"{100 * v:8.4f}" for v in s[key]["median_rel_err"]))
    print("\ntimings (wall clock; the vmapped runs are compiled ahead of time and exclude compilation):")
    for k, v in timings.items():
        print(f"  {k:40s} {v:9.3f}")
    print("targets:")
    for k, v in targets.items():
        print(f"  {k:45s} {'met' if v else 'NOT met'}")

    # --- figure ----------------------------------------------------------------------------
    fig, axes = plt.subplots(1, 2, figsize=(14, 6), gridspec_kw=dict(width_ratios=[1.5, 1]))
    x = np.arange(7)
    ax = axes[0]
    series = [
        ("LS, optimized exc.", S["ls"], "tab:blue", "o", n_seeds),
        ("LS, ZOH-aligned torque", S["ls_zoh"], "tab:purple", "o", n_seeds),
        ("LS, random exc.", S["ls_random_excitation"], "tab:cyan", "o", n_seeds),
        ("oracle LS (exact q, qd, qdd)", S["oracle_ls"], "tab:gray", "o", n_seeds),
        ("output error", S["oe"], "tab:red", "s", n_oe),
    ]
    width = 0.84 / (len(series) + (1 if seq else 0))
    for j, (label, s, colour, marker, n) in enumerate(series):
        _errorbars(ax, x - 0.42 + width * (j + 0.5), s, fmt=marker, color=colour, ms=5, label=f"{label} ({n} seeds)")
    if seq:
        xx = x - 0.42 + width * (len(series) + 0.5)
        ax.plot(xx, 100 * (seq["a"] / a_true - 1), "D", color="tab:green", ms=6, label="sequential (one run)")
    ax.set(
        ylabel="estimate / truth - 1  [%]",
        title=f"Default arm: median and 5-95 % over noise seeds\n{T:g} s at 1 kHz, 2^16 counts, 1 % torque noise",
    )
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.07), ncol=3)

    ax = axes[1]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, s in enumerate(S_arms):
        for j, (key, mfc, label) in enumerate((("ls", None, "LS"), ("ls_zoh", "white", "LS zoh"))):
            xx = x - 0.4 + 0.8 * (2 * i + j + 0.5) / (2 * len(S_arms))
            kw = dict(mfc=mfc) if mfc else {}
            _errorbars(ax, xx, s[key], fmt="o", color=colours[i], ms=5, label=f"arm {i}, {label}", **kw)
    ax.set(
        ylabel="estimate / truth - 1  [%]",
        title=f"Random arms: LS (filled), LS on ZOH-aligned torque (open)\nmedian and 5-95 % over {n_seeds} seeds",
    )
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.07), ncol=3)
    for ax in axes:
        ax.axhline(0.0, color="k", lw=1)
        for b in x[:-1] + 0.5:
            ax.axvline(b, color="0.85", lw=0.8)
        ax.set_xticks(x, NAMES)
        ax.set_xlim(-0.5, 6.5)
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path / "identification.png", dpi=120, bbox_inches="tight")
    plt.close(fig)

    def _s(s):
        return {k: _per_param(v) for k, v in s.items()}

    result = dict(
        figure=str(path / "identification.png"),
        settings=dict(
            duration_s=T,
            rate_hz=1 / DT,
            counts_per_rev=COUNTS,
            torque_noise=TORQUE_NOISE,
            window=WINDOW,
            order=ORDER,
            segment=SEGMENT,
            oe_optimizer="optax.adam(1e-3)" if quick else "optax.lbfgs()",
            oe_steps=oe_steps,
            seeds=n_seeds,
            oe_seeds=n_oe,
            oe_seed_note=oe_note,
            excitation_steps=exc_steps,
            controller=f"ComputedTorque, critically damped at {GAIN_OMEGA} rad/s, nominal model +{MODEL_ERROR:.0%}",
            quick=quick,
        ),
        truth=_per_param(a_true),
        noise_free={
            k: dict(rel_err=_per_param(v["rel_err"]), condition_number=v["condition_number"])
            for k, v in noise_free.items()
        },
        noise_free_max_rel_err=nf_max,
        noisy={k: _s(v) for k, v in S.items()},
        ls_one_log=one.as_dict(),
        random_arms=[
            dict(truth=_per_param(a), **{k: _s(v) for k, v in s.items()}) for a, s in zip(a_arms, S_arms, strict=True)
        ],
        condition_number=dict(
            design_grid=cond_design,
            measured_log=cond_log,
            optimization_history_first_last=[float(cond_hist[0]), float(cond_hist[-1])],
        ),
        sequential=None
        if seq is None
        else dict(a=_per_param(seq["a"]), rel_err=_per_param(seq["rel_err"]), consistent=seq["consistent"]),
        sequential_note="skipped in quick mode (its simulations compile for ~40 s)"
        if seq is None
        else "one noise seed; 2^16 counts and 1 % (multiplicative, per sample) torque noise",
        timings_s=timings,
        targets=targets,
    )
    write_json(path / "identification.json", result)
    print(f"figure and JSON in {path}")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    main(quick=a.quick, out=a.out)
