r"""Controller gains tuned by differentiating through closed-loop rollouts.

[`tune`][] minimizes a loss of the simulated run (see `scarajax.losses`) over a controller's
gains with any optax optimizer, the gradient taken through [`simulate`][] (diffrax, RK4) by
reverse-mode autodiff. Over a batch of plants (perturbed arms, for robust tuning) the
per-plant losses are reduced by their mean, their worst case, or their CVaR (the mean of the
worst `1 - alpha` fraction).

**Positive gains.** Gains are optimized through an unconstrained parameterization, so every
iterate is a valid controller: a scalar or diagonal (vector) gain as $K = e^{\theta}$ (which
also makes an optimizer's steps relative changes, suiting gains that span decades), a full
symmetric positive definite matrix gain as $K = L L^T$ with $L$ lower triangular and
$L_{ii} = e^{\theta_{ii}}$.

**Bounded gains.** `tune(..., bounds={"Kd": (lo, hi)})` keeps a gain inside `[lo, hi]` (a matrix
gain: its eigenvalues; strictly inside until the map saturates, which in float32 or far past a
bound in float64 can round onto the bound, and in float32 an ulp past it) through a smooth map
of the same number of parameters, a scaled $\tanh$ in the log-gain space ([`from_theta`][]),
rather than by projecting after each step: the bound is then part of the objective, so every
optimizer works unchanged, forward and reverse mode take the same gradient of it, and a line
search (`optax.lbfgs`) sees the loss it searches along and curvature pairs that are true ones (a
projection would move its iterates off its search line behind its back). Near the centre of the
bounds the map is the unbounded one; its slope falls to zero at the bounds, so an optimizer
pushing a gain outward stops short of them. Its use: gains the fixed-step integrator still
resolves (an RK4 step of 1 ms becomes unstable near `Kd dt = 2.8`).

**Long horizons.** The gradient of a rollout loss through $T/dt$ steps can grow or decay
exponentially with $T$ (a stiff or unstable closed loop multiplies the state sensitivity at
every step). Three remedies are offered:

- `truncate=K`: truncated backpropagation through time; the run is simulated in segments of
  `K` steps and the gradient is not propagated through the state handed from one segment to
  the next (the gains still act in every segment). The forward run, and so the loss, is
  unchanged; the gradient becomes a biased but bounded estimate.
- `clip_norm`: the gradient is clipped to this global norm (`optax.clip_by_global_norm`).
- [`gradient_norm_vs_horizon`][]: prints and returns the gradient norm for a list of
  horizons, the diagnostic that tells whether either is needed.

**Forward or reverse.** `mode="reverse"` backpropagates through the rollouts (diffrax's
checkpointed adjoint; its cost does not grow with the number of gains). `mode="forward"`
pushes one forward-mode tangent per parameter through the run instead (diffrax's
`ForwardMode`): the same gradient, nothing to transpose or checkpoint, so it compiles in
about half the time, but its step grows with the number of parameters. The default,
`mode="auto"`, takes forward mode up to `FORWARD_MAX_PARAMETERS` parameters and reverse
mode above, or when the optimizer has a line search or `run.adjoint` names a reverse adjoint.

A non-finite loss or gradient (a member of the batch diverging badly) skips the update
(`optax.apply_if_finite`) instead of corrupting the gains.

**Discontinuous controllers.** Sliding mode with the pure `sgn` switching function
(`boundary_layer = 0`) has a torque that jumps across $s = 0$: the trajectory's derivative
with respect to the gains then contains Dirac terms at the switching instants that a
fixed-step solver does not see, so the autodiff gradient is wrong (and chattering makes the
loss itself rough). `tune` therefore requires `boundary_layer > 0` for `SlidingMode`, whose
saturation is Lipschitz and whose gradient is the true one.

[`random_search`][] is the gradient-free baseline: log-uniform samples in a box of gains,
evaluated in one batched run, the best kept.

**Compiled once per structure.** The rollout step (loss and gradient over the batch) is a
module-level function compiled ahead of time and kept in a cache keyed by the structure of
its inputs: the controller's, plant's, loss's and run's tree structure, static fields and
array shapes and dtypes, never their values. A second `tune` (or `random_search`) with new
gains, new plants of the same batch size, new initial states or a new optimizer of the same
kind therefore compiles nothing and traces nothing; [`clear_cache`][] empties the cache.
The optimizer's own update is compiled apart (it is small) and cached by the optimizer
object. An optimizer with a line search (`optax.lbfgs`) evaluates the loss inside its
update, so its step is compiled whole, once per optimizer object and structure; every loss
and gradient its line search evaluates is counted in `rollouts_history`.

A loss function is part of the structure: two function objects with the same code are the
same loss only if the closure values, defaults and the module-level data they read (a weight
`W` in `W * jnp.mean(...)`) are equal too, so a loss rebuilt with another weight compiles anew.
As with `jax.jit`, one and the same function or object is compiled as it was when first seen:
changing a global it reads, or an attribute of it, afterwards is not seen (build a new loss, or
call [`clear_cache`][] and `jax.clear_caches()`).

**Failed runs.** A member whose run diverged or whose solver failed has a NaN loss and
gradient ([`batch_loss`][]): the step skips the update, and the gains kept are the best
finite entry, never those of a diverged run.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import time
import types
from collections.abc import Callable, Sequence

import diffrax
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float, PyTree

from .control import (
    Adaptive,
    ComputedTorque,
    Controller,
    FourierFeedforward,
    GravityPD,
    InverseDynamicsFBPD,
    InverseDynamicsFFPD,
    ModelReferenceAdaptive,
    ResolvedAcceleration,
    SelfTuning,
    SlidingMode,
)
from .params import ArmParams
from .simulation import RunConfig, Trajectory, as_run, check_plant, simulate

# The gains tuned by default, per controller class (the servo gains; models and references
# are not gains). Any other array field can be named with `gains=`.
DEFAULT_GAINS: dict[type, tuple[str, ...]] = {
    GravityPD: ("Kp", "Kd"),
    InverseDynamicsFFPD: ("Kp", "Kd"),
    InverseDynamicsFBPD: ("Kp", "Kd"),
    ComputedTorque: ("Kp", "Kd"),
    ResolvedAcceleration: ("Kp", "Kd"),
    SlidingMode: ("Lambda", "K"),
    Adaptive: ("Lambda", "K_D", "Gamma"),
    ModelReferenceAdaptive: ("Lambda", "K_D", "Gamma"),
    FourierFeedforward: ("c", "a", "b"),
}

# Fields that are signed (not gains): tuned as they are, without the positive parameterization.
SIGNED_FIELDS: dict[type, tuple[str, ...]] = {
    FourierFeedforward: ("c", "a", "b"),
}

RISKS = ("mean", "max", "cvar")
MODES = ("auto", "reverse", "forward")

FORWARD_MAX_PARAMETERS = 8
"""`tune(mode="auto")` takes the gradient in forward mode up to this many parameters
([`parameter_count`][]) and in reverse mode above: forward mode compiles in about half the time
(no reverse pass), but its step grows with the parameter count, and past it the reverse step is
faster (measured by `experiments/bench_tuning.py`, see the README's tuning section)."""


def signed_fields(controller: Controller) -> tuple[str, ...]:
    """The fields of this controller that [`tune`][] optimizes as they are (signed) by default."""
    for cls, names in SIGNED_FIELDS.items():
        if isinstance(controller, cls):
            return names
    return ()


def default_gains(controller: Controller) -> tuple[str, ...]:
    """The gain fields [`tune`][] optimizes for this controller when `gains` is not given."""
    for cls, names in DEFAULT_GAINS.items():
        if isinstance(controller, cls):
            return names
    if isinstance(controller, SelfTuning):
        raise ValueError("default_gains: name the SelfTuning fields to tune with gains=(...)")
    raise ValueError(f"default_gains: no default gains for {type(controller).__name__}; pass gains=(...)")


# --- the positive parameterization ------------------------------------------------------------


def _centre_and_radius(bounds, log: bool) -> tuple:
    """The centre and half-width of a bound `(lo, hi)`, in log space for a positive gain."""
    lo, hi = bounds
    if log:
        lo, hi = jnp.log(lo), jnp.log(hi)
    return 0.5 * (lo + hi), 0.5 * (hi - lo)


def to_theta(K: ArrayLike, name: str = "K", *, bounds: tuple | None = None, signed: bool = False) -> Array:
    r"""The unconstrained parameters of a gain (see the module docstring): $\log K$
    for a positive scalar or vector, the log-Cholesky factor (strict lower triangle of $L$, and
    $\log L_{ii}$ on the diagonal) of a symmetric positive definite matrix, the values
    themselves for a `signed` field. With `bounds = (lo, hi)`, the inverse of the bounded map
    of [`from_theta`][] (a matrix's parameters then are the lower triangle of a symmetric
    matrix). Inverse of [`from_theta`][]; a `ValueError` naming `name` for a gain that is not
    positive (definite), or not strictly inside its bounds (a matrix: its eigenvalues)."""
    K = np.asarray(K, dtype=float)
    if bounds is not None:
        lo, hi = (np.asarray(b, dtype=float) for b in bounds)
        inside = np.linalg.eigvalsh(0.5 * (K + K.T)) if (K.ndim == 2 and not signed) else K
        if not (np.all(lo < inside) and np.all(inside < hi)):
            what = "eigenvalues" if inside is not K else "value"
            raise ValueError(
                f"tune: gain {name} starts outside its bounds: its {what} {np.asarray(inside).tolist()} must lie "
                f"strictly between low {lo.tolist()} and high {hi.tolist()}"
            )
    if signed:
        if bounds is None:
            return jnp.asarray(K)
        c, r = _centre_and_radius((lo, hi), log=False)
        return jnp.asarray(c + r * np.arctanh((K - c) / r))
    if K.ndim <= 1:
        if not np.all(K > 0):
            raise ValueError(f"tune: gain {name} must be positive to be tuned in log space; got {K.tolist()}")
        if bounds is None:
            return jnp.log(jnp.asarray(K))
        c, r = (np.asarray(x) for x in _centre_and_radius((lo, hi), log=True))
        return jnp.asarray(c + r * np.arctanh((np.log(K) - c) / r))
    if K.ndim == 2 and K.shape[0] == K.shape[1]:
        try:
            L = np.linalg.cholesky(0.5 * (K + K.T))
        except np.linalg.LinAlgError:
            msg = f"tune: matrix gain {name} must be symmetric positive definite; got {K.tolist()}"
            raise ValueError(msg) from None
        if bounds is None:
            return jnp.asarray(np.tril(L, -1) + np.diag(np.log(np.diag(L))))
        lam, Q = np.linalg.eigh(0.5 * (K + K.T))
        c, r = (np.asarray(x) for x in _centre_and_radius((lo, hi), log=True))
        S = (Q * (c + r * np.arctanh((np.log(lam) - c) / r))) @ Q.T
        return jnp.asarray(np.tril(S))
    raise ValueError(f"tune: gain {name} must be a scalar, a vector or a square matrix; got shape {K.shape}")


def _spectral(f: Callable[[Array], Array], df: Callable[[Array], Array]) -> Callable[[Array], Array]:
    r"""The matrix function $F(S) = Q f(\Lambda) Q^T$ of a symmetric $S = Q \Lambda Q^T$, with
    the Daleckii-Krein derivative $\mathrm{d}F = Q (G \circ Q^T \mathrm{d}S\, Q) Q^T$,
    $G_{ij} = (f(\lambda_i) - f(\lambda_j)) / (\lambda_i - \lambda_j)$, and $f'$ at the mean where
    the eigenvalues (nearly) coincide. Written here because `eigh`'s own derivative divides by
    $\lambda_i - \lambda_j$, infinite for a gain started as a multiple of the identity, and
    `jax.scipy.linalg.expm`-based forms lose all precision a few half-widths from the centre;
    the eigenvalues of $F(S)$ are $f(\lambda)$ to rounding. First derivatives only (forward and
    reverse: the rule is linear in the tangent)."""

    @jax.custom_jvp
    def F(S):
        lam, Q = jnp.linalg.eigh(S)
        return (Q * f(lam)) @ Q.T

    @F.defjvp
    def F_jvp(primals, tangents):
        (S,), (dS,) = primals, tangents
        lam, Q = jnp.linalg.eigh(S)
        fl = f(lam)
        gap = lam[:, None] - lam[None, :]
        # below this gap the divided difference is the derivative at the mean (both errors are
        # then about eps^(2/3): rounding in the difference, the midpoint's truncation)
        tol = jnp.finfo(S.dtype).eps ** (1 / 3) * (1 + jnp.max(jnp.abs(lam)))
        close = jnp.abs(gap) <= tol
        divided = (fl[:, None] - fl[None, :]) / jnp.where(close, 1.0, gap)
        G = jnp.where(close, df(0.5 * (lam[:, None] + lam[None, :])), divided)
        return (Q * fl) @ Q.T, Q @ (G * (Q.T @ dS @ Q)) @ Q.T

    return F


_TANH_SYMMETRIC = _spectral(jnp.tanh, lambda x: 1 - jnp.tanh(x) ** 2)
_EXP_SYMMETRIC = _spectral(jnp.exp, jnp.exp)


def from_theta(theta: Array, *, bounds: tuple | None = None, signed: bool = False) -> Array:
    r"""The gain of unconstrained parameters `theta` ([`to_theta`][]): $e^\theta$ for a scalar
    or vector, $L L^T$ with $L$ lower triangular and $L_{ii} = e^{\theta_{ii}}$ for a matrix,
    `theta` itself for a `signed` field. Every `theta` gives a valid (positive / positive
    definite) gain; differentiable.

    **Bounds.** With `bounds = (lo, hi)` (scalars, or arrays broadcasting to a vector gain's
    shape), the gain lies between them (to rounding: see the module docstring), through a scaled
    $\tanh$ in the log-gain space:
    $\log K = c + r \tanh((\theta - c) / r)$ with $c, r$ the centre and half-width of
    $[\log lo, \log hi]$ (of $[lo, hi]$ for a signed field). Near the centre it is the unbounded
    map ($\mathrm{d} \log K / \mathrm{d}\theta = 1$ there, so an optimizer's step keeps its
    meaning), and the slope falls smoothly to zero at the bounds. A matrix gain has its
    eigenvalues bounded: $K = \exp(c I + r \tanh((\Theta - c I) / r))$ with $\Theta$ the
    symmetric matrix whose lower triangle is `theta` (matrix exponential and tanh of symmetric
    matrices, by their eigenvalues); bounds hold to rounding (an ulp or so at saturation)."""
    if bounds is None:
        if signed:
            return theta
        if theta.ndim <= 1:
            return jnp.exp(theta)
        L = jnp.tril(theta, -1) + jnp.diag(jnp.exp(jnp.diag(theta)))
        return L @ L.T
    c, r = _centre_and_radius(tuple(jnp.asarray(b, theta.dtype) for b in bounds), log=not signed)
    if signed or theta.ndim <= 1:
        x = c + r * jnp.tanh((theta - c) / r)
        return x if signed else jnp.exp(x)
    S = jnp.tril(theta) + jnp.tril(theta, -1).T
    eye = jnp.eye(theta.shape[0], dtype=theta.dtype)
    K = _EXP_SYMMETRIC(c * eye + r * _TANH_SYMMETRIC((S - c * eye) / r))
    return 0.5 * (K + K.T)


def gains_of(controller: Controller, gains: Sequence[str]) -> dict[str, Array]:
    """The named gain arrays of a controller."""
    return {n: getattr(controller, n) for n in gains}


def with_gains(controller: Controller, values: dict[str, ArrayLike]) -> Controller:
    """A copy of `controller` with the named gain fields replaced (shapes kept; no re-validation,
    so it can be used under `jit`)."""
    names = tuple(values)
    return eqx.tree_at(
        lambda c: tuple(getattr(c, n) for n in names),
        controller,
        tuple(jnp.asarray(values[n], dtype=jnp.result_type(getattr(controller, n))) for n in names),
    )


def _check_free(controller: Controller, gains: tuple[str, ...], free: Sequence[str] | None) -> tuple[str, ...]:
    if free is None:
        return tuple(n for n in signed_fields(controller) if n in gains)
    free = tuple(free)
    unknown = [n for n in free if n not in gains]
    if unknown:
        raise ValueError(f"tune: free names {unknown}, which are not among the tuned gains {list(gains)}")
    return free


def _check_bounds(
    controller: Controller, gains: tuple[str, ...], free: tuple[str, ...], bounds: dict | None
) -> dict[str, tuple[Array, Array]]:
    """`bounds` (gain name -> `(low, high)`) checked against the tuned gains, as arrays of each
    gain's dtype (a vector gain's broadcast to its shape); a `ValueError` naming the gain and the
    values otherwise. Whether the starting gains lie inside is checked by `to_theta`."""
    if bounds is None:
        return {}
    if not isinstance(bounds, dict):
        raise ValueError(f"tune: bounds must be a dict of gain name -> (low, high); got {type(bounds).__name__}")
    out = {}
    for n, b in bounds.items():
        if n not in gains:
            raise ValueError(f"tune: bounds names {n!r}, which is not among the tuned gains {list(gains)}")
        if not (isinstance(b, tuple | list) and len(b) == 2):
            raise ValueError(f"tune: bounds[{n!r}] must be a pair (low, high); got {b!r}")
        try:
            lo, hi = (np.asarray(x, dtype=float) for x in b)
        except (TypeError, ValueError):
            raise ValueError(f"tune: bounds[{n!r}] must be a pair of numbers (low, high); got {b!r}") from None
        shape = np.shape(getattr(controller, n))
        matrix = n not in free and len(shape) == 2
        if matrix and (lo.ndim or hi.ndim):
            raise ValueError(
                f"tune: bounds[{n!r}] of a matrix gain bound its eigenvalues: low and high must be numbers; got {b!r}"
            )
        try:
            lo, hi = np.broadcast_to(lo, () if matrix else shape), np.broadcast_to(hi, () if matrix else shape)
        except ValueError:
            raise ValueError(f"tune: bounds[{n!r}] must broadcast to the shape {shape} of {n}; got {b!r}") from None
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"tune: bounds[{n!r}] must be finite; got low {lo.tolist()}, high {hi.tolist()}")
        if not np.all(lo < hi):
            raise ValueError(f"tune: bounds[{n!r}] must have low < high; got low {lo.tolist()}, high {hi.tolist()}")
        if n not in free and not np.all(lo > 0):
            raise ValueError(
                f"tune: bounds[{n!r}] must be positive (the gain {n} is tuned in log space); got low {lo.tolist()}"
            )
        dtype = jnp.result_type(getattr(controller, n))
        out[n] = (jnp.asarray(lo, dtype), jnp.asarray(hi, dtype))
    return out


