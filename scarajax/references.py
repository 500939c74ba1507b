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
