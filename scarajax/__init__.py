"""scarajax: a differentiable JAX toolkit for the 2-DOF planar (SCARA-type) arm."""

from .dynamics import (
    METHODS as METHODS,
    coriolis_centrifugal as coriolis_centrifugal,
    coriolis_matrix as coriolis_matrix,
    forward_dynamics as forward_dynamics,
    friction_torque as friction_torque,
    gravity_torque as gravity_torque,
    inverse_dynamics as inverse_dynamics,
    is_positive_definite as is_positive_definite,
    is_skew_symmetric as is_skew_symmetric,
    kinetic_energy as kinetic_energy,
    mass_matrix as mass_matrix,
    mass_matrix_dot as mass_matrix_dot,
    potential_energy as potential_energy,
    skew_symmetry_matrix as skew_symmetry_matrix,
)
from .kinematics import (
    base_to_link2 as base_to_link2,
    dh_transform as dh_transform,
    forward_kinematics as forward_kinematics,
    inverse_kinematics as inverse_kinematics,
    inverse_kinematics_circles as inverse_kinematics_circles,
    is_singular as is_singular,
    jacobian as jacobian,
    jacobian_det as jacobian_det,
    jacobian_dot as jacobian_dot,
    joint_positions as joint_positions,
    link_transforms as link_transforms,
    manipulability as manipulability,
    mdh_transform as mdh_transform,
    reachable as reachable,
    tip_from_transforms as tip_from_transforms,
)
from .mjcf import to_mjcf as to_mjcf
from .newton_euler import newton_euler as newton_euler
from .params import (
    BASE_PARAMETER_NAMES as BASE_PARAMETER_NAMES,
    PHYSICAL_FIELDS as PHYSICAL_FIELDS,
    ArmParams as ArmParams,
    base_parameters as base_parameters,
    check_base_parameters as check_base_parameters,
    default_arm as default_arm,
    is_physically_consistent as is_physically_consistent,
    params_ok as params_ok,
    random_arm as random_arm,
    stack_params as stack_params,
    unstack_params as unstack_params,
    validate_params as validate_params,
)
from .reaction_forces import inverse_dynamics_reaction_forces as inverse_dynamics_reaction_forces
from .regressor import regressor as regressor

__version__ = "0.1.0"
