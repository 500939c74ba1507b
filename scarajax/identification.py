r"""Identification of the base parameters $a = [M_{12}, m_{11}, m_{22}, D_1, D_2, g_1, g_2]$.

The dynamics are linear in $a$: $\tau = \zeta(q, \dot q, \dot q, \ddot q)\,a$. Stacking the
regressor over the samples of a log gives $A a = y$ with $A = [\zeta(t_1); \dots; \zeta(t_n)]$,
$y = [\tau(t_1); \dots; \tau(t_n)]$ (the notes' $\hat a = (A^TA)^{-1}A^Ty$, solved here by an
SVD-based least-squares solver, never by the normal equations).

Methods of [`identify`][]:

- `"least_squares"`: batch least squares on the stacked regressor, with residuals, the
  condition number of $A$, parameter covariance and standard errors, and an explicit check of
  which combinations of $a$ the data do not excite. `weights="per_joint"` makes it a two-step
  feasible weighted least squares (rows weighted by the inverse residual variance of their joint).
- `"gradient"`: equation-error fitting of the same torque residual with an optax optimizer
  (L-BFGS by default); it reaches the least-squares answer.
- `"output_error"`: simulate the arm from the measured torques (RK4, one step per sample
  interval) and fit $a$ to the measured angles, split into segments with free initial states
  (multiple shooting) so long logs stay well conditioned. Needs no measured velocities or
  accelerations. Solved by Levenberg-Marquardt on the residual vector with the segments'
  initial states eliminated (Schur complement): an iteration costs one forward-mode pass
  through the segment rollouts with 11 tangents (7 parameters, 4 initial-state components)
  and a 7x7 solve, whatever the number of segments, so it vectorizes under `jax.vmap`.

**Output error and torque noise.** Noise in the logged torque is not measurement noise for
output error: it drives the simulation (an input disturbance), so the angle residual is the
noise integrated along the segment, strongly correlated in time, plus the angle noise. Two
residual models (`residual_model`):

- `"white"`: the classical output error, per-joint weights, the residual treated as white.
  Unbiased only when the torque is (nearly) noise free; with noisy torque its estimates
  scatter several times more than least squares.
- `"input_noise"` (default): generalized least squares with the residual covariance of the
  linearized error system, $\delta x_{l+1} = F_l\,\delta x_l + B_l e_l$, $r_l = \delta q_l + n_l$
  (torque noise $e$ white per joint, estimated from the second differences of the logged
  torque; angle noise $n$ white, estimated from what the Savitzky-Golay smoother removes):
  a Kalman filter along each segment whitens the residual and the Jacobian columns. Because
  the noise sits in the input, the Jacobian of the simulated angles carries it too, and the
  fit is biased towards larger inertia (errors in variables: about the torque noise power
  over the inertial torque power in the band that the weighting keeps, some tenths of a per
  cent at 1 % noise). The expected score that the noise alone produces is computed by forward-mode
  differentiation for a few fixed noise draws and the estimate solves the score equation with
  that offset subtracted. It runs in two phases: the white model from the start (robust far
  from the answer), then the whitened, bias-corrected fit from its estimate.

**The held torque.** A digital controller holds $\tau_k$ over $[t_k, t_{k+1})$ and logs it.
The derivatives that a zero-phase filter estimates from the angle samples at $t_k$ are smooth
across $t_k$: they answer to the mean of the torques held on either side, so the logged
$\tau_k$ leads the filtered motion by half a sample. Paired as they are, this biases the
friction by about $-m\,\omega^2\,\Delta t/2$ for a harmonic at $\omega$ on an inertia $m$
(several per cent of $D$ on a heavy arm at 1 kHz). With `torque_hold="zoh"` (the default) the
equation-error methods pair the filtered derivatives at $t_k$ with
$(\tau_{k-1} + \tau_k)/2$ (the first sample keeps $\tau_0$); for a double integrator this is
exact, since the central second difference of the samples is $\Delta t^2$ times the mean of the
two held accelerations. `torque_hold="sample"` is for logs whose $\tau_k$ is the instantaneous
torque at $t_k$ of a continuously varying torque: it is used as it is, and output error
interpolates it linearly (with `"zoh"` output error holds it, as the controller did).
Velocities and accelerations that the log itself carries are taken as instantaneous values at
$t_k$ (under a hold: the right limit, which $\tau_k$ produces), so they are paired with
$\tau_k$ whatever `torque_hold`.

**Uncertainty.** The equation-error standard errors of [`identify`][] come from the log's own
noise model ([`scarajax.diagnostics`][]): white torque noise (std from the torque's second
differences) and white angle noise (the encoder step found in the angles), propagated
*exactly* through the linear pipeline (differentiation, regressor, centring, parallel filter)
by reverse-mode differentiation: the score's covariance is
$\sum_j \sigma_{e,j}^2 (J_{\tau}^T W A)_j (J_{\tau}^T W A)_j^T + \sigma_{q,j}^2 (J_q^T W A)_j (\dots)^T$
and the estimate's $P\,(\cdot)\,P$ with $P = (A^TWA)^{-1}$. Each joint's noise is then scaled
so that the two joints' noises together leave the fitted residuals of both joints (the fit
absorbs part of any noise, more so when the filtered band holds few independent samples, and
spreads each joint's noise over both joints' residuals through the coupled inertia terms; the
second-difference estimate of the torque noise also counts a controller's high-frequency
torque, which moves the arm and leaves no residual, so it is only the shape of the model);
with fewer than 30 such samples ($2 f_p T$ per joint) the residual may only raise the noise
model, never lower it. The filtered residual is correlated in time, which is why the textbook
$s^2 (A^TWA)^{-1}$ (`variance="pooled"` of [`least_squares`][]) misstates the errors;
`info["std_hac"]` keeps the Newey-West value over `hac_lag` samples for comparison.
For output error the standard errors are the sandwich with the segments as independent
clusters (each segment has its own initial state, so its residual depends only on the noise
inside it); `info["std_gauss_newton"]` keeps the Gauss-Newton value $(J^TW^TWJ)^{-1}$ (which
is right for the whitened residual and far too small for the white model's).

**The verdict.** Every result carries `warnings` (also issued as `IdentificationWarning`)
and `trusted`; see [`identify`][] and [`scarajax.diagnostics`][] for the checks.

With `physical=True` the gradient methods keep the estimate physically consistent through a
reparameterization: $m_{22} = \mathrm{softplus}(\theta_3)$,
$m_{11} = m_{22} + (M_{12}^2 + \mathrm{softplus}(\theta_2))/m_{22}$,
$D_i = \mathrm{softplus}(\cdot)$, so that $m_{22} > 0$, $m_{22}(m_{11} - m_{22}) > M_{12}^2$
and $D \ge 0$ hold for every value of the unconstrained $\theta$.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float

from ._checks import concrete_or_none, given_settings
from ._programs import compile_ahead, lower_and_compile
from .dataset import Dataset
from .diagnostics import (
    EXCITED_SNR,
    NOISE_DRAWS,
    NOISE_KEY_POOL,
    excitation,
    floor_variance,
    hac_covariance,
    noise_floor,
    noise_response,
    noise_response_ahead,
    residual_checks,
)
from .equation_error import Band, choose_band, regression_rows
from .filtering import uniform_spacing
from .output_error import (
    RESIDUAL_MODELS,
    TORQUE_HOLDS,
    OutputErrorOptions,
    current_progress,
    default_segment,
    minimize,
    output_error_fit,
    output_error_fit_jit,
)
from .params import BASE_PARAMETER_NAMES, consistent_from_theta, is_physically_consistent, theta_from_consistent
from .regressor import regressor

TorqueHold = Literal["zoh", "sample"]
_VARIANCES = ("hac", "per_joint", "pooled")
_MIN_SAMPLES = 4  # regression samples: 8 torque equations for the 7 base parameters, one to spare


def _check_dataset(dataset, func: str) -> None:
    """A `Dataset` with enough samples for the 7 base parameters, or a clear error."""
    if not isinstance(dataset, Dataset):
        raise TypeError(
            f"{func}: dataset must be a scarajax Dataset (t, q, tau, optionally qd, qdd; "
            f"Dataset.from_csv / Dataset.from_npz read a log); got {type(dataset).__name__}"
        )
    if dataset.n < _MIN_SAMPLES:
        raise ValueError(
            f"{func}: the log has {dataset.n} samples; identifying the 7 base parameters needs at least "
            f"{_MIN_SAMPLES} regression samples (8 torque equations), and differentiation and filtering need more"
        )


def _check_steps(steps, func: str) -> None:
    """`steps` is `None` (the default) or a positive integer: 0 iterations would return the
    initial guess as if it were an estimate."""
    if steps is None:
        return
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(
            f"{func}: steps must be a positive integer (optimizer iterations) or None; got steps={steps!r}"
        )


def _check_start(a0, name: str, func: str) -> Array:
    """An initial estimate: a finite real vector of shape (7,), as a float array."""
    a = jnp.asarray(a0)
    if a.shape != (7,) or not (jnp.issubdtype(a.dtype, jnp.floating) or jnp.issubdtype(a.dtype, jnp.integer)):
        raise ValueError(
            f"{func}: {name} must be a real vector of the 7 base parameters {BASE_PARAMETER_NAMES}; "
            f"got {a.dtype} array of shape {a.shape}"
        )
    v = concrete_or_none(a)
    if v is not None and not np.all(np.isfinite(v)):
        raise ValueError(f"{func}: {name} must be finite; got {name}={v.tolist()}")
    return a if jnp.issubdtype(a.dtype, jnp.floating) else a.astype(jnp.result_type(float))


class IdentificationResult(eqx.Module):
    """An estimate of the base parameters with its uncertainty and its verdict.

    **Fields:** `a (7,)` the estimate; `std (7,)` standard errors (`inf` for a parameter the
    data do not determine); `cov (7, 7)` covariance (module docstring); `residual_rms (2,)`
    per joint (N m for equation error, rad for output error); `condition_number` of the
    column-scaled regressor; `singular_values`; `identifiable (7,)` whether each parameter is
    determined by the data, judged against the log's noise floor; `consistent` the
    physical-consistency check; `method`; `warnings` what the checks found wrong (empty when
    the estimate can be trusted: see `trusted`); `info` extra diagnostics (the band, noise
    floors, residual checks, loss history, iterations, ...).
    """

    a: Float[Array, "7"]
    std: Float[Array, "7"]
    cov: Float[Array, "7 7"]
    residual_rms: Float[Array, "2"]
    condition_number: Float[Array, ""]
    singular_values: Float[Array, "7"]
    identifiable: Array
    consistent: Array
    method: str = eqx.field(static=True)
    info: dict = eqx.field(default_factory=dict)
    warnings: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def trusted(self) -> bool:
        """No check raised a warning and every parameter is identified."""
        return not self.warnings and bool(np.all(np.asarray(self.identifiable)))

    def as_dict(self) -> dict:
        """Plain-Python summary (for JSON and printing)."""
        out = dict(
            method=self.method,
            a={k: float(v) for k, v in zip(BASE_PARAMETER_NAMES, np.asarray(self.a), strict=True)},
            std={k: float(v) for k, v in zip(BASE_PARAMETER_NAMES, np.asarray(self.std), strict=True)},
            residual_rms=[float(x) for x in np.asarray(self.residual_rms)],
            condition_number=float(self.condition_number),
            identifiable={k: bool(v) for k, v in zip(BASE_PARAMETER_NAMES, np.asarray(self.identifiable), strict=True)},
            consistent=bool(self.consistent),
            trusted=self.trusted,
            warnings=list(self.warnings),
        )
        for key in ("band", "torque_hold", "noise_floor_rms", "residual_ratio", "whiteness_p"):
            if key in self.info:
                v = self.info[key]
                out[key] = v if isinstance(v, (dict, str)) else np.asarray(v).tolist()
        return out


def stack_regressor(
    q: Float[ArrayLike, "n 2"], qd: Float[ArrayLike, "n 2"], qdd: Float[ArrayLike, "n 2"]
) -> Float[Array, "2n 7"]:
    r"""$A = [\zeta(q_1, \dot q_1, \dot q_1, \ddot q_1); \dots]$, rows ordered sample by sample
    (joint 1 then joint 2), matching `tau.reshape(-1)`."""
    q, qd, qdd = (jnp.asarray(x) for x in (q, qd, qdd))
    Y = jax.vmap(regressor)(q, qd, qd, qdd)
    return Y.reshape(-1, 7)


def _row_weights(weights, n: int, dtype) -> Array:
    if weights is None:
        return jnp.ones(2 * n, dtype)
    w = jnp.asarray(weights, dtype)
    if w.shape == (2,):
        w = jnp.tile(w, n)
    elif w.shape == (n, 2):
        w = w.reshape(-1)
    else:
        raise ValueError(
            f"weights must be 'per_joint', or have shape (2,) (per joint) or ({n}, 2) (per sample); got {w.shape}"
        )
    c = concrete_or_none(w)
    if c is not None and not bool(np.all(c > 0)):
        raise ValueError("weights must be positive")
    return w


def _check_option(value, allowed, name: str, func: str) -> None:
    if value not in allowed:
        raise ValueError(f"{func}: {name} must be one of {allowed}; got {value!r}")


def _describe(v: np.ndarray) -> str:
    v = v / np.max(np.abs(v))
    return " ".join(f"{c:+.3g}*{n}" for c, n in zip(v, BASE_PARAMETER_NAMES, strict=True) if abs(c) > 1e-3)


def unidentifiable_combinations(vt: np.ndarray, s: np.ndarray, scale: np.ndarray, tol: float) -> list[str]:
    """Human-readable parameter combinations along the right singular vectors whose singular
    values fall below `tol * s_max` (in the original, unscaled parameters)."""
    return [_describe(vt[k] / scale) for k in np.nonzero(s < tol * s[0])[0]]


class _Solve(NamedTuple):
    """Column-scaled SVD solution of a weighted least-squares problem."""

    a: Array  # (7,)
    s: Array  # (7,) singular values of W^1/2 A / scale
    U: Array  # (m, 7)
    Vt: Array  # (7, 7)
    scale: Array  # (7,) column norms of W^1/2 A
    keep: Array  # (7,) singular values above the rank tolerance
    s_inv: Array  # (7,) 1/s on the kept ones, 0 elsewhere


def _svd_solve(A, y, w, tol) -> _Solve:
    """Column-scaled SVD least squares (`tol` a concrete number)."""
    return _svd_solve_jit(A, y, w, float(tol))


# the helpers below are jitted whole (each op of them run on its own compiled once per log length)
@functools.partial(jax.jit, static_argnums=3)
def _svd_solve_jit(A, y, w, tol) -> _Solve:
    sw = jnp.sqrt(w)
    Aw, yw = A * sw[:, None], y * sw
    scale = jnp.linalg.norm(Aw, axis=0)
    scale = jnp.where(scale > 0, scale, 1.0)
    U, s, Vt = jnp.linalg.svd(Aw / scale, full_matrices=False)
    keep = s > tol * s[0]
    s_inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
    a = (Vt.T @ (s_inv * (U.T @ yw))) / scale
    return _Solve(a, s, U, Vt, scale, keep, s_inv)


def _per_joint_variance(sol: _Solve, r: Array) -> Array:
    r"""$s_j^2 = \sum_{i \in j} r_i^2 / (n - p_j)$ for rows alternating joint 1, joint 2, with
    $p_j$ the summed leverages of joint $j$'s rows (they add up to the rank)."""
    leverage = jnp.sum(jnp.where(sol.keep, sol.U**2, 0.0), axis=1).reshape(-1, 2)
    r2 = (r**2).reshape(-1, 2)
    return jnp.sum(r2, axis=0) / jnp.maximum(r2.shape[0] - jnp.sum(leverage, axis=0), 1.0)


