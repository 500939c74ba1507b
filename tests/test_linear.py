"""Linearization, pole placement, LQR, observer and the StateFeedback controller."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla
from conftest import assert_rel_close

import scarajax as sj
from scarajax.control.linear import (
    LinearModel,
    StateFeedback,
    check_stable,
    closed_loop,
    gravity_stiffness,
    linearize,
    lqr,
    observer_gain,
    place_poles,
    solve_lyapunov,
    static_gain,
    transfer_function,
)
from scarajax.simulation import simulate

N = 20


@pytest.fixture(scope="module")
def batch():
    """The default arm and N random arms (stacked), with random joint angles."""
    randoms = sj.unstack_params(sj.random_arm(jax.random.key(3), (N,)))
    arms = sj.stack_params([sj.default_arm(), *randoms])
    q0 = jnp.asarray(np.random.default_rng(5).uniform(-np.pi, np.pi, (N + 1, 2)))
    return arms, q0


def _spec_and_exact(p, q0, **kw):
    return linearize(p, q0, **kw), linearize(p, q0, exact=True, **kw)


# ---------------------------------------------------------------------------- linearization


@pytest.mark.parametrize("compensated", [False, True])
def test_spec_equals_exact_jacobians_at_equilibria(batch, compensated):
    arms, q0 = batch
    both = jax.vmap(lambda p, q: _spec_and_exact(p, q, gravity_compensated=compensated))
    spec, exact = jax.jit(both)(arms, q0)
    for i in range(N + 1):
        assert_rel_close(exact.A[i], spec.A[i], 1e-12, err_msg=f"A, arm {i}")
        assert_rel_close(exact.B[i], spec.B[i], 1e-12, err_msg=f"B, arm {i}")
    np.testing.assert_array_equal(spec.C[0], np.eye(2, 4))
    np.testing.assert_array_equal(spec.D[0], np.zeros((2, 2)))
    if compensated:  # K = 0: the lower-left block vanishes
        np.testing.assert_array_equal(spec.A[:, 2:, :2], 0.0)


def test_structure_of_spec_model():
    p, q0 = sj.default_arm(), jnp.array([0.3, 0.7])
    lin = linearize(p, q0)
    J, K = sj.mass_matrix(p, q0), gravity_stiffness(p, q0)
    Dm = np.diag([float(p.D1), float(p.D2)])
    Jinv = np.linalg.inv(J)
    want = np.block([[np.zeros((2, 2)), np.eye(2)], [-Jinv @ K, -Jinv @ Dm]])
    assert_rel_close(lin.A, want, 1e-14)
    assert_rel_close(lin.B, np.vstack([np.zeros((2, 2)), Jinv]), 1e-14)
    # without gravity K = 0, so compensated and uncompensated models coincide
    horiz = p.replace(g=0.0)
    np.testing.assert_array_equal(linearize(horiz, q0).A, linearize(horiz, q0, gravity_compensated=True).A)


def _dM_dq2(a, q):
    """dM/dq2 in closed form (M depends on q2 only through M12 cos q2)."""
    return -a[0] * np.sin(q[1]) * np.array([[2.0, 1.0], [1.0, 0.0]])


def _coriolis_jacobians(a, q, qd):
    """dh/dq and dh/dqd of h = [-M12 S2 (qd2^2 + 2 qd1 qd2), M12 S2 qd1^2], by hand."""
    s, c = a[0] * np.sin(q[1]), a[0] * np.cos(q[1])
    dh_dq = np.array([[0.0, -c * (qd[1] ** 2 + 2 * qd[0] * qd[1])], [0.0, c * qd[0] ** 2]])
    dh_dqd = np.array([[-2 * s * qd[1], -2 * s * (qd[0] + qd[1])], [2 * s * qd[0], 0.0]])
    return dh_dq, dh_dqd


def test_exact_differs_off_equilibrium_by_dM_term(batch):
    """tau0 = g(q0) + delta, qd0 = 0: the arm accelerates (qdd0 = J^-1 delta != 0) and the exact
    Jacobian gains the column -J^-1 (dM/dq2) qdd0 that the notes' model neglects."""
    arms, q0s = batch
    delta = np.array([3.0, -2.0])
    for i in (0, 1, 2):
        p, q0 = sj.unstack_params(arms)[i], np.asarray(q0s[i])
        a = np.asarray(sj.base_parameters(p))
        tau0 = np.asarray(sj.gravity_torque(p, q0)) + delta
        spec, exact = linearize(p, q0), linearize(p, q0, tau0=tau0, exact=True)
        J = np.asarray(sj.mass_matrix(p, q0))
        qdd0 = np.linalg.solve(J, delta)
        want = np.zeros((4, 4))
        want[2:, 1] = -np.linalg.solve(J, _dM_dq2(a, q0) @ qdd0)
        diff = np.asarray(exact.A - spec.A)
        assert np.abs(diff).max() > 1e-3 * np.abs(spec.A).max(), "they differ off equilibrium"
        assert_rel_close(diff, want, 1e-12, err_msg=f"arm {i}")
        assert_rel_close(exact.B, spec.B, 1e-14)  # B = [0; M(q0)^-1] either way


