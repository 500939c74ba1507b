r"""Is an identified model right? Noise floors, honest standard errors and residual checks.

An estimate is only as good as the agreement between the model and the log. The functions here
judge it against what the log itself says about its noise:

- [`noise_floor`][]: the encoder step $\delta$ found in the angles (the smallest increment of
  which every increment is a multiple), the angle-noise std $\sigma_q = \max(\delta/\sqrt{12},
  \text{what a short smoother removes (its winsorized RMS)}, 10^{-9}\max(1, |q|))$ and the
  white torque-noise std $\sigma_e$ ([`torque_noise_std`][]: what of the torque's second
  differences the motion does not explain).
- [`noise_response`][]: those noises, drawn a few times from fixed keys, pushed through the
  exact regression pipeline (differentiation, regressor, centring, parallel filter) by
  forward-mode differentiation. They give the residual that noise alone leaves (the *noise
  floor* of the residual, per joint), the noise each regressor column picks up (the Gram
  matrix $N$ that identifiability is judged against), and the reference for the whiteness test.
- [`hac_covariance`][]: the sandwich covariance with a Bartlett (Newey-West) window over the
  residual's correlation length: the residual of a filtered regression (and of any model
  error) is correlated in time, and the textbook $s^2(A^TA)^{-1}$ is then wrong either way.
- [`residual_checks`][]: the residual against its noise floor, what the simulated noise leaves
  after the same fit (overall, and where in time it exceeds the noise's local level), a
  Ljung-Box whiteness test calibrated on the simulated noise, and flat torque runs (saturation).

**Identifiability against the noise floor.** A direction $v$ of the parameters is excited when
the regressor's signal along it stands well above the noise it picks up: the generalized
eigenvalues $\lambda$ of $A^TWA\,v = \lambda N v$ are the signal-to-noise energy ratios, and a
direction with $\lambda < 10$ (amplitude ratio about 3) is not identified. Rescaling columns
to unit norm instead would make a column of pure noise (a locked joint's velocity) look as
excited as any other.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._programs import Ahead, compile_ahead, lower_and_compile
from .equation_error import Band, regression_rows
from .filtering import savgol_coefficients, savgol_filter

EXCITED_SNR = 10.0  # generalized eigenvalue (signal / noise energy) below which a direction is not identified
FLOOR_RATIO = 2.0  # residual RMS / noise floor above which the model does not explain the log
LOCAL_RATIO = 3.0  # the same, for the local RMS that locates where
WHITENESS_P = 1e-3  # Ljung-Box p-value below which the residual is not what noise leaves
NOISE_DRAWS = 8
MATERIAL = 1e-4  # residual RMS relative to the torque's below which no excess is reported
_REL_FLOOR = 1e-9  # angle-noise floor of exact logs, relative to max(1, |q|)
TORQUE_NOISE_WINDOW = 150  # samples per window of torque_noise_std's local regression
TORQUE_NOISE_LAGS = 4  # its angle second differences at lags -4..4, both joints


class NoiseFloor(NamedTuple):
    """Per-joint noise levels found in a log (NumPy arrays of shape (2,)): `delta` the
    encoder step (0 when the angles are not quantized), `sigma_q` the angle-noise std (rad),
    `sigma_e` the white torque-noise std (N m)."""

    delta: np.ndarray
    sigma_q: np.ndarray
    sigma_e: np.ndarray


def _quantization_step(x: np.ndarray) -> float:
    d = np.abs(np.diff(x))
    scale = max(1.0, float(np.max(np.abs(x))))
    nz = d[d > 1e-12 * scale]
    if nz.size == 0:
        return np.nan
    step = float(np.min(nz))
    k = nz / step
    return step if np.mean(np.abs(k - np.round(k)) < 1e-3) > 0.99 else 0.0


def torque_noise_std(tau: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
    r"""Robust per-joint std $\hat\sigma_e$ of the white measurement noise in a logged torque
    `tau (n, 2)`: what of its second difference $\Delta^2\tau$ the angles `q (n, 2)` do not explain.

    For white noise $\mathrm{Var}\,\Delta^2 e = 6\sigma^2$, and a smooth torque adds next to
    nothing to $\Delta^2\tau$. But a closed-loop controller's torque is rough at the sample rate:
    it reacts to every encoder step it reads. That torque is real (it moves the arm and leaves
    no residual), yet on the coverage experiment's MuJoCo logs it made the plain median second
    difference 11 and 4.7 times the drawn noise. The controller's torque is a function of the
    angles it reads, locally a linear one of their recent second differences (its gains change
    with the configuration, slowly). So, in windows of `TORQUE_NOISE_WINDOW` samples,
    $\Delta^2\tau_k$ is regressed on $\Delta^2 q_{k+l}$ of both joints, $|l| \le$
    `TORQUE_NOISE_LAGS`, and a constant. The lags after $k$ also take up the arm's response to
    a torque that was really applied (no noise either). What is left is the noise, which no
    motion explains, and what a local linear model misses. Its robust scale gives
    $\hat\sigma_e$: the median absolute residual over $0.6745$ and $\sqrt 6$, each window's
    residuals scaled by $\sqrt{W/(W - \mathrm{tr}\,H)}$ for the degrees of freedom its fit
    used ($H$ its hat matrix: with smooth exact angles the lagged columns are nearly collinear,
    and counting all $p$ coefficients made the estimate 7 % high).

    Measured on a MuJoCo log of a digital computed-torque loop (`mujoco_log` of
    `random_arm(key(0))`, seed 3, the coverage experiment's excitation, 10 s at 1 kHz, 2^16-count
    encoder, drawn noise 0.738 and 0.085 N m): 0.741 and 0.090 N m, where the plain median gave
    7.96 and 0.40. Where the log's angles are not the ones the controller read (another
    encoder), nothing in the log explains the controller's torque. The estimate then stays
    an upper bound, near the plain median: noise floors built on it are lenient, never strict.

    Without `q`, or for a log shorter than two windows, it is the plain robust second
    difference $\mathrm{med}|\Delta^2\tau| / (0.6745\sqrt 6)$. Hand-written: it is a
    batched small least squares, which no library offers as such."""
    tau = np.asarray(tau, np.float64)
    for name, x in (("tau", tau), ("q", q)):
        if x is not None and not np.all(np.isfinite(x)):
            row = int(np.argwhere(~np.isfinite(np.asarray(x, np.float64)))[0][0])
            raise ValueError(f"torque_noise_std: {name} has a non-finite value at row {row}")
    d2t = tau[2:] - 2 * tau[1:-1] + tau[:-2]
    L, W = TORQUE_NOISE_LAGS, TORQUE_NOISE_WINDOW
    if q is None or d2t.shape[0] < 2 * W + 2 * L:
        return np.median(np.abs(d2t), axis=0) / (0.6745 * np.sqrt(6.0))
    q = np.asarray(q, np.float64)
    d2q = q[2:] - 2 * q[1:-1] + q[:-2]
    m = d2t.shape[0] - 2 * L
    X = np.concatenate([d2q[L + lag : L + lag + m] for lag in range(-L, L + 1)], axis=1)
    nw = m // W
    Xw = X[: nw * W].reshape(nw, W, -1)
    Xw = np.concatenate([Xw, np.ones((nw, W, 1))], axis=2)
    Yw = d2t[L : L + nw * W].reshape(nw, W, 2)
    # unit columns per window (a joint that does not move leaves zero columns), a tiny ridge
    norm = np.sqrt(np.sum(Xw**2, axis=1, keepdims=True))
    Xw = Xw / np.where(norm > 0, norm, 1.0)
    p = Xw.shape[2]
    S = np.einsum("wki,wkj->wij", Xw, Xw)
    G = S + 1e-9 * np.eye(p)
    beta = np.linalg.solve(G, np.einsum("wki,wkj->wij", Xw, Yw))
    used = np.trace(np.linalg.solve(G, S), axis1=1, axis2=2)  # tr H per window
    r = (Yw - Xw @ beta) * np.sqrt(W / (W - used))[:, None, None]
    return np.median(np.abs(r.reshape(-1, 2)), axis=0) / 0.6745 / np.sqrt(6.0)


def noise_floor(dataset) -> NoiseFloor:
    """The log's own noise levels (see the module docstring); concrete data only."""
    q = np.asarray(dataset.q, np.float64)
    tau = np.asarray(dataset.tau, np.float64)
    delta = np.array([_quantization_step(q[:, j]) for j in range(2)])
    known = delta[np.isfinite(delta)]
    fill = float(np.max(known)) if known.size else 0.0
    delta = np.where(np.isfinite(delta), delta, fill)  # a joint that never moves: the other's encoder
    rough = np.zeros(2)
    if q.shape[0] >= 7:
        c0 = float(savgol_coefficients(7, 4)[3])  # centre weight of the 7-sample order-4 smoother
        qs = np.asarray(savgol_filter(q, 7, 4))
        # the RMS of what the smoother removes, winsorized at its 0.5 and 99.5 % points (a step
        # or a transient's few samples): the median absolute value with the Gaussian constant
        # misreads quantization noise, whose values are few and discrete (on the coverage
        # experiment's 2^16-count logs it gave 2.8e-5 or 4.2e-5 rad from seed to seed, for
        # delta / sqrt(12) = 2.77e-5; this gives 2.7-2.8e-5, and within 3 % with white noise added)
        d = (q - qs)[3:-3]
        lo, hi = np.percentile(d, [0.5, 99.5], axis=0)
        rough = np.sqrt(np.mean(np.clip(d, lo, hi) ** 2, axis=0) / (1 - c0))
    rel = _REL_FLOOR * max(1.0, float(np.max(np.abs(q))))
    sigma_q = np.maximum.reduce([delta / np.sqrt(12.0), rough, np.full(2, rel)])
    return NoiseFloor(delta=delta, sigma_q=sigma_q, sigma_e=torque_noise_std(tau, q))


