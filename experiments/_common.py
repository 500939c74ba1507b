"""What the experiment scripts share: float64, the output folder, JSON, the command line,
the periodic reference, the arm drawing, tracking metrics and the controller `Bundle`.

Every script imports this module first (it switches on float64 and matplotlib's file-only
backend before anything else is imported) and ends with `cli(main, ...)`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import final

import jax

jax.config.update("jax_enable_x64", True)  # experiments choose float64; the library does not

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402
import numpy as np  # noqa: E402

matplotlib.use("Agg")

import scarajax as sj  # noqa: E402

DEFAULT_OUT = Path(__file__).resolve().parent / "out"


# --------------------------------------------------------------------------------------------
# Files and the command line


def out_dir(name: str, out: str | os.PathLike | None = None) -> Path:
    """The folder a script writes to: `out` if given, else `experiments/out/<name>` (created)."""
    path = Path(out) if out is not None else DEFAULT_OUT / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_json(path: Path, data) -> None:
    path.write_text(json.dumps(data, indent=2, default=float))


def option(*flags: str, **kwargs) -> tuple[tuple[str, ...], dict]:
    """A further command-line option of one script: the arguments of `ArgumentParser.add_argument`."""
    return flags, kwargs


def cli(main: Callable[..., dict], *options: tuple[tuple[str, ...], dict], argv: Sequence[str] | None = None):
    """Run a script's `main` from the command line: `--quick`, `--out DIR` and the script's own
    `options` (made by [`option`][]), each passed to `main` as the keyword of its `dest`.

    The help text is the script's module docstring.
    """
    doc = sys.modules[main.__module__].__doc__
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="the short run (the one the tests make)")
    ap.add_argument("--out", default=None, help="output folder (default: experiments/out/<script>)")
    for flags, kwargs in options:
        ap.add_argument(*flags, **kwargs)
    return main(**vars(ap.parse_args(argv)))


def periodic_reference() -> sj.FourierSeries:
    r"""The README's periodic joint reference: two harmonics of $\omega = 2$ rad/s (period
    $\pi$ s) about $q_0 = (0.3, 0.8)$ rad."""
    return sj.FourierSeries(
        q0=jnp.array([0.3, 0.8]),
        a=jnp.array([[0.4, 0.1], [0.3, -0.2]]),
        b=jnp.array([[0.0, 0.1], [0.2, 0.0]]),
        omega=2.0,
    )


# --------------------------------------------------------------------------------------------
# Drawing


def draw_reach(ax, p: sj.ArmParams, *, inner: bool = False, fmt: str = "k", lw: float = 1.0, n: int = 200, **kw):
    """The workspace's outer circle $|p| = l_1 + l_2$ (solid) and, with `inner`, its inner circle
    $|p| = |l_1 - l_2|$ (dashed)."""
    th = np.linspace(0, 2 * np.pi, n)
    radii = [(float(p.l1 + p.l2), "-")] + ([(abs(float(p.l1 - p.l2)), "--")] if inner else [])
    for r, ls in radii:
        ax.plot(r * np.cos(th), r * np.sin(th), fmt + ls, lw=lw, **kw)


def draw_arm(
    ax,
    p: sj.ArmParams,
    qs,
    times,
    *,
    color: str = "tab:blue",
    label: str | None = None,
    time_format: str = "{:.1f} s",
    times_in_legend: bool = False,
    fade: float = 0.3,
    ref_qs=None,
    target=None,
    reach: bool = False,
):
    """Arm snapshots (base-elbow-tip) at the poses `qs`, fainter for earlier times.

    Arguments:
        qs, times: the poses `(n, 2)` (rad) and their times (s).
        label: the legend entry of the first snapshot.
        time_format: how a time is written: next to the tip, or with `times_in_legend` as
            every snapshot's legend entry (then `label` is not used).
        fade: the opacity of the first snapshot (the last is opaque).
        ref_qs: a reference pose `(n, 2)` per snapshot, drawn dashed.
        target: one target pose `(2,)`, drawn dashed.
        reach: draw the outer workspace circle.
    """
    for i, (q, t) in enumerate(zip(qs, times, strict=True)):
        P = np.asarray(sj.joint_positions(p, jnp.asarray(q)))
        alpha = fade + (1 - fade) * i / max(len(qs) - 1, 1)
        name = time_format.format(t) if times_in_legend else (label if i == 0 else None)
        ax.plot(P[:, 0], P[:, 1], "-o", color=color, alpha=alpha, lw=2.5, ms=4, label=name)
        if not times_in_legend:
            ax.annotate(time_format.format(t), P[-1], fontsize=7, xytext=(3, 3), textcoords="offset points")
        if ref_qs is not None:
            R = np.asarray(sj.joint_positions(p, jnp.asarray(ref_qs[i])))
            ax.plot(R[:, 0], R[:, 1], "--", color="k", lw=1, label="reference pose" if i == 0 else None)
    if target is not None:
        P = np.asarray(sj.joint_positions(p, jnp.asarray(target)))
        ax.plot(P[:, 0], P[:, 1], "--", color="k", lw=1.5, label="target q_d")
    if reach:
        draw_reach(ax, p, fmt="", color="grey", lw=0.5)
    ax.plot(0, 0, "ks", ms=6)
    ax.set_aspect("equal")
    ax.set(xlabel="x [m]", ylabel="y [m]")
    ax.grid(alpha=0.3)


# --------------------------------------------------------------------------------------------
# Metrics


def error_norm(tr: sj.Trajectory) -> np.ndarray:
    """$|e(t)|$ along a run (rad), the recorded tracking error `traj.e` (scarajax.tracking)."""
    return np.linalg.norm(np.asarray(tr.e), axis=-1)


def tracking_metrics(tr: sj.Trajectory, *, late_s: float) -> dict:
    """The tracking summary of one run: RMS, maximum over the last `late_s` seconds and final
    value of $|e|$ (rad), the largest torque per joint (N m) and whether the run diverged."""
    t, en = np.asarray(tr.t), error_norm(tr)
    return dict(
        rms_error_rad=float(np.sqrt(np.mean(en**2))),
        max_error_late_rad=float(en[t >= t[-1] - late_s].max()),
        final_error_rad=float(en[-1]),
        max_torque_Nm=np.abs(np.asarray(tr.tau)).max(axis=0).tolist(),
        diverged=bool(tr.diverged),
    )


def settling_time(t, e, size, band: float = 0.02) -> float:
    """The last time any joint's error `e` `(n, 2)` lies outside +-`band` of the step `size`
    `(2,)`; `inf` if it is still outside at the end (a steady-state error)."""
    outside = np.any(np.abs(e) > band * np.maximum(np.abs(size), 1e-12), axis=1)
    if outside[-1]:
        return float("inf")
    return float(t[np.nonzero(outside)[0].max() + 1]) if outside.any() else 0.0


def lyapunov_check(t, V, Vdot) -> tuple[dict, np.ndarray]:
    r"""A Lyapunov function along a run: `(summary, dV/dt numerical)`.

    The summary holds $V(0)$, $V(t_1)$, the largest increase between saves (0 if $V$ never
    grows) and the largest gap between the closed-form $\dot V$ and `np.gradient(V, t)`
    relative to the largest $|\dot V|$, both away from the two ends, where `np.gradient` is
    one-sided (first order).
    """
    V, Vdot = np.asarray(V), np.asarray(Vdot)
    Vdot_num = np.gradient(V, np.asarray(t))
    inner = slice(2, -2)
    summary = dict(
        V0=float(V[0]),
        V_final=float(V[-1]),
        V_max_increase=float(max(np.diff(V).max(), 0.0)),
        Vdot_closed_vs_numerical_rel=float(np.abs(Vdot_num[inner] - Vdot[inner]).max() / np.abs(Vdot[inner]).max()),
    )
    return summary, Vdot_num


# --------------------------------------------------------------------------------------------
# Several controllers in one compiled simulation


def _target_signature(c: sj.Controller):
    out = jax.eval_shape(c.target, 0.0)
    return jax.tree.structure(out), [(x.shape, x.dtype) for x in jax.tree.leaves(out)]


@final
class Bundle(sj.Controller):
    """Several controllers in one compiled simulation, the array `index` picking the active one.

    Compiling the closed loop dominates short runs, and every controller type compiles its
    own; a bundle of them compiles once, and a new `index` does not recompile. The state is
    the tuple of the members' states (the inactive ones frozen), the diagnostics the union of
    the members' keys (zeros where a member has none), the target the active member's (every
    member must have the same target structure: joint or tip). `lax.switch` runs only the
    active member. The trajectory's `z` is the tuple of states: `tr.z[index]` is the active
    member's.
    """

    members: tuple[sj.Controller, ...]
    index: jax.Array = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        if not self.members or not all(isinstance(c, sj.Controller) for c in self.members):
            raise ValueError("Bundle: members must be a non-empty tuple of controllers")
        if self.index.shape != () or not jnp.issubdtype(self.index.dtype, jnp.integer):
            raise ValueError(f"Bundle: index must be an integer scalar; got {self.index.dtype} {self.index.shape}")
        first = _target_signature(self.members[0])
        for i, c in enumerate(self.members[1:], start=1):
            sig = _target_signature(c)
            if sig != first:
                raise ValueError(
                    f"Bundle: every member must return the same Target structure; member 0 "
                    f"({type(self.members[0]).__name__}) gives {first}, member {i} ({type(c).__name__}) gives {sig}"
                )

    def init_state(self, q0, qd0):
        return tuple(c.init_state(q0, qd0) for c in self.members)

    def __call__(self, t, q, qd, z):
        def branch(i):
            def f():
                tau, dz = self.members[i](t, q, qd, z[i])
                zeros = [jax.tree.map(jnp.zeros_like, zj) for zj in z]
                return tau, tuple(dz if j == i else zeros[j] for j in range(len(z)))

            return f

        return jax.lax.switch(self.index, [branch(i) for i in range(len(self.members))])

    def target(self, t):
        return jax.lax.switch(self.index, [lambda c=c: c.target(t) for c in self.members])

    def diagnostics(self, t, q, qd, z):
        shapes = {}
        for c, zc in zip(self.members, z, strict=True):
            for k, v in jax.eval_shape(lambda c=c, zc=zc: c.diagnostics(t, q, qd, zc)).items():
                if k in shapes and (shapes[k].shape, shapes[k].dtype) != (v.shape, v.dtype):
                    raise ValueError(f"Bundle: members record diagnostic {k!r} with different shapes or dtypes")
                shapes[k] = v

        def branch(i):
            def f():
                d = self.members[i].diagnostics(t, q, qd, z[i])
                return {k: d[k] if k in d else jnp.zeros(v.shape, v.dtype) for k, v in shapes.items()}

            return f

        return jax.lax.switch(self.index, [branch(i) for i in range(len(self.members))])
