r"""Zero-phase smoothing and numerical differentiation of logged signals, in JAX.

Identification needs $\dot q$ and $\ddot q$, but a log holds only sampled (and quantized)
angles. The filters here are non-causal (zero phase: no lag between a signal and its
derivatives), `jit`-able, and differentiable with respect to the data (and the sample
spacing). Every filter runs along axis 0 of an `(n, ...)` array.

**Savitzky–Golay.** Around each sample, a polynomial of degree `order` is fitted by least
squares to the `window` samples centred on it, and the filter returns the polynomial's value
or derivative there. With positions $u_j = (j - h)/h$, $h = \lfloor w/2 \rfloor$,
$j = 0..w-1$ (scaled to $[-1, 1]$ for conditioning), the Vandermonde matrix
$A_{jk} = u_j^k$ and its pseudo-inverse $A^+$ give the fitted coefficients $A^+ x$, so the
$d$-th derivative at window position $i$ is

$$y^{(d)}_i = \frac{1}{(h\,\Delta t)^d} \sum_k \frac{k!}{(k-d)!} u_i^{k-d} (A^+ x)_k .$$

The centre row ($i = h$) is the filter for interior samples; at the first and last $h$
samples the polynomial fitted to the first / last `window` samples is evaluated at the sample
itself (SciPy's `savgol_filter(..., mode="interp")`), so there is no padding.

**Butterworth.** [`butter_filtfilt`][] runs a digital Butterworth low-pass forwards and
backwards (zero phase, squared magnitude response), with SciPy's `filtfilt` padding.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Float

from ._checks import as_float, concrete_or_none

_HIGHEST = lax.Precision.HIGHEST


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _check_sg(window, order, deriv, func: str) -> None:
    for name, v in (("window", window), ("order", order), ("deriv", deriv)):
        if not _is_int(v):
            raise ValueError(f"{func}: {name} must be a Python int (it fixes array shapes); got {name}={v!r}")
    if window < 1 or window % 2 == 0:
        raise ValueError(f"{func}: window must be a positive odd integer; got window={window}")
    if not 0 <= order < window:
        raise ValueError(f"{func}: order must satisfy 0 <= order < window; got order={order}, window={window}")
    if not 0 <= deriv <= order:
        raise ValueError(
            f"{func}: deriv must satisfy 0 <= deriv <= order (the derivative of a degree-{order} "
            f"polynomial of order {deriv} is zero); got deriv={deriv}"
        )


def _check_dt(dt, func: str) -> None:
    v = concrete_or_none(dt)
    if v is not None and not (np.ndim(v) == 0 and np.isfinite(v) and v > 0):
        raise ValueError(f"{func}: dt must be a positive finite scalar; got dt={np.asarray(v).tolist()!r}")


def _sg_matrix(window: int, order: int, deriv: int, dt, dtype) -> Float[Array, "w w"]:
    """Row `i`: weights giving the `deriv`-th derivative at window position `i` from the window."""
    half = window // 2
    scale = float(max(half, 1))
    u = (jnp.arange(window, dtype=dtype) - half) / scale
    k = np.arange(order + 1)
    A = u[:, None] ** jnp.asarray(k, dtype)  # (w, order+1), 0**0 = 1
    P = jnp.linalg.pinv(A)  # (order+1, w)
    falling = np.array([math.perm(int(kk), deriv) if kk >= deriv else 0 for kk in k], dtype=float)
    B = jnp.asarray(falling, dtype) * u[:, None] ** jnp.asarray(np.maximum(k - deriv, 0), dtype)
    W = jnp.matmul(B, P, precision=_HIGHEST)
    return W / (scale * jnp.asarray(dt, dtype)) ** deriv


def savgol_coefficients(window: int, order: int, deriv: int = 0, dt: ArrayLike = 1.0) -> Float[Array, " window"]:
    r"""Savitzky–Golay weights for the centre of a window, in *correlation* order.

    `y[i] = sum_j c[j] * x[i - window//2 + j]` is the `deriv`-th derivative at sample `i` of
    the degree-`order` least-squares polynomial through the `window` samples around it, for
    samples spaced `dt` apart. Equal to `scipy.signal.savgol_coeffs(window, order, deriv,
    delta=dt, use="dot")`. `window` (odd), `order < window` and `deriv <= order` are Python
    ints; `dt` may be traced (the weights are differentiable in it).
    """
    _check_sg(window, order, deriv, "savgol_coefficients")
    _check_dt(dt, "savgol_coefficients")
    dt = as_float(dt)
    return _sg_centre(window, order, deriv, dt)


@partial(jax.jit, static_argnums=(0, 1, 2))
def _sg_centre(window: int, order: int, deriv: int, dt: Array) -> Array:
    return _sg_matrix(window, order, deriv, dt, dt.dtype)[window // 2]


@partial(jax.jit, static_argnums=(2, 3, 4))
def _savgol(x: Array, dt: Array, window: int, order: int, derivs: tuple[int, ...]) -> tuple[Array, ...]:
    """The filter for each derivative order in `derivs`, in one compiled function."""
    n = x.shape[0]
    half = window // 2
    flat = x.reshape(n, -1)  # (n, C)
    out = []
    for deriv in derivs:
        W = _sg_matrix(window, order, deriv, dt, x.dtype)
        # Interior: a valid cross-correlation with the centre row (lax.conv does not flip).
        mid = lax.conv_general_dilated(
            flat.T[:, None, :], W[half][None, None, :], window_strides=(1,), padding="VALID", precision=_HIGHEST
        )[:, 0, :].T  # (n - 2 half, C)
        left = jnp.matmul(W[:half], flat[:window], precision=_HIGHEST)
        right = jnp.matmul(W[half + 1 :], flat[n - window :], precision=_HIGHEST)
        out.append(jnp.concatenate([left, mid, right], axis=0).reshape(x.shape))
    return tuple(out)


def savgol_filter(
    x: Float[ArrayLike, " n *rest"], window: int, order: int, *, deriv: int = 0, dt: ArrayLike = 1.0
) -> Float[Array, " n *rest"]:
    r"""Savitzky–Golay smoothing (`deriv=0`) or differentiation along axis 0.

    **Arguments:**
    - `x`: samples, shape `(n, ...)` with `n >= window`, uniformly spaced `dt` apart.
    - `window`: odd number of samples in each fit; `order`: polynomial degree (`< window`);
      `deriv`: derivative order (`<= order`); all Python ints.
    - `dt`: sample spacing (s), may be traced.

    **Returns:** the filtered array, same shape. Interior samples use the centred weights of
    [`savgol_coefficients`][]; the first and last `window//2` samples evaluate the polynomial
    fitted to the first / last `window` samples (SciPy's `mode="interp"`; matches
    `scipy.signal.savgol_filter(x, window, order, deriv, delta=dt, axis=0, mode="interp")` to
    rounding). Zero phase, linear in `x`, `jit`-able and differentiable in `x` and `dt`.
    """
    _check_sg(window, order, deriv, "savgol_filter")
    _check_dt(dt, "savgol_filter")
    x = as_float(x)
    if x.ndim == 0:
        raise ValueError("savgol_filter: x must have at least one axis (samples along axis 0); got a scalar")
    n = x.shape[0]
    if n < window:
        raise ValueError(f"savgol_filter: x has {n} samples along axis 0, fewer than window={window}")
    return _savgol(x, jnp.asarray(dt, x.dtype), window, order, (deriv,))[0]


# Default relative tolerance of `uniform_spacing` on each step: 1e-3 of the step (1 us at
# 1 kHz) passes real loggers' clock granularity and stamps stored with a few digits, and still
# refuses any real gap (a missing sample is an error of 100 %, a jittery clock some per cent).
UNIFORM_RTOL = 1e-3
# Rounding allowance, in units in the last place of max|t|: a stored stamp is within half an
# ulp of its true time when rounded once, within an ulp when computed as t0 + k h in the
# stored precision (two roundings); a step, the difference of two stamps, then errs by up to
# 2 ulps. Four leave a margin without hiding a gap.
_UNIFORM_ULPS = 4


def uniform_spacing(
    t: Float[ArrayLike, " n"], *, rtol: float = UNIFORM_RTOL, func: str = "uniform_spacing"
) -> Float[Array, ""]:
    r"""The sample step of a uniformly sampled log: the mean spacing $(t_{n-1} - t_0)/(n-1)$,
    checked to be uniform. This is the package's one rule for "is this log uniform, and what
    is its step".

    **Arguments:** sample times `t (n,)`, `n >= 2` (s); `rtol`, the allowed deviation of
    each step relative to the step (default `UNIFORM_RTOL = 1e-3`); `func`, the name that
    error messages start with.

    With concrete `t`, the check runs in NumPy in the precision the times are stored in (so
    float64 Unix-epoch stamps are checked exactly even when JAX runs in float32) and raises
    `ValueError`, naming the first bad row, unless every value is finite and every step obeys

    $$|t_{i+1} - t_i - \Delta t| \le \mathrm{rtol}\,\Delta t + 4\,\mathrm{ulp}(\max_i |t_i|),$$

    the second term allowing for the rounding of the stored times (float32 stamps of a 10 s
    log at 1 kHz, float64 epoch stamps near 1.7e9 s). Under `jit` nothing is checked.

    **Returns:** $\Delta t$, a scalar in JAX's float dtype for `t`.
    """
    tc = concrete_or_none(t)  # the stored values, before any conversion to JAX's precision
    t = as_float(t)
    if t.ndim != 1 or t.shape[0] < 2:
        raise ValueError(f"{func}: t must have shape (n,) with n >= 2; got shape {t.shape}")
    if tc is None:
        return (t[-1] - t[0]) / (t.shape[0] - 1)
    if not (np.ndim(rtol) == 0 and np.isfinite(rtol) and 0 <= rtol < 1):
        raise ValueError(f"{func}: rtol must be a number in [0, 1); got rtol={rtol!r}")
    if not np.issubdtype(tc.dtype, np.floating):
        tc = tc.astype(np.float64)
    bad = ~np.isfinite(tc)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(f"{func}: t has a non-finite value {float(tc[i])!r} at row {i}")
    hc = (tc[-1] - tc[0]) / tc.dtype.type(tc.shape[0] - 1)
    if not hc > 0:
        raise ValueError(f"{func}: t must increase; got t[0]={float(tc[0])!r}, t[-1]={float(tc[-1])!r}")
    steps = np.diff(tc)
    tol = rtol * hc + _UNIFORM_ULPS * np.spacing(np.max(np.abs(tc)))
    bad = ~(np.abs(steps - hc) <= tol)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(
            f"{func}: t is not uniformly sampled: t[{i + 1}] - t[{i}] = {float(steps[i])!r} at row {i} "
            f"differs from the mean spacing {float(hc)!r} by more than {float(tol):.3g} (resample first)"
        )
    return jnp.asarray(hc, t.dtype)


def differentiate(
    t: Float[ArrayLike, " n"],
    q: Float[ArrayLike, " n *rest"],
    *,
    window: int,
    order: int = 3,
    uniform_rtol: float = 1e-6,
) -> tuple[Float[Array, " n *rest"], Float[Array, " n *rest"], Float[Array, " n *rest"]]:
    r"""Smoothed signal and its first two time derivatives by Savitzky–Golay filtering.

    **Arguments:** sample times `t (n,)` (uniform: checked when concrete, see
    [`uniform_spacing`][]; `uniform_rtol` is its `rtol`), samples `q (n, ...)`, odd `window`
    and polynomial `order >= 2`.

    **Returns:** `(q_smooth, qd, qdd)`, each shaped like `q`, from the same local polynomial
    fits with spacing $\Delta t = (t_{n-1} - t_0)/(n-1)$.

    Choosing the window: the bias grows like $(\text{window}\cdot\Delta t)^{\text{order}+1-d}$
    times the signal's higher derivatives, the noise (e.g. encoder quantization of step
    $\delta$, std $\delta/\sqrt{12}$) is amplified like
    $\sigma / (\text{window}^{d+1/2}\Delta t^d)$ for the $d$-th derivative; accelerations need
    much wider windows than velocities.
    """
    if not (_is_int(order) and order >= 2):
        raise ValueError(f"differentiate: order must be an int >= 2 (qdd needs a quadratic fit); got order={order!r}")
    q = as_float(q)
    t = as_float(t)
    if q.ndim == 0 or t.ndim != 1 or q.shape[0] != t.shape[0]:
        raise ValueError(f"differentiate: t must have shape (n,) and q shape (n, ...); got {t.shape} and {q.shape}")
    h = uniform_spacing(t, rtol=uniform_rtol, func="differentiate").astype(q.dtype)
    _check_sg(window, order, 2, "differentiate")
    if q.shape[0] < window:
        raise ValueError(f"differentiate: q has {q.shape[0]} samples, fewer than window={window}")
    return _savgol(q, h, window, order, (0, 1, 2))


# --------------------------------------------------------------------------------------------
# Butterworth low-pass, forwards and backwards.


def _poly(roots: Array) -> Array:
    """Monic polynomial coefficients (highest power first) from its roots."""
    c = jnp.ones((1,), roots.dtype)
    for i in range(roots.shape[0]):
        c = jnp.concatenate([c, jnp.zeros((1,), c.dtype)]) - roots[i] * jnp.concatenate([jnp.zeros((1,), c.dtype), c])
    return c


def butter_coefficients(
    cutoff_hz: ArrayLike, fs: ArrayLike, order: int = 2
) -> tuple[Float[Array, " m"], Float[Array, " m"]]:  # m = order + 1
    r"""Digital Butterworth low-pass `(b, a)` (`a[0] = 1`), as `scipy.signal.butter(order,
    cutoff_hz, fs=fs)`.

    Analog prototype poles $p_k = -\exp(i\pi m_k / 2N)$, $m = -N+1, -N+3, \dots, N-1$, scaled
    to the pre-warped cutoff $\omega_a = 4\tan(\pi f_c / f_s)$ (SciPy's normalization to a
    sample rate of 2), then the bilinear transform $z = (4 + s)/(4 - s)$; the $N$ zeros go to
    $z = -1$. Differentiable in `cutoff_hz` and `fs`.
    """
    if not (_is_int(order) and order >= 1):
        raise ValueError(f"butter_coefficients: order must be a positive int; got order={order!r}")
    fc, f = concrete_or_none(cutoff_hz), concrete_or_none(fs)
    if f is not None and not (np.ndim(f) == 0 and np.isfinite(f) and f > 0):
        raise ValueError(f"butter_coefficients: fs must be a positive scalar (Hz); got fs={np.asarray(f).tolist()!r}")
    if fc is not None and not (np.ndim(fc) == 0 and fc > 0 and (f is None or fc < f / 2)):
        raise ValueError(
            f"butter_coefficients: cutoff_hz must be a scalar in (0, fs/2); got cutoff_hz="
            f"{np.asarray(fc).tolist()!r}, fs={None if f is None else np.asarray(f).tolist()!r}"
        )
    dtype = jnp.result_type(as_float(cutoff_hz), as_float(fs))
    return _butter_ba(jnp.asarray(cutoff_hz, dtype), jnp.asarray(fs, dtype), order)


@partial(jax.jit, static_argnums=2)
def _butter_ba(cutoff_hz: Array, fs: Array, order: int) -> tuple[Array, Array]:
    dtype = cutoff_hz.dtype
    warped = 4.0 * jnp.tan(jnp.pi * jnp.asarray(cutoff_hz, dtype) / jnp.asarray(fs, dtype))
    cdtype = jnp.result_type(dtype, jnp.complex64)
    m = np.arange(-order + 1, order, 2)
    p = -jnp.exp(1j * jnp.pi * jnp.asarray(m, dtype) / (2 * order)).astype(cdtype) * warped
    pz = (4.0 + p) / (4.0 - p)
    k = warped**order * jnp.real(1.0 / jnp.prod(4.0 - p))
    b = k * jnp.asarray([math.comb(order, i) for i in range(order + 1)], dtype)
    a = jnp.real(_poly(pz)).astype(dtype)
    return b, a


def _lfilter(b: Array, a: Array, x: Array, zi: Array) -> Array:
    """Direct form II transposed along axis 0 of `x (n, C)`, state `zi (N, C)`, `a[0] = 1`."""

    def step(z, xn):
        yn = b[0] * xn + z[0]
        z_next = b[1:, None] * xn + jnp.concatenate([z[1:], jnp.zeros_like(z[:1])]) - a[1:, None] * yn
        return z_next, yn

    _, y = lax.scan(step, zi, x)
    return y


def _lfilter_zi(b: Array, a: Array) -> Array:
    """Steady-state initial state for a unit step input (SciPy's `lfilter_zi`)."""
    N = a.shape[0] - 1
    companion = jnp.zeros((N, N), a.dtype).at[0].set(-a[1:] / a[0])
    if N > 1:
        companion = companion.at[jnp.arange(1, N), jnp.arange(N - 1)].set(1.0)
    return jnp.linalg.solve(jnp.eye(N, dtype=a.dtype) - companion.T, b[1:] - a[1:] * b[0])


@partial(jax.jit, static_argnums=3)
def _filtfilt(b: Array, a: Array, x: Array, padlen: int) -> Array:
    n = x.shape[0]
    flat = x.reshape(n, -1)
    left = 2 * flat[0] - flat[padlen:0:-1]
    right = 2 * flat[-1] - flat[-2 : -(padlen + 2) : -1]
    ext = jnp.concatenate([left, flat, right], axis=0)
    zi = _lfilter_zi(b, a)
    y = _lfilter(b, a, ext, zi[:, None] * ext[0])
    y = _lfilter(b, a, y[::-1], zi[:, None] * y[-1])[::-1]
    return y[padlen:-padlen].reshape(x.shape)


def butter_filtfilt(
    x: Float[ArrayLike, " n *rest"], cutoff_hz: ArrayLike, fs: ArrayLike, order: int = 2
) -> Float[Array, " n *rest"]:
    r"""Zero-phase Butterworth low-pass along axis 0, as
    `scipy.signal.filtfilt(*scipy.signal.butter(order, cutoff_hz, fs=fs), x, axis=0)`.

    The filter ([`butter_coefficients`][], transfer-function form, a biquad for `order=2`) runs
    by `lax.scan` over a direct form II transposed state: forwards from the steady state of the
    first sample, then backwards from the steady state of the last output. Like SciPy's
    default, the signal is first extended at both ends by `padlen = 3 * (order + 1)` samples
    by odd reflection ($2x_0 - x_{k}$), and needs `n > padlen`. The magnitude response is the
    square of the Butterworth one (-6 dB at `cutoff_hz`). `jit`-able and differentiable in
    `x`, `cutoff_hz` and `fs`. For high orders at low cutoffs the transfer-function form loses
    accuracy (as in SciPy): prefer `order <= 4`.
    """
    b, a = butter_coefficients(cutoff_hz, fs, order)
    x = as_float(x)
    if x.ndim == 0:
        raise ValueError("butter_filtfilt: x must have at least one axis (samples along axis 0); got a scalar")
    n = x.shape[0]
    padlen = 3 * (order + 1)
    if n <= padlen:
        raise ValueError(f"butter_filtfilt: x needs more than padlen={padlen} samples along axis 0; got {n}")
    return _filtfilt(b.astype(x.dtype), a.astype(x.dtype), x, padlen)


__all__ = [
    "butter_coefficients",
    "butter_filtfilt",
    "differentiate",
    "savgol_coefficients",
    "savgol_filter",
    "uniform_spacing",
]