def noise_response(dataset, band: Band, torque_hold: str, floor: NoiseFloor, draws: int = NOISE_DRAWS):
    """`(dY (draws, m, 2, 7), dy (draws, m, 2))`: what white angle noise (std `sigma_q`) and
    white torque noise (std `sigma_e`) change in the filtered regression rows, to first order
    (exact for the torque, which enters linearly), for fixed draws (compiled once per log
    shape and band)."""
    base = dataset.replace(qd=None, qdd=None) if dataset.qdd is None else dataset
    dtype = jnp.asarray(dataset.q).dtype
    sq = jnp.asarray(floor.sigma_q, dtype)
    se = jnp.asarray(floor.sigma_e, dtype)
    return _noise_response(base, band, torque_hold, sq, se, draws)


def noise_response_ahead(dataset, band: Band, torque_hold: str, draws: int = NOISE_DRAWS) -> Ahead:
    """[`noise_response`][]'s program for this log shape, band and number of draws compiled in
    a background thread while the caller goes on: wait for it (`.wait()`) before calling
    `noise_response` (a call while it compiles would compile it again)."""
    base = dataset.replace(qd=None, qdd=None) if dataset.qdd is None else dataset
    zero = jnp.zeros(2, jnp.asarray(dataset.q).dtype)  # the noise levels: their values are arguments
    return compile_ahead(lambda: lower_and_compile(_noise_response, base, band, torque_hold, zero, zero, draws))


