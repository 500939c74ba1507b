"""The URDF export (`to_urdf`, `scarajax info --urdf`) loaded by Pinocchio's URDF parser and
compared with the closed form, float64, on random arms and random states."""

import json
import xml.etree.ElementTree as ET

import jax
import numpy as np
import pinocchio as pin
import pytest
from conftest import assert_rel_close

import scarajax as sj
from scarajax.cli import main

# The file carries every parameter as repr(float), exactly; what is left is Pinocchio's float64
# arithmetic in another operation order and the base rotation rpy = (pi/2, 0, 0), whose
# cos(pi/2) is 6e-17 rather than 0: a few ulps of each term, far inside 1e-12 relative.
_RTOL = 1e-12


def _load(p: sj.ArmParams) -> pin.Model:
    model = pin.buildModelFromXML(sj.to_urdf(p))
    model.gravity.linear[:] = (0.0, 0.0, -float(p.g))  # URDF has no gravity: z up, the arm's g
    return model


def _configuration(q) -> np.ndarray:
    """Pinocchio's configuration of two continuous joints: (cos q1, sin q1, cos q2, sin q2)."""
    return np.array([np.cos(q[0]), np.sin(q[0]), np.cos(q[1]), np.sin(q[1])])


@jax.jit
@jax.vmap
def _ours(p, q, qd, qdd):
    return dict(
        M=sj.mass_matrix(p, q),
        C=sj.coriolis_matrix(p, q, qd),
        Cqd=sj.coriolis_centrifugal(p, q, qd),
        g=sj.gravity_torque(p, q),
        tau=sj.inverse_dynamics(p, q, qd, qdd),
        tip=sj.forward_kinematics(p, q),
    )


def test_pinocchio_terms_match_closed_form(arms, states):
    """M, C, C qd, g and the inverse dynamics of the loaded URDF equal the closed form on the
    default arm, its horizontal variant and 50 random arms, each at a random state."""
    q, qd, qdd = states
    ours = _ours(sj.stack_params(arms), q, qd, qdd)
    for i, p in enumerate(arms):
        model = _load(p)
        data = model.createData()
        x = _configuration(q[i])
        M = np.array(pin.crba(model, data, x))
        M = np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle
        C = np.array(pin.computeCoriolisMatrix(model, data, x, qd[i]))
        g = np.array(pin.computeGeneralizedGravity(model, data, x))
        Cqd = np.array(pin.nonLinearEffects(model, data, x, qd[i])) - g
        # Pinocchio reads the damping but does not apply it: the notes' torque adds D qd
        tau = np.array(pin.rnea(model, data, x, qd[i], qdd[i])) + np.array(model.damping) * qd[i]
        pin.framesForwardKinematics(model, data, x)
        tip = data.oMf[model.getFrameId("tip")].translation
        msg = f"arm {i}"
        for key, ref in dict(M=M, C=C, Cqd=Cqd, g=g, tau=tau).items():
            assert_rel_close(ours[key][i], ref, _RTOL, err_msg=f"{msg} {key}")
        # the notes' plane (x, y) is the world's (x, z); the arm moves in it
        assert_rel_close(tip, np.array([ours["tip"][i][0], 0.0, ours["tip"][i][1]]), _RTOL, err_msg=f"{msg} tip")


def test_structure_damping_and_friction(arms):
    """Two continuous joints about the world's -y, the damping D and no friction as Pinocchio
    reads them, the inertial values as written."""
    p = arms[2]
    model = _load(p)
    assert (model.nq, model.nv, model.njoints) == (4, 2, 3)
    assert list(model.names)[1:] == ["joint1", "joint2"]
    assert all(model.joints[j].shortname() == "JointModelRUBZ" for j in (1, 2))
    np.testing.assert_array_equal(model.damping, [float(p.D1), float(p.D2)])
    np.testing.assert_array_equal(model.friction, [0.0, 0.0])
    for j, (m, d, inertia) in enumerate([(p.m1, p.d1, p.I1), (p.m2, p.d2, p.I2)], start=1):
        Y = model.inertias[j]
        assert Y.mass == float(m)
        np.testing.assert_array_equal(Y.lever, [float(d), 0.0, 0.0])
        np.testing.assert_array_equal(Y.inertia, np.eye(3) * float(inertia))
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    np.testing.assert_allclose(data.oMi[1].rotation[:, 2], [0.0, -1.0, 0.0], atol=1e-15)  # the joint axis
    root = ET.fromstring(sj.to_urdf(p, name="arm_2"))
    assert root.tag == "robot" and root.get("name") == "arm_2"
    assert [j.get("type") for j in root.iter("joint")] == ["continuous", "continuous", "fixed"]


def test_bad_arguments():
    p = sj.default_arm()
    with pytest.raises(ValueError, match="to_urdf: p must be ArmParams, got dict"):
        sj.to_urdf({"l1": 1.0})
    with pytest.raises(ValueError, match="to_urdf: p is a batch of arms with shape"):
        sj.to_urdf(sj.random_arm(jax.random.key(0), (3,)))
    with pytest.raises(ValueError, match="to_urdf needs concrete parameter values"):
        jax.jit(lambda p: len(sj.to_urdf(p)))(p)
    for name in ("", "2arm", 'a"b', "a b", "<robot>", None):
        with pytest.raises(ValueError, match="to_urdf: name must be"):
            sj.to_urdf(p, name=name)


def test_cli_info_urdf(tmp_path, capsys):
    path = tmp_path / "arm.urdf"
    assert main(["info", "--json", "--urdf", str(path)]) == 0
    out = capsys.readouterr()
    json.loads(out.out)  # stdout stays JSON; the note goes to stderr
    assert "URDF model written to" in out.err and "(0, 0, -9.81)" in out.err
    assert path.read_text() == sj.to_urdf(sj.default_arm())
    assert main(["info", "--horizontal", "--urdf", str(path)]) == 0  # a URDF over a URDF is fine
    assert "(0, 0, 0)" in capsys.readouterr().out
    other = tmp_path / "notes.xml"
    other.write_text("<notes/>")
    assert main(["info", "--urdf", str(other)]) == 2
    assert "--urdf" in capsys.readouterr().err and other.read_text() == "<notes/>"
    assert main(["info", "--urdf", str(tmp_path / "no" / "arm.urdf")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["info", "--urdf", str(path), "--mjcf", str(path)]) == 2
    assert "the same file" in capsys.readouterr().err


def test_mujoco_loads_the_urdf(arms, states):
    """A second URDF reader: MuJoCo's import of the file gives the same M, C qd + g and the
    viscous damping -D qd (MuJoCo applies URDF damping), on the first 20 arms."""
    import mujoco

    q, qd, _ = states
    for i, p in enumerate(arms[:20]):
        m = mujoco.MjModel.from_xml_string(sj.to_urdf(p))
        m.opt.gravity[:] = (0.0, 0.0, -float(p.g))
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = q[i], qd[i]
        mujoco.mj_forward(m, d)
        M = np.zeros((2, 2))
        mujoco.mj_fullM(m, d, M)
        msg = f"arm {i}"
        assert_rel_close(sj.mass_matrix(p, q[i]), M, _RTOL, err_msg=f"{msg} M")
        bias = sj.coriolis_centrifugal(p, q[i], qd[i]) + sj.gravity_torque(p, q[i])
        assert_rel_close(bias, d.qfrc_bias, _RTOL, err_msg=f"{msg} bias")
        assert_rel_close(-sj.friction_torque(p, qd[i]), d.qfrc_passive, _RTOL, err_msg=f"{msg} passive")