def test_exact_differs_with_velocity_by_coriolis_terms():
    """qd0 != 0 (tau0 = g(q0)): the Coriolis Jacobians and the dM term both appear."""
    p, q0, qd0 = sj.default_arm(), np.array([0.4, 1.1]), np.array([1.5, -2.0])
    a = np.asarray(sj.base_parameters(p))
    spec, exact = linearize(p, q0), linearize(p, q0, qd0=qd0, exact=True)
    J = np.asarray(sj.mass_matrix(p, q0))
    h = np.asarray(sj.coriolis_centrifugal(p, q0, qd0))
    qdd0 = np.linalg.solve(J, -h - a[3:5] * qd0)
    dh_dq, dh_dqd = _coriolis_jacobians(a, q0, qd0)
    dq = dh_dq + np.stack([np.zeros(2), _dM_dq2(a, q0) @ qdd0], axis=1)
    want = np.zeros((4, 4))
    want[2:, :2] = -np.linalg.solve(J, dq)
    want[2:, 2:] = -np.linalg.solve(J, dh_dqd)
    diff = np.asarray(exact.A - spec.A)
    assert np.abs(diff).max() > 1e-2 * np.abs(spec.A).max()
    assert_rel_close(diff, want, 1e-12)
    # the compensated variant: at tau = g(q) + 0 and qd0 = 0 the exact model has K = 0 too
    spec_c, exact_c = _spec_and_exact(p, q0, gravity_compensated=True)
    assert_rel_close(exact_c.A, spec_c.A, 1e-12)


def test_gravity_stiffness_closed_form_vs_autodiff(batch):
    arms, q0 = batch
    K = jax.vmap(gravity_stiffness)(arms, q0)
    K_ad = jax.vmap(jax.jacfwd(sj.gravity_torque, argnums=1))(arms, q0)
    assert_rel_close(K, K_ad, 1e-14)
    assert np.allclose(K, np.swapaxes(K, 1, 2))  # symmetric (g = dP/dq)


