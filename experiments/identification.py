"""Identification of the base parameters a = [M12, m11, m22, D1, D2, g1, g2] from simulated logs.

    python experiments/identification.py [--quick] [--out DIR]

The arm (the default arm and a few random arms) tracks a Fourier excitation trajectory under
computed torque (a nominal model 10 % off the truth, critically damped gains at 20 rad/s),
sampled-data control at 1 kHz with the torque held over each sample (`Sensor(velocity=
"exact")`, so the logged torque is the one actually applied). Reported:

1. noise free, exact qd and qdd (qdd from the forward dynamics at the saved states): the
   relative error of every base parameter (float64: expected < 1e-8);
2. 10 s at 1 kHz, 2^16-count encoders, 1 % torque noise, derivatives from the Savitzky-Golay
   filter: the median relative error over 100 noise seeds, every method on the same seeds,
   each method's seeds in one `jax.vmap` run:
   - LS: `identify`'s default least squares (the held torque centred on the samples,
     `torque_hold="zoh"`, unweighted);
   - LS sample: the same with the logged torque paired as it is (`torque_hold="sample"`): the
     half-sample lag between the held torque and the filtered motion biases the friction;
   - LS FWLS: two-step feasible weighted least squares (`weights="per_joint"`);
   - oracle: LS with the exact q, qd, qdd (only the torque noise left);
   - OE: output error with the default input-noise residual model (Kalman-whitened residual,
     errors-in-variables correction), started from the LS estimate of the same log;
   - OE white: the classical output error (residual taken as white), same start;
   and the standard errors each method predicts from one log against the spread over seeds;
3. the optimized excitation against the random one it starts from: condition numbers and
   the LS error;
4. the wall-clock time of each method (compiled ahead of time; the times exclude compilation);
5. the notes' sequential identification (static test + locked-joint tests) on the default arm;
6. a figure of the estimates / truth per parameter (median and 5-95 % over seeds).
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
from _common import cli, out_dir, write_json  # noqa: E402

import scarajax as sj  # noqa: E402

NAMES = sj.BASE_PARAMETER_NAMES
INERTIA = ("M12", "m11", "m22")
DT = 1e-3  # 1 kHz control and logging
COUNTS = 2**16
TORQUE_NOISE = 0.01
WINDOW, ORDER = 51, 3  # Savitzky-Golay differentiation (31 is too noisy for qdd; 51-101 agree)
SEGMENT = 200  # output-error shooting segment (samples): 100 scattered more, 500-1000 no better
OE_STEPS = 8  # Levenberg-Marquardt iterations (4 white-model + 4 whitened); converged by then
GAIN_OMEGA = 20.0  # computed-torque closed-loop bandwidth (rad/s)
MODEL_ERROR = 0.10  # the controller's nominal model: every base parameter 10 % high
TARGET = 0.02  # 2 % median relative error


def simulate_log(ref, plant, t1):
    """The arm tracking `ref` under computed torque, sampled data with zero-order hold."""
    return sj.excitation_run(plant, ref, t1, model_error=MODEL_ERROR, omega_c=GAIN_OMEGA, dt=DT)


def exact_qdd(plant, traj):
    return jax.vmap(lambda q, qd, tau: sj.forward_dynamics(plant, q, qd, tau))(traj.q, traj.qd, traj.tau)


def _measure(traj, key):
    return sj.measure(traj, key, counts_per_rev=COUNTS, torque_noise=TORQUE_NOISE)


# the regression's band (the library's rule) for each kind of log, chosen from one log before
# the batched fits compile (they share it: `fit_least_squares` under vmap needs it given)
BANDS: dict = {}


def choose_bands(traj, plant, key) -> None:
    ds = _measure(traj, key)
    BANDS["zoh"] = sj.choose_band(ds, torque_hold="zoh")
    BANDS["sample"] = sj.choose_band(ds, torque_hold="sample")
    BANDS["oracle"] = sj.choose_band(ds.replace(q=traj.q, qd=traj.qd, qdd=exact_qdd(plant, traj)))


def ls_one(traj, key):
    """The library's default least squares on one noisy log, with its (HAC) standard errors."""
    return sj.fit_least_squares(_measure(traj, key), band=BANDS["zoh"], torque_hold="zoh", return_std=True)


