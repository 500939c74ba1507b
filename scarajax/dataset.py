r"""Logged data for identification: sample times, joint angles, torques, and optionally
velocities and accelerations.

A [`Dataset`][] holds one log as arrays, `t (n,)`, `q (n, 2)`, `tau (n, 2)` and optionally
`qd (n, 2)`, `qdd (n, 2)`. It is an `eqx.Module`, so it passes through `jit` and `vmap`
(a batch of logs of equal length is a `Dataset` with a leading batch axis on every field,
built e.g. by `jax.vmap` of [`measure`][]). The constructor, `replace` and the file methods
take one log; `n`, `dt`, `slice` and `with_derivatives` also accept a batch.

**Files.** Two formats, both validated on reading (nothing is silently dropped or repaired):

- **CSV** ([`Dataset.from_csv`][], [`Dataset.to_csv`][]): a header line naming the columns,
  then one line per sample. Required columns `t, q1, q2, tau1, tau2`; optional pairs
  `qd1, qd2` and `qdd1, qdd2` (both of a pair or neither). Columns may come in any order;
  other columns are ignored (their cells are not read), but every line must have as many
  cells as the header. Cell whitespace is stripped; each used cell must be a finite number;
  `t` must strictly increase; at least 2 data lines. There are no comment or blank lines
  (a blank line is an error like any short line). Errors name the file, the 1-based line
  number in the file and the column.
- **NPZ** ([`Dataset.from_npz`][], [`Dataset.to_npz`][]): a NumPy archive with arrays `t`,
  `q`, `tau` and optionally `qd`, `qdd`; other keys are ignored. Errors name the file, the
  key and the 0-based row (and column) index.

Writing uses the shortest representation that reads back to the same float (`repr`), so
`Dataset.from_csv(p)` after `d.to_csv(p)` gives back exactly `d` (and likewise for NPZ).
"""

from __future__ import annotations

import csv
import math
import os
import zipfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._checks import concrete_or_none
from .filtering import differentiate
from .simulation import Trajectory

_FIELDS = ("t", "q", "tau", "qd", "qdd")
_REQUIRED_COLUMNS = ("t", "q1", "q2", "tau1", "tau2")
_PAIRS = (("qd", ("qd1", "qd2")), ("qdd", ("qdd1", "qdd2")))
_COLUMNS = {"t": ("t",), "q": ("q1", "q2"), "tau": ("tau1", "tau2"), "qd": ("qd1", "qd2"), "qdd": ("qdd1", "qdd2")}


def _as_float_array(x: ArrayLike) -> Array:
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def _optional_float_array(x: ArrayLike | None) -> Array | None:
    return None if x is None else _as_float_array(x)


def _check_shapes(shapes: dict[str, tuple[int, ...] | None], owner: str, noun: str) -> None:
    """Shapes of one log: t (n,), the rest (n, 2), n >= 2; `ValueError` naming the field."""
    st = shapes["t"]
    if len(st) != 1:
        raise ValueError(f"{owner}: {noun} 't' must have shape (n,) for one log; got shape {st}")
    n = st[0]
    if n < 2:
        raise ValueError(f"{owner}: a log needs at least 2 samples; {noun} 't' has shape {st}")
    for name in _FIELDS[1:]:
        s = shapes.get(name)
        if s is not None and s != (n, 2):
            raise ValueError(
                f"{owner}: {noun} '{name}' must have shape (n, 2) = ({n}, 2) to match 't' of shape {st}; got {s}"
            )


def _check_values(values: dict[str, np.ndarray | None], owner: str, noun: str) -> None:
    """Finite values and strictly increasing `t`; `ValueError` naming the field and first bad row."""
    for name in _FIELDS:
        v = values.get(name)
        if v is None:
            continue
        bad = ~np.isfinite(v)
        if np.any(bad):
            if v.ndim == 1:
                i = int(np.argmax(bad))
                raise ValueError(f"{owner}: {noun} '{name}' has a non-finite value {float(v[i])!r} at row {i}")
            i, j = (int(k) for k in np.argwhere(bad)[0])
            raise ValueError(
                f"{owner}: {noun} '{name}' has a non-finite value {float(v[i, j])!r} at row {i}, column {j} "
                f"({_COLUMNS[name][j]})"
            )
    t = values.get("t")
    if t is not None:
        bad = ~(np.diff(t) > 0)
        if np.any(bad):
            i = int(np.argmax(bad)) + 1
            raise ValueError(
                f"{owner}: {noun} 't' must be strictly increasing; "
                f"t[{i}]={float(t[i])!r} <= t[{i - 1}]={float(t[i - 1])!r} "
                f"at row {i}"
            )


