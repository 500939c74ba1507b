r"""Parameter sweeps: a controller's performance over a grid of one or two parameters.

Each grid axis names a plant field (`"m2"`, `"D1"`, any of `l1 l2 d1 d2 m1 m2 I1 I2 D1 D2 g`)
or a field of the controller (`"Kp"`, `"Kd"`, `"Lambda"`, `"K"`, a dotted path such as
`"reference.T"`); prefix with `plant.` or `controller.` to be explicit. A grid value replaces
the field (a scalar is broadcast to the field's shape, so `Kp = 50` is `Kp = [50, 50]`), or,
with `relative`, multiplies it. All grid points run as one vmapped batch through
[`simulate`][] and are reduced to the per-run metrics of
[`scarajax.metrics.trajectory_metrics`][].
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from .control.base import Controller
from .files import jsonable as _jsonable
from .metrics import METRICS, trajectory_metrics
from .params import PHYSICAL_FIELDS, ArmParams
from .simulation import RunConfig, as_run, simulate
from .tracking import initial_state

_FLAGS = ("diverged", "solver_ok", "success", "t_diverged")


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """The outcome of [`sweep`][].

    **Fields:**
    - `axes`: axis name -> its grid values, in axis order (one or two entries).
    - `metric`: the name of the metric in `values`.
    - `values`: that metric on the grid, shape `(len(axis 0),)` or `(len(axis 0), len(axis 1))`.
    - `metrics`: every metric and flag on the grid ([`METRICS`][], `diverged`, `t_diverged`
      (s), `solver_ok`, `success`), each of the grid's shape. A grid point whose run diverged
      or whose solver failed has NaN metrics (never the zero error of its first sample) and
      `success` false; [`SweepResult.summary`][] counts them.
    - `relative`: the axes whose values are factors on the nominal value.
    - `config`: the run's settings.
    """

    axes: dict[str, np.ndarray]
    metric: str
    values: np.ndarray
    metrics: dict[str, np.ndarray]
    relative: tuple[str, ...]
    config: dict[str, Any]

    @property
    def summary(self) -> dict[str, int]:
        """Counts over the grid: `n` points, `n_success`, `n_diverged`, `n_solver_failed` and
        `n_failed` (diverged or failed in the solver, the points with NaN metrics)."""
        diverged = np.asarray(self.metrics["diverged"], bool)
        solver_ok = np.asarray(self.metrics.get("solver_ok", np.ones_like(diverged)), bool)
        success = np.asarray(self.metrics.get("success", ~diverged & solver_ok), bool)
        return dict(
            n=int(diverged.size),
            n_success=int(success.sum()),
            n_diverged=int(diverged.sum()),
            n_solver_failed=int((~solver_ok).sum()),
            n_failed=int((diverged | ~solver_ok).sum()),
        )

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.axes)

    @property
    def shape(self) -> tuple[int, ...]:
        return self.values.shape

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (non-finite numbers, such as the metrics of a diverged point, become `None`)."""
        return _jsonable(
            dict(
                axes={k: v for k, v in self.axes.items()},
                metric=self.metric,
                values=self.values,
                metrics=self.metrics,
                summary=self.summary,
                relative=list(self.relative),
                config=self.config,
            )
        )


class _Axis(eqx.Module):
    """Where one grid axis writes: `target` is "plant" or "controller", `path` the attributes."""

    name: str = eqx.field(static=True)
    target: str = eqx.field(static=True)
    path: tuple[str, ...] = eqx.field(static=True)
    relative: bool = eqx.field(static=True)


def _get(obj, path):
    for p in path:
        obj = getattr(obj, p)
    return obj


def _resolve(name: str, plant: ArmParams, controller: Controller, relative: bool) -> _Axis:
    if not isinstance(name, str) or not name:
        raise ValueError(f"sweep: grid names must be non-empty strings; got {name!r}")
    parts = name.split(".")
    if parts[0] in ("plant", "controller") and len(parts) > 1:
        targets, parts = (parts[0],), parts[1:]
    else:
        targets = ("plant", "controller")
    for target in targets:
        if target == "plant":
            if len(parts) == 1 and parts[0] in PHYSICAL_FIELDS:
                return _Axis(name, "plant", tuple(parts), relative)
            continue
        try:
            leaf = _get(controller, parts)
        except AttributeError:
            continue
        if not isinstance(leaf, jax.Array) or not jnp.issubdtype(leaf.dtype, jnp.floating):
            raise ValueError(
                f"sweep: grid name {name!r} is a field of {type(controller).__name__} but not a float array "
                f"(got {type(leaf).__name__}); sweep its array fields"
            )
        return _Axis(name, "controller", tuple(parts), relative)
    fields = [f.name for f in dataclasses.fields(controller) if isinstance(getattr(controller, f.name), jax.Array)]
    raise ValueError(
        f"sweep: unknown grid name {name!r}: neither a plant field {PHYSICAL_FIELDS} nor a field of "
        f"{type(controller).__name__} (its array fields: {fields})"
    )