def _check_gain_names(controller: Controller, gains: Sequence[str] | None) -> tuple[str, ...]:
    if not isinstance(controller, Controller):
        raise ValueError(f"tune: controller must be a scarajax Controller; got {type(controller).__name__}")
    gains = default_gains(controller) if gains is None else tuple(gains)
    if not gains:
        raise ValueError("tune: gains must name at least one field")
    for n in gains:
        v = getattr(controller, n, None)
        if not isinstance(v, jax.Array | np.ndarray):
            raise ValueError(f"tune: gains names {n!r}, which is not an array field of {type(controller).__name__}")
    if isinstance(controller, SlidingMode):
        phi = np.asarray(controller.boundary_layer)
        if not np.all(phi > 0):
            raise ValueError(
                "tune: SlidingMode with boundary_layer = 0 (pure sgn) has no usable gradient; "
                "tune its boundary-layer form (boundary_layer > 0; see scarajax.tuning)"
            )
    return gains


# --- rollouts ----------------------------------------------------------------------------------


def _batch_of(plant: ArmParams | ArrayLike) -> tuple[PyTree, int | None]:
    """The plant and its batch size (None for one arm)."""
    if isinstance(plant, ArmParams):
        shape = plant.batch_shape
    else:
        plant = jnp.asarray(plant)
        if plant.shape[-1:] != (7,):
            raise ValueError(f"tune: plant must be ArmParams or base parameters (..., 7); got shape {plant.shape}")
        shape = plant.shape[:-1]
    if len(shape) > 1:
        raise ValueError(f"tune: plant may have at most one batch axis; got batch shape {shape}")
    return plant, (shape[0] if shape else None)


