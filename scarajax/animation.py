r"""An animation of the arm: a simulated run drawn frame by frame and written as a GIF.

[`arm_animation`][] builds the figure and matplotlib's `FuncAnimation` (links, joints, the
path the tip has travelled, the desired tip and the final target) and returns its artists, so
that what each frame draws can be checked without reading pixels; [`animate`][] writes it as
a GIF with matplotlib's `PillowWriter` (Pillow is installed with matplotlib), atomically.

Frames are taken from the saved samples at `fps` frames per second of simulated time (the
GIF plays in real time), always ending on the last sample. Matplotlib is imported inside the
functions and the figure is drawn on its own Agg canvas (no pyplot, no global backend switch).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
from jaxtyping import Int

from .files import atomic_path
from .kinematics import forward_kinematics, joint_positions
from .params import ArmParams
from .simulation import Trajectory


class ArmAnimation(NamedTuple):
    """What [`arm_animation`][] built.

    **Fields:** `figure` (a matplotlib `Figure`), `animation` (its `FuncAnimation`), `frames`
    (the sample index of each frame, shape `(k,)`), `update` (draws frame `i` and returns the
    artists it changed), and the artists: `links` (base, elbow, tip), `tip_path` (the tip's
    positions up to the frame's sample), `desired` (the desired tip at that sample: the forward
    kinematics of the joint target, or the tip target itself; empty when the controller tracks
    nothing), `target` (the desired tip at the end of the run) and
    `clock` (the text showing the time).
    """

    figure: Any
    animation: Any
    frames: Int[np.ndarray, " k"]
    update: Callable[[int], tuple]
    links: Any
    tip_path: Any
    desired: Any
    target: Any
    clock: Any


def frame_samples(t: np.ndarray, fps: float, max_frames: int | None = None) -> np.ndarray:
    """The sample indices of the frames: one sample per `1 / fps` s of the times `t` (the
    nearest saved one at or before each frame time), the last sample included, at most
    `max_frames` of them (evenly thinned)."""
    t = np.asarray(t, np.float64)
    if t.ndim != 1 or t.size < 1:
        raise ValueError(f"frame_samples: t must be a non-empty vector of times; got shape {t.shape}")
    if isinstance(fps, bool) or not isinstance(fps, int | float | np.integer | np.floating) or not (
        np.isfinite(fps) and fps > 0
    ):
        raise ValueError(f"frame_samples: fps must be a positive number (frames per second); got {fps!r}")
    if max_frames is not None and not (isinstance(max_frames, int | np.integer) and max_frames >= 1):
        raise ValueError(f"frame_samples: max_frames must be a positive integer; got {max_frames!r}")
    times = np.arange(t[0], t[-1], 1.0 / fps)
    eps = 1e-9 * (1.0 + abs(float(t[-1])))  # a frame time that is a sample time, up to rounding, takes it
    idx = np.searchsorted(t, times + eps, side="right") - 1
    idx = np.unique(np.append(np.clip(idx, 0, None), t.size - 1))
    if max_frames is not None and idx.size > max_frames:
        idx = idx[np.unique(np.round(np.linspace(0, idx.size - 1, max_frames)).astype(int))]
    return idx


def _check(traj: Trajectory, plant: ArmParams, func: str) -> None:
    if not isinstance(traj, Trajectory):
        raise ValueError(f"{func}: traj must be a Trajectory; got {type(traj).__name__}")
    if np.ndim(traj.q) != 2:
        raise ValueError(f"{func}: traj must be one run (q of shape (n, 2)); got q of shape {np.shape(traj.q)}")
    if not isinstance(plant, ArmParams):
        raise ValueError(f"{func}: plant must be an ArmParams (the link lengths are drawn); got {type(plant).__name__}")


def arm_animation(
    traj: Trajectory,
    plant: ArmParams,
    *,
    fps: float = 20.0,
    max_frames: int | None = None,
    title: str | None = None,
    size: float = 4.0,
) -> ArmAnimation:
    r"""The animation of one run of `plant`, not yet written (see [`animate`][]).

    **Arguments:**
    - `traj`: one run of [`scarajax.simulation.simulate`][] (not a batch).
    - `plant`: the simulated arm, an `ArmParams` (its link lengths draw the links).
    - `fps`: frames per second of simulated time; `max_frames`: at most this many frames.
    - `title`: the figure's title (default none); a diverged or failed run gets
      "(run FAILED)" appended.
    - `size`: the figure's width and height in inches.

    **Returns:** an [`ArmAnimation`][].
    """
    _check(traj, plant, "arm_animation")
    from matplotlib.animation import FuncAnimation

    d = _drawing(traj, plant, fps, max_frames, title, size)
    anim = FuncAnimation(d.figure, d.update, frames=len(d.frames), interval=1000.0 / fps, blit=False, repeat=True)
    return d._replace(animation=anim)


def _drawing(traj: Trajectory, plant: ArmParams, fps, max_frames, title, size) -> ArmAnimation:
    """The figure of [`arm_animation`][] and its frame update, without an animation object
    (`animation` is `None`)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = np.asarray(traj.t, np.float64)
    frames = frame_samples(t, fps, max_frames)
    pts = np.asarray(jax.vmap(lambda q: joint_positions(plant, q))(traj.q))  # (n, 3, 2): base, elbow, tip
    tip = pts[:, 2]
    qd, pd = traj.target.q, traj.target.p  # a joint target, or a tip target
    if qd is not None:
        desired = np.asarray(jax.vmap(lambda q: forward_kinematics(plant, q))(qd))
    else:
        desired = None if pd is None else np.asarray(pd, np.float64)

    fig = Figure(figsize=(size, size), constrained_layout=True)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    reach = 1.1 * float(plant.l1 + plant.l2)
    ax.set_xlim(-reach, reach)
    ax.set_ylim(-reach, reach)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)
    failed = not bool(np.all(np.asarray(traj.ok)))
    if title or failed:
        ax.set_title((title or "") + (" (run FAILED)" if failed else ""), fontsize=9)
    end = desired[-1] if desired is not None else np.full(2, np.nan)
    (target,) = ax.plot([end[0]], [end[1]], "x", color="C3", ms=9, mew=2, label="target")
    (tip_path,) = ax.plot([], [], "-", color="C1", lw=1, label="tip path")
    (desired_dot,) = ax.plot([], [], "o", color="C3", ms=5, mfc="none", zorder=4, label="desired tip")
    (links,) = ax.plot([], [], "-o", color="C0", lw=3, ms=6, mfc="white", label="links")
    clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=9)
    ax.legend(loc="lower left", fontsize=7)

    def update(i: int) -> tuple:
        k = int(frames[i])
        links.set_data(pts[k, :, 0], pts[k, :, 1])
        tip_path.set_data(tip[: k + 1, 0], tip[: k + 1, 1])
        if desired is not None:
            desired_dot.set_data([desired[k, 0]], [desired[k, 1]])
        clock.set_text(f"t = {t[k]:.2f} s")  # also makes every frame differ (a GIF merges equal frames)
        return links, tip_path, desired_dot, clock

    return ArmAnimation(fig, None, frames, update, links, tip_path, desired_dot, target, clock)


