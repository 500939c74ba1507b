r"""Closed-loop simulation with diffrax.

The true plant (`ArmParams`) and a controller (which holds its own model estimate) are
integrated together: the state is $y = (q, \dot q, z)$ with $z$ the controller's internal state
(observer estimate, adaptive parameter estimate, filters), and

$$\ddot q = M(q)^{-1}(\tau - h(q,\dot q) - D\dot q - g(q)),\quad
(\tau, \dot z) = \text{controller}(t, q_m, \dot q_m, z),\quad \tau \leftarrow \mathrm{sat}(\tau).$$

Two modes:

- **continuous** (default, `sensor=None`): the controller is evaluated inside the vector field
  at every solver stage, with exact measurements. One `diffrax.diffeqsolve` over `[0, t1]`.
- **sampled-data** (`sensor=Sensor(...)`): a digital controller running at the step rate
  `1/dt` with zero-order hold. At each sample the sensor model quantizes the encoder angles,
  adds noise (from a PRNG key, so runs are reproducible) and estimates velocity by backward
  finite differences of the measured angles; the plant is then integrated over the sample
  interval by diffrax with the torque held, and the controller state is advanced by one
  forward-Euler step of its rate (the usual discrete implementation).

**Batches.** [`simulate`][] is written for one arm and composes with `jax.vmap` (over plants,
initial states, controller gains). [`simulate_batch`][] is the other batched path: one
diffrax solve whose state is the whole batch, the per-arm vector field `vmap`ped inside the
ODE term. With fixed steps both give the same numbers; which is faster depends on the batch
size and the controller, and `experiments/bench_throughput.py` measures both side by side
(at B = 256 passive rollouts on the 2-core CPU here, `jax.vmap(simulate)` was the faster).
With an adaptive step-size controller (anything but `diffrax.ConstantStepSize`; a
`diffrax.StepTo` grid is refused, the run's steps being set by `dt`) one solve over the
whole batch would take the error norm over the whole batch, so one stiff member would set
the steps of all and its step-count failure would fail them all; [`simulate_batch`][] then
runs `jax.vmap` of the single-arm solve instead, in which every member keeps its own step
size, step count and solver status (a member that is done idles while the others go on),
and gives the numbers of its own run.

**Divergence.** A run whose state becomes non-finite or leaves `|q|, |qd| <= max_state` is
frozen where it left (its derivative is set to zero through a double `where`, so no NaN
reaches the other members of a batch or the gradients) and flagged in `Trajectory.diverged`;
so is a run whose applied torque is non-finite at a saved time (a NaN target, a NaN gain).
A concrete non-finite `q0` or `qd0` is refused with a `ValueError`; under `jit`/`vmap` such a
run is flagged diverged from `t = 0`.

**Speed.** XLA's CPU backend gives every output of a program its own loop and recomputes in
each the work the outputs share, so a batched stage that returns the arm's four derivatives
and the controller's state derivatives used to run as several loops, each with its own
trigonometry and model torque, plus loops writing the per-arm vectors (`q`, `qd`) to memory.
Now the per-arm field is evaluated on scalars (`scarajax._scalar`: every value of one arm its
own scalar, so that the whole stage is elementwise over the batch) and its derivatives leave
through one variadic reduction that changes no bit (`scarajax._fusion`), which XLA emits as one
loop: one loop a stage for the passive arm and for computed torque, two for the adaptive law
(the plant's base parameters are computed once per run, not per stage). The numbers are those
of the vector form, to the last bit but for the order of the terms of small matrix products;
`python experiments/bench_limits.py` measures the speed (see the README).

**Gradients** flow through `simulate` with respect to the plant parameters, the controller's
gains and the initial state, by recursive checkpointing (diffrax's default adjoint; in
`simulate_batch`, a checkpoint at every step while the batch's checkpoints fit in
`EVERY_STEP_CHECKPOINT_BYTES`), which is the right one here: backsolve adjoints integrate the
damped arm backwards in time, which is unstable.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, ClassVar, Literal, NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PyTree

from ._checks import as_float, concrete_or_none, given_settings
from ._fusion import cotangents_together, together, zero_like
from ._programs import compiled_call
from ._scalar import scalarized
from .control.base import Controller, Target
from .cpu import batch_devices, has_512_bit_vectors, vectorizes_wide_loops
from .dynamics import forward_dynamics, forward_dynamics_components
from .params import ArmParams, as_base_parameters
from .tracking import error_of
from .trajectories import JointReference, TaskReference

# --------------------------------------------------------------------------------------------
# The classical 4th-order Runge-Kutta method as a diffrax explicit RK solver.

_RK4_TABLEAU = diffrax.ButcherTableau(
    c=np.array([0.5, 0.5, 1.0]),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    b_error=np.zeros(4),  # no embedded method: RK4 is for fixed steps
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
)


class RK4(diffrax.AbstractERK):
    """Classical 4th-order Runge-Kutta (diffrax ships none), for fixed steps.

    The same method as MuJoCo's `RK4` integrator, so passive rollouts agree with
    `mujoco.rollout` to rounding. It has no error estimate: use it with
    `diffrax.ConstantStepSize` (the default here), or pick an adaptive diffrax solver.
    """

    tableau: ClassVar[diffrax.ButcherTableau] = _RK4_TABLEAU
    # Cubic Hermite from the first and last stages, as diffrax does for its other non-FSAL
    # explicit methods; it passes exactly through both step ends, where the runs are saved.
    interpolation_cls: ClassVar[Callable[..., diffrax.ThirdOrderHermitePolynomialInterpolation]] = (
        diffrax.ThirdOrderHermitePolynomialInterpolation.from_k
    )

    def order(self, terms):
        del terms
        return 4

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        """One classical RK4 step, written out.

        The same method as the tableau above (which diffrax's generic ERK would run), but
        without its machinery: that loops over the stages in a `while_loop`, keeps the stage
        increments in a stacked buffer updated in place, and forms each stage by a dot
        product with a row of the tableau, its zeros included. Written out, the four stages
        and the update fuse with the vector field into a few elementwise loops. Measured on
        B = 8192 arms (2-core CPU): 1.1x faster passive rollouts, 2.4x faster computed-torque
        control and 1.8x faster gradients through it.
        """
        del solver_state, made_jump
        control = terms.contr(t0, t1)
        tm = t0 + 0.5 * (t1 - t0)

        def k(t, y):  # a stage increment h f(t, y) (`vf_prod`, as diffrax's ERK does)
            return terms.vf_prod(t, y, args, control)

        def shift(kk, c):
            return jax.tree.map(lambda y, d: y + c * d, y0, kk)

        k1 = k(t0, y0)
        k2 = k(tm, shift(k1, 0.5))
        k3 = k(tm, shift(k2, 0.5))
        k4 = k(t1, shift(k3, 1.0))
        y1 = jax.tree.map(lambda y, a, b, c, d: y + (a + 2 * (b + c) + d) / 6, y0, k1, k2, k3, k4)
        y_error = jax.tree.map(jnp.zeros_like, y1)  # as b_error = 0: no error estimate
        # first and last stage for the Hermite interpolation (only built if dense output is used)
        dense_info = dict(y0=y0, y1=y1, k=jax.tree.map(lambda a, b: jnp.stack([a, b]), k1, k4))
        return y1, y_error, dense_info, None, diffrax.RESULTS.successful


# --------------------------------------------------------------------------------------------


class _ConstantSteps(diffrax.ConstantStepSize):
    """`diffrax.ConstantStepSize` with the number of steps rounded rather than ceiled.

    diffrax takes `ceil((t1 - t0) / nextafter(dt0))` steps. Away from `t = 0` the float
    difference `t1 - t0` of an interval of `n` steps is often a few ulps above `n dt0` (at
    `t0 = 0.12`, `0.13 - 0.12 = 0.010000000000000009`), and the interval then gets `n + 1`
    unequal steps (the first `dt0`, the others `(t1 - t0 - dt0) / n`): measured, a run saved
    every 5 steps drifted from the same run saved every step by up to 1e-5 rad under adaptive
    control. Rounding gives the intended grid; the steps are then equal fractions of
    `t1 - t0`, as in diffrax.

    It also holds the step itself (`dt`, passed to `diffeqsolve` with `dt0=None`): given a
    `dt0`, `diffeqsolve` checks `(t1 - t0) * dt0 >= 0`, at run time through a host callback when
    the times are traced (as every interval's start is), and JAX's persistent compilation cache
    never stores a program with a host callback. Every closed-loop rollout, tuning step and
    Monte Carlo chunk was then compiled anew in each run (measured: the tuning, evaluation and
    Monte Carlo stages took 7.0, 8.1 and 7.1 s of a 46.4 s quick demo run with a warm cache,
    4.4, 3.4 and 2.6 s with this). The intervals here run forwards, so the check could never
    fail. The step is a size: diffrax solves in time normalized to run forwards (it multiplies
    `dt0` by the direction, and `wrap` here keeps the step), so backward solves, such as those
    of `BacksolveAdjoint`, take the same steps. (Python-number times, checked at trace time,
    were tried first: XLA then constant-folded the solves, and a controller traced once per
    diffrax probe compiled in 58 s instead of 3 s.)
    """

    dt: Array | None = None

    def wrap(self, direction):
        return self  # the held step is a size in diffrax's forward-normalized time (see above)

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        dt0 = dt0 if self.dt is None else self.dt
        t_next, (done, _, t0_sim, t1_sim) = super().init(terms, t0, t1, y0, dt0, args, func, error_order)
        n = jnp.maximum(jnp.round((t1 - t0) / dt0), 1).astype(jnp.int32)
        return t0 + (t1 - t0) / n, (done, n, t0_sim, t1_sim)


class Sensor(eqx.Module):
    r"""Measurement model for sampled-data simulation.

    **Fields:**
    - `counts_per_rev`: encoder resolution (counts per revolution); `0` means no quantization.
    - `noise_std`: standard deviation of additive angle noise (rad), scalar or `(2,)`.
    - `key`: PRNG key for the noise (a run is reproducible from it).
    - `velocity`: `"finite_difference"` (backward difference of the measured angles over one
      sample) or `"exact"` (the true velocity, for isolating quantization effects).
    """

    counts_per_rev: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=0.0)
    noise_std: Float[Array, "*2"] = eqx.field(converter=jnp.asarray, default=0.0)
    key: Array = eqx.field(default_factory=lambda: jax.random.key(0))
    velocity: Literal["finite_difference", "exact"] = eqx.field(static=True, default="finite_difference")

    def __check_init__(self):
        if self.velocity not in ("finite_difference", "exact"):
            raise ValueError(f"Sensor: velocity must be 'finite_difference' or 'exact'; got {self.velocity!r}")
        c = concrete_or_none(self.counts_per_rev)
        if c is not None and not (np.all(c >= 0) and np.all(np.isfinite(c))):
            raise ValueError(f"Sensor: counts_per_rev must be >= 0; got {c.tolist()}")
        s = concrete_or_none(self.noise_std)
        if s is not None and not np.all(s >= 0):
            raise ValueError(f"Sensor: noise_std must be >= 0; got {s.tolist()}")

    def measure_angle(self, q: Float[Array, "2"], k: int | Int[Array, ""]) -> Float[Array, "2"]:
        """Quantized, noisy angle at sample index `k >= 0` (the noise is a function of `k`)."""
        noise = jax.random.normal(jax.random.fold_in(self.key, k), q.shape, q.dtype)
        y = q + self.noise_std.astype(q.dtype) * noise
        c = self.counts_per_rev.astype(q.dtype)
        quantized = c > 0
        res = 2 * jnp.pi / jnp.where(quantized, c, 1.0)
        return jnp.where(quantized, jnp.round(y / res) * res, y)


TorqueHold = Literal["zoh", "sample"]
TORQUE_HOLDS: tuple[str, ...] = ("zoh", "sample")
"""How a logged torque `tau[k]` relates to time: `"zoh"`, held over `[t_k, t_{k+1})` (a digital
controller's command, zero-order hold); `"sample"`, the instantaneous value at `t_k` of a
continuously varying torque. `None` where a field allows it means unknown."""


def check_torque_hold(value: Any, owner: str) -> None:
    """`ValueError` naming `owner`'s field `torque_hold` unless `value` is `None`, `"zoh"` or
    `"sample"`."""
    if not (value is None or (isinstance(value, str) and value in TORQUE_HOLDS)):
        raise ValueError(f"{owner}: field 'torque_hold' must be None, 'zoh' or 'sample'; got {value!r}")


class Trajectory(eqx.Module):
    """A simulated run, saved every `save_every` steps.

    **Fields:** `t (n,)`, `q (n, 2)`, `qd (n, 2)`, `tau (n, 2)` (the applied, saturated torque),
    `z` (the controller state, leading axis `n`), `info` (the controller's diagnostics at the
    saved times, each with leading axis `n`), `diverged` (the run left the state bound or
    became non-finite), `solver_ok` (diffrax reported success). From [`simulate_batch`][]
    every field but `t` has a leading batch axis.

    `torque_hold` (static) says what `tau[k]` is: `"sample"` (the default), the torque at the
    saved time `t_k` itself, as a continuous-time controller (no `sensor`) applies it;
    `"zoh"`, the torque a digital controller held over `[t_k, t_{k+1})`, as sampled-data
    [`simulate`][] saving every step records it; `None` if unknown. A sampled-data run saved
    every `save_every > 1` steps is `"sample"`: its torque at `t_k` was held for one step
    only, not over the saved interval.

    `target` is what the controller tracked at the saved times ([`Target`][], its fields with
    leading axis `n`); `e` the tracking error there from the true state and `e_measured` from
    the angles the controller measured (the same without a sensor), both `(n, 2)` and defined
    once in [`scarajax.tracking`][]; all three are empty (`Target()`, `None`) for a controller
    that tracks nothing.
    """

    t: Float[Array, " n"]
    q: Float[Array, "*batch n 2"]
    qd: Float[Array, "*batch n 2"]
    tau: Float[Array, "*batch n 2"]
    z: PyTree
    info: dict[str, Array]
    diverged: Bool[Array, "*batch"]
    solver_ok: Bool[Array, "*batch"]
    torque_hold: TorqueHold | None = eqx.field(static=True, default="sample")
    target: Target = Target()
    e: Float[Array, "*batch n 2"] | None = None
    e_measured: Float[Array, "*batch n 2"] | None = None

    def __check_init__(self):
        check_torque_hold(self.torque_hold, "Trajectory")

    @property
    def ok(self) -> Bool[Array, "*batch"]:
        """Neither diverged nor failed in the solver."""
        return ~self.diverged & self.solver_ok


class _ZeroTorque(Controller):
    def __call__(self, t, q, qd, z):
        return jnp.zeros_like(q), z


class Horizon(NamedTuple):
    """The step grid of a run: `n_steps` steps of `dt` (s) up to `t1` (s), `n_saves` saved
    intervals (`n_saves + 1` saved samples)."""

    n_steps: int
    n_saves: int
    t1: float
    dt: float


def horizon(t1: float, dt: float, save_every: int = 1, func: str = "simulate") -> Horizon:
    """The step grid of a run over `[0, t1]` with step `dt`, saving every `save_every` steps,
    or a `ValueError` naming `func` and the argument. `t1` and `dt` must be Python numbers
    (they fix the number of steps); the run has `floor(t1/dt)` steps."""
    for name, v in (("t1", t1), ("dt", dt)):
        if isinstance(v, jax.core.Tracer) or isinstance(v, bool) or not np.ndim(v) == 0:
            raise ValueError(f"{func}: {name} must be a Python number (it fixes the number of steps); got {v!r}")
    t1, dt = float(t1), float(dt)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"{func}: dt must be positive; got dt={dt!r}")
    if not (np.isfinite(t1) and t1 >= dt):
        raise ValueError(f"{func}: t1 must be at least dt; got t1={t1!r}, dt={dt!r}")
    if isinstance(save_every, bool) or not (isinstance(save_every, (int, np.integer)) and save_every >= 1):
        raise ValueError(f"{func}: save_every must be a positive integer; got {save_every!r}")
    n_steps = int(np.floor(t1 / dt + 1e-9))
    n_saves = n_steps // int(save_every)
    if n_saves < 1:
        raise ValueError(f"{func}: save_every={save_every} exceeds the {n_steps} steps of the run")
    return Horizon(n_steps, n_saves, t1, dt)


def _state(x: ArrayLike, name: str, func: str = "simulate", shape: tuple[int, ...] = (2,)) -> Array:
    x = jnp.asarray(x)
    if x.shape != shape:
        one = " for one arm" if func == "simulate" else ""
        raise ValueError(f"{func}: {name} must have shape {shape}{one}; got shape {x.shape}")
    v = concrete_or_none(x)
    if v is not None and not np.all(np.isfinite(v)):
        raise ValueError(f"{func}: {name} must be finite; got {name}={v.tolist()}")
    return as_float(x)


def _check_tau_max(tau_max, func: str = "simulate") -> None:
    """`tau_max`: `None`, a positive scalar or a positive `(2,)` (one bound per joint)."""
    if tau_max is None:
        return
    shape = jnp.shape(tau_max)
    if shape not in ((), (2,)):
        raise ValueError(
            f"{func}: tau_max must be a scalar or have shape (2,) (one bound per joint); got shape {shape}"
        )
    tm = concrete_or_none(tau_max)
    if tm is not None and not np.all(np.asarray(tm) > 0):
        raise ValueError(f"{func}: tau_max must be positive; got {np.asarray(tm).tolist()}")


class RunConfig(eqx.Module):
    r"""How a rollout runs: one options object for every function that simulates
    ([`simulate`][], [`simulate_batch`][], [`monte_carlo`][scarajax.montecarlo.monte_carlo],
    [`sweep`][scarajax.sweep.sweep], [`tune`][scarajax.tuning.tune], [`random_search`][scarajax.tuning.random_search],
    [`batch_loss`][scarajax.tuning.batch_loss]). Each also takes the same fields as keywords
    (`t1=..., dt=...`), which build one `RunConfig`; give one form or the other.

    **Fields:**
    - `t1`: final time (s); `dt`: step (s), both Python numbers (they fix the number of
      steps, `floor(t1/dt)`); `save_every`: keep every `save_every`-th step.
    - `solver`: a diffrax solver, default [`RK4`][]; `stepsize_controller` default
      `diffrax.ConstantStepSize()` (`dt` is then the step; with an adaptive controller such as
      `diffrax.PIDController(rtol, atol)` it is the initial step; `diffrax.StepTo` is refused).
    - `tau_max`: symmetric torque saturation per joint (N m), scalar or `(2,)`, or `None`.
    - `sensor`: a [`Sensor`][] switches to sampled-data control at rate `1/dt`.
    - `max_state`: bound on `|q|` and `|qd|` beyond which a run is flagged as diverged.
    - `max_steps`, `adjoint`: passed to diffrax (defaults: enough steps for the fixed-step
      grid; recursive checkpointing, and in `simulate_batch` a checkpoint at every step of a
      save interval for a fixed-step continuous batch whose checkpoints fit in
      `EVERY_STEP_CHECKPOINT_BYTES` (512 MiB for the whole batch): faster gradients for that
      memory). In sampled-data mode `max_steps` bounds each sample interval's solve.

    The horizon, `tau_max` and the sensor are checked when it is built.
    """

    t1: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    save_every: int = eqx.field(static=True, default=1)
    solver: diffrax.AbstractSolver | None = None
    stepsize_controller: diffrax.AbstractStepSizeController | None = None
    tau_max: Float[ArrayLike, "*2"] | None = None
    sensor: Sensor | None = None
    max_state: float = eqx.field(static=True, default=1e4)
    max_steps: int | None = eqx.field(static=True, default=None)
    adjoint: diffrax.AbstractAdjoint | None = None

    def __check_init__(self):
        _check_run("RunConfig", **self.options())

    @property
    def horizon(self) -> Horizon:
        """The step grid ([`horizon`][])."""
        return horizon(self.t1, self.dt, self.save_every, "RunConfig")

    def options(self) -> dict[str, Any]:
        """The fields as keywords."""
        return {f: getattr(self, f) for f in RUN_OPTIONS}


RUN_OPTIONS: tuple[str, ...] = (
    "t1",
    "dt",
    "save_every",
    "solver",
    "stepsize_controller",
    "tau_max",
    "sensor",
    "max_state",
    "max_steps",
    "adjoint",
)
"""The fields of [`RunConfig`][], accepted as keywords by every function that simulates."""


def _check_run(
    func: str, t1, dt, save_every=1, tau_max=None, sensor=None, max_state=1e4, stepsize_controller=None, **_
) -> None:
    horizon(t1, dt, save_every, func)
    _check_tau_max(tau_max, func)
    if isinstance(stepsize_controller, diffrax.StepTo):
        # the run's grid is t1, dt and save_every, solved save interval by save interval: a
        # grid of the caller's own cannot apply (diffrax refused it with "dt0 should be None")
        raise ValueError(
            f"{func}: stepsize_controller diffrax.StepTo is not supported; the steps are set by dt "
            "(diffrax.ConstantStepSize(), the default) or by an adaptive controller such as diffrax.PIDController"
        )
    if sensor is not None and not isinstance(sensor, Sensor):
        raise ValueError(f"{func}: sensor must be a Sensor or None; got {type(sensor).__name__}")
    if isinstance(max_state, bool) or not (isinstance(max_state, (int, float)) and max_state > 0):
        raise ValueError(f"{func}: max_state must be a positive number; got {max_state!r}")


def as_run(run: RunConfig | None, options: dict[str, Any], func: str) -> RunConfig:
    """The run options of `func`: `run` itself, or a `RunConfig` built from the keywords
    `options` (checked with `func` named in the messages). Giving both, unknown keywords or
    neither `run` nor `t1`, `dt` is a clear error."""
    if given_settings(RunConfig, run, options, func, arg="run", allowed=RUN_OPTIONS, what="run options") is not None:
        return run
    missing = [k for k in ("t1", "dt") if k not in options]
    if missing:
        raise TypeError(f"{func}: missing {' and '.join(missing)} (or run=RunConfig(t1=..., dt=...))")
    _check_run(func, **options)  # first, so the messages name func
    return RunConfig(**options)


def _saturate(tau: Array, tau_max) -> Array:
    if tau_max is None:
        return tau
    tm = jnp.asarray(tau_max, tau.dtype)
    return jnp.clip(tau, -tm, tm)


def _finite_and_bounded(y: PyTree, max_state: float) -> Array:
    (q, qd), z = y[:2], y[2]
    ok = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))
    ok = ok & (jnp.max(jnp.abs(q)) <= max_state) & (jnp.max(jnp.abs(qd)) <= max_state)
    for leaf in jax.tree.leaves(z):
        ok = ok & jnp.all(jnp.isfinite(leaf))
    return ok


# --------------------------------------------------------------------------------------------
# The integrator's state is kept "split": every scalar component of (q, qd, z) is its own leaf.
#
# Why: under vmap over a batch, a per-arm vector such as qdd = stack([qdd1, qdd2]) becomes a
# (B, 2) concatenate, and XLA's CPU backend emits a concatenate fusion as a scalar loop that
# picks an operand per element: it neither vectorizes that loop nor shares the work common to
# the components (the trigonometry), so it recomputes it per component. With one leaf per
# component the stack in the vector field is immediately taken apart again (slice of
# concatenate, which XLA folds away) and every loop is a plain vectorized elementwise one:
# about 3x faster batched passive rollouts here. The arrays are re-assembled per arm for the
# controller and the dynamics (see `merge`), and for the returned trajectory.


class _Layout(eqx.Module):
    """The pytree structure, shapes and dtypes of one arm's state `(q, qd, z)`."""

    treedef: Any = eqx.field(static=True)
    shapes: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    dtypes: tuple[Any, ...] = eqx.field(static=True)

    @staticmethod
    def of(y: PyTree, n_lead: int) -> _Layout:
        leaves, treedef = jax.tree.flatten(y)
        return _Layout(treedef, tuple(v.shape[n_lead:] for v in leaves), tuple(v.dtype for v in leaves))

    def split(self, y: PyTree, lead: tuple[int, ...] = ()) -> tuple[Array, ...]:
        """Leaves shaped `(*lead, *shape)` -> a flat tuple of arrays shaped `lead`."""
        cols = []
        for v, shape in zip(jax.tree.leaves(y), self.shapes, strict=True):
            n = int(np.prod(shape))
            if n:  # one split, not an index per entry: see `dynamics._unstack`
                cols.extend(jnp.squeeze(x, -1) for x in jnp.split(v.reshape(lead + (n,)), n, axis=-1))
        return tuple(cols)

    def merge(self, cols: tuple[Array, ...], lead: tuple[int, ...] = (), *, stack: bool = False) -> PyTree:
        """Inverse of `split`.

        Small vectors (q, qd) are assembled by indexed updates, larger leaves by one stack
        (`stack`: every leaf by a stack, for a field evaluated on scalars, where a stack costs
        nothing and an update would be bound whole). Both give the same values; the difference
        is speed under vmap (measured): a stacked (B, 2) vector that the controller uses
        elementwise is a concatenate fusion (see above), which made computed-torque control
        ~1.6x slower, while updates cost a pass over the buffer per entry, which is slower than
        the stack for the 7 entries of an adaptive estimate consumed by matrix products.
        """
        leaves, i = [], 0
        for shape, dtype in zip(self.shapes, self.dtypes, strict=True):
            n = int(np.prod(shape))
            if n == 0:
                leaf = jnp.zeros(lead + shape, dtype)
            elif n <= 2 and not stack:
                leaf = jnp.zeros(lead + (n,), dtype)
                for j in range(n):
                    leaf = leaf.at[..., j].set(cols[i + j])
            else:
                leaf = jnp.stack(cols[i : i + n], axis=-1)
            leaves.append(leaf.reshape(lead + shape))
            i += n
        return jax.tree.unflatten(self.treedef, leaves)


def _guard(cols: tuple[Array, ...], n_bounded: int, max_state: float) -> tuple[Array, tuple[Array, ...]]:
    """`_finite_and_bounded` on a split state (the first `n_bounded` components are q and qd),
    as elementwise tests; returns (ok, cols where ok, zeros elsewhere): the first `where` of
    the double-where."""
    ok = jnp.asarray(True)
    for i, c in enumerate(cols):
        ok = ok & jnp.isfinite(c)
        if i < n_bounded:
            ok = ok & (jnp.abs(c) <= max_state)
    # Computed once: XLA's CPU backend fuses cheap producers into every consumer loop, so this
    # test would be recomputed in each loop of the stage and of every later stage it reaches
    # (measured: the guard cost a third of a passive rollout's time). Routed through a `sqrt`
    # (exact on 0 and 1), which XLA never duplicates, it becomes one small loop per stage.
    ok = jnp.sqrt(ok.astype(cols[0].dtype)) > 0.5
    return ok, tuple(jnp.where(ok, c, jnp.zeros_like(c)) for c in cols)


class _StaticKey:
    """The non-array part of a pytree (its structure and non-array leaves) as a hashable key,
    equal for two parts that are the same (leaves compared by identity, else by `==`)."""

    __slots__ = ("treedef", "leaves", "_hash")

    def __init__(self, treedef, leaves: tuple):
        self.treedef, self.leaves = treedef, leaves
        self._hash = hash((treedef, leaves))  # a TypeError for an unhashable leaf

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        if not (isinstance(other, _StaticKey) and self.treedef == other.treedef):
            return False
        for a, b in zip(self.leaves, other.leaves, strict=True):
            if a is b:
                continue
            try:
                if type(a) is not type(b) or not bool(a == b):
                    return False
            except Exception:  # an `==` that is not a truth value: not the same
                return False
        return True


def _traced_once(fn: Callable) -> Callable:
    """`fn` with its trace reused wherever it is called again, within one run, on inputs of the
    same structure.

    Why: the closed-loop vector field (the controller and the dynamics) is traced by diffrax
    once to check the term, once per RK4 stage in its shape probe of the step and once per stage
    in the step itself: nine traces of the same function per solve (measured: ten traces of the
    controller per rollout with the saved torques). Called through a `jax.jit` with
    `inline=True`, it is traced once per structure (JAX caches the trace by the function, the
    static part and the abstract values of the arrays) and its equations are copied into the
    enclosing trace, so the program, and every number, is the one traced inline. Inputs whose
    non-array part cannot be hashed are traced as before.

    Each run makes its own (`_run_continuous`, `_run_sampled`), so that the cache lives only as
    long as one trace of the run: a module-level one reused traces across runs whose static
    parts compare equal but behave differently (a function reading a global that changed, a
    mutated object a controller holds, a static `-0.0` after `0.0`) and returned stale results.
    """

    def staged(key, dynamic):
        return fn(*eqx.combine(dynamic, jax.tree.unflatten(key.treedef, key.leaves)))

    jitted = jax.jit(staged, static_argnums=0, inline=True)

    def call(*args):
        dynamic, static = eqx.partition(args, eqx.is_array)
        leaves, treedef = jax.tree.flatten(static)
        try:
            key = _StaticKey(treedef, tuple(leaves))
        except TypeError:
            return fn(*args)
        return jitted(key, dynamic)

    return call


# The controller state's derivatives are computed in loops of `_GROUP` entries (see `_field`).
# Measured (2 cores, `experiments/bench_limits.py`'s closed loop, B = 8192 x 1000 steps, the
# Slotine-Li law's 7 parameters): on a CPU with AVX-512, groups of 8 (the 7 in one loop) ran
# the adaptive law at 0.48-0.51x the passive arm; on a 2-core AMD EPYC without it, one loop of 7
# was left unvectorized by LLVM (no vector instruction in its IR): 0.23-0.24x in groups of 8,
# 0.34-0.35x in groups of 4 or 5, 0.26x in 3, 0.28x in 6, 0.25x in 2 (computed torque, no
# controller state, unchanged at 0.85-0.87x). Groups of 4 were not measured on the AVX-512 CPU,
# which therefore keeps its 8.
_GROUP = 8 if has_512_bit_vectors() else 4

# In reverse mode, the cotangents of a field's inputs (state, parameters, gains: one scalar entry
# each) are computed in loops of this many entries (`scarajax._fusion.cotangents_together`)
# rather than XLA's one loop per cotangent, each recomputing the shared work. Measured (2-core
# CPU, B = 1024 x 1000 steps saved every 10, `configure_cpu`, round-robin): gradients 1.4x faster
# for computed torque and sliding mode, 17x for the passive arm w.r.t. its parameters; groups of
# 3 as fast, 8 and more slower (loops over too many residuals). Such a loop reads ~40-70 arrays:
# LLVM vectorizes it only with the bound on its overlap checks that `configure_cpu` raises
# (`scarajax.cpu.vectorizes_wide_loops`); without it, a field with a controller state keeps
# XLA's loops (the adaptive law's gradient was 1.7x slower in groups), one without is grouped
# still (its loops, over fewer residuals, were vectorized: 1.37x faster).
_CT_GROUP = 4
_SCALAR_STATE = 16


def _field(t, cols, plant, controller, tau_max, max_state, layout: _Layout):
    """The closed-loop vector field of one arm, on its split state: evaluated on scalars
    (`scarajax._scalar`) when the state has at most `_SCALAR_STATE` components, its derivatives
    computed together in a few loops (`scarajax._fusion`).

    Why the bound: on scalars, a large controller state (the self-tuning law's 86 numbers, its
    7x7 covariance updated by matrix products) becomes thousands of scalar operations, whose
    reverse-mode program took XLA several times longer to compile (measured: 199 s against 42 s)
    for no gain in speed; such a state keeps the vector form."""
    arrays, static = eqx.partition((plant, controller, tau_max), eqx.is_array)
    on_scalars = len(cols) <= _SCALAR_STATE

    def body(t, cols, arrays):
        return _field_body(t, cols, *eqx.combine(arrays, static), max_state, layout, on_scalars)

    zero = zero_like(t)
    grouped = len(cols) == 4 or vectorizes_wide_loops()  # see `_CT_GROUP`

    def inputs(entries):
        # the cotangents of the arguments' scalar entries, in reverse mode, in loops of `_CT_GROUP`
        return sum(
            (cotangents_together(entries[i : i + _CT_GROUP], zero) for i in range(0, len(entries), _CT_GROUP)), ()
        )

    f = scalarized(body, inputs if grouped else None) if on_scalars else body
    # a closed loop's field keeps no intermediate values for reverse mode (it is recomputed
    # inside the loops of its cotangents instead of storing each value from a loop of its own):
    # measured (as `_CT_GROUP`), gradients 1.11x faster for computed torque, 1.04x for sliding
    # mode and the adaptive law, 0.91x for the passive arm (which therefore keeps them);
    # forward mode unchanged
    remat = on_scalars and not isinstance(controller, _ZeroTorque)
    out = (jax.checkpoint(f) if remat else f)(t, cols, arrays)
    # the arm's four derivatives in one loop, the controller's state's in loops of up to
    # `_GROUP`: XLA's CPU loops stop being vectorized beyond about 42 buffers read or written
    # (measured: 20 outputs and 22 inputs vectorized, 21 and 23 not, 10x slower: LLVM's bound on
    # run-time overlap checks, see `configure_cpu`; with it raised, the adaptive law's stage in
    # one loop of 11 outputs still ran 7x slower), and a stage reads the state, the stage's
    # increments and the parameters
    groups = [out[:4]] + [out[i : i + _GROUP] for i in range(4, len(out), _GROUP)]
    return sum((together(g, zero) for g in groups), ())


def _field_body(t, cols, plant, controller, tau_max, max_state, layout: _Layout, on_scalars: bool):
    ok, cols = _guard(cols, 4, max_state)
    q, qd, z = layout.merge(cols, stack=on_scalars)
    tau, zdot = controller(t, q, qd, z)
    tau = _saturate(tau, tau_max)
    if isinstance(controller, _ZeroTorque):
        # passive: the plant on the split components (see `forward_dynamics_components`);
        # the assembled vectors, which nothing reads, are then never built
        tau_parts = tuple(jnp.squeeze(x, 0) for x in jnp.split(tau, 2))  # split, not indexed: see `dynamics`
        qdd = forward_dynamics_components(plant, cols[:2], cols[2:4], tau_parts)
    else:
        # the plant on the vectors the controller read, so that XLA computes their
        # trigonometry once for both (it cannot tell that the split components hold the
        # same numbers): computed torque ran 1.13x faster so than on the components
        qdd = tuple(jnp.squeeze(x, 0) for x in jnp.split(forward_dynamics(plant, q, qd, tau), 2))
    dy = (*qdd, *layout.split((qd, jnp.stack(qdd), zdot))[4:])
    # the second `where` (qd is already zero where not ok)
    return (*cols[2:4], *(jnp.where(ok, v, jnp.zeros_like(v)) for v in dy))


def _plant_field(x, args, max_state):
    """The held-torque plant of a sampled-data interval, on its state split in its four
    components as in continuous mode (see `_Layout`)."""
    p, tau = args
    ok, (q1, q2, v1, v2) = _guard(x, 4, max_state)
    qdd = forward_dynamics(p, jnp.stack([q1, q2]), jnp.stack([v1, v2]), tau)
    return tuple(jnp.where(ok, v, jnp.zeros_like(v)) for v in (v1, v2, qdd[0], qdd[1]))


def _continuous_field(plant, controller, tau_max, max_state, layout: _Layout, field: Callable = _field):
    """The closed-loop vector field of one arm, on its split state (`field`: `_field`, or the
    run's `_traced_once(_field)`)."""

    def f(t, cols, args=None):
        return field(t, cols, plant, controller, tau_max, max_state, layout)

    return f


def _post_of(plant, controller, tau_max, t, y):
    q, qd, z = y
    tau, _ = controller(t, q, qd, z)
    return _saturate(tau, tau_max), controller.diagnostics(t, q, qd, z)


class _Integration(NamedTuple):
    """The diffrax pieces of a run, its defaults filled in (see [`RunConfig`][])."""

    solver: diffrax.AbstractSolver
    stepsize_controller: diffrax.AbstractStepSizeController
    adjoint: diffrax.AbstractAdjoint


def _integration(run: RunConfig) -> _Integration:
    solver = RK4() if run.solver is None else run.solver
    stepsize_controller = diffrax.ConstantStepSize() if run.stepsize_controller is None else run.stepsize_controller
    if type(stepsize_controller) is diffrax.ConstantStepSize:
        stepsize_controller = _ConstantSteps()  # the intended fixed-step grid (see the class)
    adjoint = diffrax.RecursiveCheckpointAdjoint() if run.adjoint is None else run.adjoint
    return _Integration(solver, stepsize_controller, adjoint)


# The default adjoint checkpoints every step of a save interval when the checkpoints of the
# whole run fit in this many bytes (the backward pass then recomputes nothing beyond one
# forward pass; measured 1.47x faster gradients through a batched computed-torque run than
# diffrax's binomial scheme, B = 1024 x 1000 steps saved every 10), and falls back to diffrax's
# recursive checkpointing (memory logarithmic in the steps) above it.
EVERY_STEP_CHECKPOINT_BYTES = 512 * 2**20


def _default_adjoint(run: RunConfig, how: _Integration, y0, batched: bool) -> diffrax.AbstractAdjoint:
    """The adjoint of a run that chose none (see `EVERY_STEP_CHECKPOINT_BYTES`). Only for
    `simulate_batch`, which sees its whole batch: inside a user's `jax.vmap(simulate)` the state
    is one arm's, and a per-arm budget would let the batch's checkpoints grow without bound."""
    if not batched or run.adjoint is not None or not isinstance(how.stepsize_controller, diffrax.ConstantStepSize):
        return how.adjoint
    _, n_saves, _, _ = run.horizon
    per_step = sum(int(np.prod(jnp.shape(v))) * jnp.result_type(v).itemsize for v in jax.tree.leaves(y0))
    # each checkpoint holds the state and diffrax's step bookkeeping (about as much again)
    if 2 * per_step * n_saves * (run.save_every + 1) > EVERY_STEP_CHECKPOINT_BYTES:
        return how.adjoint
    n = run.save_every + 1 if run.max_steps is None else min(run.save_every + 1, run.max_steps)
    return diffrax.RecursiveCheckpointAdjoint(checkpoints=n)


def fixed_step_grid(dt: float | Float[ArrayLike, ""], dtype: Any = None) -> tuple[diffrax.ConstantStepSize, None]:
    """`(stepsize_controller, dt0)` for a `diffrax.diffeqsolve` of one's own on the fixed-step
    grid that [`simulate`][] uses: pass both on (`dt0` is `None`).

    Unlike `diffrax.ConstantStepSize()` with `dt0=dt`, an interval `[t0, t1]` of `n` steps gets
    exactly `n` equal steps even when the float difference `t1 - t0` is a few ulps above
    `n dt` (diffrax would take `n + 1` unequal ones), and no run-time check through a host
    callback is emitted for traced times, so JAX's persistent cache can store the program.

    The number of steps of an interval is `round((t1 - t0) / dt)` (at least 1), each
    `(t1 - t0) / n`: so every interval must be a whole number of steps `dt` long (one that is
    not gets steps up to 1.5 `dt` long), and `t1` finite. Passing a `dt0` of one's own with it
    overrides nothing (the held step wins) but brings diffrax's run-time check back.

    `dt` may be traced; a concrete `dt` must be finite and positive (else `ValueError`).
    `dtype`: the step's (default: `dt`'s, else the default float)."""
    value = np.asarray(dt) if isinstance(dt, str) else concrete_or_none(dt)
    if value is not None and not (
        np.ndim(value) == 0 and value.dtype.kind in "iuf" and np.isfinite(value) and value > 0
    ):
        raise ValueError(f"fixed_step_grid: dt must be a finite positive real scalar; got dt={dt!r}")
    return _ConstantSteps(jnp.asarray(dt, dtype)), None


def _step_arguments(stepsize_controller, dt, dtype) -> tuple[Any, Array | None]:
    """`(stepsize_controller, dt0)` for `diffeqsolve`: the fixed-step grid ([`fixed_step_grid`][])
    holds the step `dt` itself and `dt0` is `None` (see `_ConstantSteps`); any other controller
    keeps `dt0 = dt`."""
    if type(stepsize_controller) is _ConstantSteps:
        return fixed_step_grid(dt, dtype)
    return stepsize_controller, jnp.asarray(dt, dtype)


def _solve_continuous(vf, y0, run: RunConfig, how: _Integration, t_start=0.0, batched: bool = False, args=None):
    """Integrate save interval by save interval: a `lax.scan` over the intervals, one diffrax
    solve per interval ending in `SaveAt(t1=True)`. `args` go to `vf` through diffrax (what
    may be differentiated must: `BacksolveAdjoint` refuses a closed-over one).

    Why not one solve with `SaveAt(ts=...)`: with the diffrax/equinox versions this was built
    on, reverse-mode gradients through a solve saving at many `ts` came out wrong (by ~10 %)
    for some step counts under the default checkpointing (e.g. 300 steps saved at 31 times),
    while final-state gradients were always right. The scan stores the saved states, which the
    backward pass needs anyway, and checkpointing runs within each interval.
    """
    _, n_saves, _, dt = run.horizon
    save_every, max_steps = run.save_every, run.max_steps
    solver, stepsize_controller, _ = how
    adjoint = _default_adjoint(run, how, y0, batched)
    dtype = jax.tree.leaves(y0)[0].dtype
    span = save_every * dt
    t_start = jnp.asarray(t_start, dtype)
    ts = t_start + (jnp.arange(n_saves + 1) * span).astype(dtype)
    constant = isinstance(stepsize_controller, diffrax.ConstantStepSize)
    if max_steps is None:
        max_steps = save_every + 1 if constant else 64 * save_every
    term = diffrax.ODETerm(vf)
    controller, dt0 = _step_arguments(stepsize_controller, dt, dtype)

    def interval(y, k):
        t0 = t_start + (k * span).astype(dtype)  # times in the state's dtype, so float32 runs stay float32
        sol = diffrax.diffeqsolve(
            term,
            solver,
            t0,
            t0 + jnp.asarray(span, dtype),
            dt0,
            y,
            args=args,
            saveat=diffrax.SaveAt(t1=True),
            stepsize_controller=controller,
            max_steps=max_steps,
            adjoint=adjoint,
            throw=False,
        )
        y1 = jax.tree.map(lambda v: v[-1], sol.ys)
        return y1, (y1, sol.result == diffrax.RESULTS.successful)

    y_end, (ys, oks) = jax.lax.scan(interval, y0, jnp.arange(n_saves))
    ys = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), y0, ys)
    return ts, ys, jnp.all(oks)


def check_plant(plant, func: str = "simulate"):
    """One arm: `ArmParams` without batch axes, or a base-parameter vector `(7,)` (an integer
    vector is cast to the default float type); returns the plant, or a `ValueError` naming
    `func`."""
    if isinstance(plant, ArmParams):
        if plant.batch_shape != ():
            raise ValueError(f"{func}: plant is a batch with shape {plant.batch_shape}; use simulate_batch or jax.vmap")
        return plant
    elif isinstance(plant, (jax.Array, np.ndarray)):
        # the motion depends on the arm only through its base parameters, so an identified
        # model `a` (7,) can be simulated directly
        real = jnp.issubdtype(plant.dtype, jnp.floating) or jnp.issubdtype(plant.dtype, jnp.integer)
        if plant.shape != (7,) or not real:
            raise ValueError(
                f"{func}: plant as a base-parameter vector must be a real array of shape (7,); "
                f"got {plant.dtype} array of shape {plant.shape}"
            )
        return plant if jnp.issubdtype(plant.dtype, jnp.floating) else jnp.asarray(plant, jnp.result_type(float))
    else:
        raise ValueError(f"{func}: plant must be ArmParams or a base-parameter vector (7,), got {type(plant).__name__}")


def simulate(
    plant: ArmParams | Float[Array, "7"],
    controller: Controller | None,
    q0: Float[ArrayLike, "2"],
    qd0: Float[ArrayLike, "2"],
    run: RunConfig | None = None,
    *,
    t0: float | Float[Array, ""] = 0.0,
    z0: PyTree | None = None,
    **options,
) -> Trajectory:
    r"""Simulate one arm in closed loop from `(q0, qd0)` over `[t0, t0 + t1]`.

    **Arguments:**
    - `plant`: the true arm (`ArmParams`, one arm), or a base-parameter vector
      $a = [M_{12}, m_{11}, m_{22}, D_1, D_2, g_1, g_2]$ of shape `(7,)` (an identified model:
      the motion depends on the arm only through $a$).
    - `controller`: any [`Controller`][]; `None` applies zero torque (a passive rollout).
    - `q0, qd0`: initial joint angles and velocities, shape `(2,)`.
    - `run`: a [`RunConfig`][] (horizon `t1`, step `dt`, saving, solver, torque saturation
      `tau_max`, `sensor` for sampled-data control at rate `1/dt`, divergence bound
      `max_state`), or its fields as keywords: `simulate(p, c, q0, qd0, t1=1.0, dt=1e-3)`.
    - `t0`, `z0`: resume a run: the start time (s; may be traced, e.g. in a `lax.scan` over
      segments) and the controller's state there (default `controller.init_state(q0, qd0)`).
      Resuming at `t0 != 0` is supported in continuous mode only; a sampled-data run (with a
      `sensor`) always starts at `t0 = 0`.

    **Returns:** a [`Trajectory`][], with `torque_hold="sample"` in continuous mode and with
    `save_every > 1`, `"zoh"` for a sampled-data run saved every step. Never raises for a
    diverging run: check `traj.diverged`.
    """
    plant = check_plant(plant)
    run = as_run(run, options, "simulate")
    if run.sensor is not None:
        t0 = _sampled_start(t0)
    q0, qd0 = _initial_angles(q0, qd0, None)  # values checked here: the program below sees tracers
    # called eagerly: one program, compiled once per program text (scarajax._programs)
    return compiled_call(_simulate, plant, controller, q0, qd0, None, run, t0, z0)


def simulate_batch(
    plant: ArmParams | Float[Array, "*B 7"],
    controller: Controller | None,
    q0: Float[ArrayLike, "*B 2"],
    qd0: Float[ArrayLike, "*B 2"],
    run: RunConfig | None = None,
    *,
    in_axes: tuple[Any, Any, Any, Any] = (0, None, None, None),
    devices: Sequence[jax.Device] | None = None,
    **options,
) -> Trajectory:
    """[`simulate`][] for a batch, as one diffrax solve whose state is the whole batch.

    `in_axes` says, as for `jax.vmap`, which of `(plant, controller, q0, qd0)` carry a leading
    batch axis (an int `0`) and which are shared (`None`); a controller's axis may also be a
    pytree of axes (e.g. batching only its gains, built with `eqx.filter_vmap`-style prefix
    trees). `run` (or its fields as keywords) as for `simulate`. The returned trajectory has a leading
    batch axis on every field except `t`.

    A sensor's noise is drawn independently for each batch member (its key is folded with the
    member's index).

    With an adaptive `stepsize_controller` (not `ConstantStepSize`) in continuous
    mode, the batch runs as `jax.vmap` of the single-arm solve: every member keeps its own
    step size and solver status, so a stiff member is flagged (`solver_ok` false or
    `diverged`) without changing the others, which equal `jax.vmap(simulate)` to the solver's tolerance
    (two compilations: the accept/reject decisions carry their last bits along).

    `devices`: the batch axis is sharded over these, each running its part as an independent
    program: the most of them that divide the batch evenly and give each at least `MIN_SHARD`
    members (default:
    [`batch_devices`][], the CPU's devices after [`configure_cpu`][], else no sharding).
    Sharded and unsharded runs agree to rounding (a shard's compiled loops can differ in
    their last bits; see [`configure_cpu`][]). By default not done inside a mesh context of
    the caller's (`jax.set_mesh`, `shard_map`): there the caller's sharding rules. Inputs the
    caller committed to one device (`jax.device_put(x, device)`) conflict with the default
    under `jax.jit` (JAX refuses a program over two device sets): pass `devices=[device]`.
    One device turns it off.
    """
    if len(in_axes) != 4:
        raise ValueError(f"simulate_batch: in_axes must have 4 entries (plant, controller, q0, qd0); got {in_axes!r}")
    sizes = set()
    for name, x, ax in zip(("plant", "controller", "q0", "qd0"), (plant, controller, q0, qd0), in_axes, strict=True):

        def collect(a, sub, name=name):
            if a is None:
                return
            for leaf in jax.tree.leaves(sub):
                shape = jnp.shape(leaf)
                if len(shape) <= a:
                    raise ValueError(f"simulate_batch: {name} has a leaf of shape {shape} with no batch axis {a}")
                sizes.add(shape[a])

        jax.tree.map(collect, ax, x, is_leaf=lambda n: n is None)
    if len(sizes) != 1:
        raise ValueError(f"simulate_batch: batched arguments must share one batch size; got sizes {sorted(sizes)}")
    run = as_run(run, options, "simulate_batch")
    B = sizes.pop()
    mesh = _batch_mesh(devices, B)
    if mesh is not None:
        q0, qd0 = jnp.asarray(q0), jnp.asarray(qd0)  # a list's entries are not array leaves to broadcast
        placed = [_shard(x, ax, mesh, B) for x, ax in zip((plant, controller, q0, qd0), in_axes, strict=True)]
        (plant, controller, q0, qd0), in_axes = zip(*placed, strict=True)
    batch = (tuple(in_axes), B)
    q0, qd0 = _initial_angles(q0, qd0, batch)  # values checked here: the program below sees tracers
    return compiled_call(_simulate, plant, controller, q0, qd0, batch, run)


MIN_SHARD = 32
"""The fewest batch members per device for which [`simulate_batch`][] shards its batch: below
it the devices' coordination costs more than it saves (measured, passive rollouts, 2 CPU
devices: 0.6x unsharded at 8 members each, even at 32, 3.3x at 128, 1.6x at 2048)."""


def _batch_mesh(devices, B: int) -> Mesh | None:
    """The one-axis mesh `simulate_batch` shards a batch of `B` over, or `None` (see there)."""
    if devices is None:
        devices = batch_devices()
        if devices is None or jax.process_count() > 1 or not jax.sharding.get_abstract_mesh().empty:
            return None
    else:
        devices = list(devices)
        if not devices or not all(isinstance(d, jax.Device) for d in devices):
            raise ValueError(f"simulate_batch: devices must be a non-empty sequence of jax devices; got {devices!r}")
    # the most devices that divide the batch evenly (JAX refuses an uneven sharding of a
    # concrete array) and give each at least MIN_SHARD members
    for k in range(len(devices), 1, -1):
        if B % k == 0 and B // k >= MIN_SHARD:
            return Mesh(np.array(devices[:k]), ("batch",))
    return None


_BROADCAST_MAX = 64  # the largest shared float leaf `_shard` gives a batch axis (gains, parameters)


def _shard(x: PyTree, axes: Any, mesh: Mesh, B: int) -> tuple[PyTree, Any]:
    """`x` with the batch axis of each array leaf (its `axes`, as in `in_axes`) sharded over
    `mesh`, and the axes that then apply, leaf by leaf.

    A small shared float leaf (a gain, a parameter: at most `_BROADCAST_MAX` entries) is
    broadcast to the batch first. Why: the reverse pass accumulates a shared leaf's cotangent
    at every step, and with the batch sharded that sum crosses the devices at every step; per
    member, it is summed once, by the broadcast's transpose (measured, gradient w.r.t. four
    shared computed-torque gains, B = 1024 x 1000 steps on 2 CPU devices: 0.84 s shared,
    0.16 s broadcast, 0.41 s unsharded). Larger shared leaves (a sampled reference) stay shared.

    A shared reference's leaves (a `JointReference` or `TaskReference` inside `x`) stay shared
    too: the reference is a function of time alone, evaluated once per stage for the whole batch
    when shared, once per member when broadcast (measured, computed torque on a quintic, B = 8192
    x 1000 steps on 2 CPU devices, in two runs: 0.52x and 0.55x passive with the reference
    broadcast, 0.66x and 0.69x shared).
    The price is the per-step sum above for a gradient with respect to the reference itself."""
    leaves, treedef = jax.tree.flatten(x)
    # the axes down to every leaf of x (a prefix tree's None or int repeated over its subtree)
    full = jax.tree.map(lambda a, sub: jax.tree.map(lambda _: a, sub), axes, x, is_leaf=lambda n: n is None)
    leaf_axes = treedef.flatten_up_to(full)
    # which leaves lie in a reference (kept shared)
    is_ref = lambda n: isinstance(n, (JointReference, TaskReference))  # noqa: E731
    in_ref = [is_ref(n) for n in jax.tree.leaves(x, is_leaf=is_ref) for _ in jax.tree.leaves(n)]
    out, out_axes, broadcast = [], [], False
    for v, a, r in zip(leaves, leaf_axes, in_ref, strict=True):
        if (
            eqx.is_array(v)
            and a is None
            and not r
            and jnp.issubdtype(v.dtype, jnp.inexact)
            and v.size <= _BROADCAST_MAX
        ):
            v, a, broadcast = jnp.broadcast_to(v, (B, *jnp.shape(v))), 0, True
        if eqx.is_array(v) and a is not None:
            a_pos = a % jnp.ndim(v)  # a negative axis, counted from the end
            v = jax.lax.with_sharding_constraint(v, NamedSharding(mesh, PartitionSpec(*([None] * a_pos), "batch")))
        out.append(v)
        out_axes.append(a)
    # the caller's own axes where nothing was broadcast (a leafless or non-array subtree keeps its None)
    return treedef.unflatten(out), (treedef.unflatten(out_axes) if broadcast else axes)


def _simulate(plant, controller, q0, qd0, batch, run: RunConfig, t0=0.0, z0=None) -> Trajectory:
    # `t0` (may be traced) shifts the time axis: the run covers [t0, t0 + t1]; `z0` replaces
    # the controller's initial state (see `simulate`).
    controller = _ZeroTorque() if controller is None else controller
    if not isinstance(controller, Controller):
        raise ValueError(f"simulate: controller must be a scarajax Controller or None; got {type(controller).__name__}")
    how = _integration(run)
    if run.sensor is not None and not isinstance(run.sensor, Sensor):
        raise ValueError(f"simulate: sensor must be a Sensor or None; got {type(run.sensor).__name__}")
    q0, qd0 = _initial_angles(q0, qd0, batch)
    if batch is not None:
        (ax_p, ax_c, ax_q, ax_qd), B = batch
        if run.sensor is None and not isinstance(how.stepsize_controller, diffrax.ConstantStepSize):
            # adaptive steps: every member its own solve (module docstring, "Batches")
            def one(p, c, a, b):
                return _simulate(p, c, a, b, None, run, t0, z0)

            traj = jax.vmap(one, in_axes=(ax_p, ax_c, ax_q, ax_qd), axis_size=B)(plant, controller, q0, qd0)
            return eqx.tree_at(lambda tr: tr.t, traj, traj.t[0])  # the time axis is shared
    y0 = _initial_state(controller, q0, qd0, batch, z0)
    if run.sensor is None:
        ts, ys, tau, info, solver_ok = _run_continuous(plant, controller, y0, batch, run, how, t0)
    else:
        _sampled_start(t0)
        ts, ys, tau, info, solver_ok = _solve_sampled(plant, controller, y0, batch, run, how)
    return _trajectory(plant, controller, batch, run, ts, ys, tau, info, solver_ok)


def _initial_angles(q0, qd0, batch) -> tuple[Array, Array]:
    """`(q0, qd0)` checked (shape, and finite where concrete) as float arrays."""
    if batch is None:
        return _state(q0, "q0"), _state(qd0, "qd0")
    (_, _, ax_q, ax_qd), B = batch
    q0 = _state(q0, "q0", "simulate_batch", (B, 2) if ax_q is not None else (2,))
    return q0, _state(qd0, "qd0", "simulate_batch", (B, 2) if ax_qd is not None else (2,)).astype(q0.dtype)


def _sampled_start(t0) -> float:
    """`0.0`, or the `ValueError` of a sampled-data run asked to start at another or a traced `t0`."""
    t0_value = concrete_or_none(t0)
    if t0_value is None or np.ndim(t0_value) != 0 or float(t0_value) != 0:
        raise ValueError(
            "simulate: a sampled-data run (with a sensor) starts at t0 = 0; resuming at another or a traced "
            f"t0 is supported in continuous mode only; got t0={t0!r}"
        )
    return 0.0


def _initial_state(controller, q0, qd0, batch, z0):
    """`(q0, qd0, z0)`, the controller's initial state from its `init_state` unless `z0` is given."""

    def init(c, a, b):
        return (a, b, c.init_state(a, b))

    if batch is None:
        y0 = init(controller, q0, qd0)
    else:
        (_, ax_c, ax_q, ax_qd), B = batch
        y0 = jax.vmap(init, in_axes=(ax_c, ax_q, ax_qd), axis_size=B)(controller, q0, qd0)
    if z0 is not None:
        if jax.tree.structure(z0) != jax.tree.structure(y0[2]):
            raise ValueError("simulate: z0 must have the structure of the controller's init_state")
        want = [jnp.shape(x) for x in jax.tree.leaves(y0[2])]
        got = [jnp.shape(x) for x in jax.tree.leaves(z0)]
        if want != got:
            raise ValueError(f"simulate: z0 must have the shapes of the controller's init_state {want}; got {got}")
        y0 = (y0[0], y0[1], jax.tree.map(lambda a, b: jnp.asarray(b, a.dtype), y0[2], z0))
    return y0


def _run_continuous(plant, controller, y0, batch, run: RunConfig, how: _Integration, t0):
    """Continuous-time control: one diffrax solve of the arm (or the whole batch) and the
    controller's state; the torque and diagnostics recomputed at the saved states."""
    tau_max, max_state = run.tau_max, run.max_state
    lead = () if batch is None else (batch[1],)
    layout = _Layout.of(y0, len(lead))

    field, post_of = _traced_once(_field), _traced_once(_post_of)  # traced once in this run

    def vf_single(t, cols, p, c, tm):
        return _continuous_field(p, c, tm, max_state, layout, field)(t, cols)

    # the plant reaches the field as its base parameters, computed once (one array of 7
    # numbers an arm, where its 11 physical parameters are 11 arrays, each read at every stage)
    if batch is not None and jax.tree.leaves(batch[0][0]):  # a batched plant
        plant = jax.vmap(lambda p: as_base_parameters(p, name="plant"), in_axes=(batch[0][0],), axis_size=batch[1])(
            plant
        )
        batch = ((0, *batch[0][1:]), batch[1])
    else:
        plant = as_base_parameters(plant, name="plant")
    # the arrays of the plant, the controller and the torque limits reach the field as
    # diffrax's `args`, not closed over (their other leaves are closed over: diffrax would hash
    # them as static arguments)
    arrays, rest = eqx.partition((plant, controller, tau_max), eqx.is_array)
    if batch is None:
        vf = lambda t, y, args: vf_single(t, y, *eqx.combine(args, rest))  # noqa: E731
    else:
        (ax_p, ax_c, _, _), B = batch
        vmapped = jax.vmap(vf_single, in_axes=(None, 0, ax_p, ax_c, None))
        vf = lambda t, y, args: vmapped(t, y, *eqx.combine(args, rest))  # noqa: E731
    ts, ys, solver_ok = _solve_continuous(
        vf, layout.split(y0, lead), run, how, t0, batched=batch is not None, args=arrays
    )
    ys = layout.merge(ys, (run.horizon.n_saves + 1, *lead))

    def post(p, c, yy):
        return jax.vmap(lambda t, y: post_of(p, c, tau_max, t, y))(ts, yy)

    if batch is None:
        tau, info = post(plant, controller, ys)
    else:
        ys = jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), ys)  # (time, batch) -> (batch, time)
        tau, info = jax.vmap(post, in_axes=(ax_p, ax_c, 0))(plant, controller, ys)
        solver_ok = jnp.broadcast_to(solver_ok, (B,))
    return ts, ys, tau, info, solver_ok