def _pinv_information(sol: _Solve) -> Array:
    """$(A^TWA)^{+}$ in the original parameters, from the column-scaled SVD."""
    B = sol.Vt.T * sol.s_inv
    return (B @ B.T) / jnp.outer(sol.scale, sol.scale)


@functools.partial(jax.jit, static_argnums=(4, 5))
def _covariance(sol: _Solve, A, r_w: Array, w, variance: str, hac_lag: int) -> Array:
    """Covariance of the estimate from the weighted residual `r_w` (module docstring)."""
    m = r_w.shape[0]
    P = _pinv_information(sol)
    rank = jnp.sum(sol.keep)
    if variance == "pooled":
        return P * (r_w @ r_w) / jnp.maximum(m - rank, 1)
    X = (A * jnp.sqrt(w)[:, None]).reshape(-1, 2, 7)
    R = r_w.reshape(-1, 2)
    cov = hac_covariance(X, R, P, hac_lag if variance == "hac" else 0)
    n = R.shape[0]
    return cov * n / jnp.maximum(n - rank, 1)  # small-sample correction


class _Excitation(NamedTuple):
    excited: np.ndarray  # (7,) bool, per generalized eigen-direction
    snr: np.ndarray  # (7,) signal / noise energy per direction, ascending
    V: np.ndarray  # (7, 7) directions (columns)
    identifiable: np.ndarray  # (7,) bool, per parameter
    combos: list  # descriptions of the unexcited directions


