r"""Linearization about an equilibrium and linear state feedback (with an optional observer).

**Linear model.** About an equilibrium $q_0 = [\theta_{10}, \theta_{20}]$ the deviation state
$x = [\delta q_1, \delta q_2, \delta\dot q_1, \delta\dot q_2]$ and input
$u = [\delta\tau_1, \delta\tau_2]$ obey

$$\dot x = A x + B u,\quad
A = \begin{bmatrix} 0 & I_2 \\ -J^{-1}K & -J^{-1}D \end{bmatrix},\quad
B = \begin{bmatrix} 0 \\ J^{-1} \end{bmatrix},\quad J = M(q_0),$$

with $K = \partial g / \partial q\,(q_0)$ the gravity stiffness,

$$K = -\begin{bmatrix} g_1 S_1 + g_2 S_{12} & g_2 S_{12} \\ g_2 S_{12} & g_2 S_{12}\end{bmatrix},$$

($K = 0$ without gravity or under gravity compensation), $D = \mathrm{diag}(D_1, D_2)$ and the
variation of the inertia matrix neglected. The output is the joint angle, $y = C x + D_u u$
with $C = [I\ 0]$, $D_u = 0$, and the transfer matrix is $G(s) = C(sI - A)^{-1}B + D_u$.
(The general recipe is $A = \partial f/\partial x$, $B = \partial f/\partial u$,
$C = \partial g/\partial x$, $D_u = \partial g/\partial u$ at the equilibrium; the notes print
$sI + A$ in $G(s)$, a slip.)

**State feedback.** With $F$ the state-feedback gain and the static pre-filter
$S_D = [C(-A + BF)^{-1}B]^{-1}$ (unit static gain from $q_d$ to $q$),

$$\tau = S_D (q_d - q_{op}) - F\hat x + \hat g(q).$$

When only the angles are measured, a Luenberger observer
$\dot{\hat x} = A\hat x + Bu + L(y - C\hat x)$ estimates the velocities; when the full state is
measured $\hat x = x$ and no observer is needed.

Everything here is pure JAX (runs on any device, under `jit`/`vmap`, differentiable), and
works in float32 and float64 (the dtype follows the inputs). Value checks (stability,
structure, pole pairs) run only on concrete values, as elsewhere in the package.
"""

from __future__ import annotations

import functools
from typing import final

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Complex, Float

from .._checks import as_float, as_vector, concrete_or_none
from ..dynamics import ParamsLike, forward_dynamics, gravity_torque, mass_matrix
from ..params import ArmParams, as_base_parameters
from ..trajectories import JointReference, as_joint_reference
from .base import Controller, Target, as_matrix, check_gain, model

__all__ = [
    "LinearModel",
    "StateFeedback",
    "check_stable",
    "closed_loop",
    "gravity_stiffness",
    "linearize",
    "lqr",
    "observer_gain",
    "place_poles",
    "solve_lyapunov",
    "static_gain",
    "transfer_function",
]


# --------------------------------------------------------------------------------------------
# The linear model


class LinearModel(eqx.Module):
    r"""A continuous-time linear model $\dot x = Ax + Bu$, $y = Cx + Du$.

    For the arm: $x = [\delta q, \delta\dot q]$ (4), $u = \delta\tau$ (2), $y = \delta q$ (2).
    Here `D` is the feedthrough matrix (zero for the arm), not the friction.
    """

    A: Float[Array, "4 4"] = eqx.field(converter=as_float)
    B: Float[Array, "4 2"] = eqx.field(converter=as_float)
    C: Float[Array, "2 4"] = eqx.field(converter=as_float)
    D: Float[Array, "2 2"] = eqx.field(converter=as_float)

    def __check_init__(self):
        n, m, p = self.A.shape[0], self.B.shape[-1], self.C.shape[0]
        want = dict(A=(n, n), B=(n, m), C=(p, n), D=(p, m))
        got = dict(A=self.A.shape, B=self.B.shape, C=self.C.shape, D=self.D.shape)
        if self.A.ndim != 2 or got != want:
            raise ValueError(
                "LinearModel: need A (n, n), B (n, m), C (p, n), D (p, m) for one model "
                f"(map over a batch with jax.vmap); got shapes {got}"
            )

    @property
    def n_states(self) -> int:
        return self.A.shape[0]


