r"""Lyapunov functions of the notes, for checking stability along simulated trajectories.

**Gravity compensation + PD** (set point $q_d$, exact gravity model):
$V = \tfrac12(\dot q^T M(q)\dot q + e^T K_p e) > 0$, $\dot V = -\dot q^T(K_d + D)\dot q \le 0$.

**Slotine-Li adaptive control**: $V = \tfrac12(s^T M(q) s + \tilde a^T\Gamma^{-1}\tilde a)$,
$\dot V = -s^T K_D s \le 0$.

**Model reference adaptive control** (`scarajax.control.mrac`): the same $V$ with
$s = \dot e + \Lambda e$, $e = q - q_m$ the error to the reference model's output (a
controller state), and again $\dot V = -s^T K_D s \le 0$.

The `*_dot` functions give the closed-form derivative of the notes; tests compare it with the
derivative of `V` along the simulated motion.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ..dynamics import mass_matrix
from ..params import ArmParams, as_base_parameters, base_parameters
from .adaptive import Adaptive
from .base import as_matrix
from .joint import GravityPD
from .mrac import ModelReferenceAdaptive, ModelReferenceState
from .sliding import reference_velocity


def gravity_pd_V(plant: ArmParams, ctrl: GravityPD, t, q: Float[Array, "2"], qd: Float[Array, "2"]) -> Float[Array, ""]:
    r"""$V = \tfrac12(\dot q^T M \dot q + (q - q_d)^T K_p (q - q_d))$ with the true $M$."""
    e = q - ctrl.reference(t).q
    return 0.5 * (qd @ mass_matrix(plant, q) @ qd + e @ as_matrix(ctrl.Kp) @ e)


def gravity_pd_Vdot(plant: ArmParams, ctrl: GravityPD, t, q, qd) -> Float[Array, ""]:
    r"""$\dot V = -\dot q^T(K_d + D)\dot q$ (exact gravity compensation, constant $q_d$)."""
    D = jnp.diag(jnp.stack([plant.D1, plant.D2]))
    return -qd @ (as_matrix(ctrl.Kd) + D) @ qd


def adaptive_V(plant: ArmParams, ctrl: Adaptive, t, q, qd, a_hat: Float[Array, "7"]) -> Float[Array, ""]:
    r"""$V = \tfrac12(s^T M s + \tilde a^T \Gamma^{-1} \tilde a)$ with the true $M$ and $a$."""
    _, _, _, _, _, s = reference_velocity(ctrl.reference, ctrl.Lambda, t, q, qd)
    a_err = a_hat - base_parameters(plant)
    G = as_matrix(ctrl.Gamma, 7)
    return 0.5 * (s @ mass_matrix(plant, q) @ s + a_err @ jnp.linalg.solve(G, a_err))


def adaptive_Vdot(plant: ArmParams, ctrl: Adaptive, t, q, qd, a_hat) -> Float[Array, ""]:
    r"""$\dot V = -s^T K_D s$."""
    _, _, _, _, _, s = reference_velocity(ctrl.reference, ctrl.Lambda, t, q, qd)
    return -s @ as_matrix(ctrl.K_D) @ s


def mrac_V(
    plant: ArmParams | Float[Array, "7"], ctrl: ModelReferenceAdaptive, t, q, qd, z: ModelReferenceState
) -> Float[Array, ""]:
    r"""$V = \tfrac12(s^T M s + \tilde a^T \Gamma^{-1} \tilde a)$ of model reference adaptive
    control, with the true $M$ and $a$ (`plant`: `ArmParams` or base parameters `(7,)`),
    $s = \dot e + \Lambda e$ and $e = q - q_m$ from the controller state `z`."""
    s = ctrl.signals(t, q, qd, z)["s"]
    a_err = z.a_hat - as_base_parameters(plant, name="plant")
    G = as_matrix(ctrl.Gamma, 7)
    return 0.5 * (s @ mass_matrix(plant, q) @ s + a_err @ jnp.linalg.solve(G, a_err))


def mrac_Vdot(
    plant: ArmParams | Float[Array, "7"], ctrl: ModelReferenceAdaptive, t, q, qd, z: ModelReferenceState
) -> Float[Array, ""]:
    r"""$\dot V = -s^T K_D s$ (model reference adaptive control, no torque saturation)."""
    s = ctrl.signals(t, q, qd, z)["s"]
    return -s @ as_matrix(ctrl.K_D) @ s
