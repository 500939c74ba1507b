r"""Excitation design for identification: a Fourier-series joint trajectory whose coefficients
are optimized by gradient to minimize the condition number of the stacked regressor.

The trajectory is $q(t) = q_0 + \sum_k a_k\sin(k\omega t) + b_k\cos(k\omega t)$ (periodic, so
a log can repeat it), its derivatives are exact, and the regressor
$A = [\zeta(q(t_i), \dot q(t_i), \dot q(t_i), \ddot q(t_i))]_i$ depends smoothly on the
coefficients, so $\mathrm{cond}(A)$ (of the column-scaled $A$, as in identification) can be
minimized with optax. Joint-angle and velocity limits enter as smooth penalties.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float

from .control import ComputedTorque
from .dataset import Dataset
from .identification import stack_regressor
from .measurement import measure
from .params import ArmParams, base_parameters, default_arm
from .simulation import Sensor, Trajectory, simulate
from .trajectories import FourierSeries


@jax.jit  # one program (op by op it was some 30, compiled once per number of samples)
def regressor_condition(ref: FourierSeries, t: Float[ArrayLike, " n"]) -> Float[Array, ""]:
    r"""Condition number of the column-scaled stacked regressor along `ref` at times `t`."""
    s = jax.vmap(ref)(jnp.asarray(t))
    A = stack_regressor(s.q, s.qd, s.qdd)
    A = A / jnp.linalg.norm(A, axis=0)
    sv = jnp.linalg.svd(A, compute_uv=False)
    return sv[0] / sv[-1]


def _limit_penalty(ref, t, q_limits, qd_limits):
    s = jax.vmap(ref)(t)
    over_q = jax.nn.relu(jnp.abs(s.q - q_limits[0]) - q_limits[1])
    over_v = jax.nn.relu(jnp.abs(s.qd) - qd_limits)
    return jnp.mean(over_q**2) * 1e3 + jnp.mean(over_v**2) * 1e2


def random_excitation(
    key: Array, *, harmonics: int = 5, omega: float = 2 * jnp.pi / 10, q_center=(0.0, 0.0), scale: float = 0.3
) -> FourierSeries:
    """A random Fourier excitation (the baseline the optimized one is compared with): coefficients
    drawn from a normal distribution with standard deviation `scale / k` for harmonic `k`."""
    ka, kb = jax.random.split(key)
    k = jnp.arange(1, harmonics + 1)
    a = jax.random.normal(ka, (2, harmonics)) * scale / k
    b = jax.random.normal(kb, (2, harmonics)) * scale / k
    return FourierSeries(q0=jnp.asarray(q_center, a.dtype), a=a, b=b, omega=jnp.asarray(omega, a.dtype))


def optimize_excitation(
    init: FourierSeries,
    *,
    duration: float,
    n_samples: int = 400,
    q_limits: tuple[Float[ArrayLike, "2"], Float[ArrayLike, "2"]] = ((0.0, 0.0), (2.5, 2.5)),
    qd_limits: Float[ArrayLike, "2"] = (3.0, 3.0),
    optimizer: optax.GradientTransformation | None = None,
    steps: int = 300,
) -> tuple[FourierSeries, Float[Array, " steps"]]:
    r"""Minimize $\log\mathrm{cond}(A)$ over the Fourier coefficients of `init` (and its offset),
    subject to $|q - c| \le r$ (`q_limits = (c, r)`) and $|\dot q| \le$ `qd_limits` as penalties.

    **Returns:** the optimized trajectory and the condition number at each step.
    """
    t = jnp.linspace(0.0, duration, n_samples, dtype=init.a.dtype)
    qc, qr = (jnp.asarray(x, init.a.dtype) for x in q_limits)
    vmax = jnp.asarray(qd_limits, init.a.dtype)
    optimizer = optax.adam(1e-2) if optimizer is None else optimizer

    def build(x):
        return FourierSeries(q0=x["q0"], a=x["a"], b=x["b"], omega=init.omega)

    def loss(x):
        ref = build(x)
        return jnp.log(regressor_condition(ref, t)) + _limit_penalty(ref, t, (qc, qr), vmax)

    x0 = dict(q0=init.q0, a=init.a, b=init.b)

    @jax.jit
    def run(x0):
        def step(carry, _):
            x, state = carry
            value, grad = jax.value_and_grad(loss)(x)
            updates, state = optimizer.update(grad, state, x)
            return (optax.apply_updates(x, updates), state), regressor_condition(build(x), t)

        (x, _), conds = jax.lax.scan(step, (x0, optimizer.init(x0)), None, length=steps)
        return x, conds

    x, conds = run(x0)
    return build(x), conds


def excitation_run(
    arm: ArmParams,
    excitation: FourierSeries,
    t1: float,
    *,
    model_error: float = 0.10,
    omega_c: float = 20.0,
    dt: float = 1e-3,
) -> Trajectory:
    """The closed-loop run of an identification experiment, without the sensor: `arm` tracks
    `excitation` over `[0, t1]` (s) under computed torque with a model `model_error` off (every
    base parameter that much high), critically damped at `omega_c` (rad/s), as a digital
    controller at `1/dt` Hz holding its torque over each sample (so the logged torque is the
    one applied). Pure: jit it with `t1` static and `jax.vmap` it over arms or excitations."""
    Kp, Kd = ComputedTorque.critically_damped(omega_c)
    ctrl = ComputedTorque(excitation, base_parameters(arm) * (1 + model_error), Kp=Kp, Kd=Kd)
    r0 = excitation(0.0)
    return simulate(arm, ctrl, r0.q, r0.qd, t1=t1, dt=dt, sensor=Sensor(velocity="exact"))


def excitation_experiment(
    seconds: float,
    k_exc: Array,
    k_meas: Array,
    *,
    arm: ArmParams | None = None,
    harmonics: int = 5,
    q_center: tuple[float, float] = (0.3, 0.6),
    scale: float = 0.35,
    model_error: float = 0.10,
    omega_c: float = 20.0,
    dt: float = 1e-3,
    counts_per_rev: int = 2**16,
    torque_noise: float = 0.01,
) -> tuple[FourierSeries, Trajectory, Dataset]:
    """The identification experiment of the demo and the command line: `arm` (default: the
    default arm) tracks a [`random_excitation`][] (drawn from `k_exc`, period `seconds`) in an
    [`excitation_run`][] (computed torque with a model `model_error` off, critically damped at
    `omega_c` rad/s, a digital controller at `1/dt` Hz holding its torque); the run
    is then [`measure`][]d (from `k_meas`) with `counts_per_rev`-count encoders and relative
    torque noise `torque_noise`.

    **Returns:** `(excitation, trajectory, measured Dataset)`."""
    p = default_arm() if arm is None else arm
    # the draw and the run each one program (op by op the set-up was some 40 small ones)
    exc = _random_excitation(k_exc, harmonics=harmonics, omega=2 * np.pi / seconds, q_center=q_center, scale=scale)
    traj = _excitation_run(p, exc, seconds, model_error=model_error, omega_c=omega_c, dt=dt)
    return exc, traj, measure(traj, k_meas, counts_per_rev=counts_per_rev, torque_noise=torque_noise)


_random_excitation = jax.jit(random_excitation, static_argnames="harmonics")
_excitation_run = jax.jit(excitation_run, static_argnames=("t1", "dt"))
