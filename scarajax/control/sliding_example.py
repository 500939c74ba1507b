r"""The notes' second-order sliding-mode example: a switched gain that stabilizes an unstable
plant, and the sliding motion along a switching line.

The plant is a double integrator with negative damping ($a > 0$), controlled by a switched
proportional gain:

$$\dot x_1 = x_2,\qquad \dot x_2 = a x_2 + u,\qquad u = -\varphi x_1,\qquad
\varphi = \begin{cases} +k & \sigma = x_1 S > 0 \quad\text{(region I)}\\
-k & \sigma = x_1 S < 0 \quad\text{(region II)}\end{cases}$$

with the switching line $S = \alpha x_1 + x_2 = 0$. The boundaries $\sigma = 0$ are the line
$S = 0$ and the axis $x_1 = 0$.

- **Region I** ($\varphi = +k$): $\dot x = A_I x$, $A_I = \begin{bmatrix}0 & 1\\ -k & a\end{bmatrix}$,
  eigenvalues $\tfrac12(a \pm \sqrt{a^2 - 4k})$: an **unstable focus** when $a^2 < 4k$
  (an unstable node otherwise).
- **Region II** ($\varphi = -k$): $A_{II} = \begin{bmatrix}0 & 1\\ k & a\end{bmatrix}$,
  eigenvalues $\lambda_\pm = \tfrac12(a \pm \sqrt{a^2 + 4k})$, one positive and one negative:
  a **saddle**, stable only along the eigenvector $v_s = (1, \lambda_s)$ of
  $\lambda_s = \lambda_- < 0$.

Neither fixed gain is stable; switching between them is. Near the line, with
$x_2 = S - \alpha x_1$,

$$\dot S = (\alpha + a)S - \big(\alpha(\alpha + a) + \varphi\big)x_1 ,$$

so for $|S| \ll |x_1|$: in region I ($S$ has the sign of $x_1$) $\dot S$ has the opposite
sign, always; in region II ($S$ opposite to $x_1$, $\varphi = -k$) $\dot S$ has the sign of
$x_1$, i.e. opposite to $S$, iff $\alpha^2 + a\alpha - k < 0$, i.e.

$$0 < \alpha < |\lambda_s| = \tfrac12\left(\sqrt{a^2 + 4k} - a\right).$$

Then $S\dot S < 0$ on both sides (the **sliding condition**): the line is shallower than the
saddle's stable eigenvector, a state that reaches it stays on it, and on it the motion is
$\dot x_1 = -\alpha x_1$, sliding to the origin along $x_2 = -\alpha x_1$ whatever $a$ and $k$
are. With $\alpha > |\lambda_s|$ the region-II flow crosses the line and there is no sliding.

**The boundary layer.** The pure law (`boundary_layer = 0`) switches $\mathrm{sgn}(\sigma)$;
with fixed steps the state chatters across the line by an amount of order one step. The
smooth version replaces the switch by a saturation inside a *sector* around the line,

$$\varphi = k\,\mathrm{sgn}(x_1)\,\mathrm{sat}\!\left(\frac{S}{\phi\,|x_1|}\right),\qquad
\text{inside: } u = -\frac{k}{\phi}S ,$$

i.e. between the lines $x_2 = -(\alpha \mp \phi)x_1$ ($\phi$ in 1/s, like $\alpha$). Inside the
layer the control is the linear high-gain feedback $u = -(k/\phi)S$, with closed-loop
polynomial $s^2 + (k/\phi - a)s + k\alpha/\phi$: stable for $\phi < k/a$, one root near
$-\alpha$ (the sliding motion) and one near $-k/\phi$. The sector (rather than a band
$|S| < \phi$ of constant width) keeps the system homogeneous, so the origin stays
exponentially stable: with a band the control inside it is $u = -k|x_1|S/\phi$, quadratic
near the origin, where the open loop ($\dot x_2 = a x_2$) is unstable, and the state is left
in a residual oscillation of size $O(\phi)$.
"""

from __future__ import annotations

from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Complex, Float

from .._checks import as_float, concrete_or_none


