r"""The equation-error regression of a log: derivatives, parallel filtering and the band rule.

Least squares and gradient fitting ([`identify`][]) both solve $\tau = \zeta(q, \dot q, \dot
q, \ddot q)\,a$ over the samples of a log. A log holds only sampled (quantized) angles, so
$\dot q, \ddot q$ come from a differentiation filter, and that filter cannot be exact at every
frequency: it loses what lies above its band, while the logged torque keeps it. A log whose
content reaches above the filter's band (a start-up transient, a reference step, a low sample
rate) then pairs accelerations that miss part of the motion with a torque that holds all of
it, and the estimate is biased with confident standard errors.

**Parallel filtering** (Gautier's method). The regressor rows $\zeta_k$ are computed from the
differentiated angles, and then *both* the regressor columns and the torque go through the
same zero-phase low-pass $F$ (a forward-backward Butterworth filter of cutoff $f_p$):

$$F[\tau] = F[\zeta]\,a .$$

The dynamics are linear in $a$ and $F$ is linear (its edge padding too), so this holds exactly
whatever the torque holds above $f_p$, as long as the regressor rows are right below $f_p$.
They are products (a velocity squared, an acceleration times a cosine), and products of fast
components land at low frequencies; so the differentiator must resolve the *motion's* whole
band, not only $f_p$. It is a Savitzky-Golay filter of order 4 (its second derivative is
accurate to $O(\omega^4)$, order 3's only to $O(\omega^2)$). The first and last
`window // 2` samples, where its fit is one-sided, are dropped before $F$, and $F$'s own
start-up (`settle` = $f_s/f_p$ rows at each end, where the differentiated noise passes nearly
unfiltered) after it.

**The band rule** ([`choose_band`][], documented so that a result can be reproduced):

1. $f_m$, the motion's band: the frequency below which 99.9 % of the angular acceleration's
   power above its noise floor lies, the larger of the two joints (Welch periodogram, Hann
   segments of about 2 s, half overlapping, of the 7-sample order-4 second derivative of the
   angles; the floor: white angle noise $\sigma_q$ through that differentiator, bins below 10
   times it count as noise).
2. $f_p = 2 f_m$, kept between $4/T$ ($T$ the log's length) and the smallest of: $0.04 f_s$
   (what a 7-sample order-4 differentiator still resolves to $10^{-3}$), $0.4 f_s$, what a
   window given by the caller resolves, and the cutoff at which the angle noise ($\sigma_q$ of
   [`noise_floor`][scarajax.diagnostics.noise_floor]: encoder quantization and white noise),
   through the differentiator and the filter (their exact frequency responses), reaches 1 % of
   the RMS acceleration (an errors-in-variables bias of about $10^{-4}$).
3. The Savitzky-Golay window: the widest odd one (at most a fifth of the log) whose smoother,
   first and second derivative keep their gain within $10^{-3}$ of the ideal up to
   $\max(f_m, f_p)$.
4. `hac_lag = ceil(2 fs / f_p)`: the filtered residual's correlation length, for the
   Newey-West standard errors that [`identify`][] reports beside its noise-model ones.

Every choice can be overridden: `window`, `order`, `cutoff` (Hz; `None` turns the parallel
filter off and gives the classical, unfiltered regression).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .filtering import butter_filtfilt, differentiate, uniform_spacing
from .regressor import regressor

GAIN_TOL = 1e-3  # the derivative filter's gain error allowed below the parallel filter's cutoff
DEFAULT_ORDER = 4  # Savitzky-Golay order: O(w^4) second derivatives
_MIN_WINDOW = 7
_SIGNAL_FRACTION = 0.999  # of the acceleration's power above its noise floor: the motion's band
_NOISE_MARGIN = 10.0  # periodogram bins below 10x the noise level count as noise
_BAND_FACTOR = 2.0  # f_p = 2 f_m
_EIV_RATIO = 0.01  # in-band acceleration noise / RMS acceleration
_HAC_CYCLES = 2.0  # hac_lag = ceil(2 fs / f_p)
_SETTLE_CYCLES = 1.0  # rows dropped at each end after filtering: fs / f_p (the filter's start-up)
_BUTTER_ORDER = 2  # each pass; forward-backward: 4th-order magnitude


class Band(eqx.Module):
    """How a log's equation-error regression is formed ([`choose_band`][]).

    **Fields:** `window`, `order` of the Savitzky-Golay differentiation; `cutoff` (Hz) of the
    parallel low-pass, or `None` for none; `hac_lag` (samples) over which the standard errors
    let the residual be correlated; `fs` the sample rate (Hz); `f_signal` the band of the
    torque found by the rule (Hz; `nan` when not measured). All static: a `Band` fixes the
    shapes of a compiled fit.
    """

    window: int = eqx.field(static=True)
    order: int = eqx.field(static=True)
    cutoff: float | None = eqx.field(static=True)
    hac_lag: int = eqx.field(static=True)
    fs: float = eqx.field(static=True)
    f_signal: float = eqx.field(static=True, default=float("nan"))
    settle: int = eqx.field(static=True, default=0)

    @property
    def trim(self) -> int:
        """Samples dropped at each end before filtering (the one-sided Savitzky-Golay fits)."""
        return self.window // 2

    def first_row(self, derived: bool) -> int:
        """The sample index of the first regression row."""
        return (0 if derived else self.trim) + self.settle

    def as_dict(self) -> dict:
        return dict(
            window=self.window,
            order=self.order,
            cutoff_hz=self.cutoff,
            hac_lag=self.hac_lag,
            settle=self.settle,
            fs_hz=self.fs,
            f_signal_hz=self.f_signal,
        )


def _sg_centre(window: int, order: int, deriv: int) -> np.ndarray:
    h = window // 2
    u = (np.arange(window) - h) / h
    A = u[:, None] ** np.arange(order + 1)
    P = np.linalg.pinv(A)
    k = np.arange(order + 1)
    falling = np.array([math.perm(int(kk), deriv) if kk >= deriv else 0 for kk in k], float)
    B = falling * u[:, None] ** np.maximum(k - deriv, 0)
    return (B @ P)[h] / h**deriv


@functools.lru_cache(maxsize=256)
def resolved_fraction(window: int, order: int, tol: float = GAIN_TOL) -> float:
    r"""The largest $f/f_s$ up to which the Savitzky-Golay smoother and first and second
    derivatives of this window and order all keep their gain within `tol` of the ideal
    ($1$, $i\omega$, $-\omega^2$)."""
    j = np.arange(window) - window // 2
    c = [_sg_centre(window, order, d) for d in range(3)]
    phis = np.geomspace(1e-5, 0.5, 2000)
    om = 2 * np.pi * phis
    E = np.exp(1j * om[:, None] * j[None, :])
    err = np.max([np.abs(E @ c[d] / (1j * om) ** d - 1) for d in range(3)], axis=0)
    bad = np.nonzero(err > tol)[0]
    return float(phis[bad[0] - 1]) if bad.size and bad[0] > 0 else (0.0 if bad.size else 0.5)


def _widest_window(phi: float, order: int, n: int) -> int | None:
    """The widest odd window (at most n / 5) that resolves f/fs = phi; the resolved band
    shrinks as the window grows, so bisect over the odd windows."""
    lo = _MIN_WINDOW if order + 2 <= _MIN_WINDOW else order + 2 + (order + 1) % 2
    hi = max(lo, (n // 5) - 1 + (n // 5) % 2)
    if resolved_fraction(lo, order) < phi:
        return None
    while hi - lo > 2:  # invariant: lo resolves phi
        mid = (lo + hi) // 2 | 1
        if resolved_fraction(mid, order) >= phi:
            lo = mid
        else:
            hi = mid
    return hi if resolved_fraction(hi, order) >= phi else lo


def centred_torque(tau: Array) -> Array:
    r"""$(\tau_{k-1} + \tau_k)/2$, the mean of the torques held on either side of $t_k$ (the
    first sample keeps $\tau_0$): what a held torque answers to in the zero-phase filtered
    motion at $t_k$ (see [`identify`][])."""
    return jnp.concatenate([tau[:1], 0.5 * (tau[1:] + tau[:-1])])


def _motion_band(q: np.ndarray, sigma_q: np.ndarray, fs: float) -> float:
    """The frequency below which 99.9 % of the acceleration's power above its noise floor lies
    (module docstring), the larger of the two joints."""
    w7 = _MIN_WINDOW
    c2 = _sg_centre(w7, DEFAULT_ORDER, 2) * fs**2
    qdd = np.stack([np.convolve(q[:, j], c2[::-1], mode="valid") for j in range(q.shape[1])], axis=1)
    # Welch: Hann segments of about 2 s, half overlapping, so that every part of the log
    # (a start-up transient too) counts
    m = qdd.shape[0]
    L = int(min(m, max(64, 2 ** math.ceil(math.log2(2 * fs)))))
    starts = range(0, m - L + 1, max(1, L // 2))
    win = np.hanning(L)
    P = 0.0
    for s0 in starts:
        seg = qdd[s0 : s0 + L]
        seg = seg - seg.mean(0)
        P = P + np.abs(np.fft.rfft(seg * win[:, None], axis=0)) ** 2
    P = P / len(starts)
    f = np.fft.rfftfreq(L, 1 / fs)
    H2 = np.abs(np.exp(1j * 2 * np.pi * np.outer(f / fs, np.arange(w7) - w7 // 2)) @ c2)
    N = np.outer(H2**2, sigma_q**2) * np.sum(win**2)  # white angle noise through the differentiator
    excess = np.maximum(P - _NOISE_MARGIN * N, 0.0)
    f_m = 0.0
    for j in range(q.shape[1]):
        tot = excess[:, j].sum()
        if tot > 0:
            k = int(np.searchsorted(np.cumsum(excess[:, j]) / tot, _SIGNAL_FRACTION))
            f_m = max(f_m, float(f[min(k, f.size - 1)]))
    return f_m


def choose_band(
    dataset,
    *,
    torque_hold: str = "zoh",
    window: int | None = None,
    order: int | None = None,
    cutoff: float | None | str = "auto",
) -> Band:
    """The regression's band for one (concrete) log, by the rule of the module docstring;
    `window`, `order` and `cutoff` (Hz, `"auto"` or `None` for no parallel filter) override
    its steps."""
    from .diagnostics import noise_floor

    t = np.asarray(dataset.t, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError("choose_band: pass one log (a batch of logs shares the band of one of them)")
    n = t.shape[0]
    fs = 1.0 / float(uniform_spacing(t, rtol=1e-3, func="identify"))
    T = (n - 1) / fs
    order = DEFAULT_ORDER if order is None else int(order)
    # the smallest window this order can use: odd and above the order (a window of 7 cannot
    # fit a polynomial of degree 9: its gain is undefined and would cap the band at 0)
    w_min = max(_MIN_WINDOW, order + 1 + order % 2)
    derived = dataset.qd is not None and dataset.qdd is not None  # the log's own derivatives
    floor = noise_floor(dataset)
    q = np.asarray(dataset.q, dtype=np.float64)
    f_m = _motion_band(q, floor.sigma_q, fs) if n > 4 * w_min else fs / 4
    if isinstance(cutoff, str):
        if cutoff != "auto":
            raise ValueError(f"identify: cutoff must be 'auto', None or a frequency in Hz; got {cutoff!r}")
        caps = [0.4 * fs, resolved_fraction(w_min, order) * fs]
        if window is not None:
            caps.append(resolved_fraction(window, order) * fs)
        sq = float(np.max(floor.sigma_q))
        if not derived and sq > 0:
            w_m = _widest_window(f_m / fs, order, n) or w_min
            qdd = np.asarray(differentiate(t, q, window=w_m, order=order, uniform_rtol=1e-3)[2])
            rms = float(np.sqrt(np.mean(qdd**2)))
            if rms > 0:
                caps.append(_noise_cap(sq, rms, f_m, fs, order, n))
        f_p = min(max(_BAND_FACTOR * f_m, 4.0 / T), *caps)
    elif cutoff is None:
        f_p = None
    else:
        f_p = float(cutoff)
        if not (np.isfinite(f_p) and 0 < f_p < fs / 2):
            raise ValueError(f"identify: cutoff must be in (0, fs/2) = (0, {fs / 2:g}) Hz; got {cutoff!r}")
    if window is None:
        if derived:
            window = 1  # nothing to differentiate, nothing to trim
        else:
            # resolve the motion's whole band (products of fast components reach low frequencies)
            # and the parallel filter's
            need = max(f_m, f_p or 0.0) / fs
            window = _widest_window(need, order, n) or w_min
    if not derived and (window % 2 == 0 or window <= order or window > n):
        raise ValueError(f"identify: window must be odd, > order={order} and <= the log's {n} samples; got {window}")
    if f_p is not None and not f_p > 0:
        raise ValueError(
            f"identify: no band is left for the regression with window={window}, order={order} on this log "
            f"({n} samples at {fs:g} Hz): lower the order or log longer"
        )
    rows = n - (0 if derived else 2 * (window // 2))
    settle = 0 if f_p is None else min(int(math.ceil(_SETTLE_CYCLES * fs / f_p)), rows // 10)
    hac = 1 if f_p is None else int(math.ceil(_HAC_CYCLES * fs / f_p))
    hac = max(1, min(hac, max(1, (rows - 2 * settle) // 5)))
    return Band(window=int(window), order=order, cutoff=f_p, hac_lag=hac, fs=fs, f_signal=f_m, settle=settle)


def _acceleration_noise(sigma_q: float, f_p: float, fs: float, order: int, n: int, f_m: float) -> float:
    """RMS of white angle noise `sigma_q` after the order-`order` Savitzky-Golay second
    derivative the rule would pick for `f_p` and the forward-backward Butterworth at `f_p`
    (exact frequency responses, summed over the band)."""
    w = _widest_window(max(f_m, f_p) / fs, order, n) or _MIN_WINDOW
    c2 = _sg_centre(w, order, 2) * fs**2
    f = np.linspace(0, fs / 2, 4001)
    H2 = np.abs(np.exp(1j * 2 * np.pi * np.outer(f / fs, np.arange(w) - w // 2)) @ c2)
    F = 1.0 / (1.0 + (f / f_p) ** (2 * _BUTTER_ORDER))  # forward-backward: |H|^2 of each pass
    power = np.sum((H2 * F) ** 2) * (f[1] - f[0]) * 2 / fs
    return sigma_q * float(np.sqrt(power))


def _noise_cap(sigma_q: float, rms: float, f_m: float, fs: float, order: int, n: int) -> float:
    """The highest cutoff whose acceleration noise stays within `_EIV_RATIO` of the RMS
    acceleration (bisection on log f: the noise grows with the cutoff)."""
    target = _EIV_RATIO * rms
    lo, hi = np.log(0.05), np.log(0.4 * fs)
    if _acceleration_noise(sigma_q, float(np.exp(hi)), fs, order, n, f_m) <= target:
        return float(np.exp(hi))
    if _acceleration_noise(sigma_q, float(np.exp(lo)), fs, order, n, f_m) > target:
        return float(np.exp(lo))
    for _ in range(12):
        mid = 0.5 * (lo + hi)
        if _acceleration_noise(sigma_q, float(np.exp(mid)), fs, order, n, f_m) <= target:
            lo = mid
        else:
            hi = mid
    return float(np.exp(lo))


def _default_window(n: int) -> int:
    """The classical window without a parallel filter: 51 samples, or less on short logs."""
    w = min(51, n // 5)
    return max(_MIN_WINDOW, w - 1 + w % 2)


def regression_rows(dataset, band: Band, torque_hold: str) -> tuple[Float[Array, "m 2 7"], Float[Array, "m 2"]]:
    r"""The filtered regressor $F[\zeta]$ `(m, 2, 7)` and torque $F[\tau]$ `(m, 2)` of one log
    (pure: `jit` / `vmap` over logs sharing `band`).

    Logged `qd, qdd` (both) are used as they are, as instantaneous values paired with
    $\tau_k$; otherwise the angles are differentiated with `band.window, band.order`, the held
    torque (`torque_hold="zoh"`) is centred ([`centred_torque`][]) and the one-sided edges
    are dropped."""
    tau = jnp.asarray(dataset.tau)
    if dataset.qd is not None and dataset.qdd is not None:
        q, qd, qdd, y, trim = dataset.q, dataset.qd, dataset.qdd, tau, 0
    else:
        q, qd, qdd = differentiate(dataset.t, dataset.q, window=band.window, order=band.order, uniform_rtol=1e-3)
        y = centred_torque(tau) if torque_hold == "zoh" else tau
        trim = band.trim
    Y = jax.vmap(regressor)(q, qd, qd, qdd)  # (n, 2, 7)
    n = Y.shape[0]
    Y, y = Y[trim : n - trim], y[trim : n - trim]
    if band.cutoff is not None:
        fs = jnp.asarray(band.fs, Y.dtype)
        Y = butter_filtfilt(Y, band.cutoff, fs, order=_BUTTER_ORDER)
        y = butter_filtfilt(y, band.cutoff, fs, order=_BUTTER_ORDER)
        # the filter's start-up at both ends passes the differentiated noise nearly unfiltered
        m = Y.shape[0]
        Y, y = Y[band.settle : m - band.settle], y[band.settle : m - band.settle]
    return Y, y


__all__ = ["Band", "centred_torque", "choose_band", "regression_rows", "resolved_fraction"]