def gravity_stiffness(p: ParamsLike, q0: Float[ArrayLike, "2"]) -> Float[Array, "2 2"]:
    r"""Gravity stiffness $K = \partial g/\partial q\,(q_0)$ in closed form,

    $$K = -\begin{bmatrix} g_1 S_1 + g_2 S_{12} & g_2 S_{12} \\
    g_2 S_{12} & g_2 S_{12}\end{bmatrix}.$$
    """
    a = as_base_parameters(p, name="gravity_stiffness: p")
    q0 = as_vector(q0, 2, "q0", "gravity_stiffness")
    g1, g2 = a[5], a[6]
    S1, S12 = jnp.sin(q0[0]), jnp.sin(q0[0] + q0[1])
    k = g2 * S12
    return -jnp.stack([jnp.stack([g1 * S1 + k, k]), jnp.stack([k, k])])


@functools.partial(jax.jit, static_argnames="gravity_compensated")
def _exact_jacobians(a, q0, qd0, tau0, gravity_compensated):
    def f(x, u):
        q, qd = q0 + x[:2], qd0 + x[2:]
        tau = tau0 + u + (gravity_torque(a, q) if gravity_compensated else 0.0)
        return jnp.concatenate([qd, forward_dynamics(a, q, qd, tau)])

    x0, u0 = jnp.zeros(4, a.dtype), jnp.zeros(2, a.dtype)
    return jax.jacfwd(f, argnums=(0, 1))(x0, u0)


def linearize(
    p: ParamsLike,
    q0: Float[ArrayLike, "2"],
    *,
    gravity_compensated: bool = False,
    tau0: Float[ArrayLike, "2"] | None = None,
    qd0: Float[ArrayLike, "2"] | None = None,
    exact: bool = False,
) -> LinearModel:
    r"""Linear model of the arm about `q0` (angles as outputs: $C = [I\ 0]$, $D = 0$).

    **Arguments:**
    - `p`: the arm (`ArmParams`) or base parameters `a` of shape `(7,)` (e.g. an estimate).
    - `q0`: the linearization point (rad), shape `(2,)`.
    - `gravity_compensated`: the input acts on top of gravity compensation,
      $\tau = g(q) + u$, so the gravity stiffness vanishes ($K = 0$).
    - `exact`: `False` (default) gives the lecture notes' model (see the module docstring):
      $A = [[0, I], [-J^{-1}K, -J^{-1}D]]$, $B = [0; J^{-1}]$, $J = M(q_0)$, valid at an
      equilibrium. `True` gives the exact Jacobians (by `jax.jacfwd`) of the full nonlinear
      model $f(x, u) = [\dot q;\ M(q)^{-1}(\tau - h(q, \dot q) - D\dot q - g(q))]$ at the
      operating point $q = q_0$, $\dot q = \dot q_0$, $u = 0$.
    - `tau0`, `qd0` (only with `exact=True`): the operating torque and velocity. Without
      compensation $\tau = \tau_0 + u$ and `tau0` defaults to $g(q_0)$; with compensation
      $\tau = g(q) + \tau_0 + u$ and `tau0` defaults to $0$. `qd0` defaults to $0$. With
      the defaults the operating point is an equilibrium.

    **Exact vs notes' model.** With $\ddot q_0 = M(q_0)^{-1}(\tau_0 - h - D\dot q_0 - g)$ the
    exact Jacobian is

    $$\frac{\partial \ddot q}{\partial q} = -J^{-1}\Big(K + \frac{\partial h}{\partial q}
    + \Big[\frac{\partial M}{\partial q_1}\ddot q_0,\
    \frac{\partial M}{\partial q_2}\ddot q_0\Big]\Big),\qquad
    \frac{\partial \ddot q}{\partial \dot q} = -J^{-1}\Big(D
    + \frac{\partial h}{\partial \dot q}\Big).$$

    At an equilibrium ($\dot q_0 = 0$, $\tau_0 = g(q_0)$, so $\ddot q_0 = 0$ and
    $h$ is quadratic in $\dot q$) the extra terms vanish and both models agree exactly: the
    neglected variation of $M$ multiplies $\ddot q_0 = 0$. At a non-equilibrium operating
    point ($\tau_0 \ne g(q_0)$ or $\dot q_0 \ne 0$) they differ by the $\partial M/\partial q$
    term and the Coriolis Jacobians, and the state no longer rests there:
    $\dot x \approx f(0, 0) + Ax + Bu$ with $f(0, 0) = [\dot q_0, \ddot q_0] \ne 0$ (the
    constant drift is not part of the returned `LinearModel`). `B` is the same in both.

    **Returns:** a [`LinearModel`][] with the dtype of `p` and `q0`.
    """
    a = as_base_parameters(p, name="linearize: p")
    if isinstance(p, ArmParams) and p.batch_shape != ():
        raise ValueError(f"linearize: p is a batch of arms with shape {p.batch_shape}; map with jax.vmap")
    q0 = as_vector(q0, 2, "q0", "linearize")
    dtype = jnp.result_type(a, q0)
    a, q0 = a.astype(dtype), q0.astype(dtype)
    I2, Z2 = jnp.eye(2, dtype=dtype), jnp.zeros((2, 2), dtype)
    C = jnp.concatenate([I2, Z2], axis=1)

    if not exact:
        if tau0 is not None or qd0 is not None:
            raise ValueError(
                "linearize: tau0 and qd0 set a (possibly non-equilibrium) operating point and "
                "apply only with exact=True; the notes' model (exact=False) assumes an "
                f"equilibrium at q0; got tau0={tau0!r}, qd0={qd0!r}"
            )
        J = mass_matrix(a, q0)
        K = Z2 if gravity_compensated else gravity_stiffness(a, q0)
        Df = jnp.diag(a[3:5])
        sol = jnp.linalg.solve(J, jnp.concatenate([K, Df, I2], axis=1))  # J^-1 [K, D, I]
        A = jnp.block([[Z2, I2], [-sol[:, :2], -sol[:, 2:4]]])
        B = jnp.concatenate([Z2, sol[:, 4:]], axis=0)
        return LinearModel(A, B, C, Z2)

    qd0 = jnp.zeros(2, dtype) if qd0 is None else as_vector(qd0, 2, "qd0", "linearize")
    if tau0 is None:
        tau0 = jnp.zeros(2, dtype) if gravity_compensated else gravity_torque(a, q0)
    else:
        tau0 = as_vector(tau0, 2, "tau0", "linearize")
    qd0, tau0 = qd0.astype(dtype), tau0.astype(dtype)

    A, B = _exact_jacobians(a, q0, qd0, tau0, gravity_compensated)
    return LinearModel(A, B, C, Z2)


