"""Independent reference engines for the arm: Pinocchio and MuJoCo, for tests and benchmarks.

Built without scarajax's dynamics code: the Pinocchio model straight from the physical
parameters, the MuJoCo model from [`to_mjcf`][]. Needs the `test` extra
(`pip install "scarajax[test]"`, which brings `pin` and `mujoco`).

[`mujoco_log`][] makes identification logs in MuJoCo: a closed-loop run under a digital
controller written here in NumPy, logged through an encoder and a noisy torque sensor, so
that identification can be tested on data that scarajax's own simulator did not make.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable

import numpy as np

from . import params as _params
from .dataset import Dataset
from .mjcf import to_mjcf
from .trajectories import FourierSeries, JointReference

try:
    import mujoco
    import pinocchio as pin
except ImportError as err:  # pragma: no cover - exercised only without the test extra
    raise ImportError("scarajax.references needs Pinocchio and MuJoCo: pip install 'scarajax[test]'") from err

ArmParams = _params.ArmParams


def pinocchio_model(p: ArmParams) -> pin.Model:
    v = {k: float(x) for k, x in p.as_dict().items()}
    model = pin.Model()
    model.gravity = pin.Motion(np.array([0.0, -v["g"], 0.0]), np.zeros(3))
    j1 = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "joint1")
    model.appendBodyToJoint(
        j1,
        pin.Inertia(v["m1"], np.array([v["d1"], 0.0, 0.0]), np.eye(3) * v["I1"]),
        pin.SE3.Identity(),
    )
    j2 = model.addJoint(j1, pin.JointModelRZ(), pin.SE3(np.eye(3), np.array([v["l1"], 0.0, 0.0])), "joint2")
    model.appendBodyToJoint(
        j2,
        pin.Inertia(v["m2"], np.array([v["d2"], 0.0, 0.0]), np.eye(3) * v["I2"]),
        pin.SE3.Identity(),
    )
    return model


def pinocchio_terms(p: ArmParams, q, qd, qdd) -> dict[str, np.ndarray]:
    """M (crba), C (computeCoriolisMatrix), g, and tau = rnea + D qd."""
    model = pinocchio_model(p)
    data = model.createData()
    q, qd, qdd = (np.asarray(x, float) for x in (q, qd, qdd))
    M = np.array(pin.crba(model, data, q))
    M = np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle
    C = np.array(pin.computeCoriolisMatrix(model, data, q, qd))
    g = np.array(pin.computeGeneralizedGravity(model, data, q))
    D = np.array([float(p.D1), float(p.D2)])
    tau = np.array(pin.rnea(model, data, q, qd, qdd)) + D * qd
    return dict(M=M, C=C, g=g, tau=tau)


def mujoco_model(p: ArmParams, **kw) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(to_mjcf(p, **kw))


def mujoco_terms(p: ArmParams, q, qd, qdd) -> dict[str, np.ndarray]:
    """M (mj_fullM), bias = C qd + g (qfrc_bias), passive = -D qd (qfrc_passive), tau (mj_inverse)."""
    m = mujoco_model(p)
    d = mujoco.MjData(m)
    d.qpos[:] = q
    d.qvel[:] = qd
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)  # MuJoCo >= 4 signature (m, d, dst)
    out = dict(M=M, bias=d.qfrc_bias.copy(), passive=d.qfrc_passive.copy())
    d.qacc[:] = qdd
    mujoco.mj_inverse(m, d)
    out["tau"] = d.qfrc_inverse.copy()
    return out


def mujoco_rollout(
    arms, q0, qd0, nstep: int, dt: float, *, tau=None, nthread: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Roll out arms in MuJoCo (`mujoco.rollout`, its RK4 integrator, step `dt`).

    **Arguments:** `arms` one `ArmParams` or a list; `q0, qd0` shape `(2,)` or `(nbatch, 2)`;
    `tau` open-loop torques `(nstep, 2)` or `(nbatch, nstep, 2)` (default zero);
    `nthread` MuJoCo threads (default: all cores).

    **Returns:** `(qpos, qvel)`, each `(nbatch, nstep, 2)`: the states after each step.
    """
    import os

    from mujoco import rollout

    arms = [arms] if isinstance(arms, ArmParams) else list(arms)
    models = [mujoco_model(p, timestep=dt, integrator="RK4") for p in arms]
    nbatch = len(models)
    q0 = np.broadcast_to(np.asarray(q0, float), (nbatch, 2))
    qd0 = np.broadcast_to(np.asarray(qd0, float), (nbatch, 2))
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nthread = os.cpu_count() if nthread is None else nthread
    datas = [mujoco.MjData(models[0]) for _ in range(nthread)]
    state0 = np.zeros((nbatch, mujoco.mj_stateSize(models[0], spec)))
    for i, m in enumerate(models):
        d = datas[0]
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = q0[i], qd0[i]
        mujoco.mj_getState(m, d, state0[i], spec)
    ctrl = np.zeros((nbatch, nstep, 2)) if tau is None else np.broadcast_to(np.asarray(tau, float), (nbatch, nstep, 2))
    state, _ = rollout.rollout(models, datas, state0, np.ascontiguousarray(ctrl), nstep=nstep)
    # FULLPHYSICS layout: time, qpos, qvel, act, ...
    return state[:, :, 1:3], state[:, :, 3:5]


