import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import scarajax as sj

_TOL = 1e-12  # float64 trigonometry on O(1) lengths


def _grid(n=400, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-np.pi, np.pi, (n, 2))


def test_dh_and_modified_dh_give_the_closed_form_tip(arms):
    qs = _grid(60)
    for p in arms[:10]:
        fk = jax.vmap(lambda q, p=p: sj.forward_kinematics(p, q))(qs)
        dh = jax.vmap(lambda q, p=p: sj.tip_from_transforms(p, q))(qs)
        mdh = jax.vmap(lambda q, p=p: sj.tip_from_transforms(p, q, modified=True))(qs)
        np.testing.assert_allclose(dh, fk, atol=_TOL)
        np.testing.assert_allclose(mdh, fk, atol=_TOL)
        # the orientation of 0T2 is the same in both conventions: rotation by q1 + q2
        T = sj.base_to_link2(p, qs[0])
        Tm = sj.base_to_link2(p, qs[0], modified=True)
        np.testing.assert_allclose(T[:3, :3], Tm[:3, :3], atol=_TOL)
        np.testing.assert_allclose(np.arctan2(T[1, 0], T[0, 0]), np.angle(np.exp(1j * qs[0].sum())), atol=_TOL)


def test_link_transforms_match_the_notes():
    p = sj.default_arm()
    q = np.array([0.3, -1.2])
    T = sj.link_transforms(p, q)
    C2, S2 = np.cos(q[1]), np.sin(q[1])
    expected_T2 = np.array([[C2, -S2, 0, 0.3 * C2], [S2, C2, 0, 0.3 * S2], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(T[1], expected_T2, atol=_TOL)
    Tm = sj.link_transforms(p, q, modified=True)
    expected_Tm2 = np.array([[C2, -S2, 0, 0.4], [S2, C2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(Tm[1], expected_Tm2, atol=_TOL)


def test_jacobian_det_and_jdot(arms):
    qs, qds = jnp.asarray(_grid(50)), jnp.asarray(_grid(50, seed=1))

    @jax.jit
    def terms(p, q, qd):
        return dict(
            J=sj.jacobian(p, q),
            J_ad=jax.jacfwd(lambda x: sj.forward_kinematics(p, x))(q),
            det=sj.jacobian_det(p, q),
            Jdot=sj.jacobian_dot(p, q, qd),
            Jdot_ad=jax.jvp(lambda x: sj.jacobian(p, x), (q,), (qd,))[1],
            w=sj.manipulability(p, q),
        )

    batched = jax.vmap(terms, in_axes=(None, 0, 0))
    for p in arms[:10]:
        t = batched(p, qs, qds)
        np.testing.assert_allclose(t["J"], t["J_ad"], atol=_TOL)
        dets = np.linalg.det(np.asarray(t["J"]))
        np.testing.assert_allclose(dets, float(p.l1 * p.l2) * np.sin(qs[:, 1]), atol=_TOL)
        np.testing.assert_allclose(t["det"], dets, atol=_TOL)
        np.testing.assert_allclose(t["Jdot"], t["Jdot_ad"], atol=_TOL)
        JJt = np.einsum("nij,nkj->nik", t["J"], t["J"])
        np.testing.assert_allclose(t["w"], np.sqrt(np.abs(np.linalg.det(JJt))), atol=1e-7)


def test_singular_lines():
    p = sj.default_arm()
    for q2 in (0.0, np.pi, -np.pi):
        assert bool(sj.is_singular(p, np.array([0.7, q2])))
        J = sj.jacobian(p, np.array([0.7, q2]))
        assert np.linalg.matrix_rank(np.asarray(J), tol=1e-9) == 1
    assert not bool(sj.is_singular(p, np.array([0.7, 0.5])))


@pytest.mark.parametrize("elbow", [1, -1])
def test_ik_round_trip_over_workspace(arms, elbow):
    for p in arms[:8]:
        l1, l2 = float(p.l1), float(p.l2)
        rng = np.random.default_rng(5)
        # sample targets uniformly in the annulus, away from its edges
        r = rng.uniform(abs(l1 - l2) + 1e-3, l1 + l2 - 1e-3, 200)
        phi = rng.uniform(-np.pi, np.pi, 200)
        xy = np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
        q, ok = jax.vmap(lambda t, p=p: sj.inverse_kinematics(p, t, elbow))(xy)
        qc, okc = jax.vmap(lambda t, p=p: sj.inverse_kinematics_circles(p, t, elbow))(xy)
        assert bool(jnp.all(ok)) and bool(jnp.all(okc))
        assert bool(jnp.all(elbow * q[:, 1] >= 0))
        back = jax.vmap(lambda x, p=p: sj.forward_kinematics(p, x))(q)
        np.testing.assert_allclose(back, xy, atol=1e-10)
        # both constructions give the same angles (modulo 2 pi)
        np.testing.assert_allclose(np.angle(np.exp(1j * (q - qc))), 0.0, atol=1e-9)


def test_ik_recovers_the_configuration_on_each_branch():
    p = sj.default_arm()
    for q in _grid(100, seed=3):
        xy = sj.forward_kinematics(p, q)
        elbow = 1 if q[1] >= 0 else -1
        q_ik, ok = sj.inverse_kinematics(p, xy, elbow)
        assert bool(ok)
        np.testing.assert_allclose(np.angle(np.exp(1j * (q_ik - q))), 0.0, atol=1e-7)


def test_ik_unreachable_raises_when_concrete():
    p = sj.default_arm()
    with pytest.raises(ValueError, match=r"unreachable.*L=1\.0"):
        sj.inverse_kinematics(p, np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="unreachable"):
        sj.inverse_kinematics(p, np.array([0.05, 0.0]))  # inside the inner hole |l1 - l2| = 0.1
    with pytest.raises(ValueError, match="unreachable"):
        sj.inverse_kinematics_circles(p, np.array([0.0, 0.9]))
    with pytest.raises(ValueError, match="elbow"):
        sj.inverse_kinematics(p, np.array([0.5, 0.0]), 0)
    with pytest.raises(ValueError, match=r"xy must have shape \(2,\)"):
        sj.inverse_kinematics(p, np.zeros(3))


@pytest.mark.slow  # long: kept in the slow set
def test_ik_under_jit_flags_unreachable_with_finite_values_and_gradients():
    p = sj.default_arm()
    targets = jnp.array([[0.5, 0.1], [1.0, 0.0], [0.0, 0.0], [0.02, 0.01], [0.7, 0.0]])
    for fn in (sj.inverse_kinematics, sj.inverse_kinematics_circles):
        q, ok = jax.jit(jax.vmap(lambda t, fn=fn: fn(p, t, 1)))(targets)
        np.testing.assert_array_equal(ok, [True, False, False, False, True])
        assert bool(jnp.all(jnp.isfinite(q)))
        grads = jax.vmap(jax.jacrev(lambda t, fn=fn: fn(p, t, 1)[0]))(targets)
        assert bool(jnp.all(jnp.isfinite(grads)))
        # outside: the arm points at the target, stretched
        np.testing.assert_allclose(q[1], [0.0, 0.0], atol=1e-12)


def test_ik_gradients():
    p = sj.default_arm()
    # first order: IK is smooth inside the workspace; second order only repeats the same path
    for elbow in (1, -1):
        check_grads(
            jax.jit(lambda t, e=elbow: sj.inverse_kinematics(p, t, e)[0]),
            (jnp.array([0.45, 0.2]),),
            order=1,
            modes=["fwd", "rev"],
        )
        check_grads(
            jax.jit(lambda t, e=elbow: sj.inverse_kinematics_circles(p, t, e)[0]),
            (jnp.array([0.3, -0.4]),),
            order=1,
            modes=["fwd", "rev"],
        )


def test_kinematics_checks_shapes_and_batches():
    p = sj.default_arm()
    with pytest.raises(ValueError, match=r"q must have shape \(2,\)"):
        sj.forward_kinematics(p, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="batch of arms"):
        sj.jacobian(sj.stack_params([p, p]), np.zeros(2))
    with pytest.raises(ValueError, match="must be ArmParams"):
        sj.jacobian(np.zeros(7), np.zeros(2))


def test_float32_kinematics():
    p = sj.default_arm(dtype=jnp.float32)
    q = jnp.array([0.3, 0.4], jnp.float32)
    assert sj.forward_kinematics(p, q).dtype == jnp.float32
    assert sj.jacobian(p, q).dtype == jnp.float32
    qi, ok = sj.inverse_kinematics(p, sj.forward_kinematics(p, q), 1)
    assert qi.dtype == jnp.float32 and bool(ok)
    np.testing.assert_allclose(qi, q, atol=1e-4)


def test_joint_positions():
    p = sj.default_arm()
    P = sj.joint_positions(p, np.array([np.pi / 2, 0.0]))
    np.testing.assert_allclose(P, [[0, 0], [0, 0.4], [0, 0.7]], atol=1e-15)