def _trajectory(plant, controller, batch, run: RunConfig, ts, ys, tau, info, solver_ok) -> Trajectory:
    """The `Trajectory` of a solved run: divergence flags, the torque convention, the target
    and the tracking errors (true and measured) at the saved times."""
    sensor, save_every, max_state = run.sensor, run.save_every, run.max_state

    def diverged_of(yy, tt):
        # a non-finite applied torque (a NaN target or gain) also counts: the run means nothing
        ok = jax.vmap(lambda y: _finite_and_bounded(y, max_state))(yy) & jnp.all(jnp.isfinite(tt), axis=-1)
        return ~ok.all()

    diverged = diverged_of(ys, tau) if batch is None else jax.vmap(diverged_of)(ys, tau)
    q, qd, z = ys
    # what tau[k] is: the continuous controller's torque at t_k, or the torque held over the
    # step from t_k (a held interval only when every step is saved)
    hold = "sample" if sensor is None or save_every > 1 else "zoh"

    def tracked(p, c, qq, idx):
        # the target and the tracking error at the saved times (scarajax.tracking), from the
        # true state and from what the controller measured: in sampled mode the angle at step
        # k = i * save_every is measured as at its control sample (noise is a function of the
        # member index and k), so this is exactly what the controller saw
        target = jax.vmap(c.target)(ts)
        kin = c.kinematics
        e = jax.vmap(lambda tg, x: error_of(p, tg, x, kin))(target, qq)
        if sensor is None or e is None:
            return target, e, e
        s = eqx.tree_at(lambda s: s.key, sensor, jax.random.fold_in(sensor.key, idx))
        ks = jnp.arange(qq.shape[0]) * save_every
        q_m = jax.vmap(s.measure_angle)(qq, ks + 1)
        return target, e, jax.vmap(lambda tg, x: error_of(p, tg, x, kin))(target, q_m)

    if batch is None:
        target, e, e_m = tracked(plant, controller, q, 0)
    else:
        (ax_p, ax_c, _, _), B = batch
        target, e, e_m = jax.vmap(tracked, in_axes=(ax_p, ax_c, 0, 0))(plant, controller, q, jnp.arange(B))
    return Trajectory(
        t=ts,
        q=q,
        qd=qd,
        tau=tau,
        z=z,
        info=info,
        diverged=diverged,
        solver_ok=solver_ok,
        torque_hold=hold,
        target=target,
        e=e,
        e_measured=e_m,
    )