def fwls_one(traj, key):
    return sj.fit_least_squares(
        _measure(traj, key), band=BANDS["zoh"], torque_hold="zoh", weights="per_joint", return_std=True
    )


def references_one(traj, plant, key):
    """The same log: LS with the torque uncentred, and LS with the exact q, qd, qdd (oracle)."""
    ds = _measure(traj, key)
    a_sample = sj.fit_least_squares(ds, band=BANDS["sample"], torque_hold="sample")
    a_oracle = sj.fit_least_squares(ds.replace(q=traj.q, qd=traj.qd, qdd=exact_qdd(plant, traj)), band=BANDS["oracle"])
    return a_sample, a_oracle


def make_oe_one(steps, residual_model):
    def oe_one(traj, key, a_start):
        """Output error on the log of `key`, from `a_start` (its LS estimate)."""
        return sj.fit_output_error(
            _measure(traj, key),
            a_start,
            dt=DT,
            window=WINDOW,
            order=ORDER,
            segment=SEGMENT,
            steps=steps,
            torque_hold="zoh",
            residual_model=residual_model,
            return_std=True,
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


def summary(est, truth, std=None) -> dict:
    """Median |relative error| per parameter, the 5/50/95 % quantiles of est / truth, the mean
    relative error (bias), the standard deviation over seeds relative to the truth, and the
    median predicted standard error relative to the truth (when given)."""
    r = np.asarray(est) / np.asarray(truth)
    out = dict(
        median_rel_err=np.median(np.abs(r - 1), axis=0),
        ratio_q05=np.quantile(r, 0.05, axis=0),
        ratio_q50=np.quantile(r, 0.50, axis=0),
        ratio_q95=np.quantile(r, 0.95, axis=0),
        mean_rel_err=np.mean(r - 1, axis=0),
        rel_std=np.std(r, axis=0, ddof=1),
    )
    if std is not None:
        out["predicted_rel_std"] = np.median(np.asarray(std), axis=0) / np.abs(np.asarray(truth))
    return out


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
    n_seeds = 4 if quick else 100
    oe_steps = 2 if quick else OE_STEPS
    exc_steps = 20 if quick else 300
    n_random_arms = 1 if quick else 3
    timings: dict[str, float] = {}

    p = sj.default_arm()
    a_true = np.asarray(sj.base_parameters(p))
    arm_list = sj.unstack_params(sj.random_arm(jax.random.key(11), (n_random_arms,)))
    a_arms = [np.asarray(sj.base_parameters(pa)) for pa in arm_list]

    # --- excitation: a random Fourier series (one period = the log) and its optimized version
    log("optimizing the excitation")
    ref_rand = sj.random_excitation(jax.random.key(1), harmonics=5, omega=2 * np.pi / T)
    t0 = time.perf_counter()
    ref_opt, cond_hist = sj.optimize_excitation(ref_rand, duration=T, steps=exc_steps)
    timings["optimize_excitation_s (incl. compile)"] = time.perf_counter() - t0
    grid = jnp.linspace(0.0, T, 400)
    cond_design = dict(
        random=float(sj.regressor_condition(ref_rand, grid)), optimized=float(sj.regressor_condition(ref_opt, grid))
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
    track_err = float(np.abs(np.asarray(traj.e)).max())

    # --- 1. noise free, exact derivatives ----------------------------------------------------
    log("noise-free identification")
    noise_free = {}
    cases = [("default", p, traj, a_true)]
    cases += [
        (f"random_{i}", pa, tr, a) for i, (pa, tr, a) in enumerate(zip(arm_list, trajs_arms, a_arms, strict=True))
    ]
    for name, plant, tr, a in cases:
        res = sj.identify(sj.Dataset.from_trajectory(tr, qdd=exact_qdd(plant, tr)))
        noise_free[name] = dict(rel_err=rel_err(res.a, a), condition_number=float(res.condition_number))
    nf_max = max(float(v["rel_err"].max()) for v in noise_free.values())

    # --- 2./3. noisy logs, all seeds in one vmapped run per method -------------------------
    log(f"least squares over {n_seeds} noise seeds")
    keys = jax.random.split(jax.random.key(2024), n_seeds)
    choose_bands(traj, p, keys[0])
    ls_c, timings["ls_compile_s"] = compiled(ls_one, (None, 0), traj, keys)
    (est_ls, std_ls), timings[f"ls_{n_seeds}_seeds_s"] = timed(ls_c, traj, keys)
    est_ls_rand, _ = timed(ls_c, traj_rand, keys)
    est_ls_rand = est_ls_rand[0]
    est_ls_arms = [timed(ls_c, tr, keys)[0][0] for tr in trajs_arms]
    fw_c, timings["fwls_compile_s"] = compiled(fwls_one, (None, 0), traj, keys)
    (est_fw, std_fw), timings[f"fwls_{n_seeds}_seeds_s"] = timed(fw_c, traj, keys)
    ref_c, _ = compiled(references_one, (None, None, 0), traj, p, keys)
    (est_sample, est_oracle), _ = timed(ref_c, traj, p, keys)
    refs_arms = [timed(ref_c, tr, pa, keys)[0] for tr, pa in zip(trajs_arms, arm_list, strict=True)]

    # where LS's inertia and friction errors come from: noise-free torque, exact or quantized
    # angles, the torque centred or as logged (deterministic: no seeds)
    log("least squares on noise-free torque (bias decomposition)")
    decomposition = {}
    for name, tr in [("default", traj)] + [(f"random_{i}", tr) for i, tr in enumerate(trajs_arms)]:
        a_ref = a_true if name == "default" else a_arms[int(name.split("_")[1])]
        rows = {}
        for counts, qlabel in ((None, "exact q"), (COUNTS, "2^16 counts")):
            ds0 = sj.measure(tr, keys[0], counts_per_rev=counts, torque_noise=0.0)
            for hold, hlabel in (("sample", "as logged"), ("zoh", "centred")):
                a0 = sj.fit_least_squares(ds0, torque_hold=hold)
                rows[f"{hlabel}, {qlabel}"] = np.asarray(a0) / a_ref - 1
        decomposition[name] = rows

    one = sj.identify(_measure(traj, keys[0]))
    one_rand = sj.identify(_measure(traj_rand, keys[0]))
    cond_log = dict(random=float(one_rand.condition_number), optimized=float(one.condition_number))

    oe = {}
    # quick mode: the default model only (the classical one compiles for another ~12 s)
    for model in ("input_noise",) if quick else ("input_noise", "white"):
        log(f"output error ({model}): compiling, then {n_seeds} seeds x {oe_steps} iterations from the LS estimates")
        c, timings[f"oe_{model}_compile_s"] = compiled(make_oe_one(oe_steps, model), (None, 0, 0), traj, keys, est_ls)
        oe[model], timings[f"oe_{model}_{n_seeds}_seeds_s"] = timed(c, traj, keys, est_ls)
    timings["oe_input_noise_per_seed_s"] = timings[f"oe_input_noise_{n_seeds}_seeds_s"] / n_seeds

    S = dict(
        ls=summary(est_ls, a_true, std_ls),
        ls_sample=summary(est_sample, a_true),
        ls_fwls=summary(est_fw, a_true, std_fw),
        ls_random_excitation=summary(est_ls_rand, a_true),
        oracle_ls=summary(est_oracle, a_true),
        oe=summary(oe["input_noise"][0], a_true, oe["input_noise"][1]),
    )
    if "white" in oe:
        S["oe_white"] = summary(oe["white"][0], a_true, oe["white"][1])
    S_arms = [
        dict(ls=summary(e, a), ls_sample=summary(r[0], a), oracle_ls=summary(r[1], a))
        for e, r, a in zip(est_ls_arms, refs_arms, a_arms, strict=True)
    ]

    # --- 5. sequential identification (full run only: its tests compile for ~40 s) ----------
    seq = None
    if not quick:
        log("sequential identification")
        t0 = time.perf_counter()
        tests = sj.sequential_tests(p, jax.random.key(7), counts_per_rev=COUNTS, torque_noise=TORQUE_NOISE)
        a_seq, details = sj.identify_sequential(tests, window=WINDOW, order=ORDER)
        timings["sequential_s (incl. compile)"] = time.perf_counter() - t0
        seq = dict(a=np.asarray(a_seq), rel_err=rel_err(a_seq, a_true), consistent=bool(details["consistent"]))
    timings["total_until_report_s"] = time.perf_counter() - t_start

    # --- targets (the requirement) and further checks ---------------------------------------
    idx = [NAMES.index(k) for k in INERTIA]

    def below(s):
        return bool(np.all(s["median_rel_err"] < TARGET))

    def better(s, than):
        return bool(np.all(s["median_rel_err"][idx] < than["median_rel_err"][idx]))

    targets = dict(
        noise_free_below_1e_8=nf_max < 1e-8,
        ls_median_below_2pct=below(S["ls"]),
        oe_median_below_2pct=below(S["oe"]),
        oe_better_than_ls_on_inertia=better(S["oe"], S["ls"]),
        optimized_excitation_smaller_condition_number=cond_design["optimized"] < cond_design["random"]
        and cond_log["optimized"] < cond_log["random"],
    )
    worst = {k: float(np.max(S[k]["median_rel_err"])) for k in ("ls", "ls_random_excitation")}
    checks = dict(
        oe_better_than_fwls_on_inertia=better(S["oe"], S["ls_fwls"]),
        oe_better_than_oe_white_on_inertia=better(S["oe"], S["oe_white"]) if "oe_white" in S else None,
        optimized_excitation_lower_ls_error_every_parameter=bool(
            np.all(S["ls"]["median_rel_err"] <= S["ls_random_excitation"]["median_rel_err"])
        ),
        optimized_excitation_lower_worst_parameter_ls_error=worst["ls"] < worst["ls_random_excitation"],
        random_arms_ls_below_2pct=all(below(s["ls"]) for s in S_arms),
        random_arms_ls_sample_below_2pct=all(below(s["ls_sample"]) for s in S_arms),
    )
    # predicted std / spread over seeds
    ratios = {k: S[k]["predicted_rel_std"] / S[k]["rel_std"] for k in ("ls", "ls_fwls", "oe", "oe_white") if k in S}
    notes = [
        "LS (the library default) centres the held torque on the samples; LS sample pairs the logged torque as "
        "it is, which lags the filtered motion by half a sample and biases the friction (D1 of the random arms; "
        "the noise-free decomposition). On the default arm LS sample's smaller inertia errors are two biases "
        "of opposite sign cancelling: the lag's (m11 above the truth with exact angles) and the quantized "
        "angles' (below).",
        "oracle: LS with the exact q, qd, qdd: the torque-noise floor of unweighted LS. What LS has on top, "
        "chiefly a bias of m11 and M12, comes from differentiating the quantized angles (errors in the "
        "regressor; see 'centred, 2^16 counts' in the decomposition; the quantization is the same in every "
        "seed, so it shows as bias, not spread).",
        "OE white: classical output error. The logged torque's noise drives the simulation, so its residual is "
        "the integrated noise, not white: weighted as if white, it scatters about twice as much as OE. OE "
        "(input-noise model) whitens the residual with a Kalman filter on the linearized error system and "
        "removes the errors-in-variables bias that the noise in its input causes; it weights the joints by "
        "their own noise, so on M12 and m22 it also beats unweighted LS's torque-noise floor.",
        "predicted std / spread: the median standard error that each method reports from one log over the "
        "standard deviation of its estimates over the seeds (1 = right; with 100 seeds the spread itself is "
        "known to about 7 %).",
    ]
    if quick:
        notes.append(
            f"quick mode: {T:g} s logs, {n_seeds} seeds, {oe_steps} OE iterations (not converged), no OE white: "
            "a smoke test only"
        )

    # --- print -----------------------------------------------------------------------------
    print(
        f"\ndefault arm, {T:g} s at {1 / DT:g} Hz, {COUNTS}-count encoders, {100 * TORQUE_NOISE:g} % torque noise, "
        f"SG window {WINDOW} order {ORDER}; max tracking error {track_err:.2e} rad"
    )
    print(
        f"median |relative error| in % over {n_seeds} seeds (the same seeds for every method; OE: {oe_steps} "
        f"iterations, segment {SEGMENT}); noise free: absolute"
    )
    cols = [
        ("LS", "ls"),
        ("LS sample", "ls_sample"),
        ("LS FWLS", "ls_fwls"),
        ("LS rand", "ls_random_excitation"),
        ("oracle", "oracle_ls"),
        ("OE", "oe"),
        ("OE white", "oe_white"),
    ]
    cols = [(c, key) for c, key in cols if key in S]
    head = f"{'param':>5} {'truth':>9} {'noise free':>10} " + " ".join(f"{c:>9}" for c, _ in cols)
    head += f" {'sequent.':>9}" if seq else ""
    print(head)
    print("-" * len(head))
    for i, k in enumerate(NAMES):
        vals = [S[key]["median_rel_err"][i] for _, key in cols] + ([seq["rel_err"][i]] if seq else [])
        print(f"{k:>5} {a_true[i]:9.5f} {noise_free['default']['rel_err'][i]:10.1e} " + " ".join(_pct(v) for v in vals))
    print("\nmean relative error (bias) in %, and the spread over seeds (std) in %")
    bias_cols = [("LS", "ls"), ("LS FWLS", "ls_fwls"), ("oracle", "oracle_ls"), ("OE", "oe"), ("OE white", "oe_white")]
    bias_cols = [(c, key) for c, key in bias_cols if key in S]
    head = f"{'param':>5} " + " ".join(f"{c + ' bias':>13}" for c, _ in bias_cols)
    head += " " + " ".join(f"{c + ' std':>12}" for c, _ in bias_cols)
    print(head)
    for i, k in enumerate(NAMES):
        b = " ".join(f"{100 * S[key]['mean_rel_err'][i]:+13.4f}" for _, key in bias_cols)
        sd = " ".join(f"{100 * S[key]['rel_std'][i]:12.4f}" for _, key in bias_cols)
        print(f"{k:>5} {b} {sd}")
    print("\nLS with noise-free torque (no seeds): relative error in % (the lag of the torque as logged, the filter,")
    print("and the quantized angles, one at a time); default arm, then the random arms' D1")
    dcols = list(decomposition["default"])
    print(f"{'param':>5} " + " ".join(f"{c:>22}" for c in dcols))
    for i, k in enumerate(NAMES):
        print(f"{k:>5} " + " ".join(f"{100 * decomposition['default'][c][i]:+22.4f}" for c in dcols))
    for name, rows in decomposition.items():
        if name != "default":
            print(f"{name + ' D1':>11} " + " ".join(f"{100 * rows[c][3]:+22.4f}" for c in dcols))
    print("\npredicted std (median over seeds) / spread over seeds")
    labels = {"ls": "LS", "ls_fwls": "LS FWLS", "oe": "OE", "oe_white": "OE white"}
    print(f"{'param':>5} " + " ".join(f"{labels[key]:>9}" for key in ratios))
    for i, k in enumerate(NAMES):
        print(f"{k:>5} " + " ".join(f"{ratios[key][i]:9.3f}" for key in ratios))
    for n in notes:
        print(f"  note: {n}")
    print(
        f"condition number (column-scaled regressor): design grid random {cond_design['random']:.3f} -> optimized "
        f"{cond_design['optimized']:.3f}; measured log random {cond_log['random']:.3f} -> optimized "
        f"{cond_log['optimized']:.3f}"
    )
    print(f"\nrandom arms (optimized excitation): truth, then median |relative error| in % over {n_seeds} seeds")
    print(f"{'arm':>11} " + " ".join(f"{k:>8}" for k in NAMES) + f" {'nf max':>9}")
    for i, s in enumerate(S_arms):
        nf = noise_free[f"random_{i}"]["rel_err"].max()
        print(f"{f'{i} truth':>11} " + " ".join(f"{v:8.4f}" for v in a_arms[i]) + f" {nf:9.1e}")
        for key, label in (("ls", "LS"), ("ls_sample", "LS sample"), ("oracle_ls", "oracle")):
            print(f"{f'{i} {label}':>11} " + " ".join(f"{100 * v:8.4f}" for v in s[key]["median_rel_err"]))
    print("\ntimings (wall clock; the vmapped runs are compiled ahead of time and exclude compilation):")
    for k, v in timings.items():
        print(f"  {k:45s} {v:9.3f}")
    print("targets (the requirement):")
    for k, v in targets.items():
        print(f"  {k:50s} {'met' if v else 'NOT met'}")
    print("further checks:")
    for k, v in checks.items():
        print(f"  {k:50s} {'-' if v is None else 'yes' if v else 'no'}")

    # --- figure ----------------------------------------------------------------------------
    fig, axes = plt.subplots(1, 2, figsize=(15, 6), gridspec_kw=dict(width_ratios=[1.6, 1]))
    x = np.arange(7)
    ax = axes[0]
    series = [
        ("LS (centred torque)", S["ls"], "tab:blue", "o"),
        ("LS, torque as logged", S["ls_sample"], "tab:purple", "o"),
        ("LS FWLS", S["ls_fwls"], "tab:olive", "o"),
        ("LS, random exc.", S["ls_random_excitation"], "tab:cyan", "o"),
        ("oracle LS (exact q, qd, qdd)", S["oracle_ls"], "tab:gray", "o"),
        ("output error", S["oe"], "tab:red", "s"),
    ]
    if "oe_white" in S:
        series.append(("output error, white residual", S["oe_white"], "tab:orange", "s"))
    width = 0.84 / (len(series) + (1 if seq else 0))
    for j, (label, s, colour, marker) in enumerate(series):
        _errorbars(ax, x - 0.42 + width * (j + 0.5), s, fmt=marker, color=colour, ms=4, label=label)
    if seq:
        xx = x - 0.42 + width * (len(series) + 0.5)
        ax.plot(xx, 100 * (seq["a"] / a_true - 1), "D", color="tab:green", ms=5, label="sequential (one run)")
    ax.set(
        ylabel="estimate / truth - 1  [%]",
        title=f"Default arm: median and 5-95 % over {n_seeds} noise seeds\n"
        f"{T:g} s at 1 kHz, 2^16 counts, 1 % torque noise",
    )
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.07), ncol=3)

    ax = axes[1]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, s in enumerate(S_arms):
        for j, (key, mfc, label) in enumerate((("ls", None, "LS"), ("ls_sample", "white", "LS, torque as logged"))):
            xx = x - 0.4 + 0.8 * (2 * i + j + 0.5) / (2 * len(S_arms))
            kw = dict(mfc=mfc) if mfc else {}
            _errorbars(ax, xx, s[key], fmt="o", color=colours[i], ms=5, label=f"arm {i}, {label}", **kw)
    ax.set(
        ylabel="estimate / truth - 1  [%]",
        title=f"Random arms: LS (filled), LS with the torque as logged (open)\nmedian and 5-95 % over {n_seeds} seeds",
    )
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.07), ncol=2)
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
            oe_steps=oe_steps,
            oe_solver="Levenberg-Marquardt with the segment states eliminated (the library default)",
            seeds=n_seeds,
            oe_seeds=n_seeds,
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
        predicted_std_over_spread={k: _per_param(v) for k, v in ratios.items()},
        ls_noise_free_torque_rel_err={
            name: {c: _per_param(v) for c, v in rows.items()} for name, rows in decomposition.items()
        },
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
        checks=checks,
        notes=notes,
    )
    write_json(path / "identification.json", result)
    print(f"figure and JSON in {path}")
    return result


if __name__ == "__main__":
    cli(main)