def test_linearize_argument_errors():
    p = sj.default_arm()
    with pytest.raises(ValueError, match="tau0 and qd0"):
        linearize(p, [0.1, 0.2], tau0=[1.0, 0.0])
    with pytest.raises(ValueError, match="q0 must have shape"):
        linearize(p, [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="batch"):
        linearize(sj.random_arm(jax.random.key(0), (3,)), [0.1, 0.2])


@pytest.mark.slow  # long: kept in the slow set
def test_base_parameters_and_float32():
    p = sj.default_arm()
    q0 = jnp.array([0.3, -0.4])
    assert_rel_close(linearize(sj.base_parameters(p), q0).A, linearize(p, q0).A, 0)
    p32 = sj.default_arm(dtype=jnp.float32)
    lin32 = linearize(p32, q0.astype(jnp.float32))
    assert lin32.A.dtype == jnp.float32
    F32, P32 = lqr(lin32, jnp.ones(4, jnp.float32), jnp.ones(2, jnp.float32))
    F64, P64 = lqr(linearize(p, q0), np.ones(4), np.ones(2))
    assert F32.dtype == P32.dtype == jnp.float32
    assert_rel_close(P32, P64, 1e-4)
    assert transfer_function(lin32, 1j).dtype == jnp.complex64


# ---------------------------------------------------------------------------- transfer function


def test_transfer_function_vs_direct_formula():
    lin = linearize(sj.default_arm(), jnp.array([0.3, 0.7]))
    A, B, C = (np.asarray(x) for x in (lin.A, lin.B, lin.C))
    for s in (0.0, 1.0, 2.5j, -0.3 + 4j):
        want = C @ np.linalg.inv(s * np.eye(4) - A) @ B
        assert_rel_close(transfer_function(lin, s), want, 1e-12, err_msg=f"s={s}")
    G = jax.vmap(lambda s: transfer_function(lin, s))(jnp.array([1j, 2j]))
    assert G.shape == (2, 2, 2)
    # static gain of the open loop under gravity: K dq = u, so G(0) = K^-1
    K = gravity_stiffness(sj.default_arm(), jnp.array([0.3, 0.7]))
    assert_rel_close(transfer_function(lin, 0.0).real, np.linalg.inv(K), 1e-12)


def test_closed_loop_dc_gain_is_identity():
    lin = linearize(sj.default_arm(), jnp.array([0.3, 0.7]), gravity_compensated=True)
    F = place_poles(lin, jnp.array([-3 + 2j, -3 - 2j, -4.0, -5.0]))
    S_D = static_gain(lin, F)
    cl = closed_loop(lin, F, S_D)
    G0 = transfer_function(cl, 0.0)
    dc = -np.asarray(cl.C) @ np.linalg.solve(np.asarray(cl.A), np.asarray(cl.B))  # DC gain
    assert_rel_close(G0, dc, 1e-12)
    assert_rel_close(G0, np.eye(2), 1e-12)
    with pytest.raises(ValueError, match="F must have shape"):
        static_gain(lin, jnp.zeros((4, 2)))


# ---------------------------------------------------------------------------- pole placement


def _sorted_eig(M):
    e = np.linalg.eigvals(np.asarray(M))
    return e[np.lexsort((e.imag, e.real))]


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("compensated", [False, True])
def test_place_poles(exact, compensated):
    poles = np.array([-2 + 3j, -2 - 3j, -4.0, -7.0])
    for i, p in enumerate([sj.default_arm(), sj.random_arm(jax.random.key(7))]):
        lin = linearize(p, jnp.array([0.5, -1.2]), exact=exact, gravity_compensated=compensated)
        F = place_poles(lin, poles)
        assert F.shape == (2, 4)
        np.testing.assert_allclose(
            _sorted_eig(lin.A - lin.B @ F), _sorted_eig(np.diag(poles)), atol=1e-10, err_msg=f"arm {i}"
        )
        check_stable(lin, F)


def test_place_poles_formula_matches_notes():
    p, q0 = sj.default_arm(), jnp.array([0.5, -1.2])
    lin = linearize(p, q0)
    F = place_poles(lin, [-1.0, -2.0, -3.0, -4.0])  # s^2 + 3 s + 2 and s^2 + 7 s + 12
    J, K = np.asarray(sj.mass_matrix(p, q0)), np.asarray(gravity_stiffness(p, q0))
    X, Y = np.diag([2.0, 12.0]), np.diag([3.0, 7.0])
    Dm = np.diag([float(p.D1), float(p.D2)])
    assert_rel_close(F, np.hstack([J @ X - K, J @ Y - Dm]), 1e-13)


def test_place_poles_errors():
    lin = linearize(sj.default_arm(), jnp.array([0.1, 0.2]))
    with pytest.raises(ValueError, match=r"poles\[0:2\].*conjugate"):
        place_poles(lin, [-1 + 1j, -2 - 1j, -3, -4])
    with pytest.raises(ValueError, match=r"poles\[2:4\]"):
        place_poles(lin, [-1, -2, -3 + 1j, -4])
    with pytest.raises(ValueError, match="poles must have shape"):
        place_poles(lin, [-1, -2, -3])
    bad = LinearModel(lin.A, lin.A[:, 2:], lin.C, lin.D)
    with pytest.raises(ValueError, match=r"lin.B must be \[0; B2\]"):
        place_poles(bad, [-1, -2, -3, -4])
    singular = LinearModel(lin.A, lin.B.at[2:].set(1.0), lin.C, lin.D)
    with pytest.raises(ValueError, match="invertible"):
        place_poles(singular, [-1, -2, -3, -4])


# ---------------------------------------------------------------------------- LQR and observer


WEIGHTS = [
    (np.eye(4), np.eye(2)),
    (np.diag([400.0, 400.0, 1.0, 1.0]), np.diag([1.0, 2.0])),
    (np.diag([1e6, 1e6, 1e2, 1e2]), 1e-3 * np.eye(2)),
    (np.diag([1.0, 1.0, 0.0, 0.0]), np.array([[2.0, 0.5], [0.5, 1.0]])),
]


@pytest.mark.parametrize("compensated", [False, True])
def test_lqr_vs_scipy(compensated):
    arms = [sj.default_arm(), *sj.unstack_params(sj.random_arm(jax.random.key(11), (3,)))]
    q0s = np.random.default_rng(2).uniform(-np.pi, np.pi, (len(arms), 2))
    solve = jax.jit(lambda lin, Q, R: lqr(lin, Q, R))
    worst = 0.0
    for p, q0 in zip(arms, q0s, strict=True):
        lin = linearize(p, q0, gravity_compensated=compensated)
        A, B = np.asarray(lin.A), np.asarray(lin.B)
        for Q, R in WEIGHTS:
            F, P = solve(lin, Q, R)
            P_ref = sla.solve_continuous_are(A, B, Q, R)
            err = np.abs(P - P_ref).max() / np.abs(P_ref).max()
            worst = max(worst, err)
            assert err < 1e-9, (Q, R, err)
            assert_rel_close(F, np.linalg.solve(R, B.T @ P_ref), 1e-9)
            check_stable(lin, F)
    print(f"worst LQR relative error vs scipy: {worst:.2e}")


@pytest.mark.slow  # long: kept in the slow set
def test_lqr_diagonal_weights_grad_and_vmap():
    lin = linearize(sj.default_arm(), jnp.array([0.2, 0.9]), gravity_compensated=True)
    F1, _ = lqr(lin, jnp.array([10.0, 10.0, 1.0, 1.0]), jnp.array([1.0, 1.0]))
    F2, _ = lqr(lin, np.diag([10.0, 10.0, 1.0, 1.0]), np.eye(2))
    assert_rel_close(F1, F2, 1e-14)

    def cost(r):  # optimal cost from x0, differentiated through the Newton iteration
        x0 = jnp.array([0.1, -0.1, 0.0, 0.0])
        return x0 @ lqr(lin, jnp.array([10.0, 10.0, 1.0, 1.0]), jnp.array([r, 1.0]))[1] @ x0

    g = jax.grad(cost)(2.0)
    fd = (cost(2.0 + 1e-5) - cost(2.0 - 1e-5)) / 2e-5
    assert abs(g - fd) <= 1e-6 * abs(fd)
    Fs = jax.vmap(lambda r: lqr(lin, jnp.ones(4), r * jnp.ones(2))[0])(jnp.array([0.5, 1.0]))
    assert_rel_close(Fs[1], lqr(lin, np.eye(4), np.eye(2))[0], 1e-12)
    with pytest.raises(ValueError, match="R must be positive definite"):
        lqr(lin, np.eye(4), np.diag([1.0, 0.0]))
    with pytest.raises(ValueError, match="Q must be symmetric"):
        lqr(lin, np.triu(np.ones((4, 4))), np.eye(2))


def test_solve_lyapunov():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 4)) - 4 * np.eye(4)
    Q = rng.normal(size=(4, 4))
    Q = Q @ Q.T
    X = solve_lyapunov(jnp.asarray(A), jnp.asarray(Q))
    assert_rel_close(X, sla.solve_continuous_lyapunov(A, -Q), 1e-12)


