r"""Output-error identification: the multiple-shooting fit of the base parameters to the
measured angles, simulating the logged torque through the model (structured
Levenberg-Marquardt, with a Kalman whitener for torque noise entering as an input
disturbance), and its uncertainty.

[`identify`][scarajax.identification.identify] and
[`fit_output_error`][scarajax.identification.fit_output_error] call [`output_error_fit`][] and
judge its result; this module holds the numerics only. See the identification module's
docstring for the method and its standard errors.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import types
from collections.abc import Callable, Iterator

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._programs import NO_AHEAD, Ahead, compile_ahead, lower_and_compile, placeholders
from .diagnostics import floor_variance
from .dynamics import forward_dynamics
from .params import consistent_from_theta, theta_from_consistent


def _chunk_plan(steps: int, chunk: int) -> list[int]:
    """The chunk lengths: the largest divisor of `steps` not above `chunk` (every chunk the same
    compiled program) when it is at least half of `chunk`, else chunks of `chunk` and one of the
    remainder (two programs, rather than `steps` one-iteration chunks for a prime `steps`)."""
    k = max(k for k in range(1, min(chunk, steps) + 1) if steps % k == 0)
    if 2 * k >= min(chunk, steps):
        return [k] * (steps // k)
    return [chunk] * (steps // chunk) + ([steps % chunk] if steps % chunk else [])


@eqx.filter_jit
def _run_chunk(body, carry, length: int):
    return jax.lax.scan(lambda c, _: body(c), carry, length=length)


def _strong(x):
    """A number or array as a strongly typed JAX array (the carry of every chunk the same type)."""
    if not eqx.is_array_like(x):
        return x
    x = jnp.asarray(x)
    return jnp.asarray(x, x.dtype)


def iterate(body: Callable, carry, steps: int, *, chunk: int | None = None, progress: Callable | None = None):
    """`steps` iterations of `carry, (cost, step, out) = body(carry)`; returns the last carry
    and the stacked `(cost, step, out)` of the iterations (`cost`, `step`: scalars each).

    The one loop of every iterative fit ([`minimize`][], output error's Levenberg-Marquardt):

    - `chunk=None`: one `lax.scan`; traceable (jit or `jax.vmap` the caller), no progress.
    - `chunk=K`: driven from Python on concrete values. One compiled program runs `k`
      iterations (`k` the largest divisor of `steps` at most `K`, so one program serves every
      chunk; where that divisor is below `K / 2`, chunks of `K` and one of the remainder: two
      programs) and returns its carry; between chunks Python calls `progress(i, cost, step)` for
      each of the chunk's iterations (1-based). No host callback enters the compiled program,
      which the persistent compilation cache would refuse to store. A `body` that is a plain
      function is closure-converted (its closed-over arrays become arguments of the program,
      not constants in it); an `eqx.Module` body keeps its compiled chunk across calls.

    The iterations are the same either way; with `chunk`, a `progress` only watches them (the
    results are bit-identical with and without it).
    """
    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
        raise ValueError(f"iterate: steps must be an integer >= 1; got steps={steps!r}")
    if chunk is None:
        if progress is not None:
            raise ValueError(f"iterate: progress is called between chunks: give chunk; got progress={progress!r}")
        return jax.lax.scan(lambda c, _: body(c), carry, length=steps)
    if isinstance(chunk, bool) or not isinstance(chunk, int | np.integer) or chunk < 1:
        raise ValueError(f"iterate: chunk must be an integer >= 1 or None; got chunk={chunk!r}")
    if progress is not None and not callable(progress):
        raise ValueError(f"iterate: progress must be a function or None; got progress={progress!r}")
    plan = _chunk_plan(int(steps), int(chunk))
    carry = jax.tree.map(_strong, carry)
    if isinstance(body, types.FunctionType) and body.__closure__:
        body = eqx.filter_closure_convert(body, carry)
    outs, done = [], 0
    for k in plan:
        carry, out = _run_chunk(body, carry, k)
        outs.append(out)
        if progress is not None:
            costs, moves = jax.device_get(out[:2])
            for j in range(k):
                progress(done + j + 1, float(costs[j]), float(moves[j]))
        done += k
    return carry, jax.tree.map(lambda *xs: jnp.concatenate(xs), *outs)


class _OptaxStep(eqx.Module):
    """One iteration of an optax optimizer on `loss` (a pytree: an `eqx.Module`, or a
    closure-converted function)."""

    loss: Callable
    optimizer: optax.GradientTransformationExtraArgs = eqx.field(static=True)
    line_search: bool = eqx.field(static=True)

    def __call__(self, carry):
        x, state = carry
        if self.line_search:
            value, grad = optax.value_and_grad_from_state(self.loss)(x, state=state)
        else:
            value, grad = jax.value_and_grad(self.loss)(x)
        updates, state = self.optimizer.update(grad, state, x, value=value, grad=grad, value_fn=self.loss)
        return (optax.apply_updates(x, updates), state), (value, optax.tree_utils.tree_norm(updates), None)


def minimize(loss, x0, optimizer, steps: int, *, chunk: int | None = None, progress: Callable | None = None):
    """Run an optax optimizer for `steps` iterations (through [`iterate`][]); returns (x, losses).

    Line-search optimizers (L-BFGS) get the value and the objective through optax's extra
    arguments and reuse the value and gradient they stored; others simply ignore them.
    `chunk=None`: one `lax.scan` (traceable). `chunk=K`: driven from Python in chunks of at
    most `K` iterations, `progress(k, value, step)` called between them for each iteration `k`
    (1-based) with the loss before it and the norm of its update.
    """
    optimizer = optax.with_extra_args_support(optimizer)
    state0 = optimizer.init(x0)
    line_search = bool(optax.tree_utils.tree_get_all_with_path(state0, "value"))
    if chunk is not None and isinstance(loss, types.FunctionType) and loss.__closure__:
        loss = eqx.filter_closure_convert(loss, x0)  # its closed-over arrays: arguments of the chunk
    (x, _), (losses, _, _) = iterate(
        _OptaxStep(loss, optimizer, line_search), (x0, state0), steps, chunk=chunk, progress=progress
    )
    return x, losses


def _savgol_smoothing_weights(window: int, order: int) -> np.ndarray:
    """Centre-row Savitzky-Golay smoothing weights (NumPy, for shapes fixed at trace time)."""
    h = window // 2
    u = (np.arange(window) - h) / max(h, 1)
    A = u[:, None] ** np.arange(order + 1)
    return (A @ np.linalg.pinv(A))[h]


# a call of its own (jit), so that JAX traces it once and transforms that trace (its JVP and
# batched forms are cached) instead of tracing the RK4 stages anew in every residual,
# linearization and noise-response program of the fit: measured on the demo's quick log
# (`identify(ds, "output_error")`, persistent cache warm), tracing 21.2 -> 9.6 s, the warm
# call 12.8 -> 7.6 s, results bit-identical and the compiled fit as fast
@functools.partial(jax.jit, static_argnums=(5, 6))
def _rk4_step(a, q, v, u0, u1, dt, torque_hold):
    """One sample interval: `_substeps(dt)` classical RK4 steps, the torque held (`"zoh"`) or
    interpolated linearly from `u0` to `u1` (`"sample"`). Several substeps keep a coarse log
    (100 Hz) from adding the integrator's error to the fit."""
    k = _substeps(dt)
    h = dt / k

    def substep(i, state):
        q, v = state
        if torque_hold == "zoh":
            ua = um = ue = u0
        else:
            ua, um, ue = (u0 + (u1 - u0) * (i + c) / k for c in (0.0, 0.5, 1.0))
        a1 = forward_dynamics(a, q, v, ua)
        v2 = v + 0.5 * h * a1
        a2 = forward_dynamics(a, q + 0.5 * h * v, v2, um)
        v3 = v + 0.5 * h * a2
        a3 = forward_dynamics(a, q + 0.5 * h * v2, v3, um)
        v4 = v + h * a3
        a4 = forward_dynamics(a, q + h * v3, v4, ue)
        return q + h / 6 * (v + 2 * v2 + 2 * v3 + v4), v + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)

    if k == 1:
        return substep(0, (q, v))
    return jax.lax.fori_loop(0, k, substep, (q, v))