# ----------------------------------------------------------------------------------------------
# Closed-loop identification logs from MuJoCo

_CONTROLLERS = ("gravity_pd", "computed_torque")
_TORQUES = ("held", "sample")
_HARMONICS = 3  # the default reference: harmonics 1..3 of omega per joint
_AMPLITUDE = (0.3, 0.6)  # rad, each joint's summed harmonic amplitude, drawn uniformly
_OFFSET = 1.0  # rad, each joint's mean angle drawn from [-_OFFSET, _OFFSET]
_MAX_PHYSICS_DT = 1e-4  # s, the default physics step is the largest divisor of 1/rate not above it
_MAX_LOOP_SPEED = 0.2  # bandwidth / rate above which a digital loop at that rate is refused
_VELOCITY_FILTER_HZ = 100.0  # cutoff of the controller's velocity filter (at most rate / 5)


def _positive_number(value, name: str, *, allow_zero: bool = False) -> float:
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not (value >= 0 if allow_zero else value > 0):
        rule = "a finite number >= 0" if allow_zero else "a finite number > 0"
        raise ValueError(f"mujoco_log: {name} must be {rule}; got {name}={value!r}")
    return float(value)


def _model_terms(a, q1, q2, v1, v2):
    """`(M11, M12, M22, b1, b2)` of the closed form with base parameters `a`, b = h + D qd + g
    (the controller's own model, on Python floats for speed)."""
    s2, c2 = math.sin(q2), math.cos(q2)
    c1, c12 = math.cos(q1), math.cos(q1 + q2)
    k = a[0] * c2
    s = a[0] * s2
    b1 = -s * (v2 * v2 + 2.0 * v1 * v2) + a[3] * v1 + a[5] * c1 + a[6] * c12
    b2 = s * v1 * v1 + a[4] * v2 + a[6] * c12
    return 2.0 * k + a[1], k + a[2], a[2], b1, b2


def _default_reference(rng: np.random.Generator, omega: float) -> FourierSeries:
    """A slow multi-sine per joint: harmonics 1..3 of `omega` with amplitudes falling as 1/k,
    summing to 0.3-0.6 rad, random phases and mean angles."""
    k = np.arange(1, _HARMONICS + 1)
    w = (1.0 / k) / np.sum(1.0 / k)
    amp = rng.uniform(*_AMPLITUDE, size=(2, 1)) * w
    phase = rng.uniform(0.0, 2.0 * np.pi, size=(2, _HARMONICS))
    q0 = rng.uniform(-_OFFSET, _OFFSET, size=2)
    return FourierSeries(q0=q0, a=amp * np.cos(phase), b=amp * np.sin(phase), omega=omega)