def _stitch(segs: Trajectory) -> Trajectory:
    """Segments stacked on a leading axis (each with its start sample) -> one trajectory."""

    def cat(a):  # (n_seg, n+1, ...) -> (n_seg * n + 1, ...)
        body = a[:, :-1].reshape((a.shape[0] * (a.shape[1] - 1),) + a.shape[2:])
        return jnp.concatenate([body, a[-1, -1:]])

    return Trajectory(
        t=cat(segs.t),
        q=cat(segs.q),
        qd=cat(segs.qd),
        tau=cat(segs.tau),
        z=jax.tree.map(cat, segs.z),
        info=jax.tree.map(cat, segs.info),
        diverged=jnp.any(segs.diverged),
        solver_ok=jnp.all(segs.solver_ok),
        target=jax.tree.map(cat, segs.target),
        e=None if segs.e is None else cat(segs.e),
        e_measured=None if segs.e_measured is None else cat(segs.e_measured),
    )


def rollout(
    plant: ArmParams | Float[Array, "7"],
    controller: Controller,
    q0: Float[ArrayLike, "2"],
    qd0: Float[ArrayLike, "2"],
    run: RunConfig | None = None,
    *,
    truncate: int | None = None,
    **options,
) -> Trajectory:
    """One closed-loop run of one arm, as [`simulate`][], optionally in segments of `truncate`
    steps with the gradient stopped between them (truncated backpropagation; the forward run
    is the same). `run` (a [`RunConfig`][scarajax.simulation.RunConfig], or its fields as
    keywords) as for `simulate`; no sensor with `truncate`."""
    run = as_run(run, options, "rollout")
    if truncate is None:
        return simulate(plant, controller, q0, qd0, run)
    plant = check_plant(plant, "tune")
    n_steps, _, _, dt = run.horizon
    save_every = run.save_every
    if run.sensor is not None:
        raise ValueError("tune: truncate is supported in continuous mode only (no sensor)")
    if not (isinstance(truncate, int | np.integer) and 1 <= truncate <= n_steps):
        raise ValueError(f"tune: truncate must be an integer number of steps in [1, {n_steps}]; got {truncate!r}")
    if n_steps % truncate or truncate % save_every:
        raise ValueError(
            f"tune: truncate={truncate} must divide the {n_steps} steps and be a multiple of save_every={save_every}"
        )
    n_seg = n_steps // truncate
    span = truncate * dt
    q0, qd0 = jnp.asarray(q0), jnp.asarray(qd0)
    z0 = controller.init_state(q0, qd0)

    def segment(carry, k):
        q, qd, z = jax.lax.stop_gradient(carry)
        tr = simulate(plant, controller, q, qd, dataclasses.replace(run, t1=span), t0=k * span, z0=z)
        end = (tr.q[-1], tr.qd[-1], jax.tree.map(lambda a: a[-1], tr.z))
        return end, tr

    _, segs = jax.lax.scan(segment, (q0, qd0, z0), jnp.arange(n_seg, dtype=q0.dtype))
    return _stitch(segs)


