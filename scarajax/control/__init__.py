"""Controllers of the lecture notes (SPEC section 4)."""

from .adaptive import Adaptive as Adaptive
from .adaptive import SelfTuning as SelfTuning
from .adaptive import SelfTuningState as SelfTuningState
from .base import Controller as Controller
from .base import Target as Target
from .feedforward import FourierFeedforward as FourierFeedforward
from .joint import AbstractJointTracking as AbstractJointTracking
from .joint import AbstractPD as AbstractPD
from .joint import ComputedTorque as ComputedTorque
from .joint import GravityPD as GravityPD
from .joint import InverseDynamicsFBPD as InverseDynamicsFBPD
from .joint import InverseDynamicsFF as InverseDynamicsFF
from .joint import InverseDynamicsFFPD as InverseDynamicsFFPD
from .linear import LinearModel as LinearModel
from .linear import StateFeedback as StateFeedback
from .linear import linearize as linearize
from .linear import lqr as lqr
from .linear import observer_gain as observer_gain
from .linear import place_poles as place_poles
from .linear import static_gain as static_gain
from .linear import transfer_function as transfer_function
from .lyapunov import adaptive_V as adaptive_V
from .lyapunov import adaptive_Vdot as adaptive_Vdot
from .lyapunov import gravity_pd_V as gravity_pd_V
from .lyapunov import gravity_pd_Vdot as gravity_pd_Vdot
from .lyapunov import mrac_V as mrac_V
from .lyapunov import mrac_Vdot as mrac_Vdot
from .mrac import ModelReferenceAdaptive as ModelReferenceAdaptive
from .mrac import ModelReferenceState as ModelReferenceState
from .mrac import reference_model_acceleration as reference_model_acceleration
from .sliding import SlidingMode as SlidingMode
from .task import ResolvedAcceleration as ResolvedAcceleration

# isort: split
from .sliding_example import PhaseTrajectory as PhaseTrajectory
from .sliding_example import SecondOrderSlidingExample as SecondOrderSlidingExample
from .sliding_example import SlidingEigen as SlidingEigen
