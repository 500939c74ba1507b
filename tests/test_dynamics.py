import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_rel_close
from jax.test_util import check_grads

import scarajax as sj

# The four routes compute the same float64 quantities in different orders: rounding only.
_RTOL = 1e-10


@pytest.fixture(scope="module")
def batch(arms, states):
    q, qd, qdd = states
    return sj.stack_params(arms), jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd)


def test_four_routes_agree_batched(batch):
    P, q, qd, qdd = batch
    ref = jax.vmap(sj.inverse_dynamics)(P, q, qd, qdd)
    for method in sj.METHODS[1:]:
        tau = jax.jit(jax.vmap(lambda p, a, b, c, m=method: sj.inverse_dynamics(p, a, b, c, method=m)))(P, q, qd, qdd)
        for i in range(len(q)):
            assert_rel_close(tau[i], ref[i], _RTOL, err_msg=f"{method} sample {i}")


def test_regressor_equals_inverse_dynamics(batch):
    P, q, qd, qdd = batch
    a = jax.vmap(sj.base_parameters)(P)
    Y = jax.vmap(sj.regressor)(q, qd, qd, qdd)
    assert Y.shape == (len(q), 2, 7)
    tau = jnp.einsum("nij,nj->ni", Y, a)
    ref = jax.vmap(sj.inverse_dynamics)(P, q, qd, qdd)
    for i in range(len(q)):
        assert_rel_close(tau[i], ref[i], _RTOL)


def test_regressor_with_reference_velocity(batch):
    """zeta(q, qd, qd_r, qdd_r) a = M qdd_r + C(q, qd) qd_r + D qd + g (the adaptive-control form)."""
    P, q, qd, qdd = batch
    rng = np.random.default_rng(11)
    qd_r = jnp.asarray(rng.normal(size=q.shape))
    for i in range(len(q)):
        p = sj.unstack_params(P)[i] if i < 3 else None
        if p is None:
            break
        a = sj.base_parameters(p)
        lhs = sj.regressor(q[i], qd[i], qd_r[i], qdd[i]) @ a
        rhs = (
            sj.mass_matrix(p, q[i]) @ qdd[i]
            + sj.coriolis_matrix(p, q[i], qd[i]) @ qd_r[i]
            + sj.friction_torque(p, qd[i])
            + sj.gravity_torque(p, q[i])
        )
        assert_rel_close(lhs, rhs, _RTOL)


def test_forward_inverse_round_trip(batch):
    P, q, qd, qdd = batch
    tau = jax.vmap(sj.inverse_dynamics)(P, q, qd, qdd)
    back = jax.vmap(sj.forward_dynamics)(P, q, qd, tau)
    for i in range(len(q)):
        assert_rel_close(back[i], qdd[i], 1e-9)


def test_h_equals_C_qd_and_properties(batch):
    P, q, qd, _ = batch
    h = jax.vmap(sj.coriolis_centrifugal)(P, q, qd)
    Cqd = jnp.einsum("nij,nj->ni", jax.vmap(sj.coriolis_matrix)(P, q, qd), qd)
    np.testing.assert_allclose(h, Cqd, rtol=1e-12, atol=1e-12)
    N = jax.vmap(sj.skew_symmetry_matrix)(P, q, qd)
    assert bool(jnp.all(jax.vmap(sj.is_skew_symmetric)(N)))
    x = jnp.asarray(np.random.default_rng(2).normal(size=q.shape))
    np.testing.assert_allclose(jnp.einsum("ni,nij,nj->n", x, N, x), 0.0, atol=1e-12)
    M = jax.vmap(sj.mass_matrix)(P, q)
    np.testing.assert_allclose(M, jnp.swapaxes(M, 1, 2), atol=0)
    assert bool(jnp.all(jax.vmap(sj.is_positive_definite)(M)))


def test_skew_symmetry_test_detects_a_wrong_C():
    p = sj.default_arm()
    q, qd = jnp.array([0.1, 0.8]), jnp.array([1.0, -2.0])
    N_wrong = sj.mass_matrix_dot(p, q, qd) - 1.0 * sj.coriolis_matrix(p, q, qd)
    assert not bool(sj.is_skew_symmetric(N_wrong))