def _blitted_frames(d: ArmAnimation, dpi: float):
    """The frames of `d` as `(h, w, 4)` RGBA arrays at `dpi`, the pixels of a full draw of each.

    Drawn by blitting, by hand: matplotlib's `Animation.save` draws the whole figure twice a
    frame (its ticks, labels and legend laid out anew each time), 0.28-0.42 s a frame of the
    demo's GIF on a 2-core CPU, measured (`scarajax demo --quick`'s 21 frames: 5.9-8.9 s, against
    0.8-1.4 s here); here the still parts are drawn once and each frame redraws only the four artists
    that move and the legend above them, onto a copy of them.
    """
    # in the order a full draw takes them (zorder 2, 2, 3, 4), and the legend over them (5)
    moving = (d.tip_path, d.links, d.clock, d.desired, d.figure.axes[0].get_legend())
    for artist in moving:
        artist.set_animated(True)  # left out of the full draw of the still parts
    fig, canvas = d.figure, d.figure.canvas
    fig.set_dpi(dpi)
    canvas.draw()
    fig.set_layout_engine("none")  # laid out once, on the still parts
    still = canvas.copy_from_bbox(fig.bbox)
    for i in range(len(d.frames)):
        canvas.restore_region(still)
        d.update(i)
        for artist in moving:
            fig.draw_artist(artist)
        yield np.array(canvas.buffer_rgba())


def animate(
    traj: Trajectory,
    plant: ArmParams,
    path: str | os.PathLike,
    *,
    fps: float = 20.0,
    max_frames: int | None = None,
    title: str | None = None,
    size: float = 4.0,
    dpi: float = 80.0,
) -> Path:
    """Write the animation of one run (see [`arm_animation`][]) to `path` as a GIF, atomically
    (a temporary file, then renamed). `path` must end in `.gif`; `dpi` sets the pixels per inch.

    **Returns:** the path written.
    """
    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ValueError(f"animate: path must end in .gif; got {os.fspath(path)!r}")
    _check(traj, plant, "animate")
    from PIL import Image

    d = _drawing(traj, plant, fps, max_frames, title, size)
    # as matplotlib's PillowWriter stores a frame: RGB, quantized to a palette
    images = [Image.fromarray(rgba).convert("RGB").quantize() for rgba in _blitted_frames(d, dpi)]
    with atomic_path(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path