def test_observer_gain():
    lin = linearize(sj.default_arm(), jnp.array([0.3, 0.7]), gravity_compensated=True)
    Qo, Ro = np.diag([1.0, 1.0, 100.0, 100.0]), 1e-4 * np.eye(2)
    L = observer_gain(lin, Qo, Ro)
    assert L.shape == (4, 2)
    assert np.all(check_stable(lin, L, "L", observer=True).real < 0)
    # the steady-state Kalman gain: L = Pf C^T Ro^-1 with Pf the filter Riccati solution
    A, C = np.asarray(lin.A), np.asarray(lin.C)
    Pf = sla.solve_continuous_are(A.T, C.T, Qo, Ro)
    assert_rel_close(L, Pf @ C.T @ np.linalg.inv(Ro), 1e-9)
    poles = np.array([-20.0, -25.0, -30 + 3j, -30 - 3j])
    Lp = observer_gain(lin, poles=poles)
    np.testing.assert_allclose(_sorted_eig(lin.A - Lp @ lin.C), _sorted_eig(np.diag(poles)), atol=1e-9)
    with pytest.raises(ValueError, match="either poles or the weights"):
        observer_gain(lin, Qo, Ro, poles=poles)
    with pytest.raises(ValueError, match="needs both Qo and Ro"):
        observer_gain(lin, Qo)


# ---------------------------------------------------------------------------- stability checks