def transfer_function(lin: LinearModel, s: ArrayLike) -> Complex[Array, "2 2"]:
    r"""The transfer matrix $G(s) = C(sI - A)^{-1}B + D$ at one complex frequency `s`
    (by a linear solve; `jax.vmap` over `s` for a frequency response)."""
    s = jnp.asarray(s)
    if s.ndim != 0:
        raise ValueError(f"transfer_function: s must be a scalar (vmap over s); got shape {s.shape}")
    cdtype = jnp.result_type(lin.A.dtype, jnp.complex64)
    n = lin.n_states
    M = s.astype(cdtype) * jnp.eye(n, dtype=cdtype) - lin.A.astype(cdtype)
    return lin.C.astype(cdtype) @ jnp.linalg.solve(M, lin.B.astype(cdtype)) + lin.D.astype(cdtype)


def closed_loop(
    lin: LinearModel, F: Float[ArrayLike, "2 4"], S_D: Float[ArrayLike, "2 2"] | None = None
) -> LinearModel:
    r"""The closed loop of $u = S_D r - Fx$: $(A - BF,\ BS_D,\ C - DF,\ DS_D)$ from the
    reference $r$ to $y$ (`S_D = None`: identity)."""
    F = as_float(F).astype(lin.A.dtype)
    S = jnp.eye(lin.B.shape[1], dtype=lin.A.dtype) if S_D is None else as_float(S_D)
    return LinearModel(lin.A - lin.B @ F, lin.B @ S, lin.C - lin.D @ F, lin.D @ S)


def static_gain(lin: LinearModel, F: Float[ArrayLike, "2 4"]) -> Float[Array, "2 2"]:
    r"""The static pre-filter $S_D = [C(-A + BF)^{-1}B]^{-1}$ that gives the closed loop
    $u = S_D r - Fx$ unit static gain from $r$ to $y$ (with a feedthrough $D \ne 0$ it is
    $[(C - DF)(-A + BF)^{-1}B + D]^{-1}$). Needs $A - BF$ stable (or at least invertible)."""
    F = as_float(F).astype(lin.A.dtype)
    if F.shape != (lin.B.shape[1], lin.n_states):
        raise ValueError(f"static_gain: F must have shape {(lin.B.shape[1], lin.n_states)}; got {F.shape}")
    dc = (lin.C - lin.D @ F) @ jnp.linalg.solve(lin.B @ F - lin.A, lin.B) + lin.D
    return jnp.linalg.inv(dc)


