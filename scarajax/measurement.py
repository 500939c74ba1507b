r"""Realistic measurement logs from a simulated run: encoder quantization and torque noise.

[`measure`][] turns a [`Trajectory`][] (exact states on the simulator's save grid) into the
[`Dataset`][] a real arm would log: angles from incremental encoders, torques from a noisy
sensor (or motor currents), and no velocities or accelerations (differentiate the angles
with [`Dataset.with_derivatives`][], as on the real arm). All randomness comes from one PRNG
key, so a log is reproducible; shapes depend only on the trajectory's length and `rate`, so
`jax.vmap(lambda k: measure(traj, k))(keys)` gives many noise realizations in one run.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._checks import concrete_or_none
from .dataset import Dataset
from .simulation import Trajectory


def _nonnegative(x: ArrayLike | None, name: str, dtype) -> Array:
    v = jnp.asarray(0.0 if x is None else x, dtype)
    if v.shape not in ((), (2,)):
        raise ValueError(f"measure: {name} must be a scalar or have shape (2,) (one per joint); got shape {v.shape}")
    c = concrete_or_none(v)
    if c is not None and not (np.all(np.isfinite(c)) and np.all(c >= 0)):
        raise ValueError(f"measure: {name} must be finite and >= 0; got {name}={c.tolist()!r}")
    return v


def _stride(t: np.ndarray, rate: float) -> int:
    h = (float(t[-1]) - float(t[0])) / (t.shape[0] - 1)
    fs = 1.0 / h
    if not (np.ndim(rate) == 0 and np.isfinite(rate) and rate > 0):
        raise ValueError(f"measure: rate must be a positive number of Hz or None; got rate={rate!r}")
    ratio = fs / float(rate)
    stride = round(ratio)
    if stride < 1 or abs(ratio - stride) > 1e-6 * ratio:
        raise ValueError(
            f"measure: rate={rate!r} Hz must divide the trajectory's save rate {fs:.9g} Hz evenly "
            f"(save rate / rate = {ratio:.9g}); pick a rate of {fs:.9g}/k Hz for an integer k"
        )
    return int(stride)


@partial(jax.jit, static_argnums=7)
def _noisy(q: Array, tau: Array, key: Array, r: Array, s: Array, sq: Array, c: Array, angle_noise: bool):
    """Quantized (noisy) angles and noisy torques of the kept samples (see `measure`)."""
    dtype = q.dtype
    k_q, k_tau = jax.random.split(key)
    y = q + sq * jax.random.normal(k_q, q.shape, dtype) if angle_noise else q
    quantized = c > 0
    res = 2 * jnp.pi / jnp.where(quantized, c, 1.0)
    q_m = jnp.where(quantized, jnp.round(y / res) * res, y)

    var = r**2 * jnp.mean(tau**2, axis=0) + s**2
    pos = var > 0  # double where: no NaN gradient at zero noise
    sigma = jnp.where(pos, jnp.sqrt(jnp.where(pos, var, 1.0)), 0.0)
    tau_m = tau + sigma * jax.random.normal(k_tau, tau.shape, dtype)
    return q_m, tau_m


def measure(
    traj: Trajectory,
    key: Array,
    *,
    counts_per_rev: int | ArrayLike | None = 2**16,
    torque_noise: Float[ArrayLike, "*2"] = 0.01,
    torque_noise_abs: Float[ArrayLike, "*2"] = 0.0,
    angle_noise: Float[ArrayLike, "*2"] = 0.0,
    rate: float | None = None,
) -> Dataset:
    r"""A noisy, quantized log of one simulated run.

    **Arguments:**
    - `traj`: one run of [`simulate`][] (not a batch). Its sample times must be concrete when
      `rate` is given (they fix the output length).
    - `key`: PRNG key; the same key gives the same log.
    - `counts_per_rev`: encoder resolution $c$; `None` or `0` keeps the exact angles.
    - `torque_noise`: *relative* torque noise level $r_j$ (scalar or per joint).
    - `torque_noise_abs`: absolute torque noise std $s_j$ (N m, scalar or per joint).
    - `angle_noise`: std of white angle noise added before quantization (rad), default 0.
    - `rate`: logging rate (Hz). It must divide the save rate $1/\Delta t$ of `traj` evenly;
      every $k$-th saved sample is kept, $k = (1/\Delta t)/\text{rate}$, starting with the
      first. `None` keeps every saved sample.

    **Model.** With the kept samples $q_k, \tau_k$ ($k = 0..n-1$), per joint $j$:

    $$q^m_{kj} = \delta\,\mathrm{round}\big((q_{kj} + \sigma_{q,j}\,\eta_{kj})/\delta\big),
    \quad \delta = 2\pi / c,$$

    $$\tau^m_{kj} = \tau_{kj} + \sigma_j\,\xi_{kj},\quad
    \sigma_j = \sqrt{\big(r_j\,\mathrm{RMS}_j\big)^2 + s_j^2},\quad
    \mathrm{RMS}_j = \Big(\tfrac1n \textstyle\sum_{k} \tau_{kj}^2\Big)^{1/2},$$

    with $\eta, \xi$ independent standard normal draws and the RMS taken over the kept
    samples of the noise-free torque (so `torque_noise=0.01` is 1 % of each joint's RMS
    torque: a signal-to-noise ratio of 40 dB). Time stamps are exact.

    **Returns:** a [`Dataset`][] with `t, q, tau`, `qd = qdd = None` and the trajectory's
    `torque_hold`, except that a `"zoh"` torque kept every $k > 1$ samples becomes `"sample"`
    (it was held for one simulation step from $t_k$, not over the logged interval).

    Raises `ValueError` for a batch trajectory, a diverged run (when concrete), a `rate`
    that does not divide the save rate, or negative noise levels.
    """
    if not isinstance(traj, Trajectory):
        raise ValueError(f"measure: traj must be a Trajectory; got {type(traj).__name__}")
    if jnp.ndim(traj.q) != 2:
        raise ValueError(
            f"measure: traj holds a batch of runs (q has shape {jnp.shape(traj.q)}); measure one run at a time "
            "(e.g. jax.vmap over the runs' q, tau with a Trajectory per run)"
        )
    diverged = concrete_or_none(traj.diverged)
    if diverged is not None and bool(np.any(diverged)):
        raise ValueError("measure: the trajectory diverged (traj.diverged is True); its frozen tail is not a log")
    t, q, tau = traj.t, traj.q, traj.tau
    hold = traj.torque_hold
    if rate is not None:
        tc = concrete_or_none(t)
        if tc is None:
            raise ValueError("measure: rate needs the trajectory's times to be concrete (call measure outside jit)")
        stride = _stride(tc, rate)
        t, q, tau = t[::stride], q[::stride], tau[::stride]
        if stride > 1 and hold == "zoh":
            hold = "sample"  # held for one step from t_k, not over the kept interval: a sample at t_k
        if t.shape[0] < 2:
            raise ValueError(f"measure: rate={rate!r} Hz leaves {t.shape[0]} sample(s); a log needs at least 2")
    dtype = q.dtype
    r = _nonnegative(torque_noise, "torque_noise", dtype)
    s = _nonnegative(torque_noise_abs, "torque_noise_abs", dtype)
    sq = _nonnegative(angle_noise, "angle_noise", dtype)
    c = _nonnegative(counts_per_rev, "counts_per_rev", dtype)
    if c.shape != ():
        raise ValueError(f"measure: counts_per_rev must be a scalar; got shape {c.shape}")

    sq_c = concrete_or_none(sq)
    angle_noise_on = sq_c is None or bool(np.any(sq_c > 0))  # skip the draw when known to be zero
    q_m, tau_m = _noisy(q, tau, key, r, s, sq, c, angle_noise_on)
    return Dataset(t=t, q=q_m, tau=tau_m, torque_hold=hold)


__all__ = ["measure"]