def _solve_sampled(plant, controller, y0, batch, run: RunConfig, how: _Integration):
    """Digital control with zero-order hold: scan over samples, diffrax over each interval."""
    _, n_saves, _, dt = run.horizon
    sensor, save_every, tau_max, max_state = run.sensor, run.save_every, run.tau_max, run.max_state
    max_steps = run.max_steps
    solver, stepsize_controller, adjoint = how
    dtype = jax.tree.leaves(y0)[0].dtype
    if max_steps is not None:
        max_steps_sampled = max_steps  # per sample interval
    else:
        max_steps_sampled = 4 if isinstance(stepsize_controller, diffrax.ConstantStepSize) else 4096

    plant_field_once = _traced_once(_plant_field)  # traced once in this run
    held, dt0 = _step_arguments(stepsize_controller, dt, dtype)

    def plant_field(t, x, args):
        return plant_field_once(x, args, max_state)

    def sample(p, c, idx, t, k, y, q_prev):
        """One controller sample and one plant interval for one arm."""
        ok = _finite_and_bounded(y, max_state)
        q, qd, z = jax.tree.map(lambda v: jnp.where(ok, v, jnp.zeros_like(v)), y)
        s = eqx.tree_at(lambda s: s.key, sensor, jax.random.fold_in(sensor.key, idx))
        q_m = s.measure_angle(q, k + 1)
        qd_m = (q_m - q_prev) / dt if sensor.velocity == "finite_difference" else qd
        # the controller's inputs zeroed too where the state is not ok (the previous measurement
        # of a member started with a NaN velocity is NaN): the first `where` of the double-where,
        # so that no NaN reaches the backward pass of the shared gains
        q_m, qd_m = (jnp.where(ok, v, jnp.zeros_like(v)) for v in (q_m, qd_m))
        tau, zdot = c(t, q_m, qd_m, z)
        tau = jnp.where(ok, _saturate(tau, tau_max), jnp.zeros_like(tau))
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(plant_field),
            solver,
            t,
            t + dt,
            dt0,
            (q[0], q[1], qd[0], qd[1]),
            args=(p, tau),
            stepsize_controller=held,
            adjoint=adjoint,
            throw=False,
            max_steps=max_steps_sampled,
        )
        x1 = [v[-1] for v in sol.ys]
        q1, qd1 = jnp.stack(x1[:2]), jnp.stack(x1[2:])
        z1 = jax.tree.map(lambda a, b: a + jnp.where(ok, dt * b, jnp.zeros_like(b)), z, zdot)
        y1 = jax.tree.map(lambda new, old: jnp.where(ok, new, old), (q1, qd1, z1), y)
        info = c.diagnostics(t, q_m, qd_m, z)
        return y1, q_m, tau, info, sol.result == diffrax.RESULTS.successful

    if batch is None:
        step = lambda t, k, y, qp: sample(plant, controller, 0, t, k, y, qp)  # noqa: E731
    else:
        (ax_p, ax_c, _, _), B = batch
        vs = jax.vmap(sample, in_axes=(ax_p, ax_c, 0, None, None, 0, 0))
        idx = jnp.arange(B)
        step = lambda t, k, y, qp: vs(plant, controller, idx, t, k, y, qp)  # noqa: E731

    def init_prev(y, idx):
        # The measurement "before" the first sample: the initial angle moved back by qd0 dt, so
        # the first finite difference already sees the initial velocity.
        s = eqx.tree_at(lambda s: s.key, sensor, jax.random.fold_in(sensor.key, idx))
        return s.measure_angle(y[0] - y[1] * dt, 0)

    q_prev0 = init_prev(y0, 0) if batch is None else jax.vmap(init_prev)(y0, jnp.arange(batch[1]))

    def inner(carry, k):
        y, qp, ok_all = carry
        t = (k * dt).astype(dtype)
        y1, q_m, tau, info, ok = step(t, k, y, qp)
        return (y1, q_m, ok_all & ok), (tau, info)

    def outer(carry, j):
        y = carry[0]
        ks = j * save_every + jnp.arange(save_every)
        carry, (taus, infos) = jax.lax.scan(inner, carry, ks)
        first = jax.tree.map(lambda v: v[0], (taus, infos))  # held torque of the saved sample
        return carry, (y, first[0], first[1])

    ok0 = jnp.asarray(True) if batch is None else jnp.ones(batch[1], bool)
    carry, (ys, tau, info) = jax.lax.scan(outer, (y0, q_prev0, ok0), jnp.arange(n_saves))
    # the final state (no control sample is taken there): repeat the last torque and info
    y_end = carry[0]
    ys = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), ys, y_end)
    tau = jnp.concatenate([tau, tau[-1:]])
    info = jax.tree.map(lambda a: jnp.concatenate([a, a[-1:]]), info)
    ts = (jnp.arange(n_saves + 1) * (save_every * dt)).astype(dtype)
    if batch is not None:  # scan stacks time first: move the batch axis to the front
        ys = jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), ys)
        tau = jnp.swapaxes(tau, 0, 1)
        info = jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), info)
    return ts, ys, tau, info, carry[2]