OE_SEGMENT_SECONDS = 0.2  # output error's default shooting-segment length


def default_segment(dt: float) -> int:
    """Samples per output-error segment by default: 0.2 s worth, at least 20."""
    return max(20, int(round(OE_SEGMENT_SECONDS / float(dt))))


OE_MAX_STEP = 1e-3  # s: output error's integration step at most (substeps per sample interval)


def _substeps(dt: float) -> int:
    return max(1, int(np.ceil(float(dt) / OE_MAX_STEP - 1e-9)))


RESIDUAL_MODELS = ("input_noise", "white")
TORQUE_HOLDS = ("zoh", "sample")


def widest_window(n: int) -> int:
    """Output error's default Savitzky-Golay window for the segments' initial states: odd, at
    most 51 samples and a fifth of the log, at least 7."""
    return max(7, min(51, n // 5) - 1 + min(51, n // 5) % 2)


class OutputErrorOptions(eqx.Module):
    r"""How output error fits a log: one settings object shared by
    [`identify`][scarajax.identification.identify] (`method="output_error"`),
    [`fit_output_error`][scarajax.identification.fit_output_error] and [`output_error_fit`][].

    **Fields** (all static: a change compiles a new fit):
    - `window, order`: the Savitzky-Golay filter giving the segments' initial states (default
      window: [`widest_window`][] of the log, order 3).
    - `segment`: samples per shooting segment (default [`default_segment`][], 0.2 s worth).
    - `optimizer`: `None` for the structured Levenberg-Marquardt (the module docstring), or an
      optax optimizer on the same objective.
    - `steps`: its iterations (default 10; with the input-noise model, half are spent on the
      white model first).
    - `torque_hold`: `"zoh"` or `"sample"` (how the logged torque acted); `None` until a caller
      resolves it from the log ([`output_error_fit`][] needs it given).
    - `physical`: keep the estimate physically consistent.
    - `residual_model`: `"input_noise"` (default) or `"white"` (the module docstring).
    - `progress`: `None` (default), or a function `progress(iteration, steps, cost, step)`
      called from Python after each iteration of a fit run by [`output_error_fit_jit`][] (the
      iterations run in compiled chunks, [`iterate`][], and the hook is called between them,
      so no host callback enters the compiled fit and its results are the same with or
      without it): the iteration (1-based, counted over both phases of the input-noise
      model), the number of iterations, the objective before the iteration (its whitening
      changes between the phases) and the norm of the step taken in the scaled unknowns (0
      for a rejected Levenberg-Marquardt step). [`reporting_progress`][] sets it for the fits
      inside a block (how `scarajax identify` prints its progress). The pure
      [`output_error_fit`][] refuses it.
    """

    window: int | None = eqx.field(static=True, default=None)
    order: int = eqx.field(static=True, default=3)
    segment: int | None = eqx.field(static=True, default=None)
    optimizer: optax.GradientTransformation | None = eqx.field(static=True, default=None)
    steps: int = eqx.field(static=True, default=10)
    torque_hold: str | None = eqx.field(static=True, default=None)
    physical: bool = eqx.field(static=True, default=False)
    residual_model: str = eqx.field(static=True, default="input_noise")
    progress: Callable | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        def positive_int(name, value, least):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least:
                raise ValueError(f"OutputErrorOptions: {name} must be an integer >= {least}; got {name}={value!r}")

        if self.window is not None:
            positive_int("window", self.window, 3)
        positive_int("order", self.order, 1)
        if self.window is not None and (self.window % 2 == 0 or self.window <= self.order):
            raise ValueError(
                f"OutputErrorOptions: window must be odd and larger than order; got window={self.window}, "
                f"order={self.order}"
            )
        if self.segment is not None:
            positive_int("segment", self.segment, 3)
        positive_int("steps", self.steps, 1)
        if self.torque_hold is not None and self.torque_hold not in TORQUE_HOLDS:
            raise ValueError(f"OutputErrorOptions: torque_hold must be one of {TORQUE_HOLDS}; got {self.torque_hold!r}")
        if self.residual_model not in RESIDUAL_MODELS:
            raise ValueError(
                f"OutputErrorOptions: residual_model must be one of {RESIDUAL_MODELS}; got {self.residual_model!r}"
            )
        if not isinstance(self.physical, bool | np.bool_):
            raise ValueError(f"OutputErrorOptions: physical must be True or False; got {self.physical!r}")
        if self.progress is not None and not callable(self.progress):
            raise ValueError(f"OutputErrorOptions: progress must be a function or None; got {self.progress!r}")


class _Shooting(eqx.Module):
    """One log cut into `S` shooting segments of `L` samples: the measured angles, the logged
    torque at each sample and the next, and the scalings of the unknowns (the parameters `xa`
    and each segment's initial state `z = [q, qd / v_scale]`)."""

    qs: jax.Array  # (S, L, 2)
    taus: jax.Array  # (S, L, 2)
    tau_next: jax.Array  # (S, L, 2)
    a_scale: jax.Array  # (7,)
    v_scale: jax.Array  # (2,)
    dt: float = eqx.field(static=True)
    torque_hold: str = eqx.field(static=True)
    physical: bool = eqx.field(static=True)

    def to_a(self, xa):
        return consistent_from_theta(xa) if self.physical else xa * self.a_scale

    def segment_residual(self, xa, z, tau_s, tau_next_s, q_s):
        a = self.to_a(xa)

        def step(state, u):
            qq, vv = state
            return _rk4_step(a, qq, vv, u[0], u[1], self.dt, self.torque_hold), qq

        _, qsim = jax.lax.scan(step, (z[:2], z[2:] * self.v_scale), (tau_s, tau_next_s))
        return qsim - q_s  # (L, 2): the angle at each sample, before its interval

    def residuals(self, xa, z):
        return jax.vmap(self.segment_residual, in_axes=(None, 0, 0, 0, 0))(xa, z, self.taus, self.tau_next, self.qs)

    def linearize(self, xa, z):
        def one(zs, tau_s, tau_next_s, q_s):
            f = lambda xa, zs: (self.segment_residual(xa, zs, tau_s, tau_next_s, q_s),) * 2  # noqa: E731
            (Ja, Jz), r = jax.jacfwd(f, argnums=(0, 1), has_aux=True)(xa, zs)
            return r, Ja, Jz

        return jax.vmap(one)(z, self.taus, self.tau_next, self.qs)  # (S, L, 2), (S, L, 2, 7), (S, L, 2, 4)


class _JointWhite(eqx.Module):
    """Per-joint weights `w (2,)` (white angle noise) applied to `(S, L, 2, ...)` arrays."""

    w: jax.Array

    def __call__(self, X):
        return X * self.w.reshape((1, 1, 2) + (1,) * (X.ndim - 3))


def _white_of(r):
    """Per-joint weights from the residual (white angle noise)."""
    return _JointWhite(1.0 / jnp.sqrt(floor_variance(jnp.mean(r**2, axis=(0, 1)))))


def _normal_equations(r, Ja, Jz, white):
    X = white(jnp.concatenate([r[..., None], Ja, Jz], axis=-1))  # one pass for all 12 columns
    rw, Jaw, Jzw = X[..., 0], X[..., 1:8], X[..., 8:]
    Haa = jnp.einsum("slji,sljk->ik", Jaw, Jaw)
    Haz = jnp.einsum("slji,sljk->sik", Jaw, Jzw)
    Hzz = jnp.einsum("slji,sljk->sik", Jzw, Jzw)
    ga = jnp.einsum("slji,slj->si", Jaw, rw)  # per segment
    gz = jnp.einsum("slji,slj->si", Jzw, rw)
    return (Haa, Haz, Hzz, ga, gz), jnp.sum(rw**2)


def _eliminate(Haa, Haz, Hzz, ga, gz):
    """Schur complement on the parameters after eliminating every segment's state."""
    X = jnp.linalg.solve(Hzz, jnp.concatenate([jnp.swapaxes(Haz, 1, 2), gz[..., None]], axis=2))
    Sc = Haa - jnp.einsum("sik,skj->ij", Haz, X[..., :7])
    g_seg = ga - jnp.einsum("sik,sk->si", Haz, X[..., 7])
    return Sc, g_seg, X


def _lm_step(H, lam, b):
    Haa, Haz, Hzz, ga, gz = H
    dtype = Haa.dtype
    eye4, eye7 = jnp.eye(4, dtype=dtype), jnp.eye(7, dtype=dtype)
    dz_ = jnp.diagonal(Hzz, axis1=1, axis2=2)
    Hzz_d = Hzz + lam * (dz_ + 1e-12 * jnp.max(dz_, axis=1, keepdims=True))[:, :, None] * eye4
    Haa_d = Haa + lam * (jnp.diag(Haa) + 1e-12 * jnp.max(jnp.diag(Haa))) * eye7
    Sc, g_seg, X = _eliminate(Haa_d, Haz, Hzz_d, ga, gz)
    da = -jnp.linalg.solve(Sc, g_seg.sum(axis=0) - b)
    dz = -(X[..., 7] + jnp.einsum("skj,j->sk", X[..., :7], da))
    return da, dz


class _LMIteration(eqx.Module):
    """One Levenberg-Marquardt iteration (Marquardt's diagonal scaling) on the score equation
    J^T W^T W r = b; `white=None`: per-joint weights re-estimated at each iteration. The carry
    is `(xa, z, lam)`; reports the objective before the iteration and the norm of the step
    taken (0 when rejected), with the residual RMS per joint and whether it was accepted."""

    pb: _Shooting
    white: Callable | None
    b: jax.Array

    def __call__(self, carry):
        pb, b = self.pb, self.b
        xa, z, lam = carry
        r, Ja, Jz = pb.linearize(xa, z)
        white = _white_of(r) if self.white is None else self.white
        H, loss = _normal_equations(r, Ja, Jz, white)
        da, dz = _lm_step(H, lam, b)
        # accept when the objective whose stationary point solves the score equation decreases
        loss_new = jnp.sum(white(pb.residuals(xa + da, z + dz)) ** 2) - 2 * b @ da
        ok = jnp.isfinite(loss_new) & (loss_new < loss)
        moved = jnp.where(ok, jnp.sqrt(jnp.sum(da**2) + jnp.sum(dz**2)), 0.0)
        xa, z = jnp.where(ok, xa + da, xa), jnp.where(ok, z + dz, z)
        lam = jnp.clip(jnp.where(ok, lam / 3, lam * 4), 1e-12, 1e12)
        return (xa, z, lam), (loss, moved, (jnp.sqrt(jnp.mean(r**2, axis=(0, 1))), ok))


class _FirstOrderLoss(eqx.Module):
    """The objective of the score equation with the whitening fixed, from the start `xa0`."""

    pb: _Shooting
    white: Callable
    b: jax.Array
    xa0: jax.Array

    def __call__(self, x):
        return (jnp.sum(self.white(self.pb.residuals(x["a"], x["z"])) ** 2) - 2 * self.b @ (x["a"] - self.xa0)) / (
            self.pb.qs.size
        )


OE_CHUNK = 1  # output error's iterations per compiled chunk when driven from Python (see `_Drive`)


class _Drive:
    """How a fit's stages run. `chunk=None`: inside the caller's trace, the fit one program
    (`output_error_fit`). `chunk=K`: driven from Python, each stage (preparation, the noise
    model, the uncertainty) its own compiled program and the iterations in chunks of
    `iterate`, `progress(iteration, total, cost, step)` called between them. Output
    error's chunk is one iteration (`OE_CHUNK`): each is a simulation of the whole log with
    its Jacobians (tens of ms on a 2 s log at 1 kHz, seconds on a minute's), which the
    dispatch of a chunk adds next to nothing to, and each then reports as it ends."""

    def __init__(self, chunk: int | None = None, progress: Callable | None = None, total: int = 0):
        self.chunk, self.progress, self.total = chunk, progress, total

    def stage(self, f):
        return f if self.chunk is None else _compiled(f)

    def hook(self, done: int) -> Callable | None:
        return _phase_progress(self.progress, done, self.total)

    def ahead(self, pb: _Shooting, x0a, z0, noise, o: OutputErrorOptions) -> dict[str, Ahead]:
        """The later stages' programs compiled in background threads while the first phase
        runs (driven from Python only; a pure fit is one program): their arguments' shapes
        are known from the start `(x0a, z0)` (every iterate has its shape, and the carry of
        every chunk is strongly typed, as `iterate` makes it)."""
        if self.chunk is None:
            return {}
        steps, dtype = o.steps, x0a.dtype
        xa, z = jax.tree.map(_strong, (x0a, z0))
        history = jnp.zeros((steps, 2), dtype), jnp.zeros(steps, bool)
        if o.residual_model == "white":
            return dict(finish=compile_ahead(lambda: lower_and_compile(_compiled(_finish_white), pb, xa, z, *history)))

        def white1():  # the shape of the noise model's whitening (its filter alone traced: cheap)
            kalman = _kalman_whitener(
                _segment_linearization_fn(pb.to_a, pb.dt, pb.torque_hold, pb.v_scale), *noise, pb.qs.dtype
            )
            return placeholders(eqx.filter_eval_shape(kalman, xa, z, pb.taus, pb.tau_next))

        b = jnp.zeros(7, dtype)

        def phase2():
            carry = jax.tree.map(_strong, (xa, z, jnp.asarray(1e-3, dtype)))
            for k in sorted(set(_chunk_plan(steps // 2, self.chunk))):  # its chunks' lengths
                lower_and_compile(_run_chunk, _LMIteration(pb, white1(), b), carry, k)

        work = dict(
            noise_model=compile_ahead(lambda: lower_and_compile(_compiled(_noise_model), pb, xa, z, noise)),
            finish=compile_ahead(
                lambda: lower_and_compile(
                    _compiled(_finish_input_noise),
                    pb,
                    xa,
                    z,
                    b,
                    white1(),
                    _uncertainty_placeholder(dtype),
                    xa,
                    z,
                    *history,
                )
            ),
        )
        if o.optimizer is None and steps // 2 >= 1:  # an optax optimizer's steps are compiled where they are first run
            work["phase2"] = compile_ahead(phase2)
        return work


@functools.cache
def _compiled(f):
    return eqx.filter_jit(f)


def _white_at(pb: _Shooting, xa, z):
    return _white_of(pb.residuals(xa, z))


def _solve(pb: _Shooting, optimizer, xa, z, white, b, n_steps, drive: _Drive, done: int):
    """`n_steps` iterations from `(xa, z)` of the score equation with the whitening `white`
    (`None`: per-joint weights from the residual, re-estimated by Levenberg-Marquardt; an
    optax `optimizer` keeps those of the start). Returns `(xa, z, rms (n, 2), accepted (n,))`."""
    if optimizer is None:
        carry = (xa, z, jnp.asarray(1e-3, xa.dtype))
        (xa, z, _), (_, _, (rms, ok)) = iterate(
            _LMIteration(pb, white, b), carry, n_steps, chunk=drive.chunk, progress=drive.hook(done)
        )
        return xa, z, rms, ok
    white = drive.stage(_white_at)(pb, xa, z) if white is None else white
    loss = _FirstOrderLoss(pb, white, b, xa)
    x, losses = minimize(loss, dict(a=xa, z=z), optimizer, n_steps, chunk=drive.chunk, progress=drive.hook(done))
    rms = jnp.broadcast_to(jnp.sqrt(jnp.abs(losses))[:, None], (n_steps, 2))
    return x["a"], x["z"], rms, jnp.ones(n_steps, bool)


def _phase_progress(progress: Callable | None, done: int, steps: int) -> Callable | None:
    """The hook of one phase of the fit: its iteration `k` reported as `done + k` of `steps`."""
    if progress is None:
        return None

    def report(k, cost, step):
        progress(done + int(k), steps, float(cost), float(step))

    return report


def _uncertainty(pb: _Shooting, xa, z, white, b, lin=None):
    """Schur complement of the undamped normal equations at the estimate; segments as
    independent clusters (sandwich); too few segments for a 7x7 estimate: Gauss-Newton.
    `lin`: `pb.linearize(xa, z)` when the caller has it."""
    S = pb.qs.shape[0]
    r, Ja, Jz = pb.linearize(xa, z) if lin is None else lin
    (Haa, Haz, Hzz, ga, gz), wss = _normal_equations(r, Ja, Jz, white)
    Sc, g_seg, _ = _eliminate(Haa, Haz, Hzz, ga, gz)
    Sc_inv = jnp.linalg.inv(Sc)
    cov_gn = wss / max(r.size - 7 - 4 * S, 1) * Sc_inv
    g_c = g_seg - b / S
    # the jackknife (CR3) correction of the cluster sandwich: each segment's score is taken
    # as if its own data were left out of the fit, g_s <- (I - Sc_s Sc^-1)^-1 g_s, with
    # Sc_s its block of the Schur complement (a fit with a few dozen segments otherwise
    # leaves their scores too small: the standard errors came out 10-20 % low)
    Jaw = white(Ja)  # the whitening acts column by column
    Haa_s = jnp.einsum("slji,sljk->sik", Jaw, Jaw)
    Sc_s = Haa_s - jnp.einsum("sik,skj->sij", Haz, jnp.linalg.solve(Hzz, jnp.swapaxes(Haz, 1, 2)))
    lev = jnp.eye(7, dtype=xa.dtype)[None] - jnp.einsum("sij,jk->sik", Sc_s, Sc_inv)
    g_c = jnp.linalg.solve(lev, g_c[..., None])[..., 0]
    meat = g_c.T @ g_c * ((S - 1) / S)
    cov_x = Sc_inv @ meat @ Sc_inv if S >= 15 else cov_gn
    Jt = jax.jacfwd(pb.to_a)(xa)
    return dict(
        cov=Jt @ cov_x @ Jt.T,
        cov_gn=Jt @ cov_gn @ Jt.T,
        rms=jnp.sqrt(jnp.mean(r**2, axis=(0, 1))),
        wrms=jnp.sqrt(wss / max(r.size - 7 - 4 * S, 1)),
    )


_INPUT_NOISE_GUARD = 1.25  # the input-noise fit may leave at most this much more angle residual


def _prepare(ds, a_start, qd_log, *, dt: float, options: OutputErrorOptions):
    """The log cut into shooting segments, the scaled start `x0a`, the segments' initial
    states `z0 (S, 4)`, and (input-noise model) the torque and angle noise variances."""
    from .filtering import differentiate

    o = options
    q_meas = jnp.asarray(ds.q)
    tau = jnp.asarray(ds.tau)
    n = q_meas.shape[0]
    window = widest_window(n) if o.window is None else o.window
    segment = default_segment(dt) if o.segment is None else o.segment
    L = int(min(segment, n))
    if L < 3:
        raise ValueError(f"identify: segment must be at least 3 samples; got {segment}")
    S = n // L
    used = S * L
    q_s, qd_f, qdd_f = differentiate(ds.t, q_meas, window=window, order=o.order, uniform_rtol=1e-3)
    qd_init = qd_f if qd_log is None else jnp.asarray(qd_log)
    v_scale = jnp.maximum(jnp.std(qd_init, axis=0), 1e-3)
    pb = _Shooting(
        qs=q_meas[:used].reshape(S, L, 2),
        taus=tau[:used].reshape(S, L, 2),
        tau_next=jnp.concatenate([tau[1 : used + 1], tau[used - 1 : used]])[:used].reshape(S, L, 2),
        a_scale=jnp.where(jnp.abs(a_start) > 0, jnp.abs(a_start), 1.0),
        v_scale=v_scale,
        dt=dt,
        torque_hold=o.torque_hold,
        physical=o.physical,
    )
    z0 = jnp.concatenate([q_s[:used:L], qd_init[:used:L] / v_scale], axis=1)  # (S, 4) segment initial states
    x0a = theta_from_consistent(a_start) if o.physical else a_start / pb.a_scale
    if o.residual_model == "white":
        return pb, x0a, z0, None
    h = window // 2
    # the white part of the logged torque, its sensor noise, from the second differences
    # (E (e_{k+1} - 2 e_k + e_{k-1})^2 = 6 s_e^2; a smooth torque adds next to nothing)
    s_e2 = floor_variance(jnp.mean((tau[2:] - 2 * tau[1:-1] + tau[:-2]) ** 2, axis=0) / 6)
    # the angle noise: what the smoothing filter removes, E (q - smooth q)^2 = (1 - c0) s_q^2
    c0 = _savgol_smoothing_weights(window, o.order)[h]
    s_q2 = floor_variance(jnp.mean((q_meas - q_s)[h : n - h] ** 2, axis=0) / (1 - c0))
    return pb, x0a, z0, (s_e2, s_q2)


def _uncertainty_placeholder(dtype) -> dict:
    """Zeros of the shapes and dtypes `_uncertainty` returns (for compiling ahead)."""
    return dict(
        cov=jnp.zeros((7, 7), dtype),
        cov_gn=jnp.zeros((7, 7), dtype),
        rms=jnp.zeros(2, dtype),
        wrms=jnp.zeros((), dtype),
    )


def _noise_model(pb: _Shooting, xa1, z1, noise):
    """The input-noise whitening along the simulation from `(xa1, z1)`, the noise score `b`,
    and the white model's uncertainty there `u1` (from the same linearization: the finish's
    guard falls back on it)."""
    s_e2, s_q2 = noise
    kalman = _kalman_whitener(
        _segment_linearization_fn(pb.to_a, pb.dt, pb.torque_hold, pb.v_scale), s_e2, s_q2, pb.qs.dtype
    )
    lin = pb.linearize(xa1, z1)
    Jz1 = lin[2]
    u1 = _uncertainty(pb, xa1, z1, _white_of(lin[0]), jnp.zeros(7, xa1.dtype), lin)
    xa1_c, z1_c = jax.lax.stop_gradient(xa1), jax.lax.stop_gradient(z1)
    white1 = kalman(xa1_c, z1_c, pb.taus, pb.tau_next)
    b = _noise_score(pb.segment_residual, white1, xa1_c, z1_c, Jz1, pb.taus, pb.tau_next, pb.qs, s_e2)
    return white1, b, u1


def _result(pb: _Shooting, xa, z, b, u, kept, rms_history, accepted) -> dict:
    cov = u["cov"]
    return dict(
        a=pb.to_a(xa),
        cov=cov,
        std=jnp.sqrt(jnp.diag(cov)),
        std_gauss_newton=jnp.sqrt(jnp.diag(u["cov_gn"])),
        residual_rms=u["rms"],
        rms_history=rms_history,
        accepted=accepted,
        noise_bias=b,
        whitened_rms=u["wrms"],
        input_noise_kept=kept,
    )


def _finish_white(pb: _Shooting, xa, z, rms_history, accepted) -> dict:
    zero = jnp.zeros(7, xa.dtype)
    u = _uncertainty(pb, xa, z, _white_of(pb.residuals(xa, z)), zero)
    return _result(pb, xa, z, zero, u, jnp.asarray(True), rms_history, accepted)


def _finish_input_noise(pb: _Shooting, xa, z, b, white1, u1, xa1, z1, rms_history, accepted) -> dict:
    # a guard: the input-noise phase corrects a bias of some tenths of a per cent; when it
    # moves the simulation away from the log instead (a torque-noise estimate inflated by
    # real, unlogged torque chatter), the white-model estimate of phase 1 is kept
    zero = jnp.zeros(7, xa.dtype)
    u2 = _uncertainty(pb, xa, z, white1, b)
    kept = jnp.all(u2["rms"] <= _INPUT_NOISE_GUARD * u1["rms"]) & jnp.all(jnp.isfinite(u2["cov"]))
    u = jax.tree.map(lambda x2, x1: jnp.where(kept, x2, x1), u2, u1)
    xa, z, b = jnp.where(kept, xa, xa1), jnp.where(kept, z, z1), jnp.where(kept, b, zero)
    return _result(pb, xa, z, b, u, kept, rms_history, accepted)


def _fit(ds, a_start, qd_log, dt: float, o: OutputErrorOptions, drive: _Drive) -> dict:
    """The fit, its stages run by `drive`. White model: one phase. Input-noise model: two
    phases, the white model (robust from a poor start), then, from its estimate, the
    input-noise whitening along that simulation with the errors-in-variables correction."""
    o = dataclasses.replace(o, progress=None)  # the hook is the drive's: the compiled stages never see it
    pb, x0a, z0, noise = drive.stage(_prepare)(ds, a_start, qd_log, dt=dt, options=o)
    ahead = drive.ahead(pb, x0a, z0, noise, o)
    try:
        return _phases(pb, x0a, z0, noise, o, drive, lambda name: ahead.get(name, NO_AHEAD).wait())
    finally:
        for a in ahead.values():
            a.cancel()


def _phases(pb: _Shooting, x0a, z0, noise, o: OutputErrorOptions, drive: _Drive, ready: Callable) -> dict:
    """The phases of `_fit`; `ready(name)` waits for the stage's programs compiled ahead."""
    zero = jnp.zeros(7, x0a.dtype)
    if o.residual_model == "white":
        xa, z, rms_history, accepted = _solve(pb, o.optimizer, x0a, z0, None, zero, o.steps, drive, 0)
        ready("finish")
        return drive.stage(_finish_white)(pb, xa, z, rms_history, accepted)
    n1 = o.steps - o.steps // 2
    xa1, z1, rms1, ok1 = _solve(pb, o.optimizer, x0a, z0, None, zero, n1, drive, 0)
    ready("noise_model")
    white1, b, u1 = drive.stage(_noise_model)(pb, xa1, z1, noise)
    ready("phase2")
    xa, z, rms2, ok2 = _solve(pb, o.optimizer, xa1, z1, white1, b, o.steps - n1, drive, n1)
    history = jnp.concatenate([rms1, rms2]), jnp.concatenate([ok1, ok2])
    ready("finish")
    return drive.stage(_finish_input_noise)(pb, xa, z, b, white1, u1, xa1, z1, *history)


def _check_options(o, func: str) -> None:
    if not isinstance(o, OutputErrorOptions):
        raise ValueError(f"{func}: options must be an OutputErrorOptions; got {type(o).__name__}")
    if o.torque_hold is None:
        raise ValueError(f"{func}: options.torque_hold must be given ('zoh' or 'sample'); got None")


def output_error_fit(ds, a_start, *, dt: float, options: OutputErrorOptions, qd_log=None) -> dict:
    """Multiple-shooting output error of the log `ds` (uniform sample step `dt`, s) from the
    estimate `a_start (7,)`, with the settings `options` (its `torque_hold` given); pure (jit /
    vmap: the fit is one program). `qd_log`: measured velocities for the segments' initial
    states (default: filtered). Returns a dict of arrays: `a, cov, std, std_gauss_newton,
    residual_rms, rms_history, accepted, noise_bias, whitened_rms, input_noise_kept`.

    A pure fit reports no progress (`options.progress` is refused): [`output_error_fit_jit`][]
    runs the same iterations driven from Python and reports them."""
    _check_options(options, "output_error_fit")
    if options.progress is not None:
        raise ValueError(
            "output_error_fit: a pure fit reports no progress (its iterations run inside one compiled "
            f"program): use output_error_fit_jit for options.progress; got progress={options.progress!r}"
        )
    return _fit(ds, a_start, qd_log, dt, options, _Drive())


_PROGRESS: contextvars.ContextVar[Callable | None] = contextvars.ContextVar("output_error_progress", default=None)


@contextlib.contextmanager
def reporting_progress(progress: Callable) -> Iterator[None]:
    """Inside the block, every iterative fit of [`identify`][scarajax.identification.identify]
    reports to `progress(iteration, steps, cost, step)` (see [`OutputErrorOptions`][]): output
    error's (run through [`output_error_fit_jit`][], unless its options have a `progress` of
    their own) and the gradient method's ([`current_progress`][] gives the hook).

    The hook is called from Python between compiled chunks of iterations ([`iterate`][]), so
    the results are the same with and without it; outside the block nothing changes."""
    if not callable(progress):
        raise ValueError(f"reporting_progress: progress must be a function; got {progress!r}")
    token = _PROGRESS.set(progress)
    try:
        yield
    finally:
        _PROGRESS.reset(token)


def progress_line(what: str, iteration: int, steps: int, cost: float, step: float) -> str:
    """One line of an iterative fit's progress, as `scarajax identify` and the demo print it
    (`what`: the fit's name): `"output error: iteration   3/10  cost 1.234568e-02  step 4.567e-03"`."""
    return f"{what}: iteration {iteration:3d}/{steps}  cost {cost:.6e}  step {step:.3e}"


def current_progress() -> Callable | None:
    """The hook of the innermost [`reporting_progress`][] block, or `None` outside one."""
    return _PROGRESS.get()


def output_error_fit_jit(ds, a_start, *, dt: float, options: OutputErrorOptions, qd_log=None) -> dict:
    """[`output_error_fit`][] driven from Python (on concrete inputs): each stage a compiled
    program (compiled once per log shape and settings) and the iterations in chunks of
    `OE_CHUNK` ([`iterate`][]), progress reported between them to `options.progress` or,
    inside [`reporting_progress`][], that block's hook. No program holds a host callback, so
    the persistent compilation cache keeps them all; with or without a hook the fit runs the
    same programs on the same numbers (bit-identical results)."""
    _check_options(options, "output_error_fit_jit")
    hook = options.progress if options.progress is not None else _PROGRESS.get()
    return _fit(ds, a_start, qd_log, dt, options, _Drive(OE_CHUNK, hook, options.steps))


def _segment_linearization_fn(to_a, dt, torque_hold, v_scale):
    """`(xa, z, tau_s, tau_next_s) -> (F (L, 4, 4), B (L, 4, 2))`: the state transition and
    torque-input Jacobians of each sample interval along one segment's simulation."""

    def linearization(xa, zs, tau_s, tau_next_s):
        a = to_a(xa)

        def step(state, u):
            def f(x, du):
                return jnp.concatenate(_rk4_step(a, x[:2], x[2:], u[0] + du, u[1] + du, dt, torque_hold))

            F, B = jax.jacfwd(f, argnums=(0, 1))(jnp.concatenate(state), jnp.zeros(2, zs.dtype))
            return _rk4_step(a, state[0], state[1], u[0], u[1], dt, torque_hold), (F, B)

        _, (F, B) = jax.lax.scan(step, (zs[:2], zs[2:] * v_scale), (tau_s, tau_next_s))
        return F, B

    return linearization


def _kalman_whitener(linearization, s_e2, s_q2, dtype):
    r"""The whitening of a segment's angle residual when the logged torque carries white noise
    $e$ (per joint variance `s_e2`) and the angles white noise (`s_q2`).

    The noise in the torque drives the simulation: its deviation follows
    $\delta x_{l+1} = F_l\,\delta x_l + B_l e_l$ ($\delta x_0 = 0$: the segment's initial state
    is a parameter), and the residual is $r_l = [I\ 0]\,\delta x_l + n_l$. A Kalman filter on
    this error system turns the residual into its innovations; scaled by the inverse Cholesky
    factor of their covariance they are white with unit variance, which is $W r$ with
    $W^TW = \Sigma^{-1}$, the exact (first-order) residual covariance. The same linear filter
    applies to each Jacobian column.
    """
    R = jnp.diag(s_q2)

    def gains(F, B):
        Qn = jnp.einsum("lij,j,lkj->lik", B, s_e2, B)

        def step(P, inp):
            F_l, Q_l = inp
            S_l = P[:2, :2] + R
            K = jnp.linalg.solve(S_l, P[:2, :]).T  # P H^T S^-1, (4, 2)
            W_l = jnp.linalg.inv(jnp.linalg.cholesky(S_l))
            P = F_l @ (P - K @ P[:2, :]) @ F_l.T + Q_l
            return 0.5 * (P + P.T), (K, W_l)

        return jax.lax.scan(step, jnp.zeros((4, 4), dtype), (F, Qn))[1]

    def whitener(xa, z, taus, tau_next):
        F, B = jax.vmap(linearization, in_axes=(None, 0, 0, 0))(xa, z, taus, tau_next)
        K, W = jax.vmap(gains)(F, B)
        return _KalmanWhite(K, W, F)

    return whitener


class _KalmanWhite(eqx.Module):
    """The Kalman whitening of `_kalman_whitener` along one simulation: its gains `K (S,
    L, 4, 2)`, innovation scalings `W (S, L, 2, 2)` and transitions `F (S, L, 4, 4)`."""

    K: jax.Array
    W: jax.Array
    F: jax.Array

    def __call__(self, X):  # (S, L, 2, ...) -> whitened, same shape
        def filt(K_s, W_s, F_s, X):  # X (L, 2, c)
            def step(xh, inp):
                K_l, W_l, F_l, X_l = inp
                nu = X_l - xh[:2]
                return F_l @ (xh + K_l @ nu), W_l @ nu

            return jax.lax.scan(step, jnp.zeros((4, X.shape[-1]), self.K.dtype), (K_s, W_s, F_s, X))[1]

        Xc = X.reshape(X.shape[:3] + (-1,))
        return jax.vmap(filt)(self.K, self.W, self.F, Xc).reshape(X.shape)


_NOISE_PROBES = 4


def _noise_score(segment_residual, white, xa, z, Jz, taus, tau_next, qs, s_e2):
    r"""$E[\tilde g]$ at the true parameters: the mean of the profiled score that the torque
    noise alone produces (the errors-in-variables bias of output error), by Monte Carlo.

    With the noise $e$ in the logged torque, the residual holds $G e$ ($G$ the response of the
    simulated angles to the torque) and the Jacobian $\partial (G e) / \partial a$, which are
    correlated, so $E[J^T W^T W r] \neq 0$ at the truth: output error is biased (towards
    larger inertia, which damps the response to the noise). Here $G e$ and its parameter
    Jacobian are computed exactly by forward-mode differentiation for a few draws of $e$ (fixed
    draws: deterministic, the same for every log); the estimate then solves
    $\tilde g(a) = E[\tilde g]$ instead of $\tilde g(a) = 0$.
    """
    Jzw = white(Jz)
    Hzz = jnp.einsum("slji,sljk->sik", Jzw, Jzw)
    keys = jax.random.split(jax.random.key(0), _NOISE_PROBES)

    def probe(key):
        e = jax.random.normal(key, taus.shape, taus.dtype) * jnp.sqrt(s_e2)
        e_next = jnp.concatenate([e.reshape(-1, 2)[1:], e.reshape(-1, 2)[-1:]]).reshape(e.shape)

        def one(zs, tau_s, tau_next_s, q_s, e_s, en_s):
            def noise_response(xa):
                Ge = jax.jvp(lambda ts, tn: segment_residual(xa, zs, ts, tn, q_s), (tau_s, tau_next_s), (e_s, en_s))[1]
                return Ge, Ge

            Je, Ge = jax.jacfwd(noise_response, has_aux=True)(xa)
            return Ge, Je

        Ge, Je = jax.vmap(one)(z, taus, tau_next, qs, e, e_next)
        X = white(jnp.concatenate([Ge[..., None], Je], axis=-1))
        rw, Jew = X[..., 0], X[..., 1:]
        a_part = jnp.einsum("slji,slj->si", Jew, rw)
        cross = jnp.einsum("slji,sljk->sik", Jew, Jzw)
        gz = jnp.einsum("slji,slj->si", Jzw, rw)
        return jnp.sum(a_part - jnp.einsum("sik,sk->si", cross, jnp.linalg.solve(Hzz, gz[..., None])[..., 0]), axis=0)

    return jnp.mean(jax.lax.map(probe, keys), axis=0)