def test_energy_balance(batch):
    """dE/dt = qd^T (tau - D qd): power in minus friction loss (gravity in the potential)."""
    P, q, qd, qdd = batch
    for i in range(5):
        p = sj.unstack_params(P)[i]
        E = lambda x, v, p=p: sj.kinetic_energy(p, x, v) + sj.potential_energy(p, x)  # noqa: E731
        dE = jax.jvp(E, (q[i], qd[i]), (qd[i], qdd[i]))[1]
        tau = sj.inverse_dynamics(p, q[i], qd[i], qdd[i])
        np.testing.assert_allclose(dE, qd[i] @ (tau - sj.friction_torque(p, qd[i])), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(
            jax.grad(sj.potential_energy, argnums=1)(p, q[i]), sj.gravity_torque(p, q[i]), atol=1e-12
        )


def test_reaction_forces_match_newton_euler(batch):
    """The reactions of the third route equal the Newton-Euler joint forces rotated to the base."""
    P, q, qd, qdd = batch
    for i in range(5):
        p = sj.unstack_params(P)[i]
        _, reac = sj.inverse_dynamics_reaction_forces(p, q[i], qd[i], qdd[i])
        ne = sj.newton_euler(p, q[i], qd[i], qdd[i])
        R1 = np.array([[np.cos(q[i][0]), -np.sin(q[i][0])], [np.sin(q[i][0]), np.cos(q[i][0])]])
        c, s = np.cos(q[i].sum()), np.sin(q[i].sum())
        R2 = np.array([[c, -s], [s, c]])
        np.testing.assert_allclose(reac[0], R1 @ ne["f"][0, :2], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(reac[1], R2 @ ne["f"][1, :2], rtol=1e-10, atol=1e-10)


def test_static_reactions_carry_the_weight():
    p = sj.default_arm()
    z = jnp.zeros(2)
    _, reac = sj.inverse_dynamics_reaction_forces(p, jnp.array([0.4, 0.3]), z, z)
    np.testing.assert_allclose(reac[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(reac[:, 1], [(5.0 + 3.0) * 9.81, 3.0 * 9.81], rtol=1e-14)


def test_base_parameter_input_matches_physical(batch):
    P, q, qd, qdd = batch
    p = sj.unstack_params(P)[4]
    a = sj.base_parameters(p)
    for fn in (sj.mass_matrix, sj.gravity_torque):
        np.testing.assert_array_equal(fn(a, q[0]), fn(p, q[0]))
    np.testing.assert_array_equal(
        sj.inverse_dynamics(a, q[0], qd[0], qdd[0]), sj.inverse_dynamics(p, q[0], qd[0], qdd[0])
    )


# Second-order checks nest autodiff through the Lagrange route's own Hessians and are slow to
# compile; first order is enough there, the closed form is checked to second order.
_GRAD_ORDER = {"closed_form": 2, "lagrange": 1, "newton_euler": 1, "reaction_forces": 2}


@pytest.mark.parametrize(
    "method", [m if m == "closed_form" else pytest.param(m, marks=pytest.mark.slow) for m in sj.METHODS]
)  # the closed form by default, the other routes (each compiles its own gradients) in the slow set
def test_gradients_of_inverse_dynamics(method):
    p = sj.default_arm()
    q, qd, qdd = jnp.array([0.3, -0.9]), jnp.array([0.7, 1.5]), jnp.array([-2.0, 0.4])
    f = jax.jit(lambda x, v, w: sj.inverse_dynamics(p, x, v, w, method=method))
    check_grads(f, (q, qd, qdd), order=_GRAD_ORDER[method], modes=["fwd", "rev"])
    g = jax.jit(lambda pp: sj.inverse_dynamics(pp, q, qd, qdd, method=method))
    check_grads(g, (p,), order=1, modes=["fwd", "rev"])


@pytest.mark.slow  # long: kept in the slow set
def test_gradients_of_forward_dynamics_and_regressor():
    p = sj.default_arm()
    q, qd, qdd = jnp.array([0.3, -0.9]), jnp.array([0.7, 1.5]), jnp.array([-2.0, 0.4])
    tau = jnp.array([3.0, -1.0])
    check_grads(jax.jit(lambda x, v, t: sj.forward_dynamics(p, x, v, t)), (q, qd, tau), order=2, modes=["fwd", "rev"])
    check_grads(jax.jit(lambda pp: sj.forward_dynamics(pp, q, qd, tau)), (p,), order=2, modes=["fwd", "rev"])
    check_grads(jax.jit(sj.regressor), (q, qd, qd * 0.5, qdd), order=2, modes=["fwd", "rev"])


def test_float32_dynamics():
    p = sj.default_arm(dtype=jnp.float32)
    q, qd, qdd = (jnp.array(x, jnp.float32) for x in ([0.3, -0.9], [0.7, 1.5], [-2.0, 0.4]))
    p64 = sj.default_arm()
    for method in sj.METHODS:
        tau = jax.jit(lambda a, b, c, m=method: sj.inverse_dynamics(p, a, b, c, method=m))(q, qd, qdd)
        assert tau.dtype == jnp.float32
        ref = sj.inverse_dynamics(p64, q.astype(float), qd.astype(float), qdd.astype(float))
        np.testing.assert_allclose(tau, ref, rtol=1e-5)
    assert sj.forward_dynamics(p, q, qd, qdd).dtype == jnp.float32
    assert sj.regressor(q, qd, qd, qdd).dtype == jnp.float32


def test_vmap_over_parameters_only_and_states_only():
    P = sj.random_arm(jax.random.key(9), (8,))
    q, qd, qdd = jnp.array([0.1, 0.2]), jnp.array([0.3, 0.4]), jnp.array([0.5, 0.6])
    tau_p = jax.vmap(sj.inverse_dynamics, in_axes=(0, None, None, None))(P, q, qd, qdd)
    assert tau_p.shape == (8, 2)
    Q = jnp.tile(q, (6, 1))
    tau_s = jax.vmap(sj.inverse_dynamics, in_axes=(None, 0, None, None))(sj.default_arm(), Q, qd, qdd)
    assert tau_s.shape == (6, 2)


def test_bad_input_errors():
    p = sj.default_arm()
    z = np.zeros(2)
    with pytest.raises(ValueError, match="method must be one of"):
        sj.inverse_dynamics(p, z, z, z, method="featherstone")
    with pytest.raises(ValueError, match="needs the physical parameters"):
        sj.inverse_dynamics(sj.base_parameters(p), z, z, z, method="lagrange")
    with pytest.raises(ValueError, match=r"qdd must have shape \(2,\)"):
        sj.inverse_dynamics(p, z, z, np.zeros(3))
    with pytest.raises(ValueError, match="batch of arms"):
        sj.mass_matrix(sj.stack_params([p, p]), z)
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        sj.mass_matrix(np.zeros(5), z)


def test_regressor_products_without_the_matrix(states):
    from scarajax.regressor import regressor_times, regressor_transpose_times

    q, qd, qdd = states
    rng = np.random.default_rng(3)
    a, s = rng.normal(size=(len(q), 7)), rng.normal(size=(len(q), 2))
    Y = jax.vmap(sj.regressor)(q, qd, qd[::-1], qdd)
    ya = jax.vmap(regressor_times)(q, qd, qd[::-1], qdd, a)
    yts = jax.vmap(regressor_transpose_times)(q, qd, qd[::-1], qdd, s)
    np.testing.assert_allclose(ya, jnp.einsum("nij,nj->ni", Y, a), rtol=0, atol=1e-12)
    np.testing.assert_allclose(yts, jnp.einsum("nij,ni->nj", Y, s), rtol=0, atol=1e-12)


def test_forward_dynamics_components_equals_the_vector_form():
    """The component form the simulator calls gives forward_dynamics' values (random arms,
    states far from the origin, both parameter forms) and the same derivatives."""
    key = jax.random.key(7)
    P = sj.random_arm(key, (64,))
    a = jax.vmap(sj.base_parameters)(P)
    rng = np.random.default_rng(7)
    q, qd, tau = (jnp.asarray(rng.uniform(-s, s, (64, 2))) for s in (40.0, 8.0, 30.0))
    want = jax.vmap(sj.forward_dynamics)(P, q, qd, tau)
    for p in (P, a):
        got = jax.vmap(lambda p, x, v, u: jnp.stack(sj.forward_dynamics_components(p, tuple(x), tuple(v), tuple(u))))(
            p, q, qd, tau
        )
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-12)
    g_vec = jax.grad(lambda x: sj.forward_dynamics(a[0], x, qd[0], tau[0])[1])(q[0])
    g_cmp = jax.grad(lambda x: sj.forward_dynamics_components(a[0], tuple(x), tuple(qd[0]), tuple(tau[0]))[1])(q[0])
    np.testing.assert_allclose(g_cmp, g_vec, rtol=1e-13)
