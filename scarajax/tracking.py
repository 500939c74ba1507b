r"""The tracking error: one definition, used by the losses, the Monte Carlo and sweep metrics
and the command line.

A controller says what it tracks through [`Controller.target`][scarajax.control.base.Controller.target]:
a joint target $q_d(t)$ or a tip target $p_d(t)$. The error is

$$e(t) = q(t) - q_d(t) \quad\text{(rad)} \qquad\text{or}\qquad e(t) = p(q(t)) - p_d(t) \quad\text{(m)},$$

with $p$ the forward kinematics of the *true* plant (of the controller's own kinematic model
when the plant is given by its base parameters, which carry no link lengths). The simulator records it at the saved
times twice (`Trajectory.e` and `Trajectory.e_measured`): from the true state, and from the
angles the controller measured (with a [`Sensor`][scarajax.simulation.Sensor]; without one
both are the same). Which one a loss or a metric uses is an explicit choice (`measured=`);
the default is the true error, so sensor noise does not count as tracking error.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._checks import as_float
from .control.base import Controller, Target
from .kinematics import forward_kinematics
from .params import ArmParams
from .trajectories import JointReference


def error_of(
    plant: ArmParams | Float[Array, "7"],
    target: Target,
    q: Float[Array, "2"],
    kinematics: ArmParams | None = None,
) -> Float[Array, "2"] | None:
    r"""$e = q - q_d$ for a joint target, $p(q) - p_d$ for a tip target, `None` when the
    controller tracks nothing.

    The tip is computed with the plant's kinematics; a base-parameter plant `(7,)` has no link
    lengths, so `kinematics` (the controller's own model, [`Controller.kinematics`][]) is used
    instead, and without one the error is NaN (a loss or metric on it is visibly undefined,
    never zero).
    """
    if target.q is not None:
        return q - target.q
    if target.p is not None:
        arm = plant if isinstance(plant, ArmParams) else kinematics
        if arm is not None:
            return forward_kinematics(arm, q) - target.p
        return jnp.full_like(target.p, jnp.nan)
    return None


def tracking_error(traj, *, measured: bool = False) -> Float[Array, "*batch n 2"]:
    """The tracking error along a run, `(n, 2)` (with the batch axes of a batched run): from
    the true state (default) or, with `measured=True`, from the measured angles.

    Raises `ValueError` for a run of a controller that tracks nothing (its `target` is
    `Target()`).
    """
    e = traj.e_measured if measured else traj.e
    if e is None:
        raise ValueError(
            "tracking_error: the run's controller tracks no target (its target(t) is Target()); "
            "use a tracking controller or write the loss on traj.q"
        )
    return e


def initial_state(controller: Controller, q0, qd0, func: str, name: str | None = None) -> tuple[Array, Array]:
    """`(q0, qd0)` as given, or else the controller's joint reference at `t = 0`."""
    if q0 is None:
        ref = getattr(controller, "reference", None)
        if not isinstance(ref, JointReference):
            which = "" if name is None else f" for controller {name!r}"
            raise ValueError(f"{func}: q0 must be given{which} ({type(controller).__name__} has no joint reference)")
        r = ref(0.0)
        q0 = r.q
        qd0 = r.qd if qd0 is None else qd0
    q0 = as_float(q0)
    qd0 = jnp.zeros_like(q0) if qd0 is None else as_float(qd0)
    for nm, x in (("q0", q0), ("qd0", qd0)):
        if x.shape != (2,):
            raise ValueError(f"{func}: {nm} must have shape (2,) (one initial state for every sample); got {x.shape}")
    return q0, qd0.astype(q0.dtype)
