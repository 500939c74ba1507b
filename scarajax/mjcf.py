"""Export an arm as a MuJoCo MJCF model (for MuJoCo's viewer, `mujoco.rollout` and MJX).

The model is the arm of the notes and nothing more: two hinge joints about z, each link a
point mass `m_i` at distance `d_i` with inertia `I_i` about its centre of mass, viscous joint
damping `D_i`, gravity along -y, no armature, no joint friction loss, no contacts. The capsule
geoms are for display only (massless, collision disabled).
"""

from __future__ import annotations

import numpy as np

from ._checks import concrete_or_none, require_single
from .params import ArmParams


def _f(x) -> str:
    return repr(float(x))


def to_mjcf(p: ArmParams, *, timestep: float = 1e-3, integrator: str = "RK4", name: str = "scarajax_arm") -> str:
    """MJCF XML text of the arm `p` (one arm, concrete values).

    **Arguments:**
    - `p`: the arm.
    - `timestep`: MuJoCo's `option/timestep` in seconds.
    - `integrator`: MuJoCo integrator name (`"RK4"`, `"Euler"`, `"implicit"`, `"implicitfast"`).

    Load with `mujoco.MjModel.from_xml_string(to_mjcf(p))`; the generalized coordinates are
    `qpos = [theta1, theta2]`.
    """
    if not isinstance(p, ArmParams):
        raise ValueError(f"to_mjcf: p must be ArmParams, got {type(p).__name__}")
    require_single(p, "to_mjcf")
    v = {k: concrete_or_none(x) for k, x in p.as_dict().items()}
    if any(x is None for x in v.values()):
        raise ValueError("to_mjcf needs concrete parameter values (call it outside jit)")
    if not timestep > 0:
        raise ValueError(f"to_mjcf: timestep must be positive; got {timestep!r}")
    if integrator not in ("RK4", "Euler", "implicit", "implicitfast"):
        raise ValueError(f"to_mjcf: unknown integrator {integrator!r}")
    r = 0.02 * float(np.maximum(v["l1"], v["l2"]))
    return f"""<mujoco model="{name}">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="{_f(timestep)}" integrator="{integrator}" gravity="0 {_f(-v["g"])} 0">
    <flag contact="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" mass="0"/>
    <joint type="hinge" axis="0 0 1" limited="false" armature="0" frictionloss="0"/>
  </default>
  <worldbody>
    <body name="link1" pos="0 0 0">
      <joint name="joint1" damping="{_f(v["D1"])}"/>
      <inertial pos="{_f(v["d1"])} 0 0" mass="{_f(v["m1"])}" diaginertia="{_f(v["I1"])} {_f(v["I1"])} {_f(v["I1"])}"/>
      <geom type="capsule" fromto="0 0 0 {_f(v["l1"])} 0 0" size="{_f(r)}" rgba="0.2 0.4 0.8 1"/>
      <body name="link2" pos="{_f(v["l1"])} 0 0">
        <joint name="joint2" damping="{_f(v["D2"])}"/>
        <inertial pos="{_f(v["d2"])} 0 0" mass="{_f(v["m2"])}" diaginertia="{_f(v["I2"])} {_f(v["I2"])} {_f(v["I2"])}"/>
        <geom type="capsule" fromto="0 0 0 {_f(v["l2"])} 0 0" size="{_f(0.8 * r)}" rgba="0.9 0.5 0.2 1"/>
        <site name="tip" pos="{_f(v["l2"])} 0 0" size="{_f(r)}"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="tau1" joint="joint1" gear="1"/>
    <motor name="tau2" joint="joint2" gear="1"/>
  </actuator>
</mujoco>
"""