def check_stable(
    lin: LinearModel,
    F: Float[ArrayLike, "..."],
    name: str = "F",
    *,
    observer: bool = False,
    owner: str = "check_stable",
) -> np.ndarray | None:
    r"""Raise `ValueError` naming `name` unless $A - BF$ (or, with `observer=True`, the
    observer error matrix $A - FC$ for an observer gain $F = L$) is Hurwitz (every eigenvalue
    has negative real part).

    Checks only concrete values (a no-op under tracing, returning `None`); otherwise returns
    the eigenvalues (computed with NumPy on the host, so it works whatever the device).
    """
    M = lin.A - (as_float(F) @ lin.C if observer else lin.B @ as_float(F))
    m = concrete_or_none(M)
    if m is None:
        return None
    m = np.asarray(m, dtype=np.float64)
    what = f"A - {name} C" if observer else f"A - B {name}"
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{owner}: {what} is not finite for {name}={np.asarray(F).tolist()}")
    eig = np.linalg.eigvals(m)
    if not np.all(eig.real < 0):
        raise ValueError(
            f"{owner}: {name} does not give a stable {'observer' if observer else 'closed loop'}: "
            f"eig({what}) = {np.round(eig, 6).tolist()} has max real part "
            f"{eig.real.max():.6g} >= 0; got {name}={np.round(np.asarray(F), 6).tolist()}"
        )
    return eig


# --------------------------------------------------------------------------------------------
# Pole placement


def _pole_pairs(poles: ArrayLike, func: str) -> tuple[Array, Array]:
    """Coefficients `(k, c)` of `s^2 + c s + k` for each of the two pairs of `poles`."""
    P = jnp.asarray(poles)
    if P.shape != (4,):
        raise ValueError(f"{func}: poles must have shape (4,) (two pairs, joint 1 then joint 2); got {P.shape}")
    if not jnp.issubdtype(P.dtype, jnp.complexfloating):
        P = P.astype(jnp.result_type(P.dtype, jnp.complex64))
    pc = concrete_or_none(P)
    if pc is not None:
        if not np.all(np.isfinite(pc)):
            raise ValueError(f"{func}: poles must be finite; got poles={pc.tolist()}")
        tol = np.sqrt(np.finfo(pc.dtype).eps)
        for i in (0, 2):
            p1, p2 = pc[i], pc[i + 1]
            scale = max(1.0, abs(p1), abs(p2))
            both_real = abs(p1.imag) <= tol * scale and abs(p2.imag) <= tol * scale
            conjugate = abs(p2 - np.conj(p1)) <= tol * scale
            if not (both_real or conjugate):
                raise ValueError(
                    f"{func}: poles[{i}:{i + 2}] (joint {i // 2 + 1}) must be a complex-conjugate "
                    f"pair or two real values; got poles={pc.tolist()}"
                )
    pr = P.reshape(2, 2)
    k = jnp.real(pr[:, 0] * pr[:, 1])
    c = -jnp.real(pr[:, 0] + pr[:, 1])
    return k, c


def _second_order_blocks(lin: LinearModel, func: str, *, observer: bool = False):
    """Check `A = [[0, I], [A21, A22]]` and `B = [0; B2]` (for an observer: `C = [I, 0]`)
    when concrete; return `A21, A22, B2`."""
    if lin.A.shape != (4, 4) or lin.B.shape != (4, 2) or lin.C.shape != (2, 4):
        raise ValueError(
            f"{func}: lin must be the arm's model (A 4x4, B 4x2, C 2x4); got "
            f"A {lin.A.shape}, B {lin.B.shape}, C {lin.C.shape}"
        )
    A, B, C = (concrete_or_none(x) for x in (lin.A, lin.B, lin.C))
    if A is not None and not (np.all(A[:2, :2] == 0) and np.array_equal(A[:2, 2:], np.eye(2))):
        raise ValueError(
            f"{func}: lin.A must have the structure [[0, I], [A21, A22]] (x = [q, qd]); got A[:2] = {A[:2].tolist()}"
        )
    if B is not None and not observer:
        if not np.all(B[:2] == 0):
            raise ValueError(f"{func}: lin.B must be [0; B2]; got B[:2] = {B[:2].tolist()}")
        if not np.all(np.isfinite(B)) or np.linalg.cond(B[2:]) > 1 / np.finfo(B.dtype).eps:
            raise ValueError(f"{func}: lin.B[2:] must be invertible; got {B[2:].tolist()}")
    if observer and C is not None and not np.array_equal(C, np.eye(2, 4)):
        raise ValueError(f"{func}: lin.C must be [I, 0] (angles measured); got {C.tolist()}")
    return lin.A[2:, :2], lin.A[2:, 2:], lin.B[2:]


