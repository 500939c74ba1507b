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
   least squares (LS) and output error (OE, started from the LS estimate of the same log), and
   LS with the exact derivatives ("oracle": only the torque noise), the floor that the torque
   noise sets for any estimator of a from these torques;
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
WINDOW, ORDER = 51, 3  # Savitzky-Golay differentiation
SEGMENT = 200  # output-error shooting segment (samples)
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


def ls_one(traj, key):
    return fit_least_squares(_measure(traj, key), window=WINDOW, order=ORDER)


def oracle_one(traj, qdd, key):
    """LS on the noisy torques with the exact q, qd, qdd: only the torque noise is left."""
    ds = _measure(traj, key)
    return fit_least_squares(ds.replace(q=traj.q, qd=traj.qd, qdd=qdd))


def make_oe_one(steps):
    def oe_one(traj, key):
        ds = _measure(traj, key)
        a_ls = fit_least_squares(ds, window=WINDOW, order=ORDER)
        a_oe = fit_output_error(
            ds,
            a_ls,
            dt=DT,
            window=WINDOW,
            order=ORDER,
            segment=SEGMENT,
            optimizer=optax.lbfgs(),
            steps=steps,
            interpolation="zoh",
        )
        return a_ls, a_oe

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
    """Median |relative error| per parameter and the 5/50/95 % quantiles of est / truth."""
    r = np.asarray(est) / np.asarray(truth)
    return dict(
        median_rel_err=np.median(np.abs(r - 1), axis=0),
        ratio_q05=np.quantile(r, 0.05, axis=0),
        ratio_q50=np.quantile(r, 0.50, axis=0),
        ratio_q95=np.quantile(r, 0.95, axis=0),
        empirical_std=np.std(np.asarray(est), axis=0, ddof=1),
    )


def _per_param(x) -> dict:
    return {k: float(v) for k, v in zip(NAMES, np.asarray(x), strict=True)}


def _pct(x) -> str:
    return f"{100 * x:9.4f}"


