"""Independent reference engines for the arm: Pinocchio and MuJoCo, for tests and benchmarks.

Built without scarajax's dynamics code: the Pinocchio model straight from the physical
parameters, the MuJoCo model from [`to_mjcf`][]. Needs the `test` extra
(`pip install "scarajax[test]"`, which brings `pin` and `mujoco`).
"""

from __future__ import annotations

import numpy as np

from . import params as _params
from .mjcf import to_mjcf

try:
    import mujoco
    import pinocchio as pin
except ImportError as err:  # pragma: no cover - exercised only without the test extra
    raise ImportError(
        "scarajax.references needs Pinocchio and MuJoCo: pip install 'scarajax[test]'"
    ) from err

ArmParams = _params.ArmParams


def pinocchio_model(p: ArmParams) -> pin.Model:
    v = {k: float(x) for k, x in p.as_dict().items()}
    model = pin.Model()
    model.gravity = pin.Motion(np.array([0.0, -v["g"], 0.0]), np.zeros(3))
    j1 = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "joint1")
    model.appendBodyToJoint(
        j1, pin.Inertia(v["m1"], np.array([v["d1"], 0.0, 0.0]), np.eye(3) * v["I1"]),
        pin.SE3.Identity(),
    )
    j2 = model.addJoint(
        j1, pin.JointModelRZ(), pin.SE3(np.eye(3), np.array([v["l1"], 0.0, 0.0])), "joint2"
    )
    model.appendBodyToJoint(
        j2, pin.Inertia(v["m2"], np.array([v["d2"], 0.0, 0.0]), np.eye(3) * v["I2"]),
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