def place_poles(lin: LinearModel, poles: ArrayLike) -> Float[Array, "2 4"]:
    r"""State-feedback gain $F$ that places the eigenvalues of $A - BF$ at `poles`.

    For the arm's structure $A = [[0, I], [A_{21}, A_{22}]]$, $B = [0; B_2]$ with $B_2$
    invertible (read from `lin`, so any such model works, e.g. the exact Jacobians), every
    closed loop of the form $A - BF = [[0, I], [-X, -Y]]$ is reachable with

    $$F = B_2^{-1}\,[A_{21} + X,\ A_{22} + Y]$$

    (for the notes' model, $F = [JX - K,\ JY - D]$). Choosing $X = \mathrm{diag}(k_i)$,
    $Y = \mathrm{diag}(c_i)$ decouples the joints: joint $i$ gets the characteristic
    polynomial $s^2 + c_i s + k_i$ with roots the $i$-th pair of `poles`.

    **Arguments:** `poles`, four values `[p1, p2, p3, p4]`: `p1, p2` for joint 1, `p3, p4`
    for joint 2; each pair a complex-conjugate pair or two real values.

    **Returns:** `F` of shape `(2, 4)`. Stability is not checked here (see [`check_stable`][]).
    """
    A21, A22, B2 = _second_order_blocks(lin, "place_poles")
    k, c = _pole_pairs(poles, "place_poles")
    dtype = lin.A.dtype
    X, Y = jnp.diag(k.astype(dtype)), jnp.diag(c.astype(dtype))
    return jnp.linalg.solve(B2, jnp.concatenate([A21 + X, A22 + Y], axis=1))


def _observer_place(lin: LinearModel, poles: ArrayLike) -> Float[Array, "4 2"]:
    r"""Observer gain with $A - LC$ having the eigenvalues `poles` (structure as above).

    The error $e = [e_1, e_2]$ obeys $\dot e_1 = -L_1 e_1 + e_2$,
    $\dot e_2 = (A_{21} - L_2)e_1 + A_{22}e_2$; with $L_1 = A_{22} + Y$,
    $L_2 = A_{21} + A_{22}L_1 + X$ this is $\ddot e_1 + Y\dot e_1 + Xe_1 = 0$.
    """
    A21, A22, _ = _second_order_blocks(lin, "observer_gain", observer=True)
    k, c = _pole_pairs(poles, "observer_gain")
    dtype = lin.A.dtype
    X, Y = jnp.diag(k.astype(dtype)), jnp.diag(c.astype(dtype))
    L1 = A22 + Y
    L2 = A21 + A22 @ L1 + X
    return jnp.concatenate([L1, L2], axis=0)


# --------------------------------------------------------------------------------------------
# LQR and the Kalman-Bucy (LQR-dual) observer


def solve_lyapunov(A: Float[Array, "n n"], Q: Float[Array, "n n"]) -> Float[Array, "n n"]:
    r"""The solution $X$ of $AX + XA^T + Q = 0$, by the Kronecker (vec) formulation
    $(A \otimes I + I \otimes A)\,\mathrm{vec}(X) = -\mathrm{vec}(Q)$, an $n^2 \times n^2$
    solve (16x16 for the arm). Unique when no two eigenvalues of $A$ sum to zero."""
    n = A.shape[0]
    I = jnp.eye(n, dtype=A.dtype)
    # row-major vec: vec(A X) = (A kron I) vec(X), vec(X A^T) = (I kron A) vec(X)
    return jnp.linalg.solve(jnp.kron(A, I) + jnp.kron(I, A), -Q.reshape(-1)).reshape(n, n)


def _symmetric_weight(W: ArrayLike, n: int, name: str, owner: str, semidefinite: bool) -> Array:
    W = as_float(W)
    check_gain(W, name, owner, n, semidefinite=semidefinite)
    W = as_matrix(W, n)
    return 0.5 * (W + W.T)