def test_unstable_designs_raise_naming_the_argument():
    p = sj.default_arm()
    up = jnp.array([np.pi / 2, 0.0])  # upright: unstable under gravity without compensation
    lin = linearize(p, up)
    assert np.linalg.eigvals(np.asarray(lin.A)).real.max() > 0
    with pytest.raises(ValueError, match=r"F does not give a stable closed loop.*eig\(A - B F\)"):
        check_stable(lin, jnp.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"StateFeedback.design: F does not give a stable"):
        StateFeedback.design(p, up, poles=[1.0, -2.0, -3.0, -4.0])
    with pytest.raises(ValueError, match=r"design: L does not give a stable observer"):
        StateFeedback.design(p, up, observer=True, observer_poles=[-1.0, -2.0, 3.0, -4.0])
    good = StateFeedback.design(p, up)
    with pytest.raises(ValueError, match=r"StateFeedback: F does not give a stable"):
        StateFeedback(good.reference, good.q_op, good.lin, jnp.zeros((2, 4)), good.S_D, good.a_hat)
    with pytest.raises(ValueError, match=r"StateFeedback: L does not give a stable observer"):
        StateFeedback(good.reference, good.q_op, good.lin, good.F, good.S_D, good.a_hat, L=jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="F must have shape"):
        StateFeedback(good.reference, good.q_op, good.lin, good.F.T, good.S_D, good.a_hat)


def test_design_under_jit_and_interface():
    p = sj.default_arm()
    q_d = jnp.array([0.6, 0.4])
    F_jit = jax.jit(lambda q: StateFeedback.design(p, q).F)(q_d)
    c = StateFeedback.design(p, q_d)
    assert_rel_close(F_jit, c.F, 1e-14)
    assert c.init_state(q_d, jnp.zeros(2)).shape == (0,)
    tau, z = c(0.0, q_d, jnp.zeros(2), c.init_state(q_d, jnp.zeros(2)))
    assert_rel_close(tau, sj.gravity_torque(p, q_d), 1e-14)  # at rest on target: only g(q)
    co = StateFeedback.design(p, q_d, observer=True, Qo=np.eye(4), Ro=1e-3 * np.eye(2))
    z0 = co.init_state(q_d + 0.1, jnp.ones(2))
    np.testing.assert_allclose(z0, [0.1, 0.1, 0.0, 0.0], atol=1e-15)
    d = co.diagnostics(0.0, q_d + 0.1, jnp.ones(2), z0)
    assert set(d) >= {"e", "x_hat"}
    np.testing.assert_allclose(d["e"], [0.1, 0.1], atol=1e-15)
    with pytest.raises(ValueError, match="either poles or"):
        StateFeedback.design(p, q_d, poles=[-1, -1, -2, -2], Q=np.eye(4), R=np.eye(2))


# ---------------------------------------------------------------------------- closed loop


@eqx.filter_jit
def _run(plant, controller, q0, qd0):
    # jitted as a whole so runs with the same controller structure share one compilation
    return simulate(plant, controller, q0, qd0, t1=3.0, dt=1e-3, save_every=10)


@pytest.mark.parametrize("observer", [False, True])
@pytest.mark.parametrize("method", ["poles", "lqr"])
def test_state_feedback_regulates_nonlinear_arm(observer, method):
    """From q_d + [0.1, -0.1] at rest the nonlinear arm reaches q_d: final error < 1e-4 rad
    (measured about 6e-8 rad for the default poles and 3e-5 rad for this LQR)."""
    p = sj.default_arm()
    q_d = jnp.array([0.6, 0.4])
    lqr_weights = dict(Q=np.diag([400.0, 400.0, 1.0, 1.0]), R=np.eye(2))
    kw = dict(poles=None) if method == "poles" else lqr_weights
    c = StateFeedback.design(p, q_d, observer=observer, **kw)
    tr = _run(p, c, q_d + jnp.array([0.1, -0.1]), jnp.zeros(2))
    assert not tr.diverged
    err = np.abs(np.asarray(tr.q[-1] - q_d)).max()
    assert err < 1e-4, err
    assert np.abs(np.asarray(tr.info["e"][-1])).max() < 1e-4


def test_observer_velocity_estimate_converges():
    """Started with the wrong velocity estimate (0 while qd0 = [0.5, -0.3]), the observer's
    velocity error decays: below 2e-2 rad/s after 0.5 s (what remains is the linearization's
    model error during the transient) and below 1e-8 rad/s at the end."""
    p = sj.default_arm()
    q_d = jnp.array([0.6, 0.4])
    c = StateFeedback.design(p, q_d, observer=True)
    tr = _run(p, c, q_d + jnp.array([0.1, -0.1]), jnp.array([0.5, -0.3]))
    ve = np.abs(np.asarray(tr.z[:, 2:] - tr.qd)).max(axis=1)
    assert ve[0] == pytest.approx(0.5)
    assert ve[tr.t >= 0.5].max() < 2e-2
    assert ve[-1] < 1e-8
    np.testing.assert_allclose(tr.info["x_hat"], tr.z, atol=0)
    assert np.abs(np.asarray(tr.q[-1] - q_d)).max() < 1e-4