def _set(axis: _Axis, plant: ArmParams, controller: Controller, value):
    obj = plant if axis.target == "plant" else controller
    old = _get(obj, axis.path)
    v = jnp.asarray(value, old.dtype)
    new = old * v if axis.relative else jnp.broadcast_to(v, old.shape)
    obj = eqx.tree_at(lambda o: _get(o, axis.path), obj, new)
    return (obj, controller) if axis.target == "plant" else (plant, obj)


def _check_plant_values(axis: _Axis, plant: ArmParams, values: np.ndarray) -> None:
    """A `ValueError` (from `ArmParams`) naming the field if a grid value makes the plant unphysical."""
    field = axis.path[0]
    new = getattr(plant, field) * values if axis.relative else values
    fields = {f: np.broadcast_to(np.asarray(getattr(plant, f)), values.shape) for f in PHYSICAL_FIELDS}
    fields[field] = np.asarray(new)
    try:
        ArmParams(**fields)
    except ValueError as err:
        raise ValueError(f"sweep: grid[{axis.name!r}] makes the plant invalid: {err}") from None


def _grid_batch(axes, plant, controller, q0, qd0, points, run: RunConfig):
    def one(v):
        p, c = plant, controller
        for j, axis in enumerate(axes):
            p, c = _set(axis, p, c, v[j])
        return trajectory_metrics(simulate(p, c, q0, qd0, run), max_state=run.max_state)

    return jax.vmap(one)(points)


_grid_batch_jit = eqx.filter_jit(_grid_batch)