def _initial_gain(A: Array, B: Array, Q: Array, R: Array) -> Array:
    r"""A stabilizing gain for any controllable $(A, B)$ by Bass's method: for
    $\beta > \max \mathrm{Re}\,\lambda(A)$ solve $(A + \beta I)W + W(A + \beta I)^T = 2BB^T$;
    then $F_0 = B^TW^{-1}$ gives $(A - BF_0)W + W(A - BF_0)^T = -2\beta W$, so every
    eigenvalue of $A - BF_0$ has real part $\le -\beta$.

    $\beta = \max(1 + \|A\|_F,\ (\|Q\|_F\|B\|_F^2/\lambda_{min}(R))^{1/4})$: above the
    spectral radius of $A$, and near the LQR bandwidth (that of a double integrator
    $\ddot q = bu$ is $(qb^2/r)^{1/4}$), which cuts the Newton steps needed for large $Q/R$
    (measured: at most about 15 in float64 over weight ratios $10^{-8}$ to $10^{12}$)."""
    n = A.shape[0]
    bandwidth = (jnp.sqrt(jnp.sum(Q**2)) * jnp.sum(B**2) / jnp.linalg.eigvalsh(R)[0]) ** 0.25
    beta = jnp.maximum(1.0 + jnp.sqrt(jnp.sum(A**2)), bandwidth)
    W = solve_lyapunov(-(A + beta * jnp.eye(n, dtype=A.dtype)), 2 * B @ B.T)
    W = 0.5 * (W + W.T)
    return jnp.linalg.solve(W, B).T


@functools.partial(jax.jit, static_argnames="iterations")
def _newton_kleinman(A, B, Q, R, iterations):
    # jitted once per shape/dtype (eager calls would retrace the loop body every time)
    def newton_step(_, F):
        Acl = A - B @ F
        P = solve_lyapunov(Acl.T, Q + F.T @ R @ F)
        P = 0.5 * (P + P.T)
        return jnp.linalg.solve(R, B.T @ P)

    F = jax.lax.fori_loop(0, iterations, newton_step, _initial_gain(A, B, Q, R))
    Acl = A - B @ F
    P = solve_lyapunov(Acl.T, Q + F.T @ R @ F)
    P = 0.5 * (P + P.T)
    return jnp.linalg.solve(R, B.T @ P), P


def lqr(
    lin: LinearModel,
    Q: Float[ArrayLike, "4 4"],
    R: Float[ArrayLike, "2 2"],
    *,
    iterations: int = 30,
) -> tuple[Float[Array, "2 4"], Float[Array, "4 4"]]:
    r"""Continuous-time LQR: the gain $F = R^{-1}B^TP$ minimizing
    $\int_0^\infty x^TQx + u^TRu\,dt$ for $u = -Fx$, with $P$ the stabilizing solution of the
    algebraic Riccati equation $A^TP + PA - PBR^{-1}B^TP + Q = 0$.

    Pure JAX, so it runs on any device, under `jit`/`vmap`, and is differentiable: the
    dependencies have no continuous-time Riccati (CARE) solver for JAX (SciPy's is NumPy-only),
    so it is written by hand as the **Newton-Kleinman** iteration. From a stabilizing $F_0$
    (Bass's method, for any controllable pair, at about the LQR bandwidth), each step solves
    the Lyapunov equation

    $$(A - BF_k)^TP_k + P_k(A - BF_k) + Q + F_k^TRF_k = 0$$

    (by the Kronecker formulation, a 16x16 solve) and sets $F_{k+1} = R^{-1}B^TP_k$. The
    iterates stay stabilizing, $P_k$ decreases monotonically to $P$, and convergence is
    quadratic near the solution. A fixed number of steps (`lax.fori_loop`, `iterations`)
    keeps it traceable; 30 is far more than the arm needs in float64.

    **Arguments:** `Q` symmetric positive semidefinite `(4, 4)` (or its diagonal `(4,)`),
    `R` symmetric positive definite `(2, 2)` (or `(2,)`); $(A, B)$ stabilizable
    (controllable for the initial gain) and $(Q^{1/2}, A)$ detectable.

    **Returns:** `(F, P)`.
    """
    n, m = lin.B.shape
    dtype = lin.A.dtype
    Q = _symmetric_weight(Q, n, "Q", "lqr", semidefinite=True).astype(dtype)
    R = _symmetric_weight(R, m, "R", "lqr", semidefinite=False).astype(dtype)
    if not (isinstance(iterations, int) and iterations >= 1):
        raise ValueError(f"lqr: iterations must be a positive int; got {iterations!r}")
    return _newton_kleinman(lin.A, lin.B, Q, R, iterations)


