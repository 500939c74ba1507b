"""Would the error bars have covered the truth? `identify` over many noise seeds, cell by cell.

    python experiments/identification_coverage.py [--quick] [--seeds N] [--methods M] [--cells C] [--out DIR]

Every log comes from MuJoCo (an engine no one here wrote, [`mujoco_log`][]): a random arm
(`random_arm(key(0))`) in closed loop under a digital computed-torque controller written in
NumPy (model 10 % off), simulated once per cell with exact angles and torque. Each noise seed
then measures that run anew: an encoder with a random zero offset (so the quantization error
differs from seed to seed, as between two mountings of the same encoder) and white torque noise
relative to each joint's RMS torque. The base cell: an optimized Fourier excitation
(`optimize_excitation`), 10 s at 1 kHz, torque held over each sample, 2^16 counts, 1 % torque
noise. The other cells change one thing each:

| cell | what changes |
| --- | --- |
| `steady` | the base cell |
| `transient` | the arm starts at rest 0.5 rad off the reference (start-up transient) |
| `point_to_point` | a single quintic move (0.5 s) and 1.5 s of holding, instead of the excitation |
| `250Hz`, `100Hz` | the sample and control rate |
| `sampled_torque` | a continuous-time controller; the log holds instantaneous torque samples |
| `counts_2^12` | a 4096-count encoder |
| `noise_0.5%`, `noise_2%` | the torque noise |
| `controller_encoder` | the log's encoder is the one the controller reads (each seed simulated anew) |

In every other cell the log's encoder is not the controller's, so nothing in the log explains
the controller's rough torque and the log's torque-noise estimate is an upper bound (lenient
noise floors); in `controller_encoder`, as on a robot that logs what its controller reads, it is
the noise's own level, and the residual checks are at their strictest.

For every method (`least_squares`, `output_error`, both with `identify`'s defaults) and
parameter: the median |relative error| over the seeds, the fraction of seeds that raised a
warning, and among the seeds that did not, the fraction with |error| <= 2 standard errors,
and the errors in units of the reported std (`z_mean`, `z_spread`: a spread above 1 is a
standard error that is too small). For least squares also `torque_noise_std` per joint: the
std the seeds drew, what the log's own estimate gives (`torque_noise_std`: what of the torque's
second differences the logged angles do not explain: an upper bound in every cell but
`controller_encoder`, see above), and what the covariance used (medians over the seeds).
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import cli, option, out_dir, write_json  # noqa: E402

import scarajax as sj  # noqa: E402
from scarajax.references import mujoco_log  # noqa: E402

NAMES = sj.BASE_PARAMETER_NAMES
METHODS = ("least_squares", "output_error")
ARM_KEY = 0
BASE = dict(
    duration=10.0, rate=1000.0, torque="held", transient=False, counts=2**16, noise=0.01, move=False, own_encoder=False
)
CELLS = {
    "steady": {},
    "transient": dict(transient=True),
    "point_to_point": dict(move=True, duration=2.0),
    "250Hz": dict(rate=250.0),
    "100Hz": dict(rate=100.0),
    "sampled_torque": dict(torque="sample"),
    "counts_2^12": dict(counts=2**12),
    "noise_0.5%": dict(noise=0.005),
    "noise_2%": dict(noise=0.02),
    "controller_encoder": dict(own_encoder=True),
}
QUICK_CELLS = ("steady", "point_to_point")


def _reference(move: bool, duration: float):
    if move:
        return sj.Quintic(jnp.array([0.3, 0.6]), jnp.array([1.1, 0.0]), 0.5)
    ref, _ = sj.optimize_excitation(
        sj.random_excitation(jax.random.key(1), q_center=(0.3, 0.6), scale=0.35), duration=duration
    )
    return ref


def _run(p, cfg, noise: float = 0.0, seed: int = 0):
    """One closed-loop run of the cell: `(dataset, truth)`, the dataset measured through the
    encoder the controller reads and with torque noise `noise`, the truth exact (angles and
    torque as the plant had them)."""
    return mujoco_log(
        p,
        duration=cfg["duration"],
        rate=cfg["rate"],
        controller="computed_torque",
        reference=_reference(cfg["move"], cfg["duration"]),
        counts_per_rev=cfg["counts"],
        torque_noise=noise,
        transient=cfg["transient"],
        seed=seed,
        torque=cfg["torque"],
    )


def _measure(truth, cfg, seed: int) -> sj.Dataset:
    rng = np.random.default_rng(seed)
    delta = 2 * np.pi / cfg["counts"]
    offset = rng.uniform(0, delta, 2)
    q = delta * np.round((truth["q"] + offset) / delta) - offset
    tau = truth["tau"]
    tau = tau + cfg["noise"] * np.sqrt(np.mean(tau**2, axis=0)) * rng.standard_normal(tau.shape)
    return sj.Dataset(t=truth["t"], q=q, tau=tau, torque_hold="zoh" if cfg["torque"] == "held" else "sample")


def _fit(ds, method):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sj.IdentificationWarning)
        try:
            r = sj.identify(ds, method)
        except ValueError as err:  # unexcited directions: the verdict is a refusal
            return None, [str(err)]
    return r, list(r.warnings)


def summarize(a_true, est, std, warned) -> dict:
    est, std, warned = np.asarray(est), np.asarray(std), np.asarray(warned, bool)
    err = est / a_true - 1
    within = np.abs(est - a_true) <= 2 * std
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (est - a_true) / std
    clean = ~warned
    return dict(
        median_abs_error_pct={k: float(100 * np.median(np.abs(err[:, i]))) for i, k in enumerate(NAMES)},
        warned_fraction=float(warned.mean()),
        seeds_without_warning=int(clean.sum()),
        coverage_2std_unwarned={
            k: (float(within[clean, i].mean()) if clean.any() else None) for i, k in enumerate(NAMES)
        },
        coverage_2std_all={k: float(within[:, i].mean()) for i, k in enumerate(NAMES)},
        # the errors in units of the reported std, over the unwarned seeds: a mean away from 0 is
        # a bias, a spread above 1 a standard error that is too small (1.18: 18 % too small)
        z_mean={k: _stat(np.mean, z[clean, i]) for i, k in enumerate(NAMES)},
        z_spread={k: _stat(lambda x: np.std(x, ddof=1), z[clean, i]) for i, k in enumerate(NAMES)},
    )


def _noise_levels(r) -> np.ndarray:
    """The torque-noise std per joint that the log's own estimate gives, and the one the
    least-squares covariance used (after its correction by the fitted residual), `(2, 2)`."""
    sigma_e = np.asarray(r.info["noise"]["sigma_e"], float)
    return np.stack([sigma_e, sigma_e * np.asarray(r.info["noise_scale"], float)])


def _level_summary(levels, true_std) -> dict:
    """The medians over the seeds of `_noise_levels`, beside the torque noise the seeds drew."""
    med = np.median(np.asarray(levels), axis=0) if levels else np.full((2, 2), np.nan)
    return dict(drawn=np.asarray(true_std).tolist(), log_estimate=med[0].tolist(), covariance=med[1].tolist())


def _stat(f, x) -> float | None:
    x = x[np.isfinite(x)]
    return float(f(x)) if x.size > 1 else None


def main(
    quick: bool = False, out: str | None = None, seeds: int | None = None, methods=METHODS, cells=tuple(CELLS)
) -> dict:
    unknown = sorted(set(cells) - set(CELLS))
    if unknown:
        raise ValueError(f"--cells: unknown cell(s) {unknown}; the cells are {list(CELLS)}")
    path = out_dir("identification_coverage", out)
    n_seeds = seeds if seeds is not None else (3 if quick else 100)
    p = sj.random_arm(jax.random.key(ARM_KEY))
    a_true = np.asarray(sj.base_parameters(p), float)
    results = dict(arm=p.as_dict(), a_true=dict(zip(NAMES, a_true.tolist(), strict=True)), seeds=n_seeds, cells={})
    for name, change in CELLS.items():
        if (quick and name not in QUICK_CELLS) or name not in cells:
            continue
        cfg = {**BASE, **change}
        if quick:
            cfg["duration"] = min(cfg["duration"], 3.0)
        _, truth = _run(p, cfg)
        cell = dict(settings=cfg)
        for method in methods:
            t0 = time.perf_counter()
            est, std, warned, examples, levels = [], [], [], {}, []
            for s in range(n_seeds):
                ds = _run(p, cfg, cfg["noise"], seed=s + 1)[0] if cfg["own_encoder"] else _measure(truth, cfg, s)
                r, w = _fit(ds, method)
                if r is None:
                    est.append(np.full(7, np.nan))
                    std.append(np.full(7, np.inf))
                else:
                    est.append(np.asarray(r.a, float))
                    std.append(np.asarray(r.std, float))
                    if method == "least_squares":
                        levels.append(_noise_levels(r))
                warned.append(bool(w))
                for msg in w:
                    key = msg.split(":")[0][:60]
                    examples.setdefault(key, msg)
            summary = summarize(a_true, est, std, warned)
            if method == "least_squares":
                drawn = cfg["noise"] * np.sqrt(np.mean(truth["tau"] ** 2, axis=0))
                summary["torque_noise_std"] = _level_summary(levels, drawn)
            summary["seconds"] = time.perf_counter() - t0
            summary["warnings_seen"] = list(examples.values())[:8]
            cell[method] = summary
            print(
                f"{name:>15} {method:<14} warned {summary['warned_fraction']:5.0%}  median |err| % "
                + " ".join(f"{k}={v:.3g}" for k, v in summary["median_abs_error_pct"].items())
                + "  coverage(unwarned) "
                + " ".join(f"{v:.2f}" if v is not None else "-" for v in summary["coverage_2std_unwarned"].values())
                + f"  [{summary['seconds']:.0f} s]",
                flush=True,
            )
        results["cells"][name] = cell
        write_json(path / "identification_coverage.json", results)
    return results


if __name__ == "__main__":
    cli(
        main,
        option("--seeds", type=int, default=None, help="noise seeds per cell (default: 3 with --quick, else 100)"),
        option(
            "--methods",
            type=lambda s: tuple(s.split(",")),
            default=METHODS,
            help=f"comma-separated, default {','.join(METHODS)}",
        ),
        option(
            "--cells",
            type=lambda s: tuple(s.split(",")),
            default=tuple(CELLS),
            help=f"comma-separated subset of {','.join(CELLS)} (default: all)",
        ),
    )