def _judge_excitation(S: np.ndarray, N: np.ndarray) -> _Excitation:
    lam, V = excitation(S, N)
    excited = lam >= EXCITED_SNR
    scale = np.sqrt(np.maximum(np.diag(S) + np.diag(N), 1e-300))
    identifiable = np.ones(7, bool)
    combos = []
    for k in np.nonzero(~excited)[0]:
        u = V[:, k] * scale
        u = u / np.max(np.abs(u))
        identifiable &= np.abs(u) < 1e-4
        combos.append(f"{_describe(V[:, k])} (signal/noise {lam[k]:.2g})")
    return _Excitation(excited, lam, V, identifiable, combos)


def least_squares(
    A: Float[ArrayLike, "m 7"],
    y: Float[ArrayLike, " m"],
    *,
    weights: Float[ArrayLike, " m"] | None = None,
    variance: Literal["hac", "per_joint", "pooled"] = "hac",
    hac_lag: int = 1,
    noise_gram: Float[ArrayLike, "7 7"] | None = None,
    tol: float = 1e-7,
    on_unidentifiable: Literal["raise", "warn"] = "raise",
) -> IdentificationResult:
    r"""Weighted least squares $\min_a \|W^{1/2}(A a - y)\|^2$ by an SVD of the column-scaled $A$.

    Rows alternate joint 1, joint 2 (as [`stack_regressor`][] orders them).

    **Identifiability.** With `noise_gram` $N$ (the Gram matrix of the noise the weighted
    regressor picks up, [`scarajax.diagnostics.noise_response`][]) a direction $v$ is excited
    when $v^TA^TWAv \ge 10\,v^TNv$ (module docstring of [`scarajax.diagnostics`][]). Without
    it, singular values of the column-scaled $A$ below `tol` times the largest mark the
    unexcited directions. `on_unidentifiable="raise"` (default) raises a `ValueError` naming
    them; `"warn"` warns and returns the estimate on the excited directions only (the
    minimum-norm one in the metric of $N$), those parameters flagged in `identifiable` with
    infinite standard errors.

    **Covariance.** `variance="hac"` (default): the sandwich $P\,\big(\sum_{|l| \le L} (1 -
    \tfrac{|l|}{L+1})\Gamma_l\big)\,P$, $P = (A^TWA)^{-1}$, over the per-sample scores, with
    $L$ = `hac_lag` samples (Newey-West; it holds when the residual is correlated in time and
    between the joints); `"per_joint"`: the same without lags (white residuals, each joint
    its own variance); `"pooled"`: the textbook $s^2 (A^TWA)^{-1}$.
    """
    A = jnp.asarray(A)
    y = jnp.asarray(y, A.dtype)
    if A.ndim != 2 or A.shape[1] != 7 or y.shape != (A.shape[0],):
        raise ValueError(f"least_squares: A must be (m, 7) and y (m,); got {A.shape}, {y.shape}")
    _check_option(variance, _VARIANCES, "variance", "least_squares")
    m = A.shape[0]
    if variance != "pooled" and m % 2:
        raise ValueError(f"least_squares: variance={variance!r} needs rows alternating the two joints; got {m} rows")
    if not (isinstance(hac_lag, (int, np.integer)) and hac_lag >= 0):
        raise ValueError(f"least_squares: hac_lag must be an int >= 0; got {hac_lag!r}")
    w = jnp.ones(m, A.dtype) if weights is None else jnp.asarray(weights, A.dtype)
    sol = _svd_solve(A, y, w, tol)
    if noise_gram is not None:
        Aw = np.asarray(A, np.float64) * np.sqrt(np.asarray(w, np.float64))[:, None]
        ex = _judge_excitation(Aw.T @ Aw, np.asarray(noise_gram, np.float64))
        combos = ex.combos
        identifiable = jnp.asarray(ex.identifiable)
    else:
        ex = None
        combos = unidentifiable_combinations(np.asarray(sol.Vt), np.asarray(sol.s), np.asarray(sol.scale), tol)
        weak = sol.Vt[~sol.keep] if combos else jnp.zeros((0, 7), A.dtype)
        identifiable = jnp.all(jnp.abs(weak) < 1e-6, axis=0) if combos else jnp.ones(7, bool)
    warns = ()
    if combos:
        msg = "the data do not excite these combinations of the base parameters above the log's noise: " + "; ".join(
            combos
        )
        if on_unidentifiable == "raise":
            raise ValueError(msg + ". Use richer excitation, or on_unidentifiable='warn' for the estimate of the rest.")
        warnings.warn(msg, stacklevel=2)
        warns = (msg,)
    if ex is not None and combos:
        # the estimate on the excited directions: a = sum_k v_k v_k^T A^T W y / lambda_k
        Vx = ex.V[:, ex.excited]
        P = jnp.asarray((Vx / ex.snr[ex.excited]) @ Vx.T, A.dtype)
        a = P @ (A.T @ (w * y))
        sol = sol._replace(a=a)
        rank = int(np.sum(ex.excited))
    else:
        P = None
        rank = int(np.sum(np.asarray(sol.keep)))
    if P is None:
        P, r, cov = _fit_covariance(sol, A, y, w, variance, int(hac_lag))
    else:
        r = A @ sol.a - y
        X = (A * jnp.sqrt(w)[:, None]).reshape(-1, 2, 7)
        cov = hac_covariance(X, (jnp.sqrt(w) * r).reshape(-1, 2), P, hac_lag if variance == "hac" else 0)
    info = dict(rank=rank, unidentifiable=combos, pinv=P)
    if ex is not None:
        info["excitation_snr"] = ex.snr
    return _result(sol.a, cov, r, sol, identifiable, "least_squares", info, warns)