@eqx.filter_jit
def _noise_response(base, band, torque_hold, sq, se, draws):
    q, tau = base.q, base.tau
    dtype = q.dtype

    def rows(qq, tt):
        return regression_rows(base.replace(q=qq, tau=tt), band, torque_hold)

    def one(key):
        kq, ke = jax.random.split(key)
        eta = sq * jax.random.normal(kq, q.shape, dtype)
        e = se * jax.random.normal(ke, tau.shape, dtype)
        if base.qdd is not None:  # logged derivatives: their noise is not modelled here
            eta = jnp.zeros_like(eta)
        return jax.jvp(rows, (q, tau), (eta, e))[1]

    # the first `draws` of one split of at least NOISE_KEY_POOL keys: a smaller number of draws is the
    # first of a larger one's whatever JAX's split does with the count (identify relies on it)
    keys = jax.random.split(jax.random.key(0), max(draws, NOISE_KEY_POOL))[:draws]
    return jax.vmap(one)(keys)


NOISE_KEY_POOL = 64
"""[`noise_response`][]'s keys are the first `draws` of a split of `max(draws, NOISE_KEY_POOL)`."""


def hac_covariance(X: Array, r: Array, B: Array, lag: int) -> Array:
    r"""Newey-West covariance $B\,\big(\sum_{|l| \le L} (1 - \tfrac{|l|}{L+1})\,\Gamma_l\big)\,B^T$
    of an estimate $\hat a = B X^T r$-like: `X (m, 2, 7)` weighted rows, `r (m, 2)` weighted
    residuals, `B (7, 7)` the inverse information ($(X^TX)^{-1}$), $\Gamma_l = \sum_k g_k
    g_{k+l}^T$ of the per-sample scores $g_k = \sum_j X_{kj}^T r_{kj}$; `lag` $= L$ (a concrete
    integer: a Python or NumPy one, or a 0-d array)."""
    return _hac_covariance(X, r, B, int(lag))


