"""The closed form and the three derivations against Pinocchio and MuJoCo, float64."""

import jax.numpy as jnp
import numpy as np
from conftest import assert_rel_close
from references import mujoco_terms, pinocchio_terms

import scarajax as sj

# Agreement with engines computing in float64 with different operation orders: a few hundred
# ulps at worst, so 1e-10 relative leaves a wide margin yet catches any modelling slip.
_RTOL = 1e-10


def test_against_pinocchio(arms, states):
    q, qd, qdd = states
    for i, p in enumerate(arms):
        ref = pinocchio_terms(p, q[i], qd[i], qdd[i])
        msg = f"arm {i}"
        assert_rel_close(sj.mass_matrix(p, q[i]), ref["M"], _RTOL, err_msg=msg + " M")
        assert_rel_close(sj.coriolis_matrix(p, q[i], qd[i]), ref["C"], _RTOL, err_msg=msg + " C")
        assert_rel_close(sj.gravity_torque(p, q[i]), ref["g"], _RTOL, err_msg=msg + " g")
        for method in sj.METHODS:
            tau = sj.inverse_dynamics(p, q[i], qd[i], qdd[i], method=method)
            assert_rel_close(tau, ref["tau"], _RTOL, err_msg=f"{msg} tau {method}")


def test_against_mujoco(arms, states):
    q, qd, qdd = states
    for i, p in enumerate(arms):
        ref = mujoco_terms(p, q[i], qd[i], qdd[i])
        msg = f"arm {i}"
        assert_rel_close(sj.mass_matrix(p, q[i]), ref["M"], _RTOL, err_msg=msg + " M")
        bias = sj.coriolis_centrifugal(p, q[i], qd[i]) + sj.gravity_torque(p, q[i])
        assert_rel_close(bias, ref["bias"], _RTOL, err_msg=msg + " bias")
        assert_rel_close(-sj.friction_torque(p, qd[i]), ref["passive"], _RTOL, err_msg=msg)
        for method in sj.METHODS:
            tau = sj.inverse_dynamics(p, q[i], qd[i], qdd[i], method=method)
            assert_rel_close(tau, ref["tau"], _RTOL, err_msg=f"{msg} tau {method}")


def test_mujoco_forward_dynamics(arms, states):
    """MuJoCo's qacc under a given torque equals forward_dynamics."""
    import mujoco
    from references import mujoco_model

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
    from references import mujoco_model

    m = mujoco_model(sj.default_arm(), timestep=2e-3)
    assert m.nq == 2 and m.nv == 2 and m.nu == 2
    assert m.opt.timestep == 2e-3
    assert np.allclose(m.opt.gravity, [0, -9.81, 0])
    assert jnp.allclose(m.dof_damping, jnp.array([0.5, 0.3]))