@functools.partial(jax.jit, static_argnums=(4, 5))
def _fit_covariance(sol: _Solve, A, y, w, variance: str, hac_lag: int):
    """`(A^T W A)^+`, the residual and the covariance of a solved fit, in one program."""
    r = A @ sol.a - y
    return _pinv_information(sol), r, _covariance(sol, A, jnp.sqrt(w) * r, w, variance, hac_lag)


def _result(a, cov, r, sol: _Solve, identifiable, method, info, warns=()) -> IdentificationResult:
    std, rms, cond, consistent = _summary(a, cov, r, sol.s, jnp.asarray(identifiable))
    return IdentificationResult(
        a=a,
        std=std,
        cov=cov,
        residual_rms=rms,
        condition_number=cond,
        singular_values=sol.s,
        identifiable=identifiable,
        consistent=consistent,
        method=method,
        info=info,
        warnings=tuple(warns),
    )


@jax.jit
def _summary(a, cov, r, s, identifiable):
    """The result's standard errors, residual RMS per joint, condition number and physical
    consistency, in one program (op by op they were eight, compiled once per log length)."""
    res = r.reshape(-1, 2) if r.shape[0] % 2 == 0 else r[:, None]
    std = jnp.where(identifiable, jnp.sqrt(jnp.maximum(jnp.diag(cov), 0.0)), jnp.inf)
    return std, jnp.sqrt(jnp.mean(res**2, axis=0)), s[0] / s[-1], is_physically_consistent(a)


# ----------------------------------------------------------------------------------------------
# Equation error (least squares, gradient)


def _weights_for(weights, A, y, n: int, tol: float) -> Array:
    """Row weights; `"per_joint"`: the inverse per-joint residual variance of an unweighted fit."""
    if isinstance(weights, str):
        if weights != "per_joint":
            raise ValueError(f"identify: weights must be 'per_joint', an array or None; got {weights!r}")
        ols = _svd_solve(A, y, jnp.ones_like(y), tol)
        var = floor_variance(_per_joint_variance(ols, A @ ols.a - y))
        return jnp.tile(1.0 / var, n)
    return _row_weights(weights, n, A.dtype)


def resolve_torque_hold(torque_hold, dataset, func: str = "identify") -> tuple[str, bool]:
    """The torque convention to use: the caller's, else the log's own, else `"zoh"`; and
    whether it was only assumed (the log does not say)."""
    if torque_hold is not None:
        _check_option(torque_hold, TORQUE_HOLDS, "torque_hold", func)
        return torque_hold, False
    own = getattr(dataset, "torque_hold", None)
    if own is not None:
        return own, False
    return "zoh", True


@eqx.filter_jit
def _rows(dataset, band: Band, hold: str):
    Y, yv = regression_rows(dataset, band, hold)
    return Y.reshape(-1, 7), yv.reshape(-1)


def _regression(dataset, band: Band, hold: str):
    A, y = _rows(dataset, band, hold)
    return A, y, A.shape[0] // 2


_WEAK_REL_STD = 0.02  # a parameter known to worse than 2 % ...
_WEAK_TORQUE_SHARE = 1e-3  # ... whose uncertainty also moves the torque by more than 0.1 % of its RMS
EXCITATION_HINT = "`scarajax simulate --excitation --log run.csv` logs an optimized excitation run"


def _weak_excitation(a, std, A, y, identifiable) -> list[str]:
    a, std, A, y = (np.asarray(x, np.float64) for x in (a, std, A, y))
    col = np.sqrt(np.mean(A**2, axis=0))
    ref = np.sqrt(np.mean(y**2))
    rel = std / np.maximum(np.abs(a), 1e-300)
    weak = [
        f"{n} {rel[i]:.1%}"
        for i, n in enumerate(BASE_PARAMETER_NAMES)
        if identifiable[i] and rel[i] > _WEAK_REL_STD and std[i] * col[i] > _WEAK_TORQUE_SHARE * ref
    ]
    if not weak:
        return []
    return [
        "weak excitation: the log determines " + ", ".join(weak) + " only to these relative standard errors; "
        "excite the arm more (longer, richer motion: " + EXCITATION_HINT + ")"
    ]


@jax.jit
def _checks_noise(parts, w):
    """The checks' noise responses (both joints' first `NOISE_DRAWS` draws summed) and the
    Gram matrix of the weighted regressor's noise, in one program."""
    dY, dy = (parts[0][i][:NOISE_DRAWS] + parts[1][i][:NOISE_DRAWS] for i in range(2))
    sw = jnp.sqrt(w).reshape(-1, 2)
    dA = (dY * sw[None, :, :, None]).reshape(dY.shape[0], -1, 7)
    return dY, dy, jnp.einsum("dki,dkj->ij", dA, dA) / dY.shape[0]


class _EquationError(NamedTuple):
    """Least squares with its verdict (`ls`), the weighted regression it solved (`A, y, w`,
    formed in `band`), its `info` and `warns`: what the gradient and output-error fits start from."""

    ls: IdentificationResult
    A: Array
    y: Array
    w: Array
    band: Band
    info: dict
    warns: list[str]


def _equation_error(dataset, hold, assumed, band, weights, variance, on_unidentifiable) -> _EquationError:
    """Least squares with the log's noise floor, residual checks and the verdict."""
    # the noise responses' program compiles in the background while the regression's does
    ahead = [noise_response_ahead(dataset, band, hold, draws=_SPLIT_DRAWS)]
    try:
        return _equation_error_fit(dataset, hold, assumed, band, weights, variance, on_unidentifiable, ahead)
    finally:
        for a in ahead:
            a.cancel()