# jitted as a whole: run op by op, its dozen operations each compiled for every new log length
# (about 1 s per log shape, measured; jitted, it compiles inside the covariance's program,
# about 0.2 s for that whole program)
@functools.partial(jax.jit, static_argnames="lag")
def _hac_covariance(X: Array, r: Array, B: Array, lag: int) -> Array:
    g = jnp.einsum("kji,kj->ki", X, r)  # (m, 7)
    m = g.shape[0]
    G = jnp.fft.rfft(g, n=2 * m, axis=0)
    cross = jnp.fft.irfft(G[:, None, :] * jnp.conj(G[:, :, None]), n=2 * m, axis=0)  # [l] = sum_k g_{k+l} g_k^T
    lag = int(min(lag, m - 1))
    w = 1.0 - jnp.arange(1, lag + 1, dtype=g.dtype) / (lag + 1)
    Gl = cross[1 : lag + 1]
    meat = cross[0] + jnp.einsum("l,lij->ij", w, Gl + jnp.swapaxes(Gl, 1, 2))
    meat = 0.5 * (meat + meat.T)
    return B @ meat @ B.T


def _ljung_box(x: np.ndarray, lags: int) -> float:
    x = x - x.mean()
    n = x.size
    c0 = float(x @ x)
    if c0 <= 0 or n <= lags + 1:
        return 0.0
    rho = np.array([float(x[k:] @ x[:-k]) / c0 for k in range(1, lags + 1)])
    return float(n * (n + 2) * np.sum(rho**2 / (n - np.arange(1, lags + 1))))


def _chi2_sf(x: float, k: float | int) -> float:
    # float64 scalars whatever the caller passes: one compiled program (an int, a Python float
    # and a NumPy float each compiled their own, about 0.2 s each)
    return float(_gammaincc(np.float64(k / 2.0), np.float64(x / 2.0)))


_gammaincc = jax.jit(jax.scipy.special.gammaincc)


class ResidualChecks(NamedTuple):
    """What [`residual_checks`][] found (plain Python / NumPy values)."""

    residual_rms: np.ndarray  # (2,)
    floor_rms: np.ndarray  # (2,) what the noise alone leaves
    ratio: np.ndarray  # (2,)
    whiteness_p: np.ndarray  # (2,)
    over_floor: list  # [(joint, t_start, t_end, local ratio)]
    saturation: list  # [(joint, value, t_start, t_end, samples)]
    warnings: list  # human-readable


def _intervals(mask: np.ndarray) -> list[tuple[int, int]]:
    out, start = [], None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        elif not m and start is not None:
            out.append((start, i - 1))
            start = None
    if start is not None:
        out.append((start, mask.size - 1))
    return out


def flat_runs(tau: np.ndarray, t: np.ndarray, min_samples: int = 5) -> list:
    """Runs of at least `min_samples` samples where a joint's torque sits at its largest
    magnitude, unchanged: the signature of a saturated actuator."""
    out = []
    for j in range(tau.shape[1]):
        x = tau[:, j]
        peak = float(np.max(np.abs(x)))
        if peak == 0:
            continue
        at = np.abs(np.abs(x) - peak) <= 1e-9 * peak
        for s, e in _intervals(at):
            if e - s + 1 >= min_samples and np.all(x[s : e + 1] == x[s]):
                out.append((j, float(x[s]), float(t[s]), float(t[e]), e - s + 1))
    return out