def sweep(
    controller: Controller,
    plant: ArmParams,
    grid: Mapping[str, Float[ArrayLike, " k"] | Sequence[float]],
    run: RunConfig | None = None,
    *,
    q0: Float[ArrayLike, "2"] | None = None,
    qd0: Float[ArrayLike, "2"] | None = None,
    metric: str = "rms_error",
    relative: bool | Collection[str] = False,
    tolerance: float = 1e-2,
    **options,
) -> SweepResult:
    r"""Run `controller` on `plant` at every point of a one- or two-parameter grid.

    **Arguments:**
    - `controller`, `plant` (one arm): the nominal closed loop.
    - `grid`: an ordered dict name -> 1-D values, one or two entries (see the module
      docstring for the names). `{"m2": [2, 3, 4], "Kp": [25, 100, 400]}` is a 3 x 3 grid.
    - `run`: a [`RunConfig`][scarajax.simulation.RunConfig] (or its fields as keywords:
      `t1=..., dt=...`), as for [`simulate`][]; `q0, qd0` default to the controller's joint
      reference at `t = 0`.
    - `metric`: the metric in `result.values`, one of [`METRICS`][], a flag (`"diverged"`,
      `"success"`, `"solver_ok"`) or `"t_diverged"`; all are in `result.metrics`.
    - `relative`: `True` (every axis) or the names of the axes whose values multiply the
      nominal value instead of replacing it.
    - `tolerance`: `success` is `final_error < tolerance` in a run that did not diverge.

    Plant values are checked (a value that makes the arm unphysical raises `ValueError`);
    controller values are not, so a sweep may go past a gain's stable range on purpose: such
    points are flagged `diverged` (with the time `t_diverged`), their metrics are NaN, and
    they leave the others untouched.

    **Returns:** a [`SweepResult`][].
    """
    if not isinstance(controller, Controller):
        raise ValueError(f"sweep: controller must be a scarajax Controller; got {type(controller).__name__}")
    if not isinstance(plant, ArmParams) or plant.batch_shape != ():
        raise ValueError("sweep: plant must be one arm (ArmParams without a batch shape)")
    if not isinstance(grid, Mapping) or not 1 <= len(grid) <= 2:
        got = len(grid) if isinstance(grid, Mapping) else type(grid).__name__
        raise ValueError(f"sweep: grid must be a dict of one or two axes (name -> values); got {got}")
    if metric not in (*METRICS, *_FLAGS):
        raise ValueError(f"sweep: metric must be one of {(*METRICS, *_FLAGS)}; got {metric!r}")
    if not (isinstance(tolerance, (int, float, np.floating)) and tolerance > 0):
        raise ValueError(f"sweep: tolerance must be a positive number; got tolerance={tolerance!r}")
    names = list(grid)
    if isinstance(relative, bool):
        rel = set(names) if relative else set()
    else:
        rel = set(relative)
        if not rel <= set(names):
            raise ValueError(f"sweep: relative names {sorted(rel - set(names))} are not grid axes {names}")
    axes = tuple(_resolve(name, plant, controller, name in rel) for name in names)
    if len(axes) == 2 and (axes[0].target, axes[0].path) == (axes[1].target, axes[1].path):
        raise ValueError(f"sweep: both grid axes address the same field ({names})")
    values = []
    for axis in axes:
        v = np.asarray(grid[axis.name], dtype=np.float64)
        if v.ndim != 1 or v.size == 0 or not np.all(np.isfinite(v)):
            raise ValueError(
                f"sweep: grid[{axis.name!r}] must be a non-empty 1-D array of finite values; got shape {v.shape}"
            )
        if axis.target == "plant":
            _check_plant_values(axis, plant, v)
        values.append(v)
    run = as_run(run, options, "sweep")
    q0, qd0 = initial_state(controller, q0, qd0, "sweep")
    mesh = np.meshgrid(*values, indexing="ij")
    shape = mesh[0].shape
    points = jnp.asarray(np.stack([m.ravel() for m in mesh], axis=-1), plant.m2.dtype)  # (points, axes)

    out = _grid_batch_jit(axes, plant, controller, q0, qd0, points, run)
    metrics = {k: np.asarray(v).reshape(shape) for k, v in out.items()}
    final = np.nan_to_num(metrics["final_error"], nan=np.inf)
    metrics["success"] = ~metrics["diverged"] & metrics["solver_ok"] & (final < tolerance)
    config = dict(
        t1=float(run.t1),
        dt=float(run.dt),
        save_every=int(run.save_every),
        q0=np.asarray(q0).tolist(),
        qd0=np.asarray(qd0).tolist(),
        tolerance=float(tolerance),
        controller=type(controller).__name__,
        sensor=run.sensor is not None,
        tau_max=None if run.tau_max is None else np.asarray(run.tau_max).tolist(),
    )
    return SweepResult(
        axes={a.name: v for a, v in zip(axes, values, strict=True)},
        metric=metric,
        values=metrics[metric],
        metrics=metrics,
        relative=tuple(a.name for a in axes if a.relative),
        config=config,
    )


_LABELS = {
    "rms_error": "RMS tracking error (rad)",
    "max_error": "max tracking error (rad)",
    "final_error": "final tracking error (rad)",
    "peak_torque": "peak torque (N m)",
    "diverged": "diverged (1 = yes)",
    "success": "success (1 = yes)",
    "solver_ok": "solver ok (1 = yes)",
    "t_diverged": "time of divergence (s)",
}

# Units of the grid axes in the heat map's labels: the plant's fields, and the gains of the
# controllers whose gains have one unit (computed torque's Kp, Kd act on the acceleration).
_PLANT_UNITS = dict(
    l1="m", l2="m", d1="m", d2="m", m1="kg", m2="kg", I1="kg m^2", I2="kg m^2", D1="N m s/rad", D2="N m s/rad",
    g="m/s^2",
)  # fmt: skip
_GAIN_UNITS = {
    "ComputedTorque": dict(Kp="1/s^2", Kd="1/s"),
    "GravityPD": dict(Kp="N m/rad", Kd="N m s/rad"),
    "SlidingMode": dict(Lambda="1/s"),
    "Adaptive": dict(Lambda="1/s", K_D="N m s/rad"),
}
_MAX_LOG_TICKS = 6  # labelled ticks on a log axis: more overlap at the figure's width