def _reduce(losses: Array, risk: str, alpha: float) -> Array:
    if risk == "mean":
        return jnp.mean(losses)
    if risk == "max":
        return jnp.max(losses)
    k = max(1, math.ceil((1 - alpha) * losses.shape[0]))
    return jnp.mean(jax.lax.top_k(losses, k)[0])  # CVaR_alpha: mean of the worst k


def _check_risk(risk: str, alpha: float) -> None:
    if risk not in RISKS:
        raise ValueError(f"tune: risk must be one of {RISKS}; got {risk!r}")
    if not (0.0 <= alpha < 1.0):
        raise ValueError(f"tune: alpha must be in [0, 1); got {alpha!r}")


def _state_axes(q0, qd0, B):
    q0, qd0 = jnp.asarray(q0), jnp.asarray(qd0)
    if not jnp.issubdtype(q0.dtype, jnp.floating):
        q0 = q0.astype(jnp.result_type(float))
    qd0 = qd0.astype(q0.dtype)
    axes = []
    for name, x in (("q0", q0), ("qd0", qd0)):
        if x.shape == (2,):
            axes.append(None)
        elif B is not None and x.shape == (B, 2):
            axes.append(0)
        else:
            want = "(2,)" if B is None else f"(2,) or ({B}, 2)"
            raise ValueError(f"tune: {name} must have shape {want}; got {x.shape}")
    return q0, qd0, tuple(axes)


def batch_loss(
    controller: Controller,
    plant: ArmParams | ArrayLike,
    loss: Callable[[Trajectory], Array],
    q0: ArrayLike,
    qd0: ArrayLike,
    run: RunConfig | None = None,
    *,
    truncate: int | None = None,
    **options,
) -> Float[Array, "*B"]:
    """The loss of every plant of a batch (or of one plant) under `controller`: shape `(B,)`
    or `()`. Differentiable w.r.t. the controller; `run` (or its fields as keywords) as for
    `simulate`.

    A run that diverged or whose solver failed has a NaN loss, and a NaN gradient: the
    simulator freezes a diverged state where it left off, so the loss of what was saved is
    finite and often small, and would read as a good run (an optimizer would walk into the
    divergence). NaN, as in [`trajectory_metrics`][scarajax.metrics.trajectory_metrics], makes
    [`tune`][] skip the update and never pick those gains."""
    run = as_run(run, options, "batch_loss")
    plant, B = _batch_of(plant)
    q0, qd0, (ax_q, ax_qd) = _state_axes(q0, qd0, B)

    def one(p, x, v):
        traj = rollout(p, controller, x, v, run, truncate=truncate)
        failed = jnp.asarray(traj.diverged) | ~jnp.asarray(traj.solver_ok)
        return loss(traj) * jnp.where(failed, jnp.nan, 1.0)  # NaN value and NaN gradient

    if B is None:
        return one(plant, q0, qd0)
    return jax.vmap(one, in_axes=(0, ax_q, ax_qd))(plant, q0, qd0)


# --- the compiled steps, cached by structure --------------------------------------------------

# Compiled executables keyed by the structure of their inputs (see the module docstring).
# `jax.jit` caches by the identity of the function it wraps, and a closure built inside every
# call of `tune` is a new function each time, so it never hits; the steps below are
# module-level functions whose data (controller, plants, loss, run, optimizer state) are
# arguments, compiled ahead of time (to time the compilation) and kept here.
_CACHE_SIZE = 32
_COMPILED: collections.OrderedDict = collections.OrderedDict()
TRACES: collections.Counter = collections.Counter()
"""How many times each compiled step of this module has been traced (a step traced again is
a step compiled again): `TRACES["gradient"]`, `TRACES["linesearch"]`, `TRACES["losses"]`."""
COMPILE_SECONDS: collections.Counter = collections.Counter()
"""Where this module's compilations spent their time, summed over all of them: `"trace"`
(tracing the step and lowering it to XLA's input, wall seconds) and `"xla"` (XLA compiling
it), each also as process CPU seconds (`"trace_cpu"`, `"xla_cpu"`), which a shared machine's
load changes less."""


def clear_cache() -> None:
    """Forget this module's compiled tuning steps (JAX's own caches may still hold their traces
    and executables)."""
    _COMPILED.clear()


class _Same:
    """Compares equal to the very object it holds only (and keeps it alive while cached, so its
    id cannot be reused by another)."""

    __slots__ = ("obj",)

    def __init__(self, obj):
        self.obj = obj

    def __eq__(self, other):
        return isinstance(other, _Same) and other.obj is self.obj

    def __hash__(self):
        return id(self.obj)


def _fingerprint(x, seen: frozenset = frozenset()):
    """A hashable value equal for two static leaves that compute the same thing.

    An optax optimizer is a pair of closures, new objects at every `optax.adam(0.1)`; `jit`
    would tell them apart by identity and compile again. Two functions with the same code,
    globals, defaults and closure contents (compared the same way, recursively) behave the
    same, so they share a compiled step. Anything not understood here matches only itself.
    (No library offers this comparison; it is written here for that reason.)
    """
    if id(x) in seen:
        return ("cycle",)
    seen = seen | {id(x)}
    if x is None or isinstance(x, bool | int | float | complex | str | bytes | type | np.dtype):
        return (type(x), x)
    if isinstance(x, types.FunctionType):
        cells = []
        for cell in x.__closure__ or ():
            try:
                cells.append(_fingerprint(cell.cell_contents, seen))
            except ValueError:  # an empty cell
                cells.append(("empty",))
        glb = x.__globals__
        # the values of the data it reads from its module (a module-level function or class read
        # there is itself: compared by identity, not walked)
        read = tuple(
            (n, _Same(glb[n]) if callable(glb[n]) else _fingerprint(glb[n], seen))
            for n in _global_names(x.__code__)
            if n in glb
        )
        return (
            "function",
            x.__code__,
            _Same(glb),
            read,
            _fingerprint(x.__defaults__, seen),
            _fingerprint(x.__kwdefaults__, seen),
            tuple(cells),
        )
    if isinstance(x, functools.partial):
        return ("partial", _fingerprint(x.func, seen), _fingerprint(x.args, seen), _fingerprint(x.keywords, seen))
    if isinstance(x, tuple | list):
        return (type(x), tuple(_fingerprint(v, seen) for v in x))
    if isinstance(x, dict):
        return (type(x), tuple((_fingerprint(k, seen), _fingerprint(v, seen)) for k, v in x.items()))
    if isinstance(x, np.ndarray | jax.Array) and not isinstance(x, jax.core.Tracer) and x.size <= 10_000:
        a = np.asarray(x)
        return ("array", type(x), a.shape, a.dtype, a.tobytes())
    if isinstance(x, types.ModuleType | types.BuiltinFunctionType):
        return _Same(x)
    try:
        hash(x)
    except TypeError:
        return _Same(x)
    if type(x).__eq__ is object.__eq__:
        # compared by identity: its attributes too, so an object changed in place is not the
        # one that was compiled
        attrs = getattr(x, "__dict__", None)
        return (type(x), _Same(x), None if attrs is None else _fingerprint(dict(attrs), seen))
    return (type(x), x)