def residual_checks(
    r: np.ndarray, dr: np.ndarray, t: np.ndarray, band: Band, tau_logged: np.ndarray, t_logged: np.ndarray
) -> ResidualChecks:
    """Compare the residual `r (m, 2)` (unweighted, N m) at sample times `t (m,)` with the
    noise-only residuals `dr (draws, m, 2)` (what the modelled noise leaves after the same
    fit); `tau_logged`, `t_logged`: the raw log, for the saturation check. Where in time is
    judged against the noise's own local level (the angle noise's share of the residual
    changes with the motion)."""
    warnings = []
    rms = np.sqrt(np.mean(r**2, axis=0))
    floor = np.sqrt(np.mean(dr**2, axis=(0, 1)))
    floor = np.maximum(floor, 1e-300)
    ratio = rms / floor
    names = ("joint 1", "joint 2")
    # an excess below 1e-4 of the torque cannot move an estimate materially (noise-free logs)
    material = rms > MATERIAL * np.sqrt(np.mean(tau_logged**2, axis=0))
    for j in range(2):
        if ratio[j] > FLOOR_RATIO and material[j]:
            warnings.append(
                f"{names[j]}: the residual (RMS {rms[j]:.3g} N m) is {ratio[j]:.1f}x what the log's noise leaves "
                f"({floor[j]:.3g} N m): the model does not explain the log"
            )
    # where: the local mean square over windows of the residual's correlation length
    m = r.shape[0]
    win = int(max(band.hac_lag, m // 50, 1))
    over = []
    if m >= 2 * win:
        kernel = np.ones(win) / win
        for j in range(2):
            noise = np.mean([np.convolve(d[:, j] ** 2, kernel, mode="same") for d in dr], axis=0)
            local = np.convolve(r[:, j] ** 2, kernel, mode="same") / np.maximum(noise, floor[j] ** 2 * 1e-6)
            if not material[j]:
                continue
            # above the floor, and standing out from the rest of the log (a fit that spreads a
            # local error lifts the residual everywhere)
            level = max(LOCAL_RATIO, 2.0 * float(np.sqrt(np.median(local))))
            for s, e in _intervals(np.sqrt(local) > level):
                peak = float(np.sqrt(np.max(local[s : e + 1])))
                over.append((j, float(t[s]), float(t[e]), peak))
    for j, t0, t1, peak in over[:6]:
        warnings.append(
            f"{names[j]}: residual {peak:.1f}x the noise floor at t = {t0:.3f}-{t1:.3f} s (a transient, a step, "
            "saturation or a model the log does not follow)"
        )
    # whiteness: decimated to about one sample per correlation length of the filtered residual,
    # Ljung-Box calibrated by the same statistic on the noise-only residuals
    step = max(1, band.hac_lag // 2)
    pvals = np.ones(2)
    for j in range(2):
        x = r[::step, j]
        lags = int(min(10, max(1, x.size // 5)))
        if x.size > lags + 5:
            q_obs = _ljung_box(x, lags)
            ref = np.mean([_ljung_box(d[::step, j], lags) for d in dr])
            scale = max(ref / lags, 1.0)
            pvals[j] = _chi2_sf(q_obs / scale, lags)
            if pvals[j] < WHITENESS_P and ratio[j] > 1.2 and material[j]:
                warnings.append(
                    f"{names[j]}: the residual is not what noise leaves (Ljung-Box p = {pvals[j]:.1e}): "
                    "unmodelled dynamics, or correlated errors the standard errors may not cover"
                )
    sat = flat_runs(tau_logged, t_logged)
    for j, v, t0, t1, k in sat[:4]:
        warnings.append(
            f"{names[j]}: the logged torque sits at {v:+.4g} N m for {k} samples (t = {t0:.3f}-{t1:.3f} s): "
            "saturation? If the log holds the command rather than the applied torque, drop those samples"
        )
    return ResidualChecks(rms, floor, ratio, pvals, over, sat, warnings)


def excitation(S: np.ndarray, N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""Generalized eigenpairs of $S v = \lambda N v$ (ascending $\lambda$, $v^T N v = 1$):
    $\lambda$ is the signal-to-noise energy ratio of the regressor along $v$. `N` is kept
    positive definite with a floor of $10^{-14}$ of `diag(S)`."""
    d = np.sqrt(np.maximum(np.diag(S), 1e-300))
    Ss, Ns = S / np.outer(d, d), N / np.outer(d, d)
    Ns = 0.5 * (Ns + Ns.T) + 1e-14 * np.eye(S.shape[0])
    L = np.linalg.cholesky(Ns)
    Li = np.linalg.inv(L)
    lam, U = np.linalg.eigh(Li @ Ss @ Li.T)
    V = (Li.T @ U) / d[:, None]
    return lam, V


__all__ = [
    "NoiseFloor",
    "ResidualChecks",
    "excitation",
    "flat_runs",
    "hac_covariance",
    "noise_floor",
    "noise_response",
    "noise_response_ahead",
    "residual_checks",
    "torque_noise_std",
]


def floor_variance(var: Array) -> Array:
    """Keep per-joint variances positive (noise-free logs) without changing real ones."""
    return var + 1e-12 * jnp.max(var) + jnp.finfo(var.dtype).tiny