def _equation_error_fit(dataset, hold, assumed, band, weights, variance, on_unidentifiable, ahead) -> _EquationError:
    A, y, m = _regression(dataset, band, hold)
    base = dataset.replace(qd=None, qdd=None) if dataset.qdd is None else dataset
    zeros = np.zeros(7, A.dtype), np.zeros((7, m, 2), A.dtype)  # the estimate and the cotangents (host arrays)
    ahead.append(compile_ahead(lambda: lower_and_compile(_score_adjoints, base, band, hold, *zeros)))
    split_ahead, adjoints_ahead = ahead  # the adjoints are needed after the fit and its checks
    if m < _MIN_SAMPLES:
        raise ValueError(
            f"identify: the regression keeps {m} of the log's {dataset.n} samples (differentiation and the "
            f"filter's start-up drop the others); the 7 base parameters need at least {_MIN_SAMPLES}: log more samples"
        )
    w = _weights_for(weights, A, y, m, 1e-7)
    floor = noise_floor(dataset)
    split_ahead.wait()
    # each joint's noise on its own, for the covariance's split of the residual between the
    # joints' noises (more draws than the checks need: the split's error is the draws' error)
    parts = [noise_response(dataset, band, hold, _joint_floor(floor, j), draws=_SPLIT_DRAWS) for j in range(2)]
    # both joints' noises together, for the checks: the response is linear in the noises and the
    # draws' keys are the same (the first NOISE_DRAWS of _SPLIT_DRAWS), so the sum of the joints'
    # first draws is `noise_response(dataset, band, hold, floor)` to rounding, without compiling
    # a second program for its other number of draws (2-4 s per log shape, measured)
    dY, dy, N = _checks_noise(parts, w)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        ls = least_squares(
            A, y, weights=w, variance=variance, hac_lag=band.hac_lag, noise_gram=N, on_unidentifiable=on_unidentifiable
        )
    warns = list(ls.warnings)
    ex_ok = np.asarray(ls.identifiable)
    r = (np.asarray(A) @ np.asarray(ls.a) - np.asarray(y)).reshape(-1, 2)
    # what noise alone leaves after the same fit (the fit spreads one joint's noise over both
    # joints' rows): the reference the residual is judged against
    a_excited = np.where(np.asarray(ls.identifiable), np.asarray(ls.a), 0.0)
    dr = _noise_after_fit(dY, dy, a_excited, A, ls.info["pinv"], w)
    first = band.first_row(dataset.qdd is not None)
    t_rows = np.asarray(dataset.t)[first : first + m]
    checks = residual_checks(r, dr, t_rows, band, np.asarray(dataset.tau), np.asarray(dataset.t))
    adjoints_ahead.wait()
    cov, scale = _noise_model_covariance(dataset, band, hold, ls, A, y, w, floor, parts)
    # differentiated: the pipeline's own resolution bounds what it can claim
    cov, std = _with_resolution(cov, ls.a, ls.identifiable, dataset.qdd is None)
    ls = eqx.tree_at(lambda x: (x.cov, x.std), ls, (cov, std))
    warns += checks.warnings
    warns += _weak_excitation(ls.a, ls.std, A, y, ex_ok)
    if assumed and dataset.qdd is None:  # logged derivatives are paired with tau_k whatever the convention
        other = "sample" if hold == "zoh" else "zoh"
        A2, y2, _ = _regression(dataset, band, other)
        r2 = A2 @ _svd_solve(A2, y2, w, 1e-7).a - y2
        rms1, rms2 = float(jnp.sqrt(jnp.mean(r**2))), float(jnp.sqrt(jnp.mean(r2**2)))
        note = (
            f"the log does not say whether its torque is held over each sample or sampled; assumed {hold!r}"
            f" (residual RMS {rms1:.3g} N m, {rms2:.3g} as {other!r})"
        )
        if rms2 < 0.8 * rms1:
            warns.append(
                note + f": the log fits {other!r} better; pass torque_hold={other!r} if that is how it was made"
            )
        else:
            warns.append(note + "; pass torque_hold= to say which")
    info = dict(ls.info)
    info.update(
        band=band.as_dict(),
        torque_hold=hold,
        torque_hold_assumed=assumed,
        noise=dict(delta=floor.delta.tolist(), sigma_q=floor.sigma_q.tolist(), sigma_e=floor.sigma_e.tolist()),
        noise_floor_rms=checks.floor_rms,
        residual_ratio=checks.ratio,
        whiteness_p=checks.whiteness_p,
        over_floor=checks.over_floor,
        saturation=checks.saturation,
        noise_std=jnp.asarray(floor.sigma_e),
        noise_scale=scale,
        std_hac=_hac_std(A, y, w, ls.a, int(band.hac_lag)),
    )
    return _EquationError(ls, A, y, w, band, info, warns)


@eqx.filter_jit
def _score_adjoints(base, band, hold, a, ct):
    """`J^T ct` for each of the 7 cotangents `ct (7, m, 2)`: the sensitivity of the weighted
    score to the raw angles and torques, `(7, n, 2)` each."""

    def resid(q, tau):
        Y, y = regression_rows(base.replace(q=q, tau=tau), band, hold)
        return jnp.einsum("kji,i->kj", Y, a) - y

    _, vjp = jax.vjp(resid, base.q, base.tau)
    return jax.vmap(vjp)(ct)


def _joint_floor(floor, j: int):
    """The noise floor of joint `j` alone (the other joint's noise set to zero)."""
    keep = np.arange(2) == j
    return floor._replace(sigma_q=np.where(keep, floor.sigma_q, 0.0), sigma_e=np.where(keep, floor.sigma_e, 0.0))


def _noise_model_covariance(dataset, band, hold, ls, A, y, w, floor, parts):
    r"""The covariance of the least-squares estimate under the log's noise model, exactly
    through the linear pipeline: white torque noise (std `sigma_e` per joint) and white angle
    noise (`sigma_q`) enter the residual as $J_\tau e + J_q \eta$, so the score's covariance
    is $\sum_j c_j \big(\sigma_{e,j}^2 (J_\tau^T X)_j (J_\tau^T X)_j^T + \sigma_{q,j}^2 (\dots)\big)$.

    The factors $c_j$ correct the noise levels by the fitted residual itself: with $G_{ij}$
    the mean square that joint $i$'s modelled noise (`parts[i]`, the noise responses of
    [`scarajax.diagnostics.noise_response`][] for that joint alone) leaves in joint $j$'s
    residual after the same fit, they solve $\overline{r_j^2} = \sum_i c_i G_{ij}$. The fit
    spreads each joint's noise over both joints' residuals (the coupled inertia terms project
    joint 1's torque noise onto joint 2's rows), so a joint's residual is not a measure of its
    own noise alone. The log's torque-noise estimate
    ([`torque_noise_std`][scarajax.diagnostics.torque_noise_std]) can only be an upper bound
    where the log's angles are not the ones a controller read (its rough torque is real torque
    and leaves no residual): on the coverage experiment's MuJoCo logs the plain second
    differences gave 11 times the true noise on joint 1 and 4.7 times on joint 2, and scaling
    each joint by its own residual ratio (what this did before) attributed joint 1's overstated
    leakage to joint 2: its noise was taken too low and the standard error of $D_2$ 15 % low
    (README, identification coverage). Where the split has no
    positive solution (a joint's residual below what the other's noise alone leaves), both take
    the common ratio
    $\overline{r_j^2} / \sum_i G_{ij}$ of their own residual."""
    base = dataset.replace(qd=None, qdd=None) if dataset.qdd is None else dataset
    a, ct = _score_cotangents(ls.a, ls.identifiable, A, w)
    m = A.shape[0] // 2
    Gq, Ge = _score_adjoints(base, band, hold, a, ct)
    # the residual of the same fit on each joint's noise alone: minus its projection on the regressor
    P = ls.info["pinv"]  # restricted to the excited directions when some are not
    G = np.zeros((2, 2))  # G[i, j]: joint i's noise in joint j's fitted residual (mean square)
    for i, (dY, dy) in enumerate(parts):
        G[i] = np.mean(_noise_after_fit(dY, dy, a, A, P, w) ** 2, axis=(0, 1))
    r = (np.asarray(A) @ np.asarray(ls.a) - np.asarray(y)).reshape(-1, 2)
    ms = np.mean(r**2, axis=0)
    c2 = _split_noise(G, ms)
    scale = np.sqrt(c2)
    # the residual's own scale has about 2 f_p T degrees of freedom per joint: with fewer than
    # _MIN_DOF it only ever raises the noise model, never lowers it
    t = np.asarray(dataset.t)
    T = float(t[-1] - t[0])
    dof = m if band.cutoff is None else 2 * band.cutoff * T
    if dof < _MIN_DOF:
        scale = np.maximum(scale, 1.0)
    c = np.asarray(scale**2, A.dtype)
    sq, se = (np.asarray(x, A.dtype) for x in (floor.sigma_q, floor.sigma_e))
    return _sandwich(P, Gq, Ge, c * sq**2, c * se**2, dataset.qdd is not None), scale