def _global_names(code: types.CodeType) -> tuple[str, ...]:
    """The global names a code object and the code nested in it (lambdas, comprehensions) read."""
    names = list(code.co_names)
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            names.extend(_global_names(c))
    return tuple(dict.fromkeys(names))


def _signature(fn: Callable, args: tuple):
    dynamic, static = eqx.partition(args, eqx.is_array)
    leaves, treedef = jax.tree.flatten(dynamic)
    static_leaves, static_def = jax.tree.flatten(static)
    avals = tuple(jax.typeof(jnp.asarray(x) if isinstance(x, np.ndarray) else x) for x in leaves)
    statics = tuple(_fingerprint(x) for x in static_leaves)
    return (fn, treedef, avals, static_def, statics, jax.config.jax_enable_x64)


def _compiled(fn: Callable, *args) -> tuple[Callable, float]:
    """`fn` compiled for `args` (from the cache when their structure was seen) and the seconds
    spent compiling now (0 on a cache hit)."""
    try:
        key = _signature(fn, args)
        hash(key)
    except TypeError:  # an unhashable static leaf: compile without caching
        key = None
    if key is not None and key in _COMPILED:
        _COMPILED.move_to_end(key)
        return _COMPILED[key], 0.0
    t, cpu = time.perf_counter(), time.process_time()
    lowered = eqx.filter_jit(fn).lower(*args)
    t_mid, cpu_mid = time.perf_counter(), time.process_time()
    compiled = lowered.compile()
    seconds = time.perf_counter() - t
    COMPILE_SECONDS.update(
        trace=t_mid - t, trace_cpu=cpu_mid - cpu, xla=time.perf_counter() - t_mid, xla_cpu=time.process_time() - cpu_mid
    )
    if key is not None:
        _COMPILED[key] = compiled
        while len(_COMPILED) > _CACHE_SIZE:
            _COMPILED.popitem(last=False)
    return compiled, seconds


class _Problem(eqx.Module):
    """What a tuning run evaluates: the controller (its tuned fields replaced by the
    parameters), the plants, the loss, the initial states and the run, and how the batch is
    reduced. Arrays are data; the names, the truncation and the reduction are structure."""

    controller: Controller
    plant: PyTree
    loss: Callable
    q0: Array
    qd0: Array
    run: RunConfig
    gains: tuple[str, ...] = eqx.field(static=True)
    free: tuple[str, ...] = eqx.field(static=True)
    truncate: int | None = eqx.field(static=True)
    risk: str = eqx.field(static=True)
    alpha: float = eqx.field(static=True)
    batched: bool = eqx.field(static=True)
    mode: str = eqx.field(static=True, default="reverse")
    bounds: dict[str, tuple[Array, Array]] = eqx.field(default_factory=dict)  # data: new bounds compile nothing


def _values(theta: dict[str, Array], free: Sequence[str], bounds: dict | None = None) -> dict[str, Array]:
    bounds = {} if bounds is None else bounds
    return {n: from_theta(v, bounds=bounds.get(n), signed=n in free) for n, v in theta.items()}


def _objective(theta: dict[str, Array], problem: _Problem) -> Array:
    c = with_gains(problem.controller, _values(theta, problem.free, problem.bounds))
    per = batch_loss(c, problem.plant, problem.loss, problem.q0, problem.qd0, problem.run, truncate=problem.truncate)
    return _reduce(per, problem.risk, problem.alpha) if problem.batched else per


def _effective(theta: dict[str, Array], free: Sequence[str]) -> dict[str, np.ndarray]:
    """Which entries of the parameters act on the gains: all of a vector's or a signed field's,
    the lower triangle of a matrix gain's log-Cholesky factor (`from_theta` ignores the rest)."""
    return {
        n: np.tril(np.ones(np.shape(v), bool)) if (n not in free and np.ndim(v) == 2) else np.ones(np.shape(v), bool)
        for n, v in theta.items()
    }


def parameter_count(
    controller: Controller, gains: Sequence[str] | None = None, free: Sequence[str] | None = None
) -> int:
    """The number of parameters [`tune`][] optimizes for these `gains` and `free` fields (the
    defaults as in `tune`): every entry of a scalar, vector or signed field, the lower triangle
    of a matrix gain (`n (n + 1) / 2`)."""
    gains = _check_gain_names(controller, gains)
    free = _check_free(controller, gains, free)
    shapes = {n: np.shape(getattr(controller, n)) for n in gains}
    return int(sum(m.sum() for m in _effective({n: np.zeros(s) for n, s in shapes.items()}, free).values()))


def _auto_mode(n_parameters: int, linesearch: bool, run: RunConfig) -> str:
    """`mode="auto"`: forward for a few parameters, unless a line search (reverse) or a reverse
    adjoint named in `run` rules it out."""
    forward_ok = not linesearch and (run.adjoint is None or isinstance(run.adjoint, diffrax.ForwardMode))
    return "forward" if forward_ok and n_parameters <= FORWARD_MAX_PARAMETERS else "reverse"


def _gradient(theta, problem):
    TRACES["gradient"] += 1
    if problem.mode == "forward":
        # one tangent per parameter that acts (not the ignored upper triangle of a matrix
        # gain's factor), batched: no reverse pass to trace, checkpoint or transpose
        flat, unravel = jax.flatten_util.ravel_pytree(theta)
        mask = np.concatenate([np.ravel(m) for m in jax.tree.leaves(_effective(theta, problem.free))])
        act = np.flatnonzero(mask)  # in ravel_pytree's order (the leaves of the dict)
        basis = jnp.zeros((act.size, flat.size), flat.dtype).at[np.arange(act.size), act].set(1.0)
        values, tangents = jax.vmap(lambda v: jax.jvp(lambda x: _objective(unravel(x), problem), (flat,), (v,)))(basis)
        value, g = values[0], unravel(jnp.zeros_like(flat).at[act].set(tangents))
    else:
        value, g = jax.value_and_grad(_objective)(theta, problem)
    return value, g, optax.tree.norm(g)


def _optimizer(optimizer, clip_norm):
    tx = optimizer if clip_norm is None else optax.chain(optax.clip_by_global_norm(clip_norm), optimizer)
    return optax.apply_if_finite(tx, max_consecutive_errors=10**9)


def _update(optimizer, clip_norm, g, opt_state, theta):
    updates, opt_state = _optimizer(optimizer, clip_norm).update(g, opt_state, theta)
    return optax.apply_updates(theta, updates), opt_state


def _linesearch_step(optimizer, theta, opt_state, value, g, problem):
    # one step of an optimizer whose update evaluates the loss (a line search): the value and
    # gradient at the new point come back in its state, and so does the number of evaluations
    TRACES["linesearch"] += 1
    updates, opt_state = optimizer.update(
        g, opt_state, theta, value=value, grad=g, value_fn=lambda th: _objective(th, problem)
    )
    finite = jnp.all(jnp.asarray([jnp.all(jnp.isfinite(u)) for u in jax.tree.leaves(updates)]))
    new_theta = jax.tree.map(lambda t, u: jnp.where(finite, t + u, t), theta, updates)
    new_value = optax.tree.get(opt_state, "value")
    new_g = optax.tree.get(opt_state, "grad")
    evaluations = optax.tree.get(opt_state, "num_linesearch_steps")
    return new_theta, opt_state, new_value, new_g, optax.tree.norm(new_g), evaluations