def _reference_table(reference, times: np.ndarray, need_qdd: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`q_d, qd_d, qdd_d`, each `(len(times), 2)` float64, of a reference at the given times."""
    if isinstance(reference, JointReference):
        import jax

        out = jax.vmap(reference)(np.asarray(times))  # eager: one dispatch per operation, no compile
        return tuple(np.asarray(x, np.float64) for x in (out.q, out.qd, out.qdd))
    rule = "reference(t) must return (q_d, qd_d) or (q_d, qd_d, qdd_d), each of shape (2,)"
    rows, size = [], None
    for t in times:
        out = reference(float(t))
        try:
            out = tuple(out)
        except TypeError:
            raise ValueError(f"mujoco_log: {rule}; got {type(out).__name__} at t={float(t)!r}") from None
        if len(out) not in (2, 3) or any(np.shape(x) != (2,) for x in out) or size not in (None, len(out)):
            raise ValueError(f"mujoco_log: {rule}; got shapes {[np.shape(x) for x in out]} at t={float(t)!r}")
        if size is None and len(out) == 2 and need_qdd:
            raise ValueError(
                "mujoco_log: controller='computed_torque' needs the reference acceleration: reference(t) must "
                "return (q_d, qd_d, qdd_d)"
            )
        size = len(out)
        rows.append(out if size == 3 else (*out, np.zeros(2)))
    qs, qds, qdds = zip(*rows, strict=True)
    table = tuple(np.asarray(x, np.float64) for x in (qs, qds, qdds))
    if not all(np.all(np.isfinite(x)) for x in table):
        raise ValueError("mujoco_log: reference(t) returned a non-finite value")
    return table


def mujoco_log(
    p: ArmParams,
    *,
    duration: float = 10.0,
    rate: float = 1000.0,
    physics_dt: float | None = None,
    controller: str = "gravity_pd",
    reference: Callable | None = None,
    omega: float = 1.0,
    bandwidth: float = 15.0,
    model_error: float = 0.1,
    counts_per_rev: int | None = 2**16,
    torque_noise: float = 0.01,
    transient: bool = False,
    start_offset: float = 0.5,
    seed: int = 0,
    torque: str = "held",
) -> tuple[Dataset, dict]:
    r"""A measured closed-loop log of the arm `p` simulated in MuJoCo, for identification tests.

    The plant is MuJoCo's model of [`to_mjcf`][]`(p)`, integrated by MuJoCo's RK4 with step
    `physics_dt`. A controller written here in NumPy (not scarajax's controllers or dynamics)
    closes the loop and the log passes through an encoder and a noisy torque sensor.

    **Control.** A reference $q_d(t)$ is tracked by
    - `controller="gravity_pd"`: $\tau = K_p (q_d - q_m) + K_d (\dot q_d - \dot q_m) + \hat g(q_m)$,
      with constant symmetric gains $K_p = \omega_c^2 \hat M(\bar q)$, $K_d = 2\omega_c \hat M(\bar q)$,
      $\hat M(\bar q)$ the model's inertia matrix at the reference's mean elbow angle and
      $\omega_c$ = `bandwidth` (rad/s): the loop is critically damped at $\omega_c$ there,
      on any arm (diagonal gains scaled by $\hat m_{11}, \hat m_{22}$ were unstable at 100 Hz on
      arms whose inertia matrix is nearly singular);
    - `controller="computed_torque"`: $\tau = \hat M(q_m)(\ddot q_d + K_p e + K_d \dot e) +
      \hat h + \hat D \dot q_m + \hat g$ with $K_p = \omega_c^2$, $K_d = 2\omega_c$;

    where the controller's model $\hat a = (1 + $ `model_error`$)\,a$ scales every true base
    parameter. With `torque="held"` the controller is digital: at each sample $t_k = k/$`rate`
    it reads the (quantized) angle $q_m$, estimates $\dot q_m$ by the backward difference of
    $q_m$ through a first-order low-pass (cutoff `min(100, rate / 5)` Hz), and its torque is held
    over $[t_k, t_{k+1})$ (`physics_dt` divides the control period). With `torque="sample"` the
    same law is evaluated at every physics step from the exact state (a continuous-time
    controller, held only over the physics step).

    **Reference.** `reference=None`: a slow multi-sine per joint, harmonics 1, 2, 3 of `omega`
    (rad/s) with amplitudes falling as $1/k$ and summing to 0.3-0.6 rad, random phases and mean
    angles in $[-1, 1]$ rad (a [`FourierSeries`][], drawn from `seed`). Otherwise a
    [`JointReference`][] or a callable `reference(t) -> (q_d, qd_d)` or `(q_d, qd_d, qdd_d)`
    (the acceleration is needed by `"computed_torque"`).

    **Start.** `transient=False`: the arm starts on the reference, $q(0) = q_d(0)$,
    $\dot q(0) = \dot q_d(0)$. `transient=True`: at rest, `start_offset` rad off the reference
    on each joint (random signs from `seed`), so the first ~0.5 s of the log hold the loop's
    start-up transient, with accelerations of order $\omega_c^2$ times the offset. No sample is
    dropped either way.

    **Log.** Samples at $t_k = k/$`rate`, $k = 0..n-1$, $n = $ `round(duration * rate) + 1`:
    the angles through an encoder of `counts_per_rev` counts, $q^m = \delta\,\mathrm{round}(q/\delta)$,
    $\delta = 2\pi/$`counts_per_rev` (`None`: exact); the torque applied at $t_k$
    (`"held"`: the command held over the interval that starts at $t_k$; `"sample"`: the
    instantaneous value at $t_k$) plus white Gaussian noise of standard deviation `torque_noise`
    times each joint's RMS torque over the log. Noise, reference and start are drawn from
    `numpy.random.default_rng` streams spawned from `seed`.

    **Arguments** besides those above: `duration` (s); `rate` the control and logging rate (Hz,
    e.g. 100 to 1000; `bandwidth / rate` must be at most 0.2); `physics_dt` (s; default: the
    largest divisor of the control period not above 0.1 ms).

    **Returns:** `(dataset, truth)`: a [`Dataset`][] (float64 when JAX's x64 mode is on, as in
    the tests and experiments) with `t (n,)`, `q (n, 2)`,
    `tau (n, 2)` (and `torque_hold="zoh"` for `"held"`, `"sample"` for `"sample"` where the
    `Dataset` has that field), and a dict of ground truth: `a (7,)` the true base parameters
    ([`base_parameters`][]`(p)`), `a_model (7,)` the controller's, `t`, the exact `q, qd` at the
    samples and MuJoCo's `qdd` there (under the torque applied from $t_k$), the noise-free
    `tau`, the reference `q_d, qd_d`, `torque_std (2,)` the noise level in N m, `reference`
    (the reference object), and `settings` (every option, the gains, the physics step).

    Raises `ValueError` naming the argument for a bad argument, `RuntimeError` if the closed loop
    diverges.
    """
    if not isinstance(p, ArmParams):
        raise ValueError(f"mujoco_log: p must be ArmParams; got {type(p).__name__}")
    if p.batch_shape != ():
        raise ValueError(f"mujoco_log: p must be one arm; got a batch of shape {p.batch_shape}")
    _params.validate_params(p)
    duration = _positive_number(duration, "duration")
    rate = _positive_number(rate, "rate")
    omega = _positive_number(omega, "omega")
    bandwidth = _positive_number(bandwidth, "bandwidth")
    torque_noise = _positive_number(torque_noise, "torque_noise", allow_zero=True)
    start_offset = _positive_number(start_offset, "start_offset", allow_zero=True)
    if controller not in _CONTROLLERS:
        raise ValueError(f"mujoco_log: controller must be one of {_CONTROLLERS}; got controller={controller!r}")
    if torque not in _TORQUES:
        raise ValueError(f"mujoco_log: torque must be one of {_TORQUES}; got torque={torque!r}")
    if not isinstance(transient, bool):
        raise ValueError(f"mujoco_log: transient must be True or False; got transient={transient!r}")
    if not (isinstance(seed, numbers.Integral) and not isinstance(seed, bool) and seed >= 0):
        raise ValueError(f"mujoco_log: seed must be a non-negative integer; got seed={seed!r}")
    if not (
        isinstance(model_error, numbers.Real)
        and not isinstance(model_error, bool)
        and math.isfinite(model_error)
        and model_error > -1
    ):
        raise ValueError(f"mujoco_log: model_error must be a finite number > -1; got model_error={model_error!r}")
    if counts_per_rev is not None and not (
        isinstance(counts_per_rev, numbers.Integral) and not isinstance(counts_per_rev, bool) and counts_per_rev >= 1
    ):
        raise ValueError(
            f"mujoco_log: counts_per_rev must be a positive integer or None; got counts_per_rev={counts_per_rev!r}"
        )
    if reference is not None and not callable(reference):
        raise ValueError(f"mujoco_log: reference must be callable or None; got reference={reference!r}")
    T = 1.0 / rate
    if bandwidth * T > _MAX_LOOP_SPEED:
        raise ValueError(
            f"mujoco_log: rate={rate!r} Hz is too slow for bandwidth={bandwidth!r} rad/s "
            f"(bandwidth / rate must be at most {_MAX_LOOP_SPEED})"
        )
    n = int(round(duration * rate)) + 1
    if physics_dt is None:
        sub = max(1, math.ceil(T / _MAX_PHYSICS_DT - 1e-9))
    else:
        physics_dt = _positive_number(physics_dt, "physics_dt")
        sub = round(T / physics_dt)
        if sub < 1 or abs(sub * physics_dt - T) > 1e-9 * T:
            raise ValueError(f"mujoco_log: physics_dt={physics_dt!r} s must divide the control period 1/rate = {T!r} s")
    h = T / sub

    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3)]
    rng_ref, rng_start, rng_noise = streams
    ref = _default_reference(rng_ref, omega) if reference is None else reference
    a = np.asarray(_params.base_parameters(p), np.float64)
    a_hat = a * (1.0 + float(model_error))
    ct = controller == "computed_torque"
    ah = tuple(float(x) for x in a_hat)
    times = np.arange(n) * T
    if torque == "held":
        r_q, r_qd, r_qdd = _reference_table(ref, times, ct)
    else:
        r_q, r_qd, r_qdd = _reference_table(ref, np.arange((n - 1) * sub + 1) * h, ct)
    if ct:
        Kp, Kd = np.diag(np.full(2, bandwidth**2)), np.diag(np.full(2, 2.0 * bandwidth))
    else:  # the model's inertia at the reference's mean elbow angle: the loop has ~bandwidth there
        M11, M12, M22, _, _ = _model_terms(ah, 0.0, float(np.mean(r_q[:, 1])), 0.0, 0.0)
        M_bar = np.array([[M11, M12], [M12, M22]])
        Kp, Kd = bandwidth**2 * M_bar, 2.0 * bandwidth * M_bar
    (kp11, kp12), (kp21, kp22) = Kp.tolist()
    (kd11, kd12), (kd21, kd22) = Kd.tolist()

    def law(q1, q2, v1, v2, r1, r2, rd1, rd2, rdd1, rdd2):
        """The torque of the control law at measured (q, v) and reference (r, rd, rdd)."""
        e1, e2, ed1, ed2 = r1 - q1, r2 - q2, rd1 - v1, rd2 - v2
        u1 = kp11 * e1 + kp12 * e2 + kd11 * ed1 + kd12 * ed2
        u2 = kp21 * e1 + kp22 * e2 + kd21 * ed1 + kd22 * ed2
        if ct:
            M11, M12, M22, b1, b2 = _model_terms(ah, q1, q2, v1, v2)
            u1, u2 = rdd1 + u1, rdd2 + u2
            return M11 * u1 + M12 * u2 + b1, M12 * u1 + M22 * u2 + b2
        c12 = math.cos(q1 + q2)
        return u1 + ah[5] * math.cos(q1) + ah[6] * c12, u2 + ah[6] * c12

    if transient:
        q_start = r_q[0] + start_offset * rng_start.choice([-1.0, 1.0], size=2)
        qd_start = np.zeros(2)
    else:
        q_start, qd_start = r_q[0].copy(), r_qd[0].copy()

    delta = None if counts_per_rev is None else 2.0 * math.pi / int(counts_per_rev)

    def encoder(x):  # a new array, never a view of MuJoCo's state
        return np.array(x) if delta is None else delta * np.round(x / delta)

    m = mujoco_model(p, timestep=h, integrator="RK4")
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q_start, qd_start
    q_log, qd_log, qdd_log, tau_log = (np.empty((n, 2)) for _ in range(4))
    ctrl = d.ctrl
    if torque == "held":
        fc = min(_VELOCITY_FILTER_HZ, rate / 5.0)
        alpha = math.exp(-2.0 * math.pi * fc * T)
        qm_prev = encoder(q_start)
        v1, v2 = (float(x) for x in qd_start)  # the controller knows how the arm starts
        for k in range(n):
            q_log[k], qd_log[k] = d.qpos, d.qvel
            qm = encoder(d.qpos)
            if k:
                v1 = alpha * v1 + (1.0 - alpha) * (qm[0] - qm_prev[0]) / T
                v2 = alpha * v2 + (1.0 - alpha) * (qm[1] - qm_prev[1]) / T
            qm_prev = qm
            ctrl[:] = law(qm[0], qm[1], v1, v2, *r_q[k], *r_qd[k], *r_qdd[k])
            mujoco.mj_forward(m, d)
            qdd_log[k], tau_log[k] = d.qacc, ctrl
            if k < n - 1:
                mujoco.mj_step(m, d, sub)
    else:
        qpos, qvel = d.qpos, d.qvel
        for j in range(len(r_q)):
            ctrl[:] = law(qpos[0], qpos[1], qvel[0], qvel[1], *r_q[j], *r_qd[j], *r_qdd[j])
            if j % sub == 0:
                k = j // sub
                mujoco.mj_forward(m, d)
                q_log[k], qd_log[k], qdd_log[k], tau_log[k] = qpos, qvel, d.qacc, ctrl
            if j < len(r_q) - 1:
                mujoco.mj_step(m, d)
        r_q, r_qd = r_q[::sub], r_qd[::sub]
    bad_acc = d.warning[int(mujoco.mjtWarning.mjWARN_BADQACC)].number
    if bad_acc or not all(np.all(np.isfinite(x)) for x in (q_log, qd_log, qdd_log, tau_log)):
        raise RuntimeError(
            f"mujoco_log: the closed loop diverged (controller={controller!r}, bandwidth={bandwidth!r} rad/s, "
            f"rate={rate!r} Hz)"
        )

    sigma = torque_noise * np.sqrt(np.mean(tau_log**2, axis=0))
    tau_m = tau_log + sigma * rng_noise.standard_normal((n, 2))
    fields = dict(t=times, q=encoder(q_log), tau=tau_m)
    if "torque_hold" in {f.name for f in dataclasses.fields(Dataset)}:
        fields["torque_hold"] = "zoh" if torque == "held" else "sample"
    dataset = Dataset(**fields)
    settings = dict(
        duration=duration,
        rate=rate,
        physics_dt=h,
        substeps=sub,
        integrator="RK4",
        controller=controller,
        bandwidth=bandwidth,
        Kp=Kp,
        Kd=Kd,
        model_error=float(model_error),
        velocity_filter_hz=min(_VELOCITY_FILTER_HZ, rate / 5.0) if torque == "held" else None,
        omega=omega,
        counts_per_rev=counts_per_rev,
        torque_noise=torque_noise,
        transient=transient,
        start_offset=start_offset,
        seed=int(seed),
        torque=torque,
    )
    truth = dict(
        a=a,
        a_model=a_hat,
        t=times,
        q=q_log,
        qd=qd_log,
        qdd=qdd_log,
        tau=tau_log,
        q_d=r_q,
        qd_d=r_qd,
        torque_std=sigma,
        reference=ref,
        settings=settings,
    )
    return dataset, truth
