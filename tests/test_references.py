"""The closed form and the three derivations against Pinocchio and MuJoCo, float64."""

import jax
import jax.numpy as jnp
import numpy as np
from conftest import assert_rel_close

import scarajax as sj
from scarajax.references import mujoco_terms, pinocchio_terms

# Agreement with engines computing in float64 with different operation orders: a few hundred
# ulps at worst, so 1e-10 relative leaves a wide margin yet catches any modelling slip.
_RTOL = 1e-10


@jax.jit
@jax.vmap
def _ours(p, q, qd, qdd):
    out = dict(
        M=sj.mass_matrix(p, q),
        C=sj.coriolis_matrix(p, q, qd),
        g=sj.gravity_torque(p, q),
        bias=sj.coriolis_centrifugal(p, q, qd) + sj.gravity_torque(p, q),
        passive=-sj.friction_torque(p, qd),
    )
    for method in sj.METHODS:
        out[method] = sj.inverse_dynamics(p, q, qd, qdd, method=method)
    return out


def test_against_pinocchio(arms, states):
    q, qd, qdd = states
    ours = _ours(sj.stack_params(arms), q, qd, qdd)
    for i, p in enumerate(arms):
        ref = pinocchio_terms(p, q[i], qd[i], qdd[i])
        msg = f"arm {i}"
        for key in ("M", "C", "g"):
            assert_rel_close(ours[key][i], ref[key], _RTOL, err_msg=f"{msg} {key}")
        for method in sj.METHODS:
            assert_rel_close(ours[method][i], ref["tau"], _RTOL, err_msg=f"{msg} tau {method}")


def test_against_mujoco(arms, states):
    q, qd, qdd = states
    ours = _ours(sj.stack_params(arms), q, qd, qdd)
    for i, p in enumerate(arms):
        ref = mujoco_terms(p, q[i], qd[i], qdd[i])
        msg = f"arm {i}"
        for key in ("M", "bias", "passive"):
            assert_rel_close(ours[key][i], ref[key], _RTOL, err_msg=f"{msg} {key}")
        for method in sj.METHODS:
            assert_rel_close(ours[method][i], ref["tau"], _RTOL, err_msg=f"{msg} tau {method}")


def test_mujoco_forward_dynamics(arms, states):
    """MuJoCo's qacc under a given torque equals forward_dynamics."""
    import mujoco

    from scarajax.references import mujoco_model

    q, qd, _ = states
    rng = np.random.default_rng(7)
    for i, p in enumerate(arms[:10]):
        m = mujoco_model(p)
        d = mujoco.MjData(m)
        tau = rng.uniform(-20, 20, 2)
        d.qpos[:], d.qvel[:], d.ctrl[:] = q[i], qd[i], tau
        mujoco.mj_forward(m, d)
        assert_rel_close(sj.forward_dynamics(p, q[i], qd[i], tau), d.qacc, _RTOL)


def test_mjcf_is_loadable_and_named():
    from scarajax.references import mujoco_model

    m = mujoco_model(sj.default_arm(), timestep=2e-3)
    assert m.nq == 2 and m.nv == 2 and m.nu == 2
    assert m.opt.timestep == 2e-3
    assert np.allclose(m.opt.gravity, [0, -9.81, 0])
    assert jnp.allclose(m.dof_damping, jnp.array([0.5, 0.3]))