@jax.jit
def _score_cotangents(a, identifiable, A, w):
    """The estimate on its identifiable parameters and the cotangents `W Y` per parameter, `(7, m, 2)`."""
    m = A.shape[0] // 2
    return jnp.where(identifiable, a, 0.0), jnp.moveaxis((A * w[:, None]).reshape(m, 2, 7), -1, 0)


@functools.partial(jax.jit, static_argnums=5)
def _sandwich(P, Gq, Ge, vq, ve, logged_derivatives: bool):
    """`P (sum_j ve_j Ge_j Ge_j^T + vq_j Gq_j Gq_j^T) P^T`, symmetrized (`Gq` left out where the
    log's derivatives were given: its angles' noise does not enter the regression)."""
    meat = jnp.einsum("inj,j,knj->ik", Ge, ve, Ge)
    if not logged_derivatives:
        meat = meat + jnp.einsum("inj,j,knj->ik", Gq, vq, Gq)
    cov = P @ meat @ P.T
    return 0.5 * (cov + cov.T)


def _noise_after_fit(dY, dy, a, A: Array, P: Array, w: Array) -> np.ndarray:
    """The noise-only residuals `dY a - dy` (noise responses `(draws, m, 2, 7)` and `(draws, m,
    2)`) after the same (weighted) fit as the estimate: minus their projection `A P A^T W d` on
    the regressor, `(draws, m, 2)`."""
    return np.asarray(_project_out(dY, dy, a, A, P, w))


@jax.jit
def _project_out(dY, dy, a, A, P, w):
    d = jnp.einsum("dkji,i->dkj", dY, a) - dy
    flat = d.reshape(d.shape[0], -1).T  # (2m, draws), rows as in A
    return (flat - A @ (P @ (A.T @ (w[:, None] * flat)))).T.reshape(d.shape)


@functools.partial(jax.jit, static_argnums=4)
def _hac_std(A, y, w, a, hac_lag: int):
    """The standard errors of `a` by the HAC sandwich of the weighted regression (a reference
    the result's `info` keeps next to the noise model's)."""
    sol = _svd_solve_jit(A, y, w, 1e-7)
    return jnp.sqrt(jnp.diag(_covariance(sol, A, jnp.sqrt(w) * (A @ a - y), w, "hac", hac_lag)))


@functools.partial(jax.jit, static_argnums=3)
def _with_resolution(cov, a, identifiable, floored: bool):
    """The covariance with each standard error at least `RESOLUTION` of its estimate (when
    `floored`), and the standard errors (infinite for the unidentifiable parameters)."""
    if floored:
        res = jnp.abs(a) * RESOLUTION
        d = jnp.sqrt(jnp.maximum(jnp.diag(cov), 0.0))
        k = jnp.maximum(d, res) / jnp.where(d > 0, d, 1.0)
        cov = cov * jnp.outer(k, k)
    return cov, jnp.where(identifiable, jnp.sqrt(jnp.diag(cov)), jnp.inf)


def _split_noise(G: np.ndarray, ms: np.ndarray) -> np.ndarray:
    """`c (2,)` with `ms[j] = sum_i c[i] G[i, j]`, positive, else each joint's own common ratio
    `ms[j] / sum_i G[i, j]` (see `_noise_model_covariance`). Two unknowns: solved here in closed
    form rather than through a non-negative least-squares library."""
    common = np.where(G.sum(axis=0) > 0, ms / np.maximum(G.sum(axis=0), 1e-300), 1.0)
    det = G[0, 0] * G[1, 1] - G[0, 1] * G[1, 0]
    if not np.isfinite(det) or abs(det) <= 1e-12 * np.abs(G).max() ** 2:
        return common
    c = np.linalg.solve(G.T, ms)
    return c if np.all(np.isfinite(c)) and np.all(c > 0) else common


_MIN_DOF = 30
# noise draws per joint behind the split of the residual: a draw's mean square over a log with
# 2 f_p T = 40 degrees of freedom is known to about 1/sqrt(20), so 8 draws leave the split
# 8 % off, the same on every seed (the draws' keys are fixed): on the coverage experiment's steady
# log 8 draws took joint 2's noise 17 % high, 64 draws 1 % low (median of 20 seeds)
_SPLIT_DRAWS = 64
# the checks' draws are the first of these (see _equation_error): both within one split of keys
assert NOISE_DRAWS <= _SPLIT_DRAWS <= NOISE_KEY_POOL
# the smallest relative standard error reported for a log whose derivatives were estimated: the
# differentiation filter keeps its gain within 1e-3 up to the band's edge, and on noise-free
# logs the estimates land within a few 1e-4 (the README chain: 3e-4 on m22)
RESOLUTION = 1e-4


def _emit(warns, stacklevel=3):
    for msg in warns:
        warnings.warn(msg, IdentificationWarning, stacklevel=stacklevel)


class IdentificationWarning(UserWarning):
    """An identification result that should not be trusted as it is (see its `warnings`)."""


