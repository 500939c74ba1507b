r"""Sequential identification, exactly as the notes do it, and the tests that produce its data.

1. **Static test.** Apply constant torques that balance gravity and let the arm come to rest;
   with $\dot q = \ddot q = 0$ the measured pose gives $\tau = g(q) = [g_1 C_1 + g_2 C_{12},\
   g_2 C_{12}]$. Several poses give $g_1, g_2$ by least squares.
2. **Motion tests**, one axis at a time, with gravity compensation $\hat g(q)$ from step 1 plus
   an input $\bar\tau$:
   - (a) joint 1 locked: $\bar\tau_2 = m_{22}\ddot\theta_2 + D_2\dot\theta_2$;
   - (b) joint 2 locked at 0 deg: $\bar\tau_1 = (2M_{12} + m_{11})\ddot\theta_1 + D_1\dot\theta_1$;
   - (c) joint 2 locked at 90 deg: $\bar\tau_1 = m_{11}\ddot\theta_1 + D_1\dot\theta_1$.

   Constant-velocity runs (constant $\bar\tau$, the joint settles at $\dot\theta = \bar\tau / D$)
   give the friction; accelerating runs (sinusoidal $\bar\tau$) then give the inertia
   coefficients, by least squares on each test with the friction term subtracted.

[`sequential_tests`][] produces these logs from the **full two-joint plant**: the locked joint
is held by a brake modelled as a very stiff joint servo (not by the reduced equation that is
then fitted), the static poses are reached under constant torque from a nearby start, and the
logs pass through the same measurement model as any other (encoder quantization, torque noise).
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .control.base import Controller
from .dynamics import gravity_torque
from .equation_error import centred_torque
from .params import ArmParams, is_physically_consistent


class _ConstantTorque(Controller):
    tau: Float[Array, "2"]

    def __call__(self, t, q, qd, z):
        return self.tau, z


class LockedJointTest(Controller):
    r"""One motion test: joint `locked` held at `q_lock` by a stiff brake servo, the other
    joint driven by $\hat g(q) + \bar\tau$ with
    $\bar\tau = K_v(v_{ref} - \dot\theta) + A\sin(\omega t)$: a velocity servo for the
    constant-velocity runs ($A = 0$; at steady state $\bar\tau = D\dot\theta$ whatever $K_v$),
    an open-loop sinusoid for the accelerating runs ($K_v = 0$)."""

    g_hat: Float[Array, "2"]  # [g1_hat, g2_hat]
    q_lock: Float[Array, ""]
    v_ref: Float[Array, ""]
    Kv: Float[Array, ""]
    amplitude: Float[Array, ""]
    omega: Float[Array, ""]
    brake_stiffness: Float[Array, ""]
    brake_damping: Float[Array, ""]
    locked: int = eqx.field(static=True)

    def __call__(self, t, q, qd, z):
        a_g = jnp.zeros(7, q.dtype).at[5:].set(self.g_hat)
        tau = gravity_torque(a_g, q)
        i, j = self.locked, 1 - self.locked
        brake = -self.brake_stiffness * (q[i] - self.q_lock) - self.brake_damping * qd[i]
        tau_bar = self.Kv * (self.v_ref - qd[j]) + self.amplitude * jnp.sin(self.omega * t)
        return tau.at[i].add(brake).at[j].add(tau_bar), z


def _settle_static(plant, tau, q_start, t1, dt):
    from .simulation import simulate

    tr = simulate(plant, _ConstantTorque(tau), q_start, jnp.zeros(2), t1=t1, dt=dt, save_every=int(round(t1 / dt)))
    return tr.q[-1], tr.qd[-1]


def sequential_tests(
    plant: ArmParams,
    key: Array,
    *,
    poses: Float[ArrayLike, "P 2"] | None = None,
    settle_time: float = 60.0,
    dt: float = 1e-3,
    counts_per_rev: float = 2**16,
    torque_noise: float = 0.0,
    velocities: tuple[float, ...] = (1.0, 2.0, 3.0),
    amplitude: float = 2.0,
    run_time: float = 3.0,
    sine_time: float = 6.0,
) -> dict:
    r"""Simulate the static and locked-joint tests on `plant` and return their logs.

    **Arguments:**
    - `plant`: the true arm (the experimenter does not know it: only its responses are used).
    - `key`: PRNG key for the measurement noise.
    - `poses`: target rest poses, default five hanging poses (stable under constant torque:
      the potential $P(q) - \tau^T q$ has a minimum there).
    - `settle_time`: how long each static test waits for the arm to come to rest (s).
    - `velocities`: targets (rad/s) of the constant-velocity runs of each test (velocity servo).
    - `amplitude`: of the sinusoidal input $\bar\tau$ (N m) of the accelerating runs.
    - `run_time`: duration of each constant-velocity run; `sine_time` of the accelerating run.

    **Returns:** a dict with `static_q (P, 2)`, `static_tau (P, 2)` (rest poses and applied
    torques), `g_hat` (the static estimate used for compensation in the motion tests), and for
    each test `"a"`, `"b"`, `"c"` a dict `{"constant": [Dataset, ...], "accelerating": Dataset}`
    whose `tau` is the *applied* torque of the driven joint minus nothing (the compensation is
    subtracted by [`identify_sequential`][], which knows `g_hat`).
    """
    from .dataset import Dataset

    if poses is None:
        poses = jnp.array([[-1.2, -0.3], [-1.6, 0.2], [-2.0, 0.5], [-1.4, -0.6], [-1.8, -0.1]])
    poses = jnp.asarray(poses)
    # The experimenter picks torques that balance gravity near each pose (from a rough nominal
    # guess would do as well: the arm simply settles where g(q) equals the applied torque).
    taus = jax.vmap(lambda qq: gravity_torque(plant, qq))(poses)
    keys = jax.random.split(key, 16)
    rest, rest_v = jax.jit(jax.vmap(lambda t, q0: _settle_static(plant, t, q0, settle_time, dt)))(taus, poses + 0.01)
    if float(jnp.abs(rest_v).max()) > 1e-5:
        raise ValueError(f"sequential_tests: the static tests did not come to rest within settle_time={settle_time}")
    res = 2 * jnp.pi / counts_per_rev
    quant = lambda x: jnp.round(x / res) * res  # noqa: E731
    static_q = quant(rest)
    static_tau = taus * (1 + torque_noise * jax.random.normal(keys[0], taus.shape))
    g_hat = static_gravity(static_q, static_tau)

    def run(locked, q_lock, q_free0, v_ref, Kv, amplitude, omega, t1, k):
        f = lambda x: jnp.asarray(x, float)  # noqa: E731
        # The brake: stiff enough to hold the joint to ~1e-3 rad against the coupling torques,
        # soft enough for RK4 at dt = 1 ms on the coupled inertia (largest rate ~1400 1/s).
        ctrl = LockedJointTest(
            g_hat=g_hat,
            q_lock=f(q_lock),
            v_ref=f(v_ref),
            Kv=f(Kv),
            amplitude=f(amplitude),
            omega=f(omega),
            brake_stiffness=f(1e4),
            brake_damping=f(40.0),
            locked=locked,
        )
        q0 = jnp.zeros(2).at[locked].set(q_lock).at[1 - locked].set(q_free0)
        tr = _run_test(plant, ctrl, q0, t1, dt)
        q_m = quant(tr.q)
        tau = tr.tau * (1 + torque_noise * jax.random.normal(k, tr.tau.shape))
        return Dataset(t=tr.t, q=q_m, tau=tau)

    out = dict(static_q=static_q, static_tau=static_tau, g_hat=g_hat)
    tests = {"a": (0, -jnp.pi / 2), "b": (1, 0.0), "c": (1, jnp.pi / 2)}
    kk = 1
    for name, (locked, q_lock) in tests.items():
        constant = []
        for v in velocities:
            constant.append(run(locked, q_lock, 0.0, v, 20.0, 0.0, 1.0, run_time, keys[kk]))
            kk += 1
        accelerating = run(locked, q_lock, 0.0, 0.0, 0.0, amplitude, 3.0, sine_time, keys[kk])
        kk += 1
        out[name] = dict(constant=constant, accelerating=accelerating)
    return out


@eqx.filter_jit
def _run_test(plant, ctrl, q0, t1, dt):
    from .simulation import Sensor, simulate

    # sampled-data with zero-order hold: the logged torque is exactly the one applied
    return simulate(plant, ctrl, q0, jnp.zeros(2), t1=t1, dt=dt, sensor=Sensor(velocity="exact"))


def static_gravity(q: Float[ArrayLike, "P 2"], tau: Float[ArrayLike, "P 2"]) -> Float[Array, "2"]:
    r"""$[g_1, g_2]$ from rest poses by least squares on $\tau = [g_1 C_1 + g_2 C_{12},\ g_2 C_{12}]$."""
    q, tau = jnp.asarray(q), jnp.asarray(tau)
    if q.ndim != 2 or q.shape[1] != 2 or tau.shape != q.shape:
        raise ValueError(f"static_gravity: q and tau must both be (P, 2); got {q.shape}, {tau.shape}")
    C1, C12 = jnp.cos(q[:, 0]), jnp.cos(q.sum(axis=1))
    A = jnp.concatenate([jnp.stack([C1, C12], 1), jnp.stack([0 * C1, C12], 1)])
    y = jnp.concatenate([tau[:, 0], tau[:, 1]])
    if np.linalg.matrix_rank(np.asarray(A)) < 2:
        raise ValueError("static_gravity: the poses do not determine g1 and g2 (use poses with different cos(q1))")
    return jnp.linalg.lstsq(A, y)[0]


def _single_axis(ds_list, joint, g_hat, window, order, torque_hold):
    """Samples (qd, qdd, tau_bar) of one driven joint, with the compensation subtracted; a held
    torque is centred on the samples as in [`identify`][] (its module docstring)."""
    outs = []
    a_g = jnp.zeros(7).at[5:].set(g_hat)
    g_of = jax.vmap(lambda qq: gravity_torque(a_g, qq))
    for ds in ds_list:
        d = ds.with_derivatives(window=window, order=order)
        g = g_of(d.q)
        tau = d.tau if torque_hold == "sample" else centred_torque(d.tau)
        outs.append((d.qd[:, joint], d.qdd[:, joint], tau[:, joint] - g[:, joint]))
    return outs


def identify_sequential(
    tests: dict,
    *,
    window: int = 51,
    order: int = 3,
    steady_fraction: float = 0.3,
    torque_hold: Literal["zoh", "sample"] = "zoh",
):
    r"""The notes' sequential identification from the logs of [`sequential_tests`][] (or your
    own logs in the same structure).

    Friction first: on the last `steady_fraction` of each constant-velocity run the joint moves
    at constant velocity, and $\bar\tau = D\dot\theta$ by least squares over all levels. Then
    the inertia: on the accelerating run, $\bar\tau - \hat D\dot\theta = m\ddot\theta$ by least
    squares, with $m = m_{22}$ (a), $2M_{12} + m_{11}$ (b), $m_{11}$ (c).

    `torque_hold`: how the logged torque relates to the samples, as in [`identify`][]: `"zoh"`
    (the tests' controller holds each torque over its sample interval, as
    [`sequential_tests`][] simulates) or `"sample"`.

    **Returns:** `(a, details)` with `a = [M12, m11, m22, D1, D2, g1, g2]` and a dict of the
    per-test estimates.
    """
    if torque_hold not in ("zoh", "sample"):
        raise ValueError(f"identify_sequential: torque_hold must be 'zoh' or 'sample'; got {torque_hold!r}")
    g_hat = jnp.asarray(tests["g_hat"]) if "g_hat" in tests else static_gravity(tests["static_q"], tests["static_tau"])
    joints = {"a": 1, "b": 0, "c": 0}
    friction, inertia = {}, {}
    for name, joint in joints.items():
        const = _single_axis(tests[name]["constant"], joint, g_hat, window, order, torque_hold)
        v, f = [], []
        for qd, _, tb in const:
            k = int(len(qd) * (1 - steady_fraction))
            v.append(qd[k:]), f.append(tb[k:])
        v, f = jnp.concatenate(v), jnp.concatenate(f)
        D = (v @ f) / (v @ v)
        ((qd, qdd, tb),) = _single_axis([tests[name]["accelerating"]], joint, g_hat, window, order, torque_hold)
        m = (qdd @ (tb - D * qd)) / (qdd @ qdd)
        friction[name], inertia[name] = D, m
    m22 = inertia["a"]
    m11 = inertia["c"]
    M12 = (inertia["b"] - inertia["c"]) / 2
    D1 = 0.5 * (friction["b"] + friction["c"])
    a = jnp.stack([M12, m11, m22, D1, friction["a"], g_hat[0], g_hat[1]])
    return a, dict(g_hat=g_hat, friction=friction, inertia=inertia, consistent=is_physically_consistent(a))
