r"""Identification of the base parameters $a = [M_{12}, m_{11}, m_{22}, D_1, D_2, g_1, g_2]$.

The dynamics are linear in $a$: $\tau = \zeta(q, \dot q, \dot q, \ddot q)\,a$. Stacking the
regressor over the samples of a log gives $A a = y$ with $A = [\zeta(t_1); \dots; \zeta(t_n)]$,
$y = [\tau(t_1); \dots; \tau(t_n)]$ (the notes' $\hat a = (A^TA)^{-1}A^Ty$, solved here by an
SVD-based least-squares solver, never by the normal equations).

Methods of [`identify`][]:

- `"least_squares"`: batch (weighted) least squares on the stacked regressor, with residuals,
  the condition number of $A$, parameter covariance and standard errors, and an explicit
  check of which combinations of $a$ the data do not excite.
- `"gradient"`: equation-error fitting of the same torque residual with an optax optimizer
  (L-BFGS by default); it reaches the least-squares answer.
- `"output_error"`: simulate the arm from the measured torques and fit $a$ to the measured
  angles by differentiating through the rollouts (diffrax), split into segments with free
  initial states (multiple shooting) so long logs stay well conditioned. Needs no measured
  velocities or accelerations.

With `physical=True` the gradient methods keep the estimate physically consistent through a
reparameterization: $m_{22} = \mathrm{softplus}(\theta_3)$,
$m_{11} = m_{22} + (M_{12}^2 + \mathrm{softplus}(\theta_2))/m_{22}$,
$D_i = \mathrm{softplus}(\cdot)$, so that $m_{22} > 0$, $m_{22}(m_{11} - m_{22}) > M_{12}^2$
and $D \ge 0$ hold for every value of the unconstrained $\theta$.
"""

from __future__ import annotations

import warnings
from typing import Literal

import diffrax
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from .dynamics import forward_dynamics
from .params import BASE_PARAMETER_NAMES, is_physically_consistent
from .regressor import regressor


