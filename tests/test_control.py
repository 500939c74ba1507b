"""Each controller of the notes on the default arm: tracking, error dynamics, Lyapunov
functions, and bad gains."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scarajax as sj
from scarajax.control import adaptive_V, adaptive_Vdot, gravity_pd_V, gravity_pd_Vdot

P = sj.default_arm()
A = sj.base_parameters(P)
REF = sj.FourierSeries(
    q0=jnp.array([0.3, 0.8]),
    a=jnp.array([[0.4, 0.1], [0.3, -0.2]]),
    b=jnp.array([[0.0, 0.1], [0.2, 0.0]]),
    omega=2.0,
)
Q0 = REF(0.0).q + jnp.array([0.05, -0.05])  # start off the reference
QD0 = REF(0.0).qd
KP, KD = sj.ComputedTorque.critically_damped(10.0)


@jax.jit
def run(ctrl, q0=Q0, qd0=QD0):
    return sj.simulate(P, ctrl, q0, qd0, t1=4.0, dt=1e-3, save_every=10)


def tail_error(tr, key="e", n=100):
    return float(jnp.abs(tr.info[key][-n:]).max())


def test_computed_torque_error_dynamics_are_exactly_linear():
    """e_dd + Kd e_d + Kp e = 0 with e(0) = e0, e_d(0) = 0: e = e0 (1 + w t) exp(-w t)."""
    tr = run(sj.ComputedTorque(REF, A, Kp=KP, Kd=KD))
    e0 = Q0 - REF(0.0).q
    w = 10.0
    t = tr.t[:, None]
    expected = e0 * (1 + w * t) * jnp.exp(-w * t)
    # RK4 with dt = 1 ms on this stiff-free closed loop: global error ~ (w dt)^4 e0
    np.testing.assert_allclose(tr.info["e"], expected, atol=1e-9)
    assert not bool(tr.diverged)


@pytest.mark.parametrize(
    "name,ctrl,bound",
    [
        ("FF+PD", sj.InverseDynamicsFFPD(REF, A, Kp=np.array([200.0, 50.0]), Kd=np.array([30.0, 8.0])), 1e-6),
        ("FB+PD", sj.InverseDynamicsFBPD(REF, A, Kp=np.array([200.0, 50.0]), Kd=np.array([30.0, 8.0])), 1e-6),
        ("CT", sj.ComputedTorque(REF, A, Kp=KP, Kd=KD), 1e-8),
        ("RAC", sj.ResolvedAcceleration(REF, P, A, Kp=KP, Kd=KD), 1e-8),
    ],
)
def test_tracking_with_exact_model(name, ctrl, bound):
    tr = run(ctrl)
    key = "e_p" if name == "RAC" else "e"
    assert tail_error(tr, key) < bound, (name, tail_error(tr, key))
    assert float(jnp.abs(tr.info[key][0]).max()) > 1e-3  # it really started off the reference


@pytest.mark.slow  # long: kept in the slow set
def test_feedforward_tracks_from_the_reference_state_only():
    """FF is open loop: exact from the reference's initial state, but an initial error on the
    gravity-loaded arm is not corrected."""
    on = run(sj.InverseDynamicsFF(REF, A), REF(0.0).q, REF(0.0).qd)
    # open loop about an unstable (gravity-loaded) motion: integration error grows, slowly
    assert tail_error(on) < 1e-3
    off = run(sj.InverseDynamicsFF(REF, A))
    assert tail_error(off) > 1e-2


def test_gravity_pd_lyapunov_function_decreases_and_error_converges():
    q_d = jnp.array([0.8, -0.5])
    ctrl = sj.GravityPD(q_d, A, Kp=np.array([50.0, 20.0]), Kd=np.array([10.0, 4.0]))
    tr = jax.jit(lambda c: sj.simulate(P, c, jnp.zeros(2), jnp.zeros(2), t1=4.0, dt=1e-3, save_every=1))(ctrl)
    V = jax.vmap(lambda t, q, qd: gravity_pd_V(P, ctrl, t, q, qd))(tr.t, tr.q, tr.qd)
    Vdot = jax.vmap(lambda t, q, qd: gravity_pd_Vdot(P, ctrl, t, q, qd))(tr.t, tr.q, tr.qd)
    assert float(jnp.diff(V).max()) <= 1e-12 * float(V[0])  # non-increasing (to rounding)
    assert bool(jnp.all(Vdot <= 0))
    # V(t) - V(0) = integral of Vdot (trapezoid on the saved grid)
    integral = jnp.concatenate([jnp.zeros(1), jnp.cumsum(0.5 * (Vdot[1:] + Vdot[:-1]) * jnp.diff(tr.t))])
    np.testing.assert_allclose(V - V[0], integral, atol=1e-4 * float(V[0]))
    assert float(jnp.abs(tr.q[-1] - q_d).max()) < 1e-4


def test_gravity_pd_without_compensation_leaves_an_offset():
    a_no_g = A.at[5:].set(0.0)
    ctrl = sj.GravityPD(jnp.array([0.8, -0.5]), a_no_g, Kp=np.array([50.0, 20.0]), Kd=np.array([10.0, 4.0]))
    tr = jax.jit(lambda c: sj.simulate(P, c, jnp.zeros(2), jnp.zeros(2), t1=4.0, dt=1e-3, save_every=50))(ctrl)
    assert float(jnp.abs(tr.q[-1] - jnp.array([0.8, -0.5])).max()) > 0.05


def test_adaptive_lyapunov_and_convergence():
    ctrl = sj.Adaptive(
        REF,
        A * 0.5,
        Lambda=np.array([10.0, 10.0]),
        K_D=np.array([20.0, 5.0]),
        Gamma=np.array([0.5, 2.0, 0.5, 5.0, 5.0, 200.0, 50.0]),
    )
    tr = jax.jit(lambda c: sj.simulate(P, c, Q0, QD0, t1=8.0, dt=1e-3, save_every=10))(ctrl)
    V = jax.vmap(lambda t, q, qd, z: adaptive_V(P, ctrl, t, q, qd, z))(tr.t, tr.q, tr.qd, tr.z)
    Vdot = jax.vmap(lambda t, q, qd, z: adaptive_Vdot(P, ctrl, t, q, qd, z))(tr.t, tr.q, tr.qd, tr.z)
    assert float(jnp.diff(V).max()) <= 1e-9 * float(V[0])
    assert bool(jnp.all(Vdot <= 0))
    assert float(V[-1]) < 0.1 * float(V[0])
    assert tail_error(tr) < 5e-3
    assert float(jnp.abs(tr.info["e"][:50]).max()) > 5 * tail_error(tr)


@pytest.mark.slow  # long: kept in the slow set
def test_sliding_mode_is_robust_to_model_error():
    bl = sj.SlidingMode(REF, A * 0.8, Lambda=np.array([10.0, 10.0]), K=np.array([15.0, 5.0]), boundary_layer=0.1)
    tr = run(bl)
    assert tail_error(tr) < 5e-3
    # the same model error without the switching term tracks much worse
    weak = sj.SlidingMode(REF, A * 0.8, Lambda=np.array([10.0, 10.0]), K=np.array([1e-3, 1e-3]), boundary_layer=0.1)
    assert tail_error(run(weak)) > 3 * tail_error(tr)
    # pure sgn with fixed steps: tracks, but the torque chatters
    sgn = sj.SlidingMode(REF, A * 0.8, Lambda=np.array([10.0, 10.0]), K=np.array([15.0, 5.0]))
    assert tail_error(run(sgn)) < 5e-3

    def chatter(ctrl):  # mean torque change per 1 ms step over the last second
        tr = jax.jit(lambda c: sj.simulate(P, c, Q0, QD0, t1=2.0, dt=1e-3, save_every=1))(ctrl)
        return float(jnp.abs(jnp.diff(tr.tau[-1000:], axis=0)).mean())

    assert chatter(sgn) > 20 * chatter(bl)


@pytest.mark.slow  # long: kept in the slow set
def test_self_tuning_identifies_the_model_online():
    ctrl = sj.SelfTuning(REF, A * 0.5, Kp=KP, Kd=KD, P0=100.0, filter_bandwidth=20.0)
    tr = jax.jit(lambda c: sj.simulate(P, c, Q0, QD0, t1=5.0, dt=1e-3, save_every=10))(ctrl)
    rel = jnp.abs(tr.info["a_hat"][-1] - A) / jnp.abs(A)
    assert float(rel.max()) < 0.05, rel
    assert tail_error(tr) < 5e-3


def test_resolved_acceleration_damped_least_squares_near_the_boundary():
    """A circle that grazes the outer boundary L = l1 + l2 (the stretched singularity)."""
    circle = sj.TaskCircle(center=jnp.array([0.35, 0.0]), radius=0.345, omega=1.5)
    q0, _ = sj.inverse_kinematics(P, circle(0.0).p, 1)
    q0 = q0 + jnp.array([0.0, 0.3])  # start bent, away from the singular line
    ctrl = sj.ResolvedAcceleration(circle, P, A, Kp=KP, Kd=KD, dls_damping=0.05, dls_threshold=0.1)
    tr = jax.jit(lambda c: sj.simulate(P, c, q0, jnp.zeros(2), t1=4.0, dt=1e-3, save_every=10))(ctrl)
    assert bool(tr.info["dls_active"].any()) and not bool(tr.info["dls_active"].all())
    assert not bool(tr.diverged) and bool(jnp.all(jnp.isfinite(tr.tau)))
    # away from the boundary the tip is on the circle
    far = ~tr.info["dls_active"]
    assert float(jnp.abs(jnp.where(far[:, None], tr.info["e_p"], 0.0))[-100:].max()) < 5e-3


@pytest.mark.slow  # long: kept in the slow set
def test_joint_controller_accepts_task_reference_through_ik():
    line = sj.TaskLine(jnp.array([0.5, 0.1]), jnp.array([0.3, 0.4]), 2.0)
    ref = sj.JointFromTask(line, P, elbow=1.0)
    q0 = ref(0.0).q
    ctrl = sj.ComputedTorque(ref, A, Kp=KP, Kd=KD)
    tr = jax.jit(lambda c: sj.simulate(P, c, q0, jnp.zeros(2), t1=3.0, dt=1e-3, save_every=10))(ctrl)
    tips = jax.vmap(lambda q: sj.forward_kinematics(P, q))(tr.q)
    np.testing.assert_allclose(tips[-1], [0.3, 0.4], atol=1e-8)
    assert float(jnp.abs(tr.info["e"]).max()) < 1e-8


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: sj.ComputedTorque(REF, A, Kp=np.array([-1.0, 1.0]), Kd=KD), "Kp must be positive definite"),
        (
            lambda: sj.GravityPD(np.zeros(2), A, Kp=np.array([[1.0, 2.0], [2.0, 1.0]]), Kd=KD),
            "Kp must be positive definite",
        ),
        (lambda: sj.GravityPD(np.zeros(2), A, Kp=KP, Kd=np.array([[1.0, 0.5], [0.0, 1.0]])), "Kd must be symmetric"),
        (lambda: sj.InverseDynamicsFFPD(REF, A, Kp=KP, Kd=np.zeros(3)), "Kd must be a scalar"),
        (lambda: sj.SlidingMode(REF, A, Lambda=np.array([0.0, 1.0]), K=np.ones(2)), "Lambda must be positive definite"),
        (lambda: sj.SlidingMode(REF, A, Lambda=np.ones(2), K=np.ones(2), boundary_layer=-0.1), "boundary_layer"),
        (
            lambda: sj.Adaptive(REF, A, Lambda=np.ones(2), K_D=np.ones(2), Gamma=-np.ones(7)),
            "Gamma must be positive definite",
        ),
        (lambda: sj.SelfTuning(REF, A, Kp=KP, Kd=KD, filter_bandwidth=0.0), "filter_bandwidth"),
        (lambda: sj.ResolvedAcceleration(REF, P, A, Kp=KP, Kd=KD, dls_damping=-1.0), "dls_damping"),
        (lambda: sj.ComputedTorque(np.zeros(3), A, Kp=KP, Kd=KD), "reference"),
        (lambda: sj.ComputedTorque(REF, np.zeros(5), Kp=KP, Kd=KD), "a_hat"),
    ],
)
def test_bad_gains_raise_naming_the_argument(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_references_have_exact_derivatives():
    refs = [
        REF,
        sj.Quintic(jnp.zeros(2), jnp.array([1.0, -0.5]), 2.0, 0.5),
        sj.sinusoid([0.1, 0.2], [0.3, 0.4], 1.7, [0.5, -0.2]),
        sj.JointFromTask(sj.TaskCircle(jnp.array([0.3, 0.2]), 0.15, 2.0), P),
    ]
    for ref in refs:
        for t in (0.3, 1.1, 2.2):
            s = ref(t)
            qd = jax.jacfwd(lambda tt, ref=ref: ref(tt).q)(t)
            qdd = jax.jacfwd(lambda tt, ref=ref: ref(tt).qd)(t)
            np.testing.assert_allclose(s.qd, qd, atol=1e-10)
            np.testing.assert_allclose(s.qdd, qdd, atol=1e-9)
    for task in (sj.TaskLine(jnp.zeros(2), jnp.ones(2), 1.5), sj.TaskCircle(jnp.zeros(2), 0.2, 3.0, 0.4)):
        s = task(0.7)
        np.testing.assert_allclose(s.pd, jax.jacfwd(lambda tt, task=task: task(tt).p)(0.7), atol=1e-10)
        np.testing.assert_allclose(s.pdd, jax.jacfwd(lambda tt, task=task: task(tt).pd)(0.7), atol=1e-10)
    with pytest.raises(ValueError, match="T must be positive"):
        sj.Quintic(jnp.zeros(2), jnp.ones(2), 0.0)