def observer_gain(
    lin: LinearModel,
    Qo: Float[ArrayLike, "4 4"] | None = None,
    Ro: Float[ArrayLike, "2 2"] | None = None,
    *,
    poles: ArrayLike | None = None,
    iterations: int = 30,
) -> Float[Array, "4 2"]:
    r"""Luenberger observer gain $L$ (so that $A - LC$ is stable) for
    $\dot{\hat x} = A\hat x + Bu + L(y - C\hat x - Du)$.

    - With weights `Qo` (process noise covariance, `(4, 4)` or `(4,)`) and `Ro` (measurement
      noise covariance, `(2, 2)` or `(2,)`): the steady-state Kalman-Bucy gain, by duality
      with LQR: $L = F_d^T$ with $F_d$ the LQR gain of $(A^T, C^T)$ with weights $Q_o, R_o$.
    - With `poles` (four values, two pairs as in [`place_poles`][]): the eigenvalues of
      $A - LC$ are placed there, per joint (needs the arm's structure and $C = [I, 0]$).
    """
    if poles is not None:
        if Qo is not None or Ro is not None:
            raise ValueError("observer_gain: give either poles or the weights (Qo, Ro), not both")
        return _observer_place(lin, poles)
    if Qo is None or Ro is None:
        raise ValueError(f"observer_gain: needs both Qo and Ro (or poles); got Qo={Qo!r}, Ro={Ro!r}")
    dual = LinearModel(lin.A.T, lin.C.T, lin.B.T, lin.D.T)
    Fd, _ = lqr(dual, Qo, Ro, iterations=iterations)
    return Fd.T


# --------------------------------------------------------------------------------------------
# The controller


def _optional_float(x):
    return None if x is None else as_float(x)


def _reference(ref) -> JointReference:
    return as_joint_reference(ref, name="StateFeedback: reference")