def identify(
    dataset,
    method: Literal["least_squares", "gradient", "output_error"] = "least_squares",
    *,
    weights: Literal["per_joint"] | Float[ArrayLike, "*w"] | None = None,
    variance: Literal["hac", "per_joint", "pooled"] = "hac",
    torque_hold: TorqueHold | None = None,
    window: int | None = None,
    order: int | None = None,
    cutoff: float | None | Literal["auto"] = "auto",
    physical: bool = False,
    a0: Float[ArrayLike, "7"] | None = None,
    optimizer: optax.GradientTransformation | None = None,
    steps: int | None = None,
    segment: int | None = None,
    residual_model: Literal["input_noise", "white"] = "input_noise",
    on_unidentifiable: Literal["raise", "warn"] = "raise",
) -> IdentificationResult:
    r"""Estimate the base parameters from a log, with standard errors and a verdict.

    **Arguments:**
    - `dataset`: a `scarajax.Dataset` (`t, q, tau`, optionally measured `qd, qdd`).
    - `method`: `"least_squares"`, `"gradient"` (equation error) or `"output_error"`.
    - `weights`: of the torque residual: `None` (unweighted), `"per_joint"` (two-step feasible
      weighted least squares: an unweighted fit estimates each joint's residual variance, and
      the rows are weighted by its inverse, which is efficient when the joints' torque noise
      differs), or per-joint `(2,)` / per-sample `(n, 2)` weights (of the regression rows).
    - `variance`: `"hac"` (default), `"per_joint"` or `"pooled"` (see [`least_squares`][]).
    - `torque_hold`: `"zoh"` when each logged $\tau_k$ was held over $[t_k, t_{k+1})$ (a
      digital controller's command), `"sample"` when it is the instantaneous torque at $t_k$;
      default: what the log records (`dataset.torque_hold`), else `"zoh"` with a warning.
    - `window, order, cutoff`: the Savitzky-Golay differentiation and the parallel filter's
      cutoff (Hz, or `None` for none); default: chosen from the log
      ([`scarajax.equation_error.choose_band`][]; `info["band"]` says what was used).
    - `physical`: keep the estimate physically consistent (gradient methods).
    - `a0`: initial estimate for the gradient methods, a finite vector `(7,)` (default: the
      least-squares estimate for output error and for `physical=True`, else zero).
    - `optimizer`: an optax optimizer; default `optax.lbfgs()` for equation error and the
      structured Levenberg-Marquardt (module docstring) for output error. `steps`: its
      iterations, a positive integer (default 300 for equation error, 10 for output error).
    - `segment`: samples per shooting segment for output error; default `OE_SEGMENT_SECONDS`
      (0.2 s) worth, at least 20: open-loop simulation of the arm over much longer segments
      lets a slightly wrong model drift far (at 100 Hz, 200-sample segments gave D2 +33 %).
    - `residual_model`: output error's model of the angle residual, `"input_noise"` (default)
      or `"white"` (module docstring).
    - `on_unidentifiable`: `"raise"` (default) or `"warn"` when the log leaves combinations of
      the parameters unexcited.

    **Returns:** an [`IdentificationResult`][]. Whatever a check finds (residual far above
    the log's noise floor, and where in time; a residual that is not what noise leaves;
    saturated torque; weak excitation; an assumed torque convention) is in its `warnings`
    and is also issued as an `IdentificationWarning`.
    """
    methods = ("least_squares", "gradient", "output_error")
    _check_dataset(dataset, "identify")
    _check_option(method, methods, "method", "identify")
    _check_steps(steps, "identify")
    if a0 is not None:
        a0 = _check_start(a0, "a0", "identify")
    _check_option(variance, _VARIANCES, "variance", "identify")
    _check_option(residual_model, RESIDUAL_MODELS, "residual_model", "identify")
    # the iterative methods' options are refused where they do not apply, never ignored
    options = dict(physical=physical or None, a0=a0, optimizer=optimizer, steps=steps, segment=segment)
    options["residual_model"] = None if residual_model == "input_noise" else residual_model
    for name, value in options.items():
        only_oe = name in ("segment", "residual_model")
        if value is not None and not (method == "output_error" if only_oe else method != "least_squares"):
            which = "output error" if only_oe else "the iterative methods (gradient, output_error)"
            raise ValueError(
                f"identify: {name} applies to {which} only, not to method={method!r}; got {name}={value!r}"
            )
    hold, assumed = resolve_torque_hold(torque_hold, dataset)
    if method == "output_error":  # its settings checked before anything runs
        settings = dict(window=window, order=3 if order is None else order, segment=segment, optimizer=optimizer)
        settings.update(steps=steps, torque_hold=hold, physical=physical, residual_model=residual_model)
        oe = _output_error_options(None, settings, "identify")
    band = choose_band(dataset, torque_hold=hold, window=window, order=order, cutoff=cutoff)
    fit = _equation_error(dataset, hold, assumed, band, weights, variance, on_unidentifiable)
    if method == "least_squares":
        res = eqx.tree_at(lambda r: r.info, fit.ls, fit.info)
        res = IdentificationResult(**{**{f: getattr(res, f) for f in _RESULT_FIELDS}, "warnings": tuple(fit.warns)})
        _emit(fit.warns)
        return res
    if method == "gradient":
        res = _identify_gradient(fit, variance, physical, a0, optimizer, steps)
        _emit(fit.warns)
        return res
    return _identify_output_error(dataset, fit, oe, a0)


# the gradient method's iterations per compiled chunk (`minimize(..., chunk=)`): each is one
# 7-parameter least-squares step, cheap next to the dispatch of a chunk, so chunks of up to 25
# (the largest divisor of `steps`); progress is reported after each chunk
GRADIENT_CHUNK = 25


def _identify_gradient(fit: _EquationError, variance, physical, a0, optimizer, steps) -> IdentificationResult:
    """Equation error by an optax optimizer (default L-BFGS, 300 steps) in column-normalized
    coordinates (units of N m at the data's scale), optionally physically consistent."""
    ls, A, y, w = fit.ls, fit.A, fit.y, fit.w
    optimizer = optax.lbfgs() if optimizer is None else optimizer
    steps = 300 if steps is None else steps
    sw = jnp.sqrt(w)
    Aw, yw = A * sw[:, None], y * sw
    col = jnp.linalg.norm(Aw, axis=0)
    col = jnp.where(col > 0, col, 1.0)
    yscale = jnp.sqrt(jnp.mean(yw**2))

    def to_a(x):
        return consistent_from_theta(x) if physical else x / col * yscale * jnp.sqrt(yw.shape[0])

    if physical:
        x0 = theta_from_consistent(ls.a if a0 is None else jnp.asarray(a0, A.dtype))
    else:
        x0 = jnp.zeros(7, A.dtype) if a0 is None else jnp.asarray(a0, A.dtype) * col / yscale / jnp.sqrt(yw.shape[0])
    loss = lambda x: jnp.mean(((Aw @ to_a(x) - yw) / yscale) ** 2)  # noqa: E731
    hook = current_progress()  # inside `reporting_progress`: `hook(k, steps, loss, step)` between chunks
    report = None if hook is None else (lambda k, value, step: hook(k, steps, value, step))
    x, losses = minimize(loss, x0, optimizer, steps, chunk=GRADIENT_CHUNK, progress=report)
    a = to_a(x)
    sol = _svd_solve(A, y, w, 1e-7)
    r = A @ a - y
    cov = _covariance(sol, A, jnp.sqrt(w) * r, w, variance, fit.band.hac_lag)
    return _result(a, cov, r, sol, ls.identifiable, "gradient", dict(fit.info, loss=np.asarray(losses)), fit.warns)