class Dataset(eqx.Module):
    r"""One identification log (all fields are arrays).

    **Fields:** `t (n,)` sample times (s), `q (n, 2)` joint angles (rad), `tau (n, 2)` joint
    torques (N m), and optionally `qd (n, 2)` (rad/s) and `qdd (n, 2)` (rad/s^2), `None` when
    not measured (compute them with [`Dataset.with_derivatives`][]).

    The constructor checks the shapes (`ValueError` naming the field and the shapes; `n >= 2`)
    and, when the values are concrete, that every value is finite and `t` strictly increases
    (naming the field and the first bad 0-based row). Under `jit`/`vmap` only the shapes are
    checked.
    """

    t: Float[Array, " n"] = eqx.field(converter=_as_float_array)
    q: Float[Array, "n 2"] = eqx.field(converter=_as_float_array)
    tau: Float[Array, "n 2"] = eqx.field(converter=_as_float_array)
    qd: Float[Array, "n 2"] | None = eqx.field(converter=_optional_float_array, default=None)
    qdd: Float[Array, "n 2"] | None = eqx.field(converter=_optional_float_array, default=None)

    def __check_init__(self):
        shapes = {name: None if getattr(self, name) is None else jnp.shape(getattr(self, name)) for name in _FIELDS}
        _check_shapes(shapes, "Dataset", "field")
        values = {}
        for name in _FIELDS:
            x = getattr(self, name)
            values[name] = None if x is None else concrete_or_none(x)
        _check_values(values, "Dataset", "field")

    # ---------------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of samples."""
        return self.t.shape[-1]

    @property
    def dt(self) -> Float[Array, ""]:
        """Median sample spacing (s)."""
        return jnp.median(jnp.diff(self.t, axis=-1), axis=-1)

    @property
    def has_velocities(self) -> bool:
        return self.qd is not None

    @property
    def has_accelerations(self) -> bool:
        return self.qdd is not None

    def slice(self, start: int | None = None, stop: int | None = None) -> Dataset:
        """Samples `start:stop` (Python slice semantics on the sample axis), validated. For a
        batch of logs, the same samples of every log."""
        if jnp.ndim(self.t) > 1:
            return jax.vmap(lambda d: d.slice(start, stop))(self)
        return Dataset(
            t=self.t[..., start:stop],
            **{
                name: None if getattr(self, name) is None else getattr(self, name)[..., start:stop, :]
                for name in _FIELDS[1:]
            },
        )

    def replace(self, **changes: ArrayLike | None) -> Dataset:
        """A copy with some fields changed (validated like the constructor); e.g.
        `d.replace(qd=None, qdd=None)` drops the derivatives."""
        unknown = set(changes) - set(_FIELDS)
        if unknown:
            raise ValueError(f"Dataset.replace: unknown field(s) {sorted(unknown)}; fields are {list(_FIELDS)}")
        values = {name: getattr(self, name) for name in _FIELDS}
        values.update(changes)
        return Dataset(**values)

    def with_derivatives(
        self, *, window: int, order: int = 3, smooth: bool = False, uniform_rtol: float = 1e-6
    ) -> Dataset:
        r"""Velocities and accelerations by Savitzky–Golay differentiation of `q`
        ([`differentiate`][]; the sampling must be uniform).

        Returns a `Dataset` whose `qd`, `qdd` are replaced by the filtered derivatives (any
        previous values are discarded); `q` is replaced by the smoothed angles when `smooth`
        is true and kept as logged otherwise; `t` and `tau` are unchanged. The filter is zero
        phase, so it adds no lag of its own; but a torque that a digital controller held over
        each sample interval leads the smooth derivatives at $t_k$ by half a sample (they answer
        to the mean of the torques held on either side). [`identify`][] pairs them with
        $(\tau_{k-1} + \tau_k)/2$ for that reason (`torque_hold="zoh"`, its default); when
        fitting these derivatives yourself, do the same. A batch of logs is filtered log by
        log (`vmap`; the uniform-sampling check is then skipped).
        """
        if jnp.ndim(self.t) > 1:  # a batch of logs: filter each
            return jax.vmap(
                lambda d: d.with_derivatives(window=window, order=order, smooth=smooth, uniform_rtol=uniform_rtol)
            )(self)
        qs, qd, qdd = differentiate(self.t, self.q, window=window, order=order, uniform_rtol=uniform_rtol)
        return self.replace(q=qs if smooth else self.q, qd=qd, qdd=qdd)

    # ---------------------------------------------------------------------------------------
    @classmethod
    def from_trajectory(cls, traj, *, qdd: Float[ArrayLike, "n 2"] | None = None) -> Dataset:
        """The exact `t`, `q`, `qd`, `tau` of one simulated run ([`Trajectory`][]), with
        optional accelerations `qdd (n, 2)` (e.g. from the forward dynamics at the saved
        states). For noisy, quantized logs use [`measure`][] instead."""
        if not isinstance(traj, Trajectory):
            raise ValueError(f"Dataset.from_trajectory: traj must be a Trajectory; got {type(traj).__name__}")
        if jnp.ndim(traj.q) != 2:
            raise ValueError(
                f"Dataset.from_trajectory: traj holds a batch of runs (q has shape {jnp.shape(traj.q)}); "
                "pass one run, e.g. Dataset(traj.t, traj.q[i], traj.tau[i], traj.qd[i])"
            )
        return cls(t=traj.t, q=traj.q, tau=traj.tau, qd=traj.qd, qdd=qdd)

    # ---------------------------------------------------------------------------------------
    @classmethod
    def from_csv(cls, path: str | os.PathLike) -> Dataset:
        """Read a CSV log (format in the module docstring).

        Raises `ValueError` naming the file, the 1-based line and the column for: a missing
        header or required column, half of an optional pair, a duplicated column name, a line
        with the wrong number of cells, an empty, non-numeric or non-finite cell, a time not
        greater than the previous line's, or fewer than 2 data lines.
        """
        name = os.fspath(path)
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            try:
                header = next(reader, None)
                if header is None:
                    raise ValueError(
                        f"{name}: the file is empty; expected a header line naming the columns "
                        f"{','.join(_REQUIRED_COLUMNS)}"
                    )
                cols = _parse_header(header, name)
                fields = {k: [] for k in cols}
                ncell = len(header)
                index = {c: j for j, c in enumerate(h.strip() for h in header)}
                prev_t, prev_line = -math.inf, None
                for row in reader:
                    line = reader.line_num
                    if len(row) != ncell:
                        _wrong_cell_count(row, header, name, line)
                    for col in cols:
                        j = index[col]
                        fields[col].append(_parse_cell(row[j], name, line, col, j))
                    t = fields["t"][-1]
                    if not t > prev_t:
                        raise ValueError(
                            f"{name}: line {line}, column 't' (column {index['t'] + 1}): time "
                            f"{row[index['t']].strip()} is not greater than the previous line's {prev_t!r} "
                            f"(line {prev_line}); t must strictly increase"
                        )
                    prev_t, prev_line = t, line
            except csv.Error as err:
                raise ValueError(f"{name}: line {reader.line_num}: malformed CSV ({err})") from err
        n = len(fields["t"])
        if n < 2:
            raise ValueError(f"{name}: a log needs at least 2 data lines after the header on line 1; got {n}")
        arrays = {
            field: np.array([fields[c] for c in columns], dtype=np.float64).T.reshape(n, len(columns))
            for field, columns in _COLUMNS.items()
            if columns[0] in fields
        }
        arrays["t"] = arrays["t"][:, 0]
        return cls(**arrays)

    def to_csv(self, path: str | os.PathLike) -> None:
        """Write the log as CSV: header `t,q1,q2,tau1,tau2[,qd1,qd2][,qdd1,qdd2]`, one line
        per sample, every value as `repr(float(x))` (reads back exactly)."""
        self._require_single("to_csv")
        fields = ["t", "q", "tau"] + [f for f in ("qd", "qdd") if getattr(self, f) is not None]
        header = [c for f in fields for c in _COLUMNS[f]]
        columns = [np.asarray(self.t)[:, None]] + [np.asarray(getattr(self, f)) for f in fields[1:]]
        table = np.concatenate(columns, axis=1).tolist()
        with open(path, "w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f, lineterminator="\n")
            writer.writerow(header)
            writer.writerows([repr(float(v)) for v in row] for row in table)

    # ---------------------------------------------------------------------------------------
    @classmethod
    def from_npz(cls, path: str | os.PathLike) -> Dataset:
        """Read an NPZ log with keys `t, q, tau` and optional `qd, qdd` (other keys ignored).

        Raises `ValueError` naming the file and key for: an unreadable or non-`.npz` file, a
        missing key, a non-numeric array, wrong shapes, a non-finite value (with its 0-based
        row and column), or a non-increasing `t` (with the row).
        """
        name = os.fspath(path)
        try:
            archive = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
            raise ValueError(f"{name}: not a readable .npz archive ({err})") from err
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise ValueError(f"{name}: holds a single array, not an .npz archive with keys t, q, tau (use to_npz)")
        with archive:
            keys = set(archive.files)
            for k in ("t", "q", "tau"):
                if k not in keys:
                    raise ValueError(f"{name}: missing key '{k}' (the archive has keys {sorted(keys)})")
            values = {}
            for k in _FIELDS:
                if k not in keys:
                    continue
                try:
                    v = archive[k]
                except ValueError as err:
                    raise ValueError(f"{name}: key '{k}' cannot be read ({err})") from err
                if v.dtype.kind not in "iuf":
                    raise ValueError(f"{name}: key '{k}' must hold real numbers; got dtype {v.dtype}")
                values[k] = v.astype(np.float64) if v.dtype.kind != "f" else v
        owner = f"Dataset.from_npz: {name}"
        _check_shapes({k: v.shape for k, v in values.items()}, owner, "key")
        _check_values(values, owner, "key")
        return cls(**values)

    def to_npz(self, path: str | os.PathLike) -> None:
        """Write the log as an uncompressed `.npz` archive at exactly `path` (no suffix is
        added), with keys `t, q, tau` and `qd, qdd` when present."""
        self._require_single("to_npz")
        arrays = {f: np.asarray(getattr(self, f)) for f in _FIELDS if getattr(self, f) is not None}
        with open(path, "wb") as f:
            np.savez(f, **arrays)

    def _require_single(self, func: str) -> None:
        if jnp.ndim(self.t) != 1:
            raise ValueError(
                f"Dataset.{func}: this Dataset is a batch of logs (t has shape {jnp.shape(self.t)}); "
                "write one log at a time"
            )


def _parse_header(header: list[str], name: str) -> list[str]:
    """The used column names, after checking the header line."""
    names = [h.strip() for h in header]

    def numeric(s):
        try:
            float(s)
        except ValueError:
            return False
        return True

    if names and all(numeric(s) for s in names):
        raise ValueError(
            f"{name}: line 1 must be a header naming the columns ({','.join(_REQUIRED_COLUMNS)}, optional "
            f"qd1,qd2,qdd1,qdd2); got a line of numbers: {','.join(header)}"
        )
    seen: dict[str, int] = {}
    for j, c in enumerate(names):
        if c in seen and c:
            raise ValueError(f"{name}: line 1: column name '{c}' appears twice (columns {seen[c] + 1} and {j + 1})")
        seen[c] = j
    for c in _REQUIRED_COLUMNS:
        if c not in seen:
            raise ValueError(
                f"{name}: line 1: missing required column '{c}' (the header has columns {', '.join(map(repr, names))})"
            )
    used = list(_REQUIRED_COLUMNS)
    for _, (c1, c2) in _PAIRS:
        if (c1 in seen) != (c2 in seen):
            have, lack = (c1, c2) if c1 in seen else (c2, c1)
            raise ValueError(
                f"{name}: line 1, column '{have}' (column {seen[have] + 1}): its pair '{lack}' is missing "
                "(give both columns of a pair or neither)"
            )
        if c1 in seen:
            used += [c1, c2]
    return used


def _wrong_cell_count(row: list[str], header: list[str], name: str, line: int) -> None:
    k, ncell = len(row), len(header)
    if k == 0:
        raise ValueError(f"{name}: line {line}: empty line; expected {ncell} cells as in the header")
    if k < ncell:
        raise ValueError(
            f"{name}: line {line}, column '{header[k].strip()}' (column {k + 1}): missing; the line has {k} cells, "
            f"the header {ncell}"
        )
    raise ValueError(
        f"{name}: line {line}, column {ncell + 1}: extra cell {row[ncell]!r}; the line has {k} cells, "
        f"the header {ncell}"
    )


def _parse_cell(cell: str, name: str, line: int, col: str, j: int) -> float:
    where = f"{name}: line {line}, column '{col}' (column {j + 1})"
    s = cell.strip()
    if not s:
        raise ValueError(f"{where}: empty cell")
    try:
        v = float(s)
    except ValueError:
        raise ValueError(f"{where}: not a number: {cell!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{where}: non-finite value {cell!r}")
    return v
