"""scarajax: a differentiable JAX toolkit for the 2-DOF planar (SCARA-type) arm."""

from .control import Adaptive as Adaptive
from .control import ComputedTorque as ComputedTorque
from .control import Controller as Controller
from .control import GravityPD as GravityPD
from .control import InverseDynamicsFBPD as InverseDynamicsFBPD
from .control import InverseDynamicsFF as InverseDynamicsFF
from .control import InverseDynamicsFFPD as InverseDynamicsFFPD
from .control import ResolvedAcceleration as ResolvedAcceleration
from .control import SelfTuning as SelfTuning
from .control import SlidingMode as SlidingMode
from .dynamics import METHODS as METHODS
from .dynamics import coriolis_centrifugal as coriolis_centrifugal
from .dynamics import coriolis_matrix as coriolis_matrix
from .dynamics import forward_dynamics as forward_dynamics
from .dynamics import friction_torque as friction_torque
from .dynamics import gravity_torque as gravity_torque
from .dynamics import inverse_dynamics as inverse_dynamics
from .dynamics import is_positive_definite as is_positive_definite
from .dynamics import is_skew_symmetric as is_skew_symmetric
from .dynamics import kinetic_energy as kinetic_energy
from .dynamics import mass_matrix as mass_matrix
from .dynamics import mass_matrix_dot as mass_matrix_dot
from .dynamics import potential_energy as potential_energy
from .dynamics import skew_symmetry_matrix as skew_symmetry_matrix
from .kinematics import base_to_link2 as base_to_link2
from .kinematics import dh_transform as dh_transform
from .kinematics import forward_kinematics as forward_kinematics
from .kinematics import inverse_kinematics as inverse_kinematics
from .kinematics import inverse_kinematics_circles as inverse_kinematics_circles
from .kinematics import is_singular as is_singular
from .kinematics import jacobian as jacobian
from .kinematics import jacobian_det as jacobian_det
from .kinematics import jacobian_dot as jacobian_dot
from .kinematics import joint_positions as joint_positions
from .kinematics import link_transforms as link_transforms
from .kinematics import manipulability as manipulability
from .kinematics import mdh_transform as mdh_transform
from .kinematics import reachable as reachable
from .kinematics import tip_from_transforms as tip_from_transforms
from .mjcf import to_mjcf as to_mjcf
from .newton_euler import newton_euler as newton_euler
from .params import BASE_PARAMETER_NAMES as BASE_PARAMETER_NAMES
from .params import PHYSICAL_FIELDS as PHYSICAL_FIELDS
from .params import ArmParams as ArmParams
from .params import base_parameters as base_parameters
from .params import check_base_parameters as check_base_parameters
from .params import default_arm as default_arm
from .params import is_physically_consistent as is_physically_consistent
from .params import params_ok as params_ok
from .params import random_arm as random_arm
from .params import stack_params as stack_params
from .params import unstack_params as unstack_params
from .params import validate_params as validate_params
from .reaction_forces import inverse_dynamics_reaction_forces as inverse_dynamics_reaction_forces
from .regressor import regressor as regressor
from .simulation import RK4 as RK4
from .simulation import Sensor as Sensor
from .simulation import Trajectory as Trajectory
from .simulation import simulate as simulate
from .simulation import simulate_batch as simulate_batch
from .trajectories import FourierSeries as FourierSeries
from .trajectories import JointFromTask as JointFromTask
from .trajectories import JointReference as JointReference
from .trajectories import JointSample as JointSample
from .trajectories import Quintic as Quintic
from .trajectories import SetPoint as SetPoint
from .trajectories import TaskCircle as TaskCircle
from .trajectories import TaskFromJoint as TaskFromJoint
from .trajectories import TaskLine as TaskLine
from .trajectories import TaskReference as TaskReference
from .trajectories import TaskSample as TaskSample
from .trajectories import sinusoid as sinusoid

__version__ = "0.1.0"
from .control.linear import LinearModel as LinearModel  # noqa: E402
from .control.linear import StateFeedback as StateFeedback
from .control.linear import linearize as linearize
from .control.linear import lqr as lqr
from .control.linear import observer_gain as observer_gain
from .control.linear import place_poles as place_poles
from .control.linear import static_gain as static_gain
from .control.linear import transfer_function as transfer_function
from .control.sliding_example import SecondOrderSlidingExample as SecondOrderSlidingExample  # noqa: E402
from .dataset import Dataset as Dataset  # noqa: E402
from .filtering import butter_filtfilt as butter_filtfilt  # noqa: E402
from .filtering import differentiate as differentiate  # noqa: E402
from .filtering import savgol_filter as savgol_filter  # noqa: E402
from .measurement import measure as measure  # noqa: E402