_LINESEARCH_STATES = (optax.ScaleByZoomLinesearchState, optax.ScaleByBacktrackingLinesearchState)


def _has_linesearch(opt_state) -> bool:
    nodes = jax.tree.leaves(opt_state, is_leaf=lambda x: isinstance(x, _LINESEARCH_STATES))
    return any(isinstance(x, _LINESEARCH_STATES) for x in nodes)


# --- tune ---------------------------------------------------------------------------------------


class TuneResult(eqx.Module):
    """The outcome of [`tune`][] or [`random_search`][].

    **Fields:** `controller` (with the best gains found), `gains` (name -> array),
    `loss_history (k,)` the reduced loss after each evaluation (for `tune`: at the initial
    gains and after every step; for `random_search`: the best so far after each batch),
    `rollouts_history (k,)` the closed-loop runs simulated up to each entry, `grad_norm_history`
    (the gradient norm before clipping at every step; empty for random search),
    `initial_loss`, `final_loss`, `rollouts`, `seconds` (wall time, compilation excluded),
    `compile_seconds`, `method`, `gains_history` (the gains of every entry of `loss_history`:
    for `tune` the iterate evaluated, for `random_search` the best so far), `seconds_history`
    (the wall time spent up to each entry), `mode` (for `tune`: `"forward"` or `"reverse"`,
    how the gradient was taken; empty for random search).
    """

    controller: Controller
    gains: dict[str, Array]
    loss_history: np.ndarray
    rollouts_history: np.ndarray
    grad_norm_history: np.ndarray
    initial_loss: float
    final_loss: float
    rollouts: int
    seconds: float
    compile_seconds: float
    method: str
    gains_history: tuple[dict[str, np.ndarray], ...] = ()
    seconds_history: np.ndarray = eqx.field(default_factory=lambda: np.zeros(0))
    mode: str = ""

    def as_dict(self) -> dict:
        """Plain-Python summary (for JSON)."""
        return dict(
            method=self.method,
            gains={k: np.asarray(v).tolist() for k, v in self.gains.items()},
            initial_loss=float(self.initial_loss),
            final_loss=float(self.final_loss),
            rollouts=int(self.rollouts),
            seconds=float(self.seconds),
            compile_seconds=float(self.compile_seconds),
            mode=self.mode,
            loss_history=[float(x) for x in self.loss_history],
            rollouts_history=[int(x) for x in self.rollouts_history],
            grad_norm_history=[float(x) for x in self.grad_norm_history],
        )


def tune(
    controller: Controller,
    plant: ArmParams | Float[ArrayLike, "*B 7"],
    loss: Callable[[Trajectory], Array],
    optimizer: optax.GradientTransformation,
    *,
    steps: int,
    q0: Float[ArrayLike, "*B 2"],
    qd0: Float[ArrayLike, "*B 2"] | None = None,
    run: RunConfig | None = None,
    gains: Sequence[str] | None = None,
    risk: str = "mean",
    alpha: float = 0.9,
    truncate: int | None = None,
    clip_norm: float | None = None,
    free: Sequence[str] | None = None,
    bounds: dict[str, tuple[ArrayLike, ArrayLike]] | None = None,
    max_rollouts: int | None = None,
    mode: str = "auto",
    progress: Callable[[int, float, float], None] | None = None,
    **options,
) -> TuneResult:
    r"""Tune a controller's gains by gradient descent through closed-loop rollouts.

    **Arguments:**
    - `controller`: the controller to tune (its current gains are the starting point; they
      must be positive / positive definite).
    - `plant`: the true arm (`ArmParams` or base parameters `(7,)`, e.g. an identified model),
      or a batch `(B,)` of them for robust tuning.
    - `loss`: `Trajectory -> scalar` for one run (see `scarajax.losses`).
    - `optimizer`: any optax optimizer (e.g. `optax.adam(0.05)`); it acts on the log-gains.
    - `steps`: optimizer steps; `q0`, `qd0`: initial state `(2,)`, or `(B, 2)` per plant
      (`qd0` default zero).
    - `run`: a [`RunConfig`][scarajax.simulation.RunConfig] (horizon `t1`, RK4 step `dt`,
      saving, `tau_max`, `sensor`, ...), or its fields as keywords (`t1=1.0, dt=1e-3`).
    - `gains`: the field names to tune (default [`default_gains`][]).
    - `risk`: how the batch's losses are reduced: `"mean"`, `"max"`, or `"cvar"` (mean of the
      worst `1 - alpha` fraction).
    - `truncate`: truncated backpropagation in segments of this many steps (see the module).
    - `clip_norm`: clip the gradient to this global norm.
    - `free`: the tuned fields optimized as they are, signed, without the positive
      parameterization (default [`signed_fields`][]: a feedforward's coefficients).
    - `bounds`: gain name -> `(low, high)`: the tuned gain stays between them, to rounding (a
      vector gain's entries, bounds broadcast to its shape; a matrix gain's eigenvalues, bounds
      numbers), through a smooth map of its parameters ([`from_theta`][]: a scaled `tanh` in
      the log-gain space, the plain one for a signed field). Positive for a gain tuned in log
      space; the starting gains must lie strictly inside. Bounds are data: other bounds of the
      same names compile nothing. Use them to keep gains the integrator resolves (see the
      README's tuning section: `Kd dt <= 0.5`, `Kp dt^2 <= 0.25` for computed torque).
    - `mode`: how the gradient is taken: `"reverse"` (backpropagation through the rollouts,
      diffrax's checkpointed adjoint: cost independent of the number of parameters),
      `"forward"` (one forward-mode tangent per parameter, batched, with diffrax's
      `ForwardMode` adjoint: the same gradient, no reverse pass to compile, a step growing
      with the parameter count; not with a line-search optimizer, whose search is reverse),
      or `"auto"` (default): forward for at most `FORWARD_MAX_PARAMETERS` parameters
      ([`parameter_count`][]) when neither a line search nor `run.adjoint` rules it out,
      else reverse (see `experiments/bench_tuning.py`). `result.mode` says which ran.
    - `max_rollouts`: stop early once this many closed-loop runs have been simulated (a
      line-search step may end past it: `rollouts` says how many were used).
    - `progress`: called as `progress(step, loss, grad_norm)` after every step.

    **Returns:** a [`TuneResult`][]; `result.controller` has the gains with the lowest loss
    seen (the last iterate is evaluated too).
    """
    gains = _check_gain_names(controller, gains)
    if not (isinstance(steps, int | np.integer) and steps >= 1):
        raise ValueError(f"tune: steps must be a positive integer; got {steps!r}")
    _check_risk(risk, alpha)
    if clip_norm is not None and not (np.isfinite(clip_norm) and clip_norm > 0):
        raise ValueError(f"tune: clip_norm must be positive; got {clip_norm!r}")
    if not isinstance(optimizer, optax.GradientTransformation):
        raise ValueError(f"tune: optimizer must be an optax GradientTransformation; got {type(optimizer).__name__}")
    if mode not in MODES:
        raise ValueError(f"tune: mode must be one of {MODES}; got {mode!r}")
    if max_rollouts is not None and (
        isinstance(max_rollouts, bool) or not (isinstance(max_rollouts, int | np.integer) and max_rollouts >= 1)
    ):
        raise ValueError(f"tune: max_rollouts must be a positive integer; got {max_rollouts!r}")
    plant, B = _batch_of(plant)
    if max_rollouts is not None and max_rollouts < (1 if B is None else B):
        raise ValueError(
            f"tune: max_rollouts={max_rollouts} is below one evaluation of the batch ({B} runs): nothing could be tuned"
        )
    qd0 = jnp.zeros_like(jnp.asarray(q0, dtype=jnp.result_type(float))) if qd0 is None else qd0
    run = as_run(run, options, "tune")  # validated before compiling

    free = _check_free(controller, gains, free)
    bounds = _check_bounds(controller, gains, free, bounds)
    theta0 = {
        n: to_theta(getattr(controller, n), n, bounds=bounds.get(n), signed=n in free).astype(
            getattr(controller, n).dtype
        )
        for n in gains
    }
    q0, qd0, _ = _state_axes(q0, qd0, B)  # checked (and cast) before compiling
    opt_state = optimizer.init(theta0)
    linesearch = _has_linesearch(opt_state)
    if mode == "auto":
        mode = _auto_mode(parameter_count(controller, gains, free), linesearch, run)
    if mode == "forward":
        if run.adjoint is not None and not isinstance(run.adjoint, diffrax.ForwardMode):
            raise ValueError(
                f"tune: mode='forward' needs run.adjoint None or diffrax.ForwardMode(); got {run.adjoint!r}"
            )
        run = dataclasses.replace(run, adjoint=diffrax.ForwardMode())
    problem = _Problem(
        controller, plant, loss, q0, qd0, run, gains, free, truncate, risk, float(alpha), B is not None, mode, bounds
    )
    runs = 1 if B is None else B
    theta = theta0
    if linesearch and mode == "forward":
        raise ValueError("tune: mode='forward' is not supported with a line-search optimizer (its search is reverse)")
    if linesearch and clip_norm is not None:
        raise ValueError("tune: clip_norm is not supported with a line-search optimizer (it scales its own steps)")
    grad_c, compile_s = _compiled(_gradient, theta, problem)
    if linesearch:
        value0 = jnp.zeros((), jnp.result_type(*jax.tree.leaves(theta)))  # stands for the loss when compiling
        step_c, more = _compiled(_linesearch_step, optimizer, theta, opt_state, value0, theta, problem)
    else:
        opt_state = _optimizer(optimizer, clip_norm).init(theta0)
        step_c, more = _compiled(_update, optimizer, clip_norm, theta, opt_state, theta)
    compile_s += more

    losses, grad_norms, thetas, rollouts, clock = [], [], [], [], []
    t_start = time.perf_counter()
    value, g, gnorm = grad_c(theta, problem)
    done = runs
    for k in range(int(steps)):
        losses.append(float(value))
        grad_norms.append(float(gnorm))
        thetas.append(theta)
        rollouts.append(done)
        clock.append(time.perf_counter() - t_start)
        if max_rollouts is not None and (done >= max_rollouts if linesearch else done + runs > max_rollouts):
            break
        if linesearch:
            theta, opt_state, value, g, gnorm, evaluations = step_c(optimizer, theta, opt_state, value, g, problem)
            done += runs * int(evaluations)
        else:
            theta, opt_state = step_c(optimizer, clip_norm, g, opt_state, theta)
            value, g, gnorm = grad_c(theta, problem)  # the new point's loss and gradient
            done += runs
        if progress is not None:
            progress(k + 1, losses[-1], grad_norms[-1])
    seconds = time.perf_counter() - t_start
    if len(thetas) == 0 or thetas[-1] is not theta:
        losses.append(float(value))  # the last iterate's loss, from the compiled step
        thetas.append(theta)
        rollouts.append(done)
        clock.append(seconds)

    finite = np.where(np.isfinite(losses), losses, np.inf)
    best = int(np.argmin(finite))
    best_gains = _values(thetas[best], free, bounds)
    return TuneResult(
        controller=with_gains(controller, best_gains),
        gains=best_gains,
        loss_history=np.asarray(losses),
        rollouts_history=np.asarray(rollouts),
        grad_norm_history=np.asarray(grad_norms),
        initial_loss=losses[0],
        final_loss=float(finite[best]),
        rollouts=int(done),
        seconds=seconds,
        compile_seconds=compile_s,
        method="gradient",
        gains_history=tuple({n: np.asarray(v) for n, v in _values(th, free, bounds).items()} for th in thetas),
        seconds_history=np.asarray(clock),
        mode=mode,
    )