@final
class StateFeedback(Controller):
    r"""Linear state feedback about `q_op` with gravity compensation and an optional observer:

    $$u = S_D(q_d - q_{op}) - F\hat x,\qquad \tau = u + \hat g(q),$$

    with the deviation state $x = [q - q_{op}, \dot q]$ and $\hat g$ the gravity torque of the
    model `a_hat` (so `lin` is the model linearized with `gravity_compensated=True`).

    - `L = None`: the full state is measured, $\hat x = x$ (no controller state).
    - `L` given: only the angles are used; the controller state is the estimate
      $z = \hat x$ with $\dot{\hat x} = A\hat x + Bu + L(y - C\hat x)$, $y = q - q_{op}$
      (the measured velocity is *not* used), started from $[q_0 - q_{op}, 0]$.

    Build it with [`StateFeedback.design`][]. With concrete values the constructor checks that
    $A - BF$ (and $A - LC$) are stable, raising `ValueError` naming `F` (or `L`).

    **Fields:** `reference` (a `JointReference`; a `(2,)` target becomes a set point), `q_op`
    `(2,)`, `lin`, `F (2, 4)`, `S_D (2, 2)`, `a_hat (7,)` (an `ArmParams` is converted),
    `L (4, 2)` or `None`.
    """

    reference: JointReference = eqx.field(converter=_reference)
    q_op: Float[Array, "2"] = eqx.field(converter=as_float)
    lin: LinearModel
    F: Float[Array, "2 4"] = eqx.field(converter=as_float)
    S_D: Float[Array, "2 2"] = eqx.field(converter=as_float)
    a_hat: Float[Array, "7"] = eqx.field(converter=model)
    L: Float[Array, "4 2"] | None = eqx.field(converter=_optional_float, default=None)

    def __check_init__(self):
        owner = "StateFeedback"
        if not isinstance(self.lin, LinearModel):
            raise ValueError(f"{owner}: lin must be a LinearModel; got {type(self.lin).__name__}")
        shapes = dict(q_op=(2,), F=(2, 4), S_D=(2, 2), a_hat=(7,))
        shapes.update(A=(4, 4), B=(4, 2), C=(2, 4))
        vals = dict(q_op=self.q_op, F=self.F, S_D=self.S_D, a_hat=self.a_hat, A=self.lin.A, B=self.lin.B, C=self.lin.C)
        if self.L is not None:
            shapes["L"], vals["L"] = (4, 2), self.L
        for name, shape in shapes.items():
            if vals[name].shape != shape:
                raise ValueError(
                    f"{owner}: {name} must have shape {shape} (one controller; vmap for a batch); "
                    f"got {vals[name].shape}"
                )
        check_stable(self.lin, self.F, "F", owner=owner)
        if self.L is not None:
            check_stable(self.lin, self.L, "L", observer=True, owner=owner)

    @classmethod
    def design(
        cls,
        p_model: ParamsLike,
        q_d,
        *,
        q_op: Float[ArrayLike, "2"] | None = None,
        poles: ArrayLike | None = None,
        Q: Float[ArrayLike, "4 4"] | None = None,
        R: Float[ArrayLike, "2 2"] | None = None,
        observer: bool = False,
        observer_poles: ArrayLike | None = None,
        Qo: Float[ArrayLike, "4 4"] | None = None,
        Ro: Float[ArrayLike, "2 2"] | None = None,
    ) -> StateFeedback:
        r"""Design a state-feedback controller on the model `p_model`.

        **Arguments:**
        - `p_model`: the controller's model (`ArmParams` or base parameters `(7,)`).
        - `q_d`: the target (a `(2,)` set point) or a `JointReference`.
        - `q_op`: the linearization point, default `q_d` (for a reference, its value at `t = 0`).
        - `poles` (pole placement, see [`place_poles`][]) or `Q, R` (LQR, see [`lqr`][]);
          default `poles = [-6, -6, -6, -6]` (each joint critically damped at 6 rad/s).
        - `observer`: estimate the velocities from the angles; `observer_poles` (default
          `[-30, -30, -30, -30]`, five times the default controller poles) or weights
          `Qo, Ro` (steady-state Kalman gain, see [`observer_gain`][]).

        Raises `ValueError` naming `F` (or `L`) if the design is not stable.
        """
        a_hat = model(p_model)
        reference = _reference(q_d)
        if q_op is None:
            q_op = reference(jnp.zeros((), a_hat.dtype)).q
        q_op = as_vector(q_op, 2, "q_op", "StateFeedback.design")
        lin = linearize(a_hat, q_op, gravity_compensated=True)
        if poles is not None and (Q is not None or R is not None):
            raise ValueError("StateFeedback.design: give either poles or (Q, R), not both")
        if Q is not None or R is not None:
            if Q is None or R is None:
                raise ValueError(f"StateFeedback.design: LQR needs both Q and R; got Q={Q!r}, R={R!r}")
            F, _ = lqr(lin, Q, R)
        else:
            F = place_poles(lin, jnp.full(4, -6.0) if poles is None else poles)
        check_stable(lin, F, "F", owner="StateFeedback.design")
        L = None
        if observer:
            if Qo is not None or Ro is not None:
                L = observer_gain(lin, Qo, Ro, poles=observer_poles)
            else:
                op = jnp.full(4, -30.0) if observer_poles is None else observer_poles
                L = observer_gain(lin, poles=op)
            check_stable(lin, L, "L", observer=True, owner="StateFeedback.design")
        elif observer_poles is not None or Qo is not None or Ro is not None:
            raise ValueError("StateFeedback.design: observer_poles/Qo/Ro need observer=True")
        return cls(reference=reference, q_op=q_op, lin=lin, F=F, S_D=static_gain(lin, F), a_hat=a_hat, L=L)

    def init_state(self, q0, qd0):
        dtype = jnp.result_type(q0)
        if self.L is None:
            return jnp.zeros((0,), dtype)
        return jnp.concatenate([q0 - self.q_op.astype(dtype), jnp.zeros_like(q0)])

    def _x_hat(self, q, qd, z):
        return jnp.concatenate([q - self.q_op, qd]) if self.L is None else z

    def _u(self, t, q, qd, z):
        q_d = self.reference(t).q
        x_hat = self._x_hat(q, qd, z)
        return self.S_D @ (q_d - self.q_op) - self.F @ x_hat, x_hat, q_d

    def __call__(self, t, q, qd, z):
        u, x_hat, _ = self._u(t, q, qd, z)
        tau = u + gravity_torque(self.a_hat, q)
        if self.L is None:
            return tau, z
        lin = self.lin
        y = q - self.q_op
        z_dot = lin.A @ x_hat + lin.B @ u + self.L @ (y - lin.C @ x_hat - lin.D @ u)
        return tau, z_dot

    def target(self, t) -> Target:
        return Target(q=self.reference(t).q)

    def diagnostics(self, t, q, qd, z):
        u, x_hat, q_d = self._u(t, q, qd, z)
        return dict(e=q - q_d, x_hat=x_hat, u=u)