def plot_heatmap(
    result: SweepResult,
    path: str | os.PathLike,
    *,
    metric: str | None = None,
    log: bool = False,
    title: str | None = None,
) -> Path:
    """Plot a sweep: a heat map for a 2-D grid, a line for a 1-D grid; write it to `path`.

    Diverged grid points are marked with a red `x` (and left blank in the heat map). `metric`
    defaults to `result.metric`; `log` puts the colour scale (2-D) or the y axis (1-D) on a
    log scale; an axis whose values are geometrically spaced over a decade or more (e.g.
    `np.geomspace`) is drawn on a log scale. Matplotlib is imported here, and the figure is drawn on its own Agg canvas
    (no pyplot, no global backend switch), so it works without a display.

    **Returns:** the path written.
    """
    if not isinstance(result, SweepResult):
        raise ValueError(f"plot_heatmap: result must be a SweepResult; got {type(result).__name__}")
    metric = result.metric if metric is None else metric
    if metric not in result.metrics:
        raise ValueError(f"plot_heatmap: metric must be one of {sorted(result.metrics)}; got {metric!r}")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure

    z = np.asarray(result.metrics[metric], dtype=np.float64)
    diverged = np.asarray(result.metrics["diverged"], bool)
    names = result.names
    label = _LABELS.get(metric, metric)

    def axis_label(name):
        if name in result.relative:
            return f"{name} (x nominal)"
        field = name.split(".", 1)[1] if name.startswith(("plant.", "controller.")) else name
        units = {**_GAIN_UNITS.get(result.config.get("controller", ""), {}), "reference.T": "s", **_PLANT_UNITS}
        unit = units.get(field)
        return f"{name} ({unit})" if unit else name

    def plain(x):  # 3 significant digits, without an exponent between 1e-3 and 1e5 (1590, not 1.59e+03)
        if x == 0 or not 1e-3 <= abs(x) < 1e5:
            return f"{x:.3g}"
        return np.format_float_positional(x, precision=3, unique=False, fractional=False, trim="-")

    def log_ticks(axis, v):  # the grid's own values as ticks, plain numbers, no crowded minor labels
        from matplotlib.ticker import FixedLocator, FuncFormatter, NullFormatter

        v = np.asarray(v, np.float64)
        step = -(-(v.size - 1) // (_MAX_LOG_TICKS - 1)) if v.size > _MAX_LOG_TICKS else 1  # ceil
        axis.set_major_locator(FixedLocator(v[::step]))
        axis.set_major_formatter(FuncFormatter(lambda x, _: plain(x)))
        axis.set_minor_formatter(NullFormatter())

    def geometric(v):  # positive values evenly spaced on a log scale over a decade or more
        v = np.asarray(v, np.float64)
        if v.size < 3 or np.any(v <= 0) or v.max() / v.min() < 10:
            return False
        r = np.diff(np.log(v))
        return bool(np.allclose(r, r[0], rtol=1e-6))

    fig = Figure(figsize=(6.4, 4.8), constrained_layout=True)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    if len(names) == 2:
        x, y = result.axes[names[1]], result.axes[names[0]]  # rows: axis 0, columns: axis 1
        shown = np.where(diverged, np.nan, z)
        norm = None
        if log:
            positive = shown[np.isfinite(shown) & (shown > 0)]
            if positive.size:
                norm = LogNorm(vmin=positive.min(), vmax=positive.max())
            shown = np.where(shown > 0, shown, np.nan)
        mesh = ax.pcolormesh(x, y, shown, shading="nearest", norm=norm, cmap="viridis")
        fig.colorbar(mesh, ax=ax, label=label)
        if diverged.any():
            yy, xx = np.meshgrid(y, x, indexing="ij")
            ax.plot(xx[diverged], yy[diverged], "rx", label="diverged")
            ax.legend(loc="best")
        ax.set_xlabel(axis_label(names[1]))
        ax.set_ylabel(axis_label(names[0]))
        if geometric(x):
            ax.set_xscale("log")
            log_ticks(ax.xaxis, x)
        if geometric(y):
            ax.set_yscale("log")
            log_ticks(ax.yaxis, y)
    else:
        x = result.axes[names[0]]
        ax.plot(x, np.where(diverged, np.nan, z), "o-", label=label)
        if diverged.any():
            finite = z[~diverged & np.isfinite(z)]
            y0 = finite.max() if finite.size else 0.0
            ax.plot(x[diverged], np.full(int(diverged.sum()), y0), "rx", label="diverged")
        if log:
            ax.set_yscale("log")
        if geometric(x):
            ax.set_xscale("log")
            log_ticks(ax.xaxis, x)
        ax.set_xlabel(axis_label(names[0]))
        ax.set_ylabel(label)
        ax.legend(loc="best")
        ax.grid(True, alpha=0.3)
    controller = result.config.get("controller", "")
    ax.set_title(title if title is not None else f"{label}{': ' + controller if controller else ''}")
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path


__all__ = ["SweepResult", "plot_heatmap", "sweep"]