def _identify_output_error(dataset, fit: _EquationError, oe: OutputErrorOptions, a0) -> IdentificationResult:
    """Output error from `a0` (default: the least-squares estimate), judged against it."""
    ls, A, y, info, warns = fit.ls, fit.A, fit.y, fit.info, fit.warns
    start = ls.a if a0 is None else jnp.asarray(a0, A.dtype)
    work = jnp.result_type(float)  # a float32 log runs in the working precision (float64 under x64)
    if jnp.asarray(dataset.q).dtype != work:
        dataset = dataset.replace(**{f: jnp.asarray(getattr(dataset, f), work) for f in ("t", "q", "tau")})
        start = jnp.asarray(start, work)
    dt = float(uniform_spacing(np.asarray(dataset.t, np.float64), rtol=1e-3, func="identify"))
    segment = default_segment(dt) if oe.segment is None else oe.segment
    out = output_error_fit_jit(dataset.replace(qd=None, qdd=None), start, dt=dt, options=oe, qd_log=dataset.qd)
    a = out["a"]
    oe_warns = [m for m in warns if not m.startswith(("joint 1: the residual", "joint 2: the residual"))]
    oe_warns += _output_error_checks(out, oe.residual_model, ls)
    oe_warns += [
        m.replace("the log determines", "output error: the log determines")
        for m in _weak_excitation(out["a"], out["std"], A, y, np.asarray(ls.identifiable))
    ]
    _emit(oe_warns, stacklevel=4)
    return IdentificationResult(
        a=a,
        std=jnp.where(ls.identifiable, out["std"], jnp.inf),
        cov=out["cov"],
        residual_rms=out["residual_rms"],
        condition_number=ls.condition_number,
        singular_values=ls.singular_values,
        identifiable=ls.identifiable,
        consistent=is_physically_consistent(a),
        method="output_error",
        info=dict(
            info,
            std_gauss_newton=out["std_gauss_newton"],
            residual_rms_history=np.asarray(out["rms_history"]),
            accepted=np.asarray(out["accepted"]),
            noise_score=out["noise_bias"],
            whitened_rms=out["whitened_rms"],
            input_noise_kept=bool(out["input_noise_kept"]),
            segment=min(segment, dataset.n),
            segments=dataset.n // min(segment, dataset.n),
            least_squares=ls.a,
        ),
        warnings=tuple(oe_warns),
    )


_RESULT_FIELDS = (
    "a",
    "std",
    "cov",
    "residual_rms",
    "condition_number",
    "singular_values",
    "identifiable",
    "consistent",
    "method",
    "info",
)


_OE_WHITE_RATIO = 1.5  # whitened residual RMS above which the input-noise model does not hold


_OE_LS_AGREEMENT = 4.0  # output error and least squares differ by more than this many combined std


def _output_error_checks(out, residual_model, ls) -> list[str]:
    warns = []
    d = np.abs(np.asarray(out["a"]) - np.asarray(ls.a))
    s = np.sqrt(np.asarray(out["std"]) ** 2 + np.asarray(ls.std) ** 2)
    off = [
        n
        for i, n in enumerate(BASE_PARAMETER_NAMES)
        if np.isfinite(s[i]) and (not np.isfinite(d[i]) or d[i] > _OE_LS_AGREEMENT * s[i])
    ]
    if off:
        warns.append(
            "output error and least squares disagree on " + ", ".join(off) + " by more than "
            f"{_OE_LS_AGREEMENT:g} combined standard errors: at least one of them is biased on this log"
        )
    # when the white model's estimate was kept (info["input_noise_kept"]) its residual is not whitened
    if residual_model == "input_noise" and bool(out["input_noise_kept"]):
        wr = float(out["whitened_rms"])
        if not np.isfinite(wr) or wr > _OE_WHITE_RATIO:
            warns.append(
                f"output error: the whitened residual RMS is {wr:.3g} where the noise model predicts 1: the "
                "simulation does not follow the log to its noise level (model error, a transient the torque "
                "does not explain, or noise the log's own estimate misses)"
            )
    return warns


def _oe_steps(steps):
    return 10 if steps is None else int(steps)


def fit_least_squares(
    dataset,
    *,
    band: Band | None = None,
    weights: Literal["per_joint"] | Float[ArrayLike, "*w"] | None = None,
    torque_hold: TorqueHold | None = None,
    return_std: bool = False,
) -> Float[Array, "7"] | tuple[Float[Array, "7"], Float[Array, "7"]]:
    """The least-squares estimate alone, as a pure function (jit / `jax.vmap` over logs).

    `band`: how the regression is formed ([`scarajax.equation_error.choose_band`][]); needed
    under `jit`/`vmap` (choose it from one of the logs), chosen from the log when it is
    concrete. `weights` and `torque_hold` as in [`identify`][] (`torque_hold` defaults to the
    log's own convention, else `"zoh"`); `return_std=True` also returns the (HAC) standard
    errors. No rank checks and no verdict: use [`identify`][] for those."""
    _check_dataset(dataset, "fit_least_squares")
    hold, _ = resolve_torque_hold(torque_hold, dataset, "fit_least_squares")
    if band is None:
        if concrete_or_none(dataset.t) is None:
            raise ValueError("fit_least_squares: under jit/vmap pass band=scarajax.equation_error.choose_band(one_log)")
        band = choose_band(dataset, torque_hold=hold)
    Y, yv = regression_rows(dataset, band, hold)
    A, y = Y.reshape(-1, 7), yv.reshape(-1)
    w = _weights_for(weights, A, y, Y.shape[0], 1e-7)
    sol = _svd_solve(A, y, w, 1e-7)
    if not return_std:
        return sol.a
    cov = _covariance(sol, A, jnp.sqrt(w) * (A @ sol.a - y), w, "hac", band.hac_lag)
    return sol.a, jnp.sqrt(jnp.diag(cov))


def fit_output_error(
    dataset,
    a_start: Float[ArrayLike, "7"],
    *,
    dt: float,
    options: OutputErrorOptions | None = None,
    return_std: bool = False,
    **settings,
) -> Float[Array, "7"] | tuple[Float[Array, "7"], Float[Array, "7"]]:
    """The output-error estimate alone, as a pure function: jit it, or `jax.vmap` it over
    logs (e.g. noise seeds). `dt` is the (uniform) sample step; initial segment states come
    from Savitzky-Golay filtering of `q`. The settings are an
    [`OutputErrorOptions`][scarajax.output_error.OutputErrorOptions] `options`, or its fields
    as keywords (`window=51, segment=200, steps=8, torque_hold="zoh", ...`; `window` defaults
    to 51 here, `torque_hold` to the log's own convention, else `"zoh"`), not both.
    `return_std=True` also returns the (segment-clustered) standard errors. See [`identify`][]
    for the full result and its checks."""
    _check_dataset(dataset, "fit_output_error")
    a_start = _check_start(a_start, "a_start", "fit_output_error")
    options = _output_error_options(options, settings, "fit_output_error")
    hold, _ = resolve_torque_hold(options.torque_hold, dataset, "fit_output_error")
    out = output_error_fit(dataset, jnp.asarray(a_start), dt=dt, options=dataclasses.replace(options, torque_hold=hold))
    return (out["a"], out["std"]) if return_std else out["a"]


def _output_error_options(options, settings: dict, func: str) -> OutputErrorOptions:
    """`options` itself, or an `OutputErrorOptions` from the keywords `settings` (window 51 by
    default), named `func` in the messages."""
    fields = tuple(OutputErrorOptions.__dataclass_fields__)
    kw = dict(arg="options", allowed=fields, what="output-error settings")
    if given_settings(OutputErrorOptions, options, settings, func, **kw) is not None:
        return options
    _check_steps(settings.get("steps"), func)
    if "residual_model" in settings:
        _check_option(settings["residual_model"], RESIDUAL_MODELS, "residual_model", func)
    settings = {"window": 51, **settings, "steps": _oe_steps(settings.get("steps"))}
    try:
        return OutputErrorOptions(**settings)
    except ValueError as e:
        raise ValueError(str(e).replace("OutputErrorOptions:", f"{func}:", 1)) from None