def gradient_norm_vs_horizon(
    controller: Controller,
    plant: ArmParams | ArrayLike,
    loss: Callable[[Trajectory], Array],
    horizons: Sequence[float],
    *,
    q0: ArrayLike,
    qd0: ArrayLike | None = None,
    run: RunConfig | None = None,
    gains: Sequence[str] | None = None,
    truncate: int | None = None,
    verbose: bool = True,
    **options,
) -> dict[str, list[float]]:
    r"""The loss and the norm of its gradient w.r.t. the (log-)gains for each horizon `T`
    (one compilation per horizon); `run` (its `t1` replaced by each `T`) or its fields other
    than `t1` as keywords (`dt=...`) as for [`tune`][]. Printed as a table when `verbose`. A norm growing
    exponentially with `T` calls for `truncate` or `clip_norm` in [`tune`][]; one collapsing
    to zero means the loss has stopped seeing the gains (a shorter horizon or another loss).

    **Returns:** `dict(horizon=[...], loss=[...], grad_norm=[...])`.
    """
    gains = _check_gain_names(controller, gains)
    if "t1" in options:
        raise ValueError("gradient_norm_vs_horizon: the horizons replace t1; give dt and the other run options")
    func = "gradient_norm_vs_horizon"
    if run is None:
        runs = {T: as_run(None, dict(options, t1=T), func) for T in horizons}
    else:
        as_run(run, options, func)
        runs = {T: dataclasses.replace(run, t1=T) for T in horizons}
    plant, B = _batch_of(plant)
    qd0 = jnp.zeros_like(jnp.asarray(q0, dtype=jnp.result_type(float))) if qd0 is None else qd0
    theta0 = {n: to_theta(getattr(controller, n), n) for n in gains}
    out = dict(horizon=[], loss=[], grad_norm=[])
    for T in horizons:

        def objective(theta, T=T):
            c = with_gains(controller, {n: from_theta(v) for n, v in theta.items()})
            per = batch_loss(c, plant, loss, q0, qd0, runs[T], truncate=truncate)
            return jnp.mean(per)

        value, g = jax.jit(jax.value_and_grad(objective))(theta0)
        out["horizon"].append(float(T))
        out["loss"].append(float(value))
        out["grad_norm"].append(float(optax.tree.norm(g)))
    if verbose:
        note = "" if truncate is None else f"  truncate={truncate}"
        print(f"{'horizon s':>10s} {'loss':>12s} {'|grad|':>12s}{note}")
        for T, v, n in zip(out["horizon"], out["loss"], out["grad_norm"], strict=True):
            print(f"{T:10.3f} {v:12.4e} {n:12.4e}")
    return out


# --- random search --------------------------------------------------------------------------------


def _candidate_losses(values: dict[str, Array], problem: _Problem) -> Array:
    """The reduced loss of every candidate gain set (`values`: name -> `(n, *shape)`)."""
    TRACES["losses"] += 1

    def one(v):
        per = batch_loss(
            with_gains(problem.controller, v), problem.plant, problem.loss, problem.q0, problem.qd0, problem.run
        )
        return _reduce(per, problem.risk, problem.alpha) if problem.batched else per

    return jax.vmap(one)(values)


