r"""Per-run metrics of a closed-loop run and their summary over many runs (Monte Carlo,
sweeps)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .simulation import Trajectory
from .tracking import tracking_error

METRICS: tuple[str, ...] = ("rms_error", "max_error", "final_error", "peak_torque")
"""The per-sample metrics, in this order: RMS, maximum and final norm of the tracking error
(rad for a joint-space controller, m for a task-space one) and the peak absolute torque (N m)."""

QUANTILES: tuple[float, ...] = (0.05, 0.5, 0.95, 0.99)
"""Default quantiles of the summary."""


def _finite(x) -> Array:
    """Per saved sample: every entry of `x (n, ...)` finite."""
    return jnp.all(jnp.isfinite(x), axis=tuple(range(1, jnp.ndim(x))))


def _state_valid(traj: Trajectory, max_state: float) -> Array:
    """Per saved sample: the state (and the controller's state) finite and within `max_state`."""
    valid = _finite(traj.q) & _finite(traj.qd)
    valid = valid & (jnp.max(jnp.abs(traj.q), -1) <= max_state) & (jnp.max(jnp.abs(traj.qd), -1) <= max_state)
    for leaf in jax.tree.leaves(traj.z):
        valid = valid & _finite(leaf)
    return valid


def failure_reason(traj: Trajectory, *, max_state: float = 1e4) -> str | None:
    """Why and when one concrete run failed, in words, or `None` when it did not: the first
    saved time at which the state (or the controller's state) was non-finite or left
    `|q|, |qd| <= max_state` (the bound of [`simulate`][scarajax.simulation.simulate]), a
    divergence between saved samples, or a failed ODE solve. The same test as
    [`trajectory_metrics`][]' `diverged` and `t_diverged`, for a message (passive runs too).
    The trajectory does not record the bound it ran with: for a run simulated with another
    `max_state`, pass the same one here (and to `trajectory_metrics`) to get the time."""
    if not bool(traj.diverged) and bool(traj.solver_ok):
        return None
    q, qd = np.asarray(traj.q), np.asarray(traj.qd)
    finite = np.all(np.isfinite(q), -1) & np.all(np.isfinite(qd), -1)
    bounded = np.asarray(_state_valid(traj, max_state))
    if not bounded.all():
        k = int(np.argmax(~bounded))
        why = "the state became non-finite" if not finite[k] else f"the state left the bound |q|, |qd| <= {max_state:g}"
        return f"diverged at t = {float(np.asarray(traj.t)[k]):.6g} s: {why}"
    if bool(traj.diverged):
        return (
            "diverged: the run flagged it, with no saved state beyond |q|, |qd| <= "
            f"{max_state:g} (the state or the controller's state left the run's bound between saved "
            "samples, or a bound tighter than this one: pass the run's max_state to date it)"
        )
    return "the ODE solver failed"


def trajectory_metrics(traj: Trajectory, *, max_state: float = 1e4, measured: bool = False) -> dict[str, Array]:
    r"""Reduce one simulated run to the numbers of [`METRICS`][] plus `diverged`, `solver_ok`
    and `t_diverged`.

    With $e_k$ the norm of the tracking error ([`tracking_error`][scarajax.tracking.tracking_error],
    from the true state, or from the measured angles with `measured=True`) at the saved times:
    `rms_error` $= \sqrt{\mathrm{mean}_k\, e_k^2}$, `max_error` $= \max_k e_k$, `final_error`
    the last $e_k$, `peak_torque` $= \max_{k,j} |\tau_{kj}|$ (the applied, saturated torque).

    A run that diverged (`traj.diverged`, or a saved state beyond `max_state`, a non-finite
    torque or tracking error) or whose solver failed (`traj.solver_ok` false) has every metric
    NaN and `diverged` true: it did not track, and a number measured over its part before the
    failure (often a single sample, with zero error) would read as a perfect run. `t_diverged`
    is the first saved time at which the state, the applied torque or the tracking error was
    non-finite or the state beyond `max_state`; NaN for a run that left no such saved state.
    Gradients stay NaN-free for the runs that did not fail.
    """
    if not isinstance(traj, Trajectory) or traj.q.ndim != 2:
        shape = getattr(getattr(traj, "q", None), "shape", type(traj).__name__)
        raise ValueError(f"trajectory_metrics: expected one run (q of shape (n, 2)); got {shape}: use jax.vmap")
    tau = traj.tau
    valid = _finite(tau) & _state_valid(traj, max_state)
    e = tracking_error(traj, measured=measured)
    valid = valid & jnp.all(jnp.isfinite(e), -1)  # a NaN target is no zero error
    e = jnp.where(valid[:, None], e, 0.0)
    e2 = jnp.sum(e**2, -1)
    e2_safe = jnp.where(e2 > 0, e2, 1.0)  # double where: a NaN-free gradient of the norm at 0
    en = jnp.where(e2 > 0, jnp.sqrt(e2_safe), 0.0)
    count = jnp.maximum(jnp.sum(valid), 1)
    ms = jnp.sum(e2) / count
    rms = jnp.where(ms > 0, jnp.sqrt(jnp.where(ms > 0, ms, 1.0)), 0.0)
    peak = jnp.max(jnp.where(valid[:, None], jnp.abs(tau), 0.0))
    left = jnp.any(~valid)  # a saved state beyond this call's max_state also counts as diverged
    diverged = traj.diverged | left
    failed = diverged | ~traj.solver_ok
    nan = jnp.asarray(jnp.nan, rms.dtype)
    t_div = jnp.where(left, traj.t.astype(rms.dtype)[jnp.argmax(~valid)], nan)
    return dict(
        rms_error=jnp.where(failed, nan, rms),
        max_error=jnp.where(failed, nan, jnp.max(en)),
        final_error=jnp.where(failed, nan, en[-1]),
        peak_torque=jnp.where(failed, nan, peak),
        diverged=diverged,
        solver_ok=traj.solver_ok,
        t_diverged=t_div,
    )


def quantile_name(q: float) -> str:
    """`0.05 -> "q5"`, `0.5 -> "q50"`, `0.995 -> "q99.5"`."""
    return f"q{100 * q:g}"


def summarize(
    samples: Mapping[str, np.ndarray], *, tolerance: float, quantiles: Sequence[float] = QUANTILES
) -> dict[str, Any]:
    """The summary of per-sample results (as in `MonteCarloResult.summary`).

    `success`: neither diverged nor failed in the solver, and `final_error < tolerance`; a
    diverged or failed run counts as a failure in `success_rate`. `n_diverged` and
    `n_solver_failed` count those runs, `n_failed` the runs that did either. The metric
    statistics (mean, standard deviation, min, quantiles, max) are over the runs that neither
    diverged nor failed and whose value is finite (`n` of them per metric, `metrics_n` runs
    that neither diverged nor failed); `None` where there are none. A diverged run's metrics
    are NaN ([`trajectory_metrics`][]) and never enter them.
    """
    diverged = np.asarray(samples["diverged"], bool)
    solver_ok = np.asarray(samples["solver_ok"], bool)
    n = int(diverged.size)
    ok = ~diverged & solver_ok
    final = np.asarray(samples["final_error"], np.float64)
    success = ok & np.isfinite(final) & (final < tolerance)
    stats = {}
    for m in METRICS:
        x = np.asarray(samples[m], np.float64)
        x = x[ok & np.isfinite(x)]
        if x.size == 0:
            stats[m] = {k: None for k in ("mean", "std", "min", *map(quantile_name, quantiles), "max")}
            stats[m]["n"] = 0
            continue
        qs = np.quantile(x, list(quantiles))
        stats[m] = dict(
            mean=float(x.mean()),
            std=float(x.std()),
            min=float(x.min()),
            **{quantile_name(q): float(v) for q, v in zip(quantiles, qs, strict=True)},
            max=float(x.max()),
            n=int(x.size),
        )
    out = dict(
        n=n,
        tolerance=float(tolerance),
        n_success=int(success.sum()),
        success_rate=float(success.mean()),
        n_diverged=int(diverged.sum()),
        diverged_rate=float(diverged.mean()),
        n_solver_failed=int((~solver_ok).sum()),
        n_failed=int((~ok).sum()),
        metrics_n=int(ok.sum()),
        metrics=stats,
    )
    if "t_diverged" in samples:
        td = np.asarray(samples["t_diverged"], np.float64)[diverged]
        td = td[np.isfinite(td)]
        out["t_diverged_min"] = float(td.min()) if td.size else None
    if "resampled" in samples:
        out["draws"] = dict(
            n_resampled=int(np.sum(samples["resampled"])),
            n_clipped=int(np.sum(samples["clipped"])),
            payload_mean=float(np.mean(samples["payload"])),
        )
    return out