def main(quick: bool = False, out: str | None = None) -> dict:
    t_start = time.perf_counter()
    path = out_dir("identification", out)

    def log(msg):
        print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", flush=True)
    T = 2.0 if quick else 10.0
    n_seeds = 8 if quick else 100
    n_oe = 4 if quick else 16
    oe_steps = 3 if quick else 100
    exc_steps = 20 if quick else 300
    n_random_arms = 1 if quick else 3
    oe_note = (
        f"output error fitted to the first {n_oe} of the {n_seeds} seeds (the same logs as LS's first {n_oe}); "
        f"100 seeds x {oe_steps} L-BFGS steps would take about {100 / n_oe:.0f}x the OE time below on this "
        "2-core CPU, more than the ~10 min budget of the full run"
        if n_oe < n_seeds
        else f"output error fitted to all {n_seeds} seeds"
    )
    if quick:
        oe_note += " (quick mode: 2 s logs, few optimizer steps: not converged, a smoke test only)"
    timings: dict[str, float] = {}

    p = sj.default_arm()
    a_true = np.asarray(sj.base_parameters(p))
    arms = sj.random_arm(jax.random.key(11), (n_random_arms,))
    arm_list = sj.unstack_params(arms)
    a_arms = np.asarray(sj.base_parameters(arms))

    # --- excitation: random Fourier series (one period = the log) and its optimized version --
    log("optimizing the excitation")
    omega = 2 * np.pi / T
    ref_rand = random_excitation(jax.random.key(1), harmonics=5, omega=omega)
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
    traj = sim(ref_opt, p, T)
    jax.block_until_ready(traj.q)
    timings["simulate_first_s (incl. compile)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj_rand = jax.block_until_ready(sim(ref_rand, p, T))
    timings["simulate_s"] = time.perf_counter() - t0
    trajs_arms = [sim(ref_opt, pa, T) for pa in arm_list]
    for name, tr in [("default/optimized", traj), ("default/random", traj_rand)] + [
        (f"random arm {i}", tr) for i, tr in enumerate(trajs_arms)
    ]:
        if bool(tr.diverged) or not bool(tr.solver_ok):
            raise RuntimeError(f"the simulation of {name} diverged")
    track_err = float(np.abs(np.asarray(traj.info["e"])).max())

    # --- 1. noise free, exact derivatives ----------------------------------------------------
    log("noise-free identification")
    noise_free = {}
    for name, plant, tr, a in [("default", p, traj, a_true)] + [
        (f"random_{i}", pa, tr, a_arms[i]) for i, (pa, tr) in enumerate(zip(arm_list, trajs_arms, strict=True))
    ]:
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
    qdd_true = exact_qdd(p, traj)
    or_c, _ = compiled(oracle_one, (None, None, 0), traj, qdd_true, keys)
    est_oracle, timings[f"oracle_ls_{n_seeds}_seeds_s"] = timed(or_c, traj, qdd_true, keys)

    # uncertainty predicted from one log, for comparison with the spread over seeds
    one = identify(_measure(traj, keys[0]), window=WINDOW, order=ORDER)
    one_rand = identify(_measure(traj_rand, keys[0]), window=WINDOW, order=ORDER)
    cond_log = dict(random=float(one_rand.condition_number), optimized=float(one.condition_number))

    log(f"output error: compiling, then {n_oe} seeds x {oe_steps} L-BFGS steps")
    oe_c, timings["oe_compile_s"] = compiled(make_oe_one(oe_steps), (None, 0), traj, keys[:n_oe])
    (est_ls_sub, est_oe), timings[f"oe_{n_oe}_seeds_s"] = timed(oe_c, traj, keys[:n_oe])
    timings["oe_per_seed_per_step_ms"] = 1e3 * timings[f"oe_{n_oe}_seeds_s"] / n_oe / oe_steps
    if not np.allclose(np.asarray(est_ls_sub), np.asarray(est_ls[:n_oe]), rtol=1e-9, atol=0):
        raise RuntimeError("the LS start of output error differs from the LS run on the same seeds")

    S = dict(
        ls=summary(est_ls, a_true),
        ls_random_excitation=summary(est_ls_rand, a_true),
        oracle_ls=summary(est_oracle, a_true),
        oe=summary(est_oe, a_true),
        ls_oe_seeds=summary(est_ls_sub, a_true),
    )
    S_arms = [summary(e, a) for e, a in zip(est_ls_arms, a_arms, strict=True)]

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
    targets = dict(
        noise_free_below_1e_8=nf_max < 1e-8,
        ls_median_below_2pct=bool(np.all(S["ls"]["median_rel_err"] < TARGET)),
        oe_median_below_2pct=bool(np.all(S["oe"]["median_rel_err"] < TARGET)),
        oe_better_than_ls_on_inertia_same_seeds=bool(
            np.all(S["oe"]["median_rel_err"][idx] < S["ls_oe_seeds"]["median_rel_err"][idx])
        ),
        oe_better_than_ls_on_inertia_all_ls_seeds=bool(
            np.all(S["oe"]["median_rel_err"][idx] < S["ls"]["median_rel_err"][idx])
        ),
        optimized_excitation_better_conditioned=cond_design["optimized"] < cond_design["random"]
        and cond_log["optimized"] < cond_log["random"],
    )

    # --- print -----------------------------------------------------------------------------
    print(
        f"default arm, {T:g} s at {1 / DT:g} Hz, {COUNTS}-count encoders, {100 * TORQUE_NOISE:g} % torque noise, "
        f"SG window {WINDOW} order {ORDER}; max tracking error {track_err:.2e} rad"
    )
    print(f"median |relative error| in %: LS/oracle over {n_seeds} seeds, OE over {n_oe} seeds ({oe_steps} L-BFGS")
    print(f"steps, segment {SEGMENT}); noise free = exact qd, qdd (absolute, not %)")
    head = (
        f"{'param':>5} {'truth':>10} {'noise free':>10} {'LS':>9} {'LS rand':>9} {'oracle':>9} "
        f"{'OE':>9} {'LS(OEsd)':>9} {'LS std':>9} {'emp std':>9}" + (f" {'sequent.':>9}" if seq else "")
    )
    print(head)
    print("-" * len(head))
    for i, k in enumerate(NAMES):
        row = (
            f"{k:>5} {a_true[i]:10.5f} {noise_free['default']['rel_err'][i]:10.1e} "
            f"{_pct(S['ls']['median_rel_err'][i])} {_pct(S['ls_random_excitation']['median_rel_err'][i])} "
            f"{_pct(S['oracle_ls']['median_rel_err'][i])} {_pct(S['oe']['median_rel_err'][i])} "
            f"{_pct(S['ls_oe_seeds']['median_rel_err'][i])} "
            f"{_pct(float(one.std[i]) / a_true[i])} {_pct(S['ls']['empirical_std'][i] / a_true[i])}"
        )
        if seq:
            row += f" {_pct(seq['rel_err'][i])}"
        print(row)
    print(
        "  LS rand = LS on the random (unoptimized) excitation; oracle = LS with exact qd, qdd (torque noise only);"
        "\n  LS(OEsd) = LS on the OE seeds; LS std = predicted std of one log / truth; emp std = std over seeds / truth"
    )
    print(f"  note: {oe_note}")
    print(
        f"condition number (column-scaled regressor): design grid random {cond_design['random']:.3f} -> optimized "
        f"{cond_design['optimized']:.3f}; measured log random {cond_log['random']:.3f} -> optimized "
        f"{cond_log['optimized']:.3f}"
    )
    print(f"random arms (optimized excitation), noise free max rel err and LS median |rel err| in % ({n_seeds} seeds):")
    print(f"{'arm':>9} " + " ".join(f"{k:>8}" for k in NAMES) + f" {'nf max':>9}")
    for i, s in enumerate(S_arms):
        print(
            f"{'truth ' + str(i):>9} "
            + " ".join(f"{v:8.4f}" for v in a_arms[i])
            + f" {noise_free[f'random_{i}']['rel_err'].max():9.1e}"
        )
        print(f"{'LS % ' + str(i):>9} " + " ".join(f"{100 * v:8.4f}" for v in s["median_rel_err"]))
    print("timings (wall clock; vmapped runs compiled ahead of time, times exclude compilation):")
    for k, v in timings.items():
        print(f"  {k:40s} {v:9.3f}")
    print("targets:")
    for k, v in targets.items():
        print(f"  {k:45s} {'met' if v else 'NOT met'}")

    # --- figure ----------------------------------------------------------------------------
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2), gridspec_kw=dict(width_ratios=[1.4, 1]))
    ax = axes[0]
    series = [
        ("LS, optimized exc.", S["ls"], "tab:blue", n_seeds),
        ("LS, random exc.", S["ls_random_excitation"], "tab:cyan", n_seeds),
        ("oracle LS (exact qd, qdd)", S["oracle_ls"], "tab:gray", n_seeds),
        ("output error", S["oe"], "tab:red", n_oe),
    ]
    x = np.arange(7)
    width = 0.8 / (len(series) + (1 if seq else 0))
    for j, (label, s, colour, n) in enumerate(series):
        xx = x - 0.4 + width * (j + 0.5)
        med = 100 * (s["ratio_q50"] - 1)
        lo, hi = 100 * (s["ratio_q50"] - s["ratio_q05"]), 100 * (s["ratio_q95"] - s["ratio_q50"])
        ax.errorbar(xx, med, yerr=[lo, hi], fmt="o", color=colour, capsize=3, ms=5, label=f"{label} ({n} seeds)")
    if seq:
        xx = x - 0.4 + width * (len(series) + 0.5)
        ax.plot(xx, 100 * (seq["a"] / a_true - 1), "D", color="tab:green", ms=6, label="sequential (1 run)")
    ax.axhline(0.0, color="k", lw=1, label="truth")
    ax.set_xticks(x, NAMES)
    ax.set(
        ylabel="estimate / truth - 1  [%]",
        title=f"Default arm: median and 5-95 % over noise seeds\n{T:g} s at 1 kHz, 2^16 counts, 1 % torque noise",
    )
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8, loc="best")

    ax = axes[1]
    for i, s in enumerate(S_arms):
        xx = x - 0.3 + 0.6 * (i + 0.5) / len(S_arms)
        med = 100 * (s["ratio_q50"] - 1)
        lo, hi = 100 * (s["ratio_q50"] - s["ratio_q05"]), 100 * (s["ratio_q95"] - s["ratio_q50"])
        ax.errorbar(xx, med, yerr=[lo, hi], fmt="s", capsize=3, ms=4, label=f"random arm {i}")
    ax.axhline(0.0, color="k", lw=1)
    ax.set_xticks(x, NAMES)
    ax.set(ylabel="estimate / truth - 1  [%]", title=f"Random arms: LS, median and 5-95 % over {n_seeds} seeds")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path / "identification.png", dpi=120)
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
        random_arms=[dict(truth=_per_param(a), ls=_s(s)) for a, s in zip(a_arms, S_arms, strict=True)],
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
        else "one noise seed, 2^16 counts, 1 % (multiplicative) torque noise",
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