def _population_problem(controller, plant, loss, q0, qd0, run, names, risk, alpha) -> tuple[_Problem, int | None]:
    """The `_Problem` of a population method (`population_loss`, `random_search`) and the
    plant batch size: the fields `names` evaluated as they are, the batch reduced by `risk`;
    inputs checked."""
    _check_risk(risk, alpha)
    plant, B = _batch_of(plant)
    qd0 = jnp.zeros_like(jnp.asarray(q0, dtype=jnp.result_type(float))) if qd0 is None else qd0
    q0, qd0, _ = _state_axes(q0, qd0, B)
    return _Problem(controller, plant, loss, q0, qd0, run, names, (), None, risk, float(alpha), B is not None), B


def population_loss(
    controller: Controller,
    plant: ArmParams | Float[ArrayLike, "*B 7"],
    loss: Callable[[Trajectory], Array],
    values: dict[str, ArrayLike],
    *,
    q0: Float[ArrayLike, "*B 2"],
    qd0: Float[ArrayLike, "*B 2"] | None = None,
    run: RunConfig | None = None,
    risk: str = "mean",
    alpha: float = 0.9,
    **options,
) -> np.ndarray:
    """The loss of each of `n` candidate settings of a controller's fields, reduced over the
    plant batch by `risk`, in one batched run compiled once per structure (the cache of
    [`tune`][]; the values are data).

    `values` maps field names to arrays `(n, *field shape)` of the fields' values (gains as
    they are, not their parameters). For population methods (random search in a box of one's
    own, CMA-ES) and for judging tuned controllers on held-out arms. `run` (or its fields as
    keywords) as for [`tune`][].

    **Returns:** `(n,)` NumPy losses; NaN for a candidate with a diverged or failed run (see
    [`batch_loss`][]).
    """
    run = as_run(run, options, "population_loss")
    if not isinstance(values, dict) or not values:
        raise ValueError("population_loss: values must be a non-empty dict of field name -> (n, *shape) array")
    names = _check_gain_names(controller, tuple(values))
    values = {k: jnp.asarray(v, dtype=jnp.result_type(getattr(controller, k))) for k, v in values.items()}
    sizes = set()
    for k, v in values.items():
        want = jnp.shape(getattr(controller, k))
        if v.ndim != len(want) + 1 or v.shape[1:] != want:
            raise ValueError(f"population_loss: values[{k!r}] must have shape (n, *{want}); got {v.shape}")
        sizes.add(v.shape[0])
    if len(sizes) != 1:
        raise ValueError(f"population_loss: every value must have the same n; got {sorted(sizes)}")
    problem, _ = _population_problem(controller, plant, loss, q0, qd0, run, names, risk, alpha)
    evaluate, _ = _compiled(_candidate_losses, values, problem)
    return np.asarray(evaluate(values, problem))


def random_search(
    controller: Controller,
    plant: ArmParams | ArrayLike,
    loss: Callable[[Trajectory], Array],
    box: dict[str, tuple[float, float]],
    n: int,
    key: Array,
    *,
    q0: ArrayLike,
    qd0: ArrayLike | None = None,
    run: RunConfig | None = None,
    batch_size: int = 64,
    risk: str = "mean",
    alpha: float = 0.9,
    **options,
) -> TuneResult:
    """The gradient-free baseline: `n` gain sets drawn log-uniformly in `box`
    (name -> `(low, high)`, applied to every element of a scalar or vector gain), each
    evaluated on the plant (or the batch, reduced by `risk`), `batch_size` candidates per
    batched run. `run` (or its fields as keywords) as for [`tune`][]. Returns the best, with
    the best-so-far loss after each batch."""
    run = as_run(run, options, "random_search")
    if not box:
        raise ValueError("random_search: box must name at least one gain")
    names = _check_gain_names(controller, tuple(box))
    for nme in names:
        lo, hi = box[nme]
        if not (0 < lo <= hi and np.isfinite(hi)):
            raise ValueError(f"random_search: box[{nme!r}] must satisfy 0 < low <= high; got {box[nme]!r}")
        if np.ndim(getattr(controller, nme)) > 1:
            raise ValueError(f"random_search: gain {nme} is a matrix; only scalar and vector gains are sampled")
    if not (isinstance(n, int | np.integer) and n >= 1):
        raise ValueError(f"random_search: n must be a positive integer; got {n!r}")
    if not (isinstance(batch_size, int | np.integer) and batch_size >= 1):
        raise ValueError(f"random_search: batch_size must be a positive integer; got {batch_size!r}")
    problem, B = _population_problem(controller, plant, loss, q0, qd0, run, names, risk, alpha)
    dtype = jnp.result_type(float)

    def draw(k):
        out = {}
        for i, nme in enumerate(names):
            lo, hi = box[nme]
            shape = jnp.shape(getattr(controller, nme))
            u = jax.random.uniform(jax.random.fold_in(k, i), shape, dtype=dtype)
            out[nme] = jnp.exp(np.log(lo) + u * (np.log(hi) - np.log(lo))).astype(getattr(controller, nme).dtype)
        return out

    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))
    candidates = jax.vmap(draw)(keys)  # every candidate, drawn before the (cached) evaluation
    n_batches = -(-n // batch_size)
    pad = n_batches * batch_size - n
    if pad:
        candidates = jax.tree.map(lambda v: jnp.concatenate([v, jnp.repeat(v[-1:], pad, axis=0)]), candidates)
    first = jax.tree.map(lambda v: v[:batch_size], candidates)
    evaluate, compile_s = _compiled(_candidate_losses, first, problem)
    runs = 1 if B is None else B
    best_loss, best_values = np.inf, None
    history, rollouts, best_history, clock = [], [], [], []
    t_start = time.perf_counter()
    for b in range(n_batches):
        values = jax.tree.map(lambda v, b=b: v[b * batch_size : (b + 1) * batch_size], candidates)
        ls = np.asarray(evaluate(values, problem))
        valid = min(batch_size, n - b * batch_size)
        ls = np.where(np.isfinite(ls[:valid]), ls[:valid], np.inf)
        i = int(np.argmin(ls))
        if ls[i] < best_loss:
            best_loss = float(ls[i])
            best_values = {k: v[i] for k, v in values.items()}
        history.append(best_loss)
        rollouts.append(runs * (b * batch_size + valid))
        best_history.append({k: np.asarray(v) for k, v in (best_values or {}).items()})
        clock.append(time.perf_counter() - t_start)
    seconds = time.perf_counter() - t_start
    if best_values is None:
        raise ValueError("random_search: every candidate gave a non-finite loss")
    # the initial gains' loss, from the same compiled evaluation (the gains repeated over a
    # batch: no second compilation; not counted among the search's rollouts)
    start = jax.tree.map(lambda v: jnp.broadcast_to(v, (batch_size, *jnp.shape(v))), gains_of(controller, names))
    initial = float(np.asarray(evaluate(start, problem))[0])
    return TuneResult(
        controller=with_gains(controller, best_values),
        gains=best_values,
        loss_history=np.asarray(history),
        rollouts_history=np.asarray(rollouts),
        grad_norm_history=np.zeros(0),
        initial_loss=initial,
        final_loss=best_loss,
        rollouts=runs * n,
        seconds=seconds,
        compile_seconds=compile_s,
        method="random_search",
        gains_history=tuple(best_history),
        seconds_history=np.asarray(clock),
    )