class IdentificationResult(eqx.Module):
    """An estimate of the base parameters with its uncertainty.

    **Fields:** `a (7,)` the estimate; `std (7,)` standard errors; `cov (7, 7)` covariance
    (from the residual variance and $(A^TA)^{-1}$, evaluated at the estimate for every
    method); `residual_rms (2,)` per joint (N m for equation error, rad for output error);
    `condition_number` of the column-scaled regressor; `singular_values`; `identifiable (7,)`
    whether each parameter is determined by the data; `consistent` the physical-consistency
    check; `method`; `info` extra diagnostics (loss history, iterations, ...).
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

    def as_dict(self) -> dict:
        """Plain-Python summary (for JSON and printing)."""
        return dict(
            method=self.method,
            a={k: float(v) for k, v in zip(BASE_PARAMETER_NAMES, np.asarray(self.a), strict=True)},
            std={k: float(v) for k, v in zip(BASE_PARAMETER_NAMES, np.asarray(self.std), strict=True)},
            residual_rms=[float(x) for x in np.asarray(self.residual_rms)],
            condition_number=float(self.condition_number),
            identifiable={k: bool(v) for k, v in zip(BASE_PARAMETER_NAMES, np.asarray(self.identifiable), strict=True)},
            consistent=bool(self.consistent),
        )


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
        raise ValueError(f"weights must have shape (2,) (per joint) or ({n}, 2) (per sample); got {w.shape}")
    if not bool(jnp.all(w > 0)):
        raise ValueError("weights must be positive")
    return w


def unidentifiable_combinations(vt: np.ndarray, s: np.ndarray, scale: np.ndarray, tol: float) -> list[str]:
    """Human-readable parameter combinations along the right singular vectors whose singular
    values fall below `tol * s_max` (in the original, unscaled parameters)."""
    out = []
    for k in np.nonzero(s < tol * s[0])[0]:
        v = vt[k] / scale  # back to unscaled parameter directions
        v = v / np.max(np.abs(v))
        terms = [f"{c:+.3g}*{n}" for c, n in zip(v, BASE_PARAMETER_NAMES, strict=True) if abs(c) > 1e-6]
        out.append(" ".join(terms))
    return out


def least_squares(
    A: Float[ArrayLike, "m 7"],
    y: Float[ArrayLike, " m"],
    *,
    weights: Float[ArrayLike, " m"] | None = None,
    tol: float = 1e-7,
    on_unidentifiable: Literal["raise", "warn"] = "raise",
) -> IdentificationResult:
    r"""Weighted least squares $\min_a \|W^{1/2}(A a - y)\|^2$ by an SVD of the column-scaled $A$.

    Columns are scaled to unit norm first, so the condition number and the rank decision do not
    depend on the units of the parameters. Singular values below `tol` times the largest mark
    combinations of $a$ the data do not excite: `on_unidentifiable="raise"` (default) raises a
    `ValueError` naming them; `"warn"` warns and returns the minimum-norm estimate, with those
    parameters flagged in `identifiable` and infinite standard errors.
    """
    A = jnp.asarray(A)
    y = jnp.asarray(y, A.dtype)
    if A.ndim != 2 or A.shape[1] != 7 or y.shape != (A.shape[0],):
        raise ValueError(f"least_squares: A must be (m, 7) and y (m,); got {A.shape}, {y.shape}")
    m = A.shape[0]
    w = jnp.ones(m, A.dtype) if weights is None else jnp.asarray(weights, A.dtype)
    a, s, Vt, scale, keep, s_inv, r = _svd_solve(A, y, w, tol)
    s_np, vt_np = np.asarray(s), np.asarray(Vt)
    combos = unidentifiable_combinations(vt_np, s_np, np.asarray(scale), tol)
    if combos:
        msg = (
            "the data do not excite these combinations of the base parameters (singular values "
            f"below {tol:g} of the largest): " + "; ".join(combos)
        )
        if on_unidentifiable == "raise":
            raise ValueError(
                msg + ". Use richer excitation, or on_unidentifiable='warn' for the minimum-norm estimate."
            )
        warnings.warn(msg, stacklevel=2)
    rank = int(np.sum(np.asarray(keep)))
    dof = max(m - rank, 1)
    sigma2 = (r @ r) / dof
    cov_theta = (Vt.T * s_inv**2) @ Vt
    cov = sigma2 * cov_theta / jnp.outer(scale, scale)
    # a parameter is identifiable when it has no component along an unexcited direction
    weak = Vt[~keep] if combos else jnp.zeros((0, 7), A.dtype)
    identifiable = jnp.all(jnp.abs(weak) < 1e-6, axis=0) if combos else jnp.ones(7, bool)
    std = jnp.where(identifiable, jnp.sqrt(jnp.diag(cov)), jnp.inf)
    res = (A @ a - y).reshape(-1, 2) if m % 2 == 0 else (A @ a - y)[:, None]
    return IdentificationResult(
        a=a,
        std=std,
        cov=cov,
        residual_rms=jnp.sqrt(jnp.mean(res**2, axis=0)),
        condition_number=s[0] / s[-1],
        singular_values=s,
        identifiable=identifiable,
        consistent=is_physically_consistent(a),
        method="least_squares",
        info=dict(rank=rank, unidentifiable=combos, cov_unit=cov_theta / jnp.outer(scale, scale)),
    )


# ----------------------------------------------------------------------------------------------
# Physically consistent reparameterization


def consistent_from_theta(theta: Float[Array, "7"]) -> Float[Array, "7"]:
    r"""Map unconstrained $\theta$ to a physically consistent $a$ (see the module docstring)."""
    M12 = theta[0]
    m22 = jax.nn.softplus(theta[2])
    m11 = m22 + (M12**2 + jax.nn.softplus(theta[1])) / m22
    D = jax.nn.softplus(theta[3:5])
    return jnp.concatenate([jnp.stack([M12, m11, m22]), D, theta[5:7]])


def _softplus_inv(x):
    x = jnp.maximum(x, 1e-12)
    return x + jnp.log(-jnp.expm1(-x))


def theta_from_consistent(a: Float[Array, "7"]) -> Float[Array, "7"]:
    """Inverse of [`consistent_from_theta`][] (inputs are clipped into the consistent set)."""
    M12, m11, m22 = a[0], a[1], a[2]
    m22 = jnp.maximum(m22, 1e-9)
    margin = jnp.maximum(m22 * (m11 - m22) - M12**2, 1e-9 * m22**2)
    return jnp.concatenate([jnp.stack([M12, _softplus_inv(margin), _softplus_inv(m22)]), _softplus_inv(a[3:5]), a[5:7]])


# ----------------------------------------------------------------------------------------------


def _minimize(loss, x0, optimizer, steps: int):
    """Run an optax optimizer for `steps` iterations in one `lax.scan`; returns (x, losses).

    Line-search optimizers (L-BFGS) get the value and the objective through optax's extra
    arguments and reuse the value and gradient they stored; others simply ignore them.
    """
    optimizer = optax.with_extra_args_support(optimizer)
    state0 = optimizer.init(x0)
    if optax.tree_utils.tree_get_all_with_path(state0, "value"):
        value_and_grad = optax.value_and_grad_from_state(loss)
    else:
        plain = jax.value_and_grad(loss)
        value_and_grad = lambda x, state: plain(x)  # noqa: E731

    def step(carry, _):
        x, state = carry
        value, grad = value_and_grad(x, state=state)
        updates, state = optimizer.update(grad, state, x, value=value, grad=grad, value_fn=loss)
        return (optax.apply_updates(x, updates), state), value

    (x, _), losses = jax.lax.scan(step, (x0, state0), None, length=steps)
    return x, losses


def _needs_derivatives(ds, window: int, order: int):
    if ds.qd is not None and ds.qdd is not None:
        return ds.q, ds.qd, ds.qdd
    ds2 = ds.with_derivatives(window=window, order=order)
    return ds2.q, ds2.qd, ds2.qdd


def _equation_error_result(a, A, y, method, info, ls: IdentificationResult) -> IdentificationResult:
    r"""Uncertainty of an equation-error estimate: $\sigma^2 (A^TWA)^{-1}$ at the estimate."""
    r = A @ a - y
    sigma2 = (r @ r) / max(A.shape[0] - ls.info["rank"], 1)
    cov = sigma2 * ls.info["cov_unit"]
    return IdentificationResult(
        a=a,
        std=jnp.where(ls.identifiable, jnp.sqrt(jnp.diag(cov)), jnp.inf),
        cov=cov,
        residual_rms=jnp.sqrt(jnp.mean(r.reshape(-1, 2) ** 2, axis=0)),
        condition_number=ls.condition_number,
        singular_values=ls.singular_values,
        identifiable=ls.identifiable,
        consistent=is_physically_consistent(a),
        method=method,
        info=info,
    )


def identify(
    dataset,
    method: Literal["least_squares", "gradient", "output_error"] = "least_squares",
    *,
    weights: Float[ArrayLike, "*w"] | None = None,
    window: int = 51,
    order: int = 3,
    physical: bool = False,
    a0: Float[ArrayLike, "7"] | None = None,
    optimizer: optax.GradientTransformation | None = None,
    steps: int | None = None,
    segment: int = 200,
    interpolation: Literal["zoh", "linear"] = "zoh",
    on_unidentifiable: Literal["raise", "warn"] = "raise",
) -> IdentificationResult:
    r"""Estimate the base parameters from a log.

    **Arguments:**
    - `dataset`: a `scarajax.Dataset` (`t, q, tau`, optionally measured `qd, qdd`).
    - `method`: `"least_squares"`, `"gradient"` (equation error) or `"output_error"`.
    - `weights`: per-joint `(2,)` or per-sample `(n, 2)` weights of the torque residual.
    - `window, order`: Savitzky-Golay differentiation of `q` when `qd, qdd` are not measured
      (equation-error methods; output error uses them only for the initial states).
    - `physical`: keep the estimate physically consistent (gradient methods).
    - `a0`: initial estimate for the gradient methods (default: the least-squares estimate,
      itself from the filtered derivatives, projected to the consistent set if `physical`).
    - `optimizer`: an optax optimizer; default `optax.lbfgs()` for equation error and
      Levenberg-Marquardt (optimistix) on the residuals for output error. `steps`: its
      iterations (default 300 for equation error, 200 for output error, at most).
    - `segment`: samples per shooting segment for output error.
    - `interpolation`: how the torque is held between samples in the output-error simulation:
      `"zoh"` (as a digital controller applies it) or `"linear"`.
    """
    methods = ("least_squares", "gradient", "output_error")
    if method not in methods:
        raise ValueError(f"identify: method must be one of {methods}; got {method!r}")
    q, qd, qdd = _needs_derivatives(dataset, window, order)
    n = q.shape[0]
    A = stack_regressor(q, qd, qdd)
    y = jnp.asarray(dataset.tau).reshape(-1)
    w = _row_weights(weights, n, A.dtype)
    ls = least_squares(A, y, weights=w, on_unidentifiable=on_unidentifiable)
    if method == "least_squares":
        return ls
    if method == "gradient":
        optimizer = optax.lbfgs() if optimizer is None else optimizer
        steps = 300 if steps is None else steps
        sw = jnp.sqrt(w)
        Aw, yw = A * sw[:, None], y * sw
        # optimize in column-normalized coordinates (units of N m at the data's scale)
        col = jnp.linalg.norm(Aw, axis=0)
        col = jnp.where(col > 0, col, 1.0)
        yscale = jnp.sqrt(jnp.mean(yw**2))

        def to_a(x):
            return consistent_from_theta(x) if physical else x / col * yscale * jnp.sqrt(yw.shape[0])

        if physical:
            x0 = theta_from_consistent(ls.a if a0 is None else jnp.asarray(a0, A.dtype))
        else:
            x0 = (
                jnp.zeros(7, A.dtype) if a0 is None else jnp.asarray(a0, A.dtype) * col / yscale / jnp.sqrt(yw.shape[0])
            )
        loss = lambda x: jnp.mean(((Aw @ to_a(x) - yw) / yscale) ** 2)  # noqa: E731
        x, losses = jax.jit(lambda x0: _minimize(loss, x0, optimizer, steps))(x0)
        return _equation_error_result(to_a(x), Aw, yw, "gradient", dict(loss=np.asarray(losses)), ls)
    start = ls.a if a0 is None else jnp.asarray(a0, A.dtype)
    return _output_error(
        dataset,
        start,
        q,
        qd,
        optimizer,
        200 if steps is None else steps,
        segment,
        interpolation,
        physical,
        ls,
        _sample_step(dataset),
    )


def _sample_step(ds) -> float:
    dt_all = np.diff(np.asarray(ds.t))
    dt = float(np.median(dt_all))
    if not np.allclose(dt_all, dt, rtol=1e-6, atol=0):
        raise ValueError("identify(method='output_error') needs uniformly sampled data")
    return dt


def fit_output_error(
    dataset,
    a_start: Float[ArrayLike, "7"],
    *,
    dt: float,
    window: int = 51,
    order: int = 3,
    segment: int = 200,
    optimizer: optax.GradientTransformation | None = None,
    steps: int = 200,
    interpolation: Literal["zoh", "linear"] = "zoh",
    physical: bool = False,
) -> Float[Array, "7"]:
    """The output-error estimate alone, as a pure function: jit it, or `jax.vmap` it over
    logs (e.g. noise seeds). `dt` is the (uniform) sample step; initial segment states come
    from Savitzky-Golay filtering of `q`. See [`identify`][] for the full result."""
    from .filtering import differentiate

    q_f, qd_f, _ = differentiate(dataset.t, dataset.q, window=window, order=order)
    return _output_error(
        dataset, jnp.asarray(a_start), q_f, qd_f, optimizer, steps, segment, interpolation, physical, None, dt
    )[0]


def fit_least_squares(dataset, *, window: int = 51, order: int = 3, weights=None) -> Float[Array, "7"]:
    """The least-squares estimate alone, as a pure function (jit / `jax.vmap` over logs);
    derivatives by Savitzky-Golay filtering unless the log has them. No rank checks: use
    [`identify`][] for diagnostics."""
    q, qd, qdd = _needs_derivatives(dataset, window, order)
    A = stack_regressor(q, qd, qdd)
    y = jnp.asarray(dataset.tau).reshape(-1)
    w = _row_weights(weights, q.shape[0], A.dtype) if weights is not None else jnp.ones_like(y)
    return _svd_solve(A, y, w, 1e-7)[0]


def _svd_solve(A, y, w, tol):
    """Column-scaled SVD least squares (jittable): returns a, s, Vt, scale, keep, residual."""
    sw = jnp.sqrt(w)
    Aw, yw = A * sw[:, None], y * sw
    scale = jnp.linalg.norm(Aw, axis=0)
    scale = jnp.where(scale > 0, scale, 1.0)
    U, s, Vt = jnp.linalg.svd(Aw / scale, full_matrices=False)
    keep = s > tol * s[0]
    s_inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
    a = (Vt.T @ (s_inv * (U.T @ yw))) / scale
    return a, s, Vt, scale, keep, s_inv, Aw @ a - yw


def _output_error(ds, a_start, q_f, qd_f, optimizer, steps, segment, interpolation, physical, ls, dt):
    q_meas = jnp.asarray(ds.q)
    tau = jnp.asarray(ds.tau)
    n = q_meas.shape[0]
    L = int(min(segment, n))
    if L < 3:
        raise ValueError(f"identify: segment must be at least 3 samples; got {segment}")
    S = n // L
    used = S * L
    qs = q_meas[:used].reshape(S, L, 2)
    taus = tau[:used].reshape(S, L, 2)
    tau_next = jnp.concatenate([tau[1 : used + 1], tau[used - 1 : used]])[:used].reshape(S, L, 2)
    x0_q = q_f[:used].reshape(S, L, 2)[:, 0]
    x0_qd = qd_f[:used].reshape(S, L, 2)[:, 0]
    solver = _rk4()

    def field(tt, state, args):
        a, tk, t0, t1 = args
        s = (tt - t0) / (t1 - t0)
        u = tk[0] if interpolation == "zoh" else tk[0] + s * (tk[1] - tk[0])
        qq, vv = state
        return vv, forward_dynamics(a, qq, vv, u)

    term = diffrax.ODETerm(field)

    def rollout(a, q0, v0, tau_seg, tau_seg_next):
        # One step of the diffrax RK4 solver per sample interval, the torque held (or
        # interpolated) over it; `solver.step` directly, since each interval is exactly one step.
        def step(state, inp):
            k, tk0, tk1 = inp
            t0 = k * dt
            args = (a, (tk0, tk1), t0, t0 + dt)
            new, _, _, _, _ = solver.step(term, t0, t0 + dt, state, args, None, made_jump=False)
            return new, state[0]

        _, qsim = jax.lax.scan(step, (q0, v0), (jnp.arange(L, dtype=q0.dtype), tau_seg, tau_seg_next))
        return qsim  # angle at each sample (before its interval)

    q_scale = jnp.maximum(jnp.std(q_meas, axis=0), 1e-6)
    a_scale = jnp.where(jnp.abs(a_start) > 0, jnp.abs(a_start), 1.0)
    v_scale = jnp.maximum(jnp.std(qd_f, axis=0), 1e-3)

    def unpack(x):
        a = consistent_from_theta(x["a"]) if physical else x["a"] * a_scale
        return a, x["q0"], x["v0"] * v_scale

    def residuals(x):
        a, q0, v0 = unpack(x)
        qsim = jax.vmap(rollout, in_axes=(None, 0, 0, 0, 0))(a, q0, v0, taus, tau_next)
        return (qsim - qs) / q_scale

    def loss(x):
        return jnp.mean(residuals(x) ** 2)

    x0 = dict(
        a=theta_from_consistent(a_start) if physical else a_start / a_scale,
        q0=x0_q,
        v0=x0_qd / v_scale,
    )
    if optimizer is None:
        # Output error is a nonlinear least-squares problem: Levenberg-Marquardt (optimistix)
        # on the residual vector converges in tens of iterations where first-order methods
        # crawl along the valley between parameters and segment initial states.
        def solve(x0):
            sol = optx.least_squares(
                lambda x, _: residuals(x),
                optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12),
                x0,
                max_steps=steps,
                throw=False,
            )
            return sol.value, jnp.stack([loss(x0), loss(sol.value)])

        x, losses = jax.jit(solve)(x0)
    else:
        x, losses = jax.jit(lambda x0: _minimize(loss, x0, optimizer, steps))(x0)
    a, _, _ = unpack(x)
    if ls is None:  # the pure fit: no diagnostics
        return a, x, losses
    r = residuals(x)
    # Gauss-Newton covariance over all unknowns (parameters and segment initial states),
    # then the block of a: sigma^2 (J^T J)^-1 with J = d residual / d a_all.
    flat, unravel = jax.flatten_util.ravel_pytree(x)
    J = jax.jit(jax.jacfwd(lambda f: residuals(unravel(f)).reshape(-1)))(flat)
    sigma2 = jnp.sum(r**2) / max(r.size - flat.size, 1)
    cov_x = sigma2 * jnp.linalg.pinv(J.T @ J)
    Ja = jax.jacfwd(lambda xa: unpack(dict(x, a=xa))[0])(x["a"])  # d a / d x_a
    cov = Ja @ cov_x[:7, :7] @ Ja.T  # "a" sorts first among the keys a, q0, v0
    res = (r * q_scale).reshape(-1, 2)
    return IdentificationResult(
        a=a,
        std=jnp.sqrt(jnp.diag(cov)),
        cov=cov,
        residual_rms=jnp.sqrt(jnp.mean(res**2, axis=0)),
        condition_number=ls.condition_number,
        singular_values=ls.singular_values,
        identifiable=ls.identifiable,
        consistent=is_physically_consistent(a),
        method="output_error",
        info=dict(loss=np.asarray(losses), segments=S, segment=L),
    )


def _rk4():
    from .simulation import RK4

    return RK4(scan_kind="bounded")  # stage loop that supports both forward and reverse mode
