import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scarajax as sj


def test_default_arm_and_base_parameters():
    p = sj.default_arm()
    a = sj.base_parameters(p)
    assert a.shape == (7,)
    # hand-computed from the documented values
    M12 = 3.0 * 0.4 * 0.15
    m22 = 3.0 * 0.15**2 + 3.0 * 0.09 / 12
    m11 = 5.0 * 0.2**2 + 3.0 * (0.4**2 + 0.15**2) + 5.0 * 0.16 / 12 + 3.0 * 0.09 / 12
    expected = [M12, m11, m22, 0.5, 0.3, (5.0 * 0.2 + 3.0 * 0.4) * 9.81, 3.0 * 0.15 * 9.81]
    np.testing.assert_allclose(a, expected, rtol=1e-14)
    assert len(sj.BASE_PARAMETER_NAMES) == 7
    assert bool(sj.is_physically_consistent(a))


@pytest.mark.parametrize(
    "field,value,match",
    [("m1", -1.0, "m1"), ("l2", 0.0, "l2"), ("I1", -0.1, "I1"), ("D2", -0.5, "D2"), ("d1", float("nan"), "d1")],
)
def test_invalid_parameters_raise_naming_field(field, value, match):
    with pytest.raises(ValueError, match=match) as err:
        sj.default_arm().replace(**{field: value})
    assert repr(value) in str(err.value) or "nan" in str(err.value)


def test_batched_validation_names_index():
    arms = [sj.default_arm(), sj.default_arm(), sj.default_arm()]
    batch = sj.stack_params(arms)
    bad = {k: np.asarray(v).copy() for k, v in batch.as_dict().items()}
    bad["m2"][2] = -3.0
    with pytest.raises(ValueError, match=r"m2.*batch index 2"):
        sj.ArmParams(**bad)


def test_mismatched_shapes_raise():
    kw = {k: v for k, v in sj.default_arm().as_dict().items()}
    kw["l1"] = np.ones(3)
    with pytest.raises(ValueError, match="same shape"):
        sj.ArmParams(**kw)


def test_params_ok_under_jit_and_vmap_reports_one_bad_element():
    batch = sj.stack_params([sj.default_arm()] * 4)
    # build an invalid batch without the constructor check (as happens inside jit)
    m1 = batch.m1.at[1].set(-1.0)
    bad = jax.tree_util.tree_map(lambda x: x, batch)
    bad = jax.tree_util.tree_unflatten(
        jax.tree_util.tree_structure(batch),
        [m1 if i == 4 else leaf for i, leaf in enumerate(jax.tree_util.tree_leaves(batch))],
    )
    status = jax.jit(jax.vmap(sj.params_ok))(bad)
    np.testing.assert_array_equal(status, [True, False, True, True])


def test_stack_unstack_and_vmap():
    arms = sj.unstack_params(sj.random_arm(jax.random.key(3), (5,)))
    batch = sj.stack_params(arms)
    assert batch.batch_shape == (5,)
    a = jax.vmap(sj.base_parameters)(batch)
    for i, p in enumerate(arms):
        np.testing.assert_allclose(a[i], sj.base_parameters(p), rtol=1e-15)
    with pytest.raises(ValueError, match="not ArmParams"):
        sj.stack_params([arms[0], 3.0])
    with pytest.raises(ValueError, match="non-empty"):
        sj.stack_params([])


def test_random_arms_are_valid_and_consistent():
    batch = sj.random_arm(jax.random.key(1), (200,))
    assert bool(jnp.all(sj.params_ok(batch)))
    assert bool(jnp.all(sj.is_physically_consistent(sj.base_parameters(batch))))


def test_consistency_check_of_estimates():
    a = np.asarray(sj.base_parameters(sj.default_arm()))
    assert bool(sj.is_physically_consistent(a))
    sj.check_base_parameters(a)
    bad = a.copy()
    bad[0] = 10.0  # |M12| too large: M(q) indefinite near q2 = 0
    assert not bool(sj.is_physically_consistent(bad))
    with pytest.raises(ValueError, match="M12"):
        sj.check_base_parameters(bad)
    neg = a.copy()
    neg[2] = -0.1
    with pytest.raises(ValueError, match="m22"):
        sj.check_base_parameters(neg)
    fr = a.copy()
    fr[4] = -0.1
    assert not bool(sj.is_physically_consistent(fr))
    assert bool(sj.is_physically_consistent(fr, require_friction=False))
    with pytest.raises(ValueError, match="D2"):
        sj.check_base_parameters(fr)
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        sj.is_physically_consistent(np.ones(6))


def test_consistency_condition_is_exactly_positive_definiteness():
    """m22 > 0 and m22 (m11 - m22) > M12^2  <=>  M(q) > 0 for all q (sampled densely)."""
    rng = np.random.default_rng(0)
    q2 = np.linspace(-np.pi, np.pi, 721)
    for _ in range(300):
        a = np.concatenate([rng.uniform(-1, 1, 1), rng.uniform(-0.5, 2, 2), np.zeros(4)])
        pd = all(bool(sj.is_positive_definite(sj.mass_matrix(a, np.array([0.0, t])))) for t in q2[::40])
        pd = pd and bool(sj.is_positive_definite(sj.mass_matrix(a, np.array([0.0, 0.0]))))
        pd = pd and bool(sj.is_positive_definite(sj.mass_matrix(a, np.array([0.0, np.pi]))))
        assert bool(sj.is_physically_consistent(a)) == pd, a


def test_float32_params():
    p = sj.default_arm(dtype=jnp.float32)
    assert sj.base_parameters(p).dtype == jnp.float32
    assert sj.default_arm().astype(jnp.float32).l1.dtype == jnp.float32


def test_consistency_check_of_huge_values_is_an_error_not_an_overflow():
    """Found by the property tests: M12 = 1e155 overflowed Python's float power (OverflowError)."""
    a = np.array([1e155, 1.0, 0.5, 0.1, 0.1, 1.0, 1.0])
    with pytest.raises(ValueError, match="must be finite and > 0"):
        sj.check_base_parameters(a)
