r"""Export an arm as a URDF robot description (for ROS tools, Pinocchio, Drake, Gazebo).

The model is the arm of the notes, the same as [`to_mjcf`][]'s: two joints that turn without
limits (URDF `continuous`), each link a point mass `m_i` at distance `d_i` along the link
with inertia `I_i` about its centre of mass (the inertia tensor is `I_i` times the identity,
as in the MJCF export; only its component about the joint axis enters the planar dynamics),
viscous joint damping `D_i`, no Coulomb friction, no armature. The geometry is a cylinder per
link, for display only (no `<collision>` elements).

**Frames and gravity.** The arm moves in a vertical plane of a z-up world, as ROS expects:
the notes' plane `(x, y)` is the world's `(x, z)` (the first joint's origin turns the base
frame by `rpy = (pi/2, 0, 0)`, so the joint axes, the links' local `z`, point along the
world's `-y`), and the notes' gravity along `-y` is the world's gravity along `-z`. URDF has
no gravity element: set the simulator's to `(0, 0, -g)` with the arm's `g` (Pinocchio's
default, `model.gravity`, is `(0, 0, -9.81)`; a horizontal SCARA, `g = 0`, needs it set to
zero). With that, Pinocchio's `crba`, `computeCoriolisMatrix` and `computeGeneralizedGravity`
of the loaded model are [`mass_matrix`][], [`coriolis_matrix`][] and [`gravity_torque`][].

**Joint coordinates.** A `continuous` joint has no limits, like the notes' joints; Pinocchio
represents its angle as the pair `(cos q_i, sin q_i)` (`model.nq == 4`, `model.nv == 2`).
"""

from __future__ import annotations

import math
import re

import numpy as np

from ._checks import concrete_or_none, require_single
from .params import PHYSICAL_FIELDS, ArmParams, validate_params

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*")


def _f(x) -> str:
    return repr(float(x))


def to_urdf(p: ArmParams, *, name: str = "scarajax_arm") -> str:
    r"""URDF XML text of the arm `p` (one arm, concrete values); the frames, the gravity
    convention and the coordinates are in the module docstring (`scarajax.urdf`).

    **Arguments:**
    - `p`: the arm (physically valid: positive lengths and masses, non-negative inertias and
      damping).
    - `name`: the robot's name (letters, digits, `_`, `.`, `-`; not starting with a digit).

    **Returns:** the XML text. Links `base_link`, `link1`, `link2`, `tip` (massless, at the end
    of the second link); joints `joint1`, `joint2` (`continuous`) and `tip_joint` (fixed).

    **Damping and friction.** Each joint has `<dynamics damping="D_i" friction="0"/>`. Pinocchio
    reads them into `model.damping` and `model.friction` but none of its dynamics algorithms
    (`rnea`, `aba`, `crba`, `computeCoriolisMatrix`) applies them: the torque of the notes is
    `pinocchio.rnea(model, data, q, qd, qdd) + D * qd` ([`inverse_dynamics`][]). MuJoCo's
    URDF import (`mujoco.MjModel.from_xml_string(to_urdf(p))`, then `opt.gravity`) and
    Gazebo apply the damping, as the viscous joint torque `-D_i qd_i`.

    Load with `pinocchio.buildModelFromXML(to_urdf(p))`, then
    `model.gravity.linear[:] = (0, 0, -g)`; the configuration of the angles `q` is
    `(cos q1, sin q1, cos q2, sin q2)`.
    """
    if not isinstance(p, ArmParams):
        raise ValueError(f"to_urdf: p must be ArmParams, got {type(p).__name__}")
    require_single(p, "to_urdf")
    v = {k: concrete_or_none(getattr(p, k)) for k in PHYSICAL_FIELDS}  # (as_dict fails on tracers)
    if any(x is None for x in v.values()):
        raise ValueError("to_urdf needs concrete parameter values (call it outside jit)")
    validate_params(p)
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(
            f"to_urdf: name must be letters, digits, '_', '.' or '-', not starting with a digit; got {name!r}"
        )
    r = 0.02 * float(np.maximum(v["l1"], v["l2"]))

    def link(i: int, rgba: str, radius: float) -> str:
        m, d, inertia, length = (_f(v[f"{k}{i}"]) for k in ("m", "d", "I", "l"))
        half = _f(0.5 * float(v[f"l{i}"]))
        return f"""  <link name="link{i}">
    <inertial>
      <origin xyz="{d} 0 0" rpy="0 0 0"/>
      <mass value="{m}"/>
      <inertia ixx="{inertia}" ixy="0" ixz="0" iyy="{inertia}" iyz="0" izz="{inertia}"/>
    </inertial>
    <visual>
      <origin xyz="{half} 0 0" rpy="0 {_f(math.pi / 2)} 0"/>
      <geometry><cylinder radius="{_f(radius)}" length="{length}"/></geometry>
      <material name="link{i}_color"><color rgba="{rgba}"/></material>
    </visual>
  </link>
"""

    def joint(i: int, parent: str, xyz: str, rpy: str) -> str:
        return f"""  <joint name="joint{i}" type="continuous">
    <parent link="{parent}"/>
    <child link="link{i}"/>
    <origin xyz="{xyz}" rpy="{rpy}"/>
    <axis xyz="0 0 1"/>
    <dynamics damping="{_f(v[f"D{i}"])}" friction="0"/>
  </joint>
"""

    return (
        f'<?xml version="1.0"?>\n<robot name="{name}">\n'
        '  <link name="base_link"/>\n'
        + joint(1, "base_link", "0 0 0", f"{_f(math.pi / 2)} 0 0")
        + link(1, "0.2 0.4 0.8 1", r)
        + joint(2, "link1", f"{_f(v['l1'])} 0 0", "0 0 0")
        + link(2, "0.9 0.5 0.2 1", 0.8 * r)
        + f"""  <joint name="tip_joint" type="fixed">
    <parent link="link2"/>
    <child link="tip"/>
    <origin xyz="{_f(v["l2"])} 0 0" rpy="0 0 0"/>
  </joint>
  <link name="tip"/>
</robot>
"""
    )