def _strong_float(x) -> Array:
    return as_float(x, strong=True)  # an explicit dtype: not weakly typed


class SlidingEigen(NamedTuple):
    """Eigen-structure of the two regions of [`SecondOrderSlidingExample`][].

    `region_I`, `region_II`: eigenvalues (complex, shape `(2,)`, ascending real part);
    `lambda_stable`, `v_stable`: the saddle's negative eigenvalue and its eigenvector
    `(1, lambda_stable)`; `lambda_unstable`, `v_unstable`: the positive one.
    """

    region_I: Complex[Array, "2"]
    region_II: Complex[Array, "2"]
    lambda_stable: Float[Array, ""]
    v_stable: Float[Array, "2"]
    lambda_unstable: Float[Array, ""]
    v_unstable: Float[Array, "2"]


class PhaseTrajectory(eqx.Module):
    r"""A simulated phase-plane trajectory: `t (n,)`, `x (n, 2)`, the switching function
    `S = alpha x1 + x2 (n,)` and `sigma = x1 S (n,)` at the saved times."""

    t: Float[Array, " n"]
    x: Float[Array, "n 2"]
    S: Float[Array, " n"]
    sigma: Float[Array, " n"]


class SecondOrderSlidingExample(eqx.Module):
    r"""The notes' switched-gain example $\dot x_1 = x_2$, $\dot x_2 = a x_2 - \varphi x_1$,
    $\varphi = \pm k$ by the sign of $\sigma = x_1(\alpha x_1 + x_2)$ (see the module docstring).

    **Fields** (scalar arrays, leaves: the example can be vmapped and differentiated):
    - `a > 0`: the plant's negative damping (1/s);
    - `k > 0`: the gain magnitude (1/s^2);
    - `alpha > 0`: slope of the switching line $S = \alpha x_1 + x_2 = 0$ (1/s);
    - `boundary_layer` $\phi \ge 0$ (1/s): `0` is the pure switching law, `phi > 0` the smooth
      sector law $\varphi = k\,\mathrm{sgn}(x_1)\mathrm{sat}(S/(\phi|x_1|))$.

    With concrete values the constructor raises `ValueError` for `a <= 0`, `k <= 0`,
    `alpha <= 0` or `boundary_layer < 0`.
    """

    a: Float[Array, ""] = eqx.field(converter=_strong_float)
    k: Float[Array, ""] = eqx.field(converter=_strong_float)
    alpha: Float[Array, ""] = eqx.field(converter=_strong_float)
    boundary_layer: Float[Array, ""] = eqx.field(converter=_strong_float, default=0.0)

    def __check_init__(self):
        for name in ("a", "k", "alpha", "boundary_layer"):
            v = getattr(self, name)
            if v.shape != ():
                raise ValueError(f"SecondOrderSlidingExample: {name} must be a scalar; got shape {v.shape}")
            c = concrete_or_none(v)
            if c is None:
                continue
            ok = (c >= 0) if name == "boundary_layer" else (c > 0)
            if not (np.isfinite(c) and ok):
                kind = "non-negative" if name == "boundary_layer" else "positive"
                msg = f"SecondOrderSlidingExample: {name} must be {kind} and finite; got {name}={float(c)!r}"
                raise ValueError(msg)

    # ------------------------------------------------------------------------------------
    # the switching functions and the vector field

    def S(self, x: Float[ArrayLike, "*n 2"]) -> Float[Array, "*n"]:
        r"""The switching line function $S = \alpha x_1 + x_2$."""
        x = jnp.asarray(x)
        return self.alpha * x[..., 0] + x[..., 1]

    def sigma(self, x: Float[ArrayLike, "*n 2"]) -> Float[Array, "*n"]:
        r"""The switching function $\sigma = x_1 S$."""
        x = jnp.asarray(x)
        return x[..., 0] * self.S(x)

    def region(self, x: Float[ArrayLike, "*n 2"]) -> Float[Array, "*n"]:
        r"""`+1` in region I ($\sigma > 0$, $\varphi = +k$), `-1` in region II ($\sigma < 0$,
        $\varphi = -k$), `0` on the boundaries $\sigma = 0$ ($x_1 = 0$ or $S = 0$)."""
        return jnp.sign(self.sigma(x))

    def switch(self, x: Float[ArrayLike, "2"]) -> Float[Array, ""]:
        r"""$\varphi / k \in [-1, 1]$: $\mathrm{sgn}(\sigma)$, or the sector saturation when
        `boundary_layer > 0` (`0` on the axis $x_1 = 0$, where $u = 0$ anyway)."""
        x = jnp.asarray(x)
        x1, S = x[0], self.S(x)
        phi = self.boundary_layer.astype(x.dtype)
        smooth = phi > 0
        off_axis = x1 != 0
        den = jnp.where(smooth & off_axis, phi * jnp.abs(x1), 1.0)  # double-where: no 0/0
        sat = jnp.where(off_axis, jnp.sign(x1) * jnp.clip(S / den, -1.0, 1.0), 0.0)
        return jnp.where(smooth, sat, jnp.sign(x1 * S))

    def control(self, x: Float[ArrayLike, "2"], gain: ArrayLike | None = None) -> Float[Array, ""]:
        r"""$u = -\varphi x_1$; with `gain` given, the fixed (unswitched) $u = -\text{gain}\cdot x_1$."""
        x = jnp.asarray(x)
        phi = self.k * self.switch(x) if gain is None else jnp.asarray(gain, x.dtype)
        return -phi * x[0]

    def vector_field(self, t, x: Float[Array, "2"], args=None) -> Float[Array, "2"]:
        r"""$(\dot x_1, \dot x_2) = (x_2, a x_2 + u)$, in diffrax's `(t, y, args)` form.
        `args=None` is the switched law; a number is a fixed gain $\varphi$ (no switching)."""
        del t
        x = jnp.asarray(x)
        return jnp.stack([x[1], self.a * x[1] + self.control(x, args)])

    # ------------------------------------------------------------------------------------
    # linear analysis

    def matrices(self) -> tuple[Float[Array, "2 2"], Float[Array, "2 2"]]:
        r"""$(A_I, A_{II})$: the system matrices with $\varphi = +k$ and $\varphi = -k$."""
        a, k = self.a, self.k
        one, zero = jnp.ones_like(a), jnp.zeros_like(a)
        A_I = jnp.stack([jnp.stack([zero, one]), jnp.stack([-k, a])])
        A_II = jnp.stack([jnp.stack([zero, one]), jnp.stack([k, a])])
        return A_I, A_II

    def eigen(self) -> SlidingEigen:
        r"""Eigenvalues of both regions (closed form) and the saddle's eigenvectors.

        Region I: $\tfrac12(a \pm \sqrt{a^2 - 4k})$ (complex when $a^2 < 4k$); region II:
        $\lambda_\pm = \tfrac12(a \pm \sqrt{a^2 + 4k})$ with eigenvectors $(1, \lambda_\pm)$.
        """
        a, k = self.a, self.k
        cdt = jnp.result_type(a.dtype, jnp.complex64)
        root_I = jnp.sqrt((a**2 - 4 * k).astype(cdt))
        root_II = jnp.sqrt(a**2 + 4 * k)
        lam_s, lam_u = (a - root_II) / 2, (a + root_II) / 2
        ev_I = jnp.stack([(a - root_I) / 2, (a + root_I) / 2])
        ev_II = jnp.stack([lam_s, lam_u]).astype(cdt)
        one = jnp.ones_like(a)
        return SlidingEigen(
            region_I=ev_I,
            region_II=ev_II,
            lambda_stable=lam_s,
            v_stable=jnp.stack([one, lam_s]),
            lambda_unstable=lam_u,
            v_unstable=jnp.stack([one, lam_u]),
        )

    def max_alpha(self) -> Float[Array, ""]:
        r"""$|\lambda_s| = \tfrac12(\sqrt{a^2 + 4k} - a)$: the steepest line that still slides."""
        return -self.eigen().lambda_stable

    def sliding_condition(self) -> Bool[Array, ""]:
        r"""Whether the line $S = 0$ is a sliding line: $\alpha < |\lambda_s|$, equivalently
        $\alpha^2 + a\alpha < k$, which makes $S\dot S < 0$ on both sides near the line."""
        return self.alpha < self.max_alpha()

    # ------------------------------------------------------------------------------------
    # simulation

    def simulate_phase(
        self,
        x0: Float[ArrayLike, "2"],
        *,
        t1: float,
        dt: float,
        save_every: int = 1,
        gain: ArrayLike | None = None,
        adjoint: diffrax.AbstractAdjoint | None = None,
    ) -> PhaseTrajectory:
        r"""Integrate from `x0` over `[0, t1]` with fixed steps `dt` of the classical RK4
        (`scarajax.simulation.RK4`, `scarajax.fixed_step_grid`), saving every `save_every`
        steps (and at `t = 0`).

        `gain=None` simulates the switched law; a number the fixed gain $\varphi$ (e.g. `+k`:
        region I's unstable focus everywhere). `t1`, `dt` are Python numbers (they fix the
        number of steps), so wrap calls in `jax.jit` with them static, or close over them.
        `adjoint` is passed to diffrax (default: recursive checkpointing, for reverse mode;
        `diffrax.ForwardMode()` for `jax.jvp` / `jax.jacfwd`).

        With the pure switching law the fixed-step solution chatters about $S = 0$ at the
        step rate, by $O(dt)$: the step is not refined at the switches, and RK4's inner stages
        straddle the line (the saved step ends then mostly stay on one side of it).
        """
        from ..simulation import RK4, fixed_step_grid

        for name, v in (("t1", t1), ("dt", dt)):
            if isinstance(v, jax.core.Tracer) or np.ndim(v) != 0:
                raise ValueError(f"simulate_phase: {name} must be a Python number; got {v!r}")
        t1, dt = float(t1), float(dt)
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"simulate_phase: dt must be positive; got dt={dt!r}")
        if not (np.isfinite(t1) and t1 >= dt):
            raise ValueError(f"simulate_phase: t1 must be at least dt; got t1={t1!r}, dt={dt!r}")
        if not (isinstance(save_every, (int, np.integer)) and save_every >= 1):
            raise ValueError(f"simulate_phase: save_every must be a positive integer; got {save_every!r}")
        n_saves = int(np.floor(t1 / dt + 1e-9)) // int(save_every)
        if n_saves < 1:
            raise ValueError(f"simulate_phase: save_every={save_every} exceeds the steps of the run")
        x0 = jnp.asarray(x0)
        if x0.shape != (2,):
            raise ValueError(f"simulate_phase: x0 must have shape (2,); got {x0.shape}")
        dtype = jnp.result_type(x0.dtype, self.a.dtype, float)
        x0 = x0.astype(dtype)
        args = None if gain is None else jnp.asarray(gain, dtype)
        span = save_every * dt
        term = diffrax.ODETerm(self.vector_field)
        steps, dt0 = fixed_step_grid(dt, dtype)  # n equal steps per interval, no host callback

        # one solve per save interval (as `scarajax.simulate` does): states exactly at the
        # step ends, no interpolation across a switch
        def interval(x, i):
            t0 = (i * span).astype(dtype)
            sol = diffrax.diffeqsolve(
                term,
                RK4(),
                t0,
                t0 + jnp.asarray(span, dtype),
                dt0,
                x,
                args=args,
                saveat=diffrax.SaveAt(t1=True),
                stepsize_controller=steps,
                max_steps=save_every + 1,
                adjoint=diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint,
                throw=False,
            )
            x1 = sol.ys[-1]
            return x1, x1

        _, xs = jax.lax.scan(interval, x0, jnp.arange(n_saves))
        xs = jnp.concatenate([x0[None], xs])
        ts = (jnp.arange(n_saves + 1) * span).astype(dtype)
        return PhaseTrajectory(t=ts, x=xs, S=self.S(xs), sigma=self.sigma(xs))
