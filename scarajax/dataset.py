r"""Logged data for identification: sample times, joint angles, torques, and optionally
velocities and accelerations, with the torque convention of the log.

A [`Dataset`][] holds one log as arrays, `t (n,)`, `q (n, 2)`, `tau (n, 2)` and optionally
`qd (n, 2)`, `qdd (n, 2)`, and the static `torque_hold`: `"zoh"` when each `tau[k]` was held
over `[t_k, t_{k+1})` (a digital controller's command), `"sample"` when it is the
instantaneous torque at `t_k`, `None` when unknown. It is an `eqx.Module`, so it passes
through `jit` and `vmap` (a batch of logs of equal length is a `Dataset` with a leading batch
axis on every array field, built e.g. by `jax.vmap` of [`measure`][]). The constructor,
`replace` and the file methods take one log; `n`, `dt`, `slice` and `with_derivatives` also
accept a batch.

**Values.** Besides being finite, `q`, `qd`, `qdd` and `tau` must stay within the limits
`MAX_ABS_Q`, `MAX_ABS_QD`, `MAX_ABS_QDD`, `MAX_ABS_TAU` below: generous for any real arm,
they refuse corrupt values (a torque of `1e300`) that would otherwise pass through the
regression as absurd estimates. Times are only required to be finite and strictly increasing
(Unix-epoch stamps are fine).

**Files.** Three formats, all validated on reading (nothing is silently dropped or repaired):

- **CSV** ([`Dataset.from_csv`][], [`Dataset.to_csv`][]): optional comment lines starting
  with `#`, then a header line naming the columns, then one line per sample. A comment
  `# torque_hold: zoh` or `# torque_hold: sample` (spaces optional, key case-insensitive)
  gives the torque convention; other comments are ignored; comments may only come before
  the header. Required columns `t, q1, q2, tau1, tau2`; optional pairs `qd1, qd2` and
  `qdd1, qdd2` (both of a pair or neither). Columns may come in any order; other columns are
  ignored (their cells are not read), but every line must have as many cells as the header.
  Cell whitespace is stripped; each used cell must be a finite number within the limits
  (written as `[+-]digits[.digits][e[+-]digits]`: no underscores, `1_0` is not 10); `t`
  must strictly increase; at least 2 data lines. There are no blank lines (a blank line is
  an error like any short line). The file must be UTF-8 (a byte-order mark is accepted).
  Errors name the file, the 1-based line number in the file (comment lines counted) and the
  column. The writer puts `# torque_hold: <value>` on the first line when the convention is
  known.
- **NPZ** ([`Dataset.from_npz`][], [`Dataset.to_npz`][]): a NumPy archive with arrays `t`,
  `q`, `tau` and optionally `qd`, `qdd`, and optionally `torque_hold`, a 0-d string array
  (`np.array("zoh")` or `np.array("sample")`, readable without pickle); other keys are
  ignored. Errors name the file, the key and the 0-based row (and column) index.
- **ROS bags** ([`Dataset.from_rosbag`][], [`Dataset.to_rosbag`][]): the
  `sensor_msgs/msg/JointState` messages of one topic of a ROS 2 bag directory (sqlite3 or MCAP
  storage), of a single `.mcap` or `.db3` file, or of a ROS 1 `.bag` file, through the optional
  package `rosbags`
  (`pip install "scarajax[ros]"`); the two joints chosen by name, the times from the header
  stamps. Errors name the file, the topic, the 0-based message index and the joint. The
  writer makes a single `.mcap` file; a bag keeps no `qdd` and no `torque_hold`.

Writing uses the shortest representation that reads back to the same float (`repr`), so
`Dataset.from_csv(p)` after `d.to_csv(p)` gives back exactly `d`, `torque_hold` included
(and likewise for NPZ).
"""

from __future__ import annotations

import csv
import errno
import io
import itertools
import math
import os
import re
import tempfile
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._checks import as_float, concrete_or_none
from .files import decode_text, parse_number
from .filtering import UNIFORM_RTOL, differentiate, uniform_spacing
from .simulation import TORQUE_HOLDS, TorqueHold, Trajectory, check_torque_hold

_FIELDS = ("t", "q", "tau", "qd", "qdd")
_REQUIRED_COLUMNS = ("t", "q1", "q2", "tau1", "tau2")
_PAIRS = (("qd", ("qd1", "qd2")), ("qdd", ("qdd1", "qdd2")))
_COLUMNS = {"t": ("t",), "q": ("q1", "q2"), "tau": ("tau1", "tau2"), "qd": ("qd1", "qd2"), "qdd": ("qdd1", "qdd2")}
_FIELD_OF_COLUMN = {c: field for field, columns in _COLUMNS.items() for c in columns}

# Limits on the magnitude of logged values (the times have none: Unix-epoch stamps near 1.7e9 s
# are fine). A real arm stays far inside them: joint angles of some turns, velocities of tens
# of rad/s, accelerations of thousands of rad/s^2, torques of at most thousands of N m. They
# are there to refuse corrupt values (a torque cell of 1e300 otherwise gives estimates like
# g2 = -5e296 without an error). With them the regressor's entries are at most
# qd^2 <= 1e10 and |qdd| <= 1e8 and the torques |tau| <= 1e8, so the squares and products a
# least-squares fit forms stay below 1e20 per sample (times n samples), far from the float64
# (1.8e308) and float32 (3.4e38) overflow, and a value at a limit is at most ~1e5 to 1e6
# times a real arm's, so mixed with real samples it costs at most ~6 of float64's ~16 digits.
MAX_ABS_Q = 1e5  # rad: ~16 000 turns, an unwrapped multi-turn joint over a long log
MAX_ABS_QD = 1e5  # rad/s: ~1e6 rpm, beyond any motor or encoder
MAX_ABS_QDD = 1e8  # rad/s^2: ~1e4 times a fast direct-drive arm's peak acceleration
MAX_ABS_TAU = 1e8  # N m: ~1e5 times a large industrial arm's joint torque
_LIMITS = {
    "q": (MAX_ABS_Q, "rad", "MAX_ABS_Q"),
    "qd": (MAX_ABS_QD, "rad/s", "MAX_ABS_QD"),
    "qdd": (MAX_ABS_QDD, "rad/s^2", "MAX_ABS_QDD"),
    "tau": (MAX_ABS_TAU, "N m", "MAX_ABS_TAU"),
}


# what a damaged archive raises from zipfile / zlib / numpy: a version or compression method the
# reader does not know is NotImplementedError, an absurd size a MemoryError or OverflowError
_NPZ_ERRORS = (
    ValueError,
    OSError,
    EOFError,
    zipfile.BadZipFile,
    zlib.error,
    NotImplementedError,
    OverflowError,
    MemoryError,
)


def _limit_text(field: str) -> str:
    limit, unit, const = _LIMITS[field]
    mantissa, exponent = f"{limit:e}".split("e")
    text = f"{float(mantissa):g}e{int(exponent)}"  # 1e8, not 1e+08
    return (
        f"beyond the limit |{field}| <= {text} {unit} (scarajax.dataset.{const}); "
        "no real arm logs such a value (a corrupt cell?)"
    )


def _optional_float_array(x: ArrayLike | None) -> Array | None:
    return None if x is None else as_float(x)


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
    """Finite values within the limits and strictly increasing `t`; `ValueError` naming the
    field and the first bad row (and column)."""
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
        if name in _LIMITS:
            big = np.abs(v) > _LIMITS[name][0]
            if np.any(big):
                i, j = (int(k) for k in np.argwhere(big)[0])
                raise ValueError(
                    f"{owner}: {noun} '{name}' has the value {float(v[i, j])!r} at row {i}, column {j} "
                    f"({_COLUMNS[name][j]}), {_limit_text(name)}"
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
    not measured (compute them with [`Dataset.with_derivatives`][]); `torque_hold` (static),
    what each `tau[k]` is: `"zoh"`, held over `[t_k, t_{k+1})` (a digital controller's
    command), `"sample"`, the instantaneous torque at `t_k`, or `None` (default), unknown.
    [`identify`][] needs to know which (its `torque_hold` argument).

    The constructor checks `torque_hold` and the shapes (`ValueError` naming the field and the
    value or shapes; `n >= 2`) and, when the values are concrete, that every value is finite,
    `|q|, |qd|, |qdd|, |tau|` stay within `MAX_ABS_Q`, `MAX_ABS_QD`, `MAX_ABS_QDD`,
    `MAX_ABS_TAU` (module `scarajax.dataset`), and `t` strictly increases (naming the field,
    the first bad 0-based row and the column). Under `jit`/`vmap` only the shapes are checked.
    """

    t: Float[Array, " n"] = eqx.field(converter=as_float)
    q: Float[Array, "n 2"] = eqx.field(converter=as_float)
    tau: Float[Array, "n 2"] = eqx.field(converter=as_float)
    qd: Float[Array, "n 2"] | None = eqx.field(converter=_optional_float_array, default=None)
    qdd: Float[Array, "n 2"] | None = eqx.field(converter=_optional_float_array, default=None)
    torque_hold: TorqueHold | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        check_torque_hold(self.torque_hold, "Dataset")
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
    def dt(self) -> Float[Array, "*batch"]:
        r"""The sample step (s) of a uniformly sampled log: the mean step
        $(t_{n-1} - t_0)/(n-1)$, by the rule of [`uniform_spacing`][] (with its default
        tolerance). With concrete times a log that is not uniform raises `ValueError` naming
        the first bad row; under `jit`/`vmap` it is the mean step, unchecked. For a batch of
        logs, one step per log (each checked when concrete)."""
        if jnp.ndim(self.t) == 1:
            return uniform_spacing(self.t, func="Dataset.dt")
        tc = concrete_or_none(self.t)
        if tc is not None:
            for idx in np.ndindex(tc.shape[:-1]):
                uniform_spacing(tc[idx], func=f"Dataset.dt (log {idx if len(idx) > 1 else idx[0]})")
        return (self.t[..., -1] - self.t[..., 0]) / (self.n - 1)

    @property
    def has_velocities(self) -> bool:
        return self.qd is not None

    @property
    def has_accelerations(self) -> bool:
        return self.qdd is not None

    def slice(self, start: int | None = None, stop: int | None = None) -> Dataset:
        """Samples `start:stop` (Python slice semantics on the sample axis), validated; keeps
        `torque_hold` (a contiguous slice keeps every sample). For a batch of logs, the same
        samples of every log."""
        if jnp.ndim(self.t) > 1:
            return jax.vmap(lambda d: d.slice(start, stop))(self)
        return Dataset(
            t=self.t[..., start:stop],
            **{
                name: None if getattr(self, name) is None else getattr(self, name)[..., start:stop, :]
                for name in _FIELDS[1:]
            },
            torque_hold=self.torque_hold,
        )

    def replace(self, **changes: ArrayLike | str | None) -> Dataset:
        """A copy with some fields changed (validated like the constructor); e.g.
        `d.replace(qd=None, qdd=None)` drops the derivatives, `d.replace(torque_hold="zoh")`
        sets the torque convention."""
        fields = (*_FIELDS, "torque_hold")
        unknown = set(changes) - set(fields)
        if unknown:
            raise ValueError(f"Dataset.replace: unknown field(s) {sorted(unknown)}; fields are {list(fields)}")
        values = {name: getattr(self, name) for name in fields}
        values.update(changes)
        return Dataset(**values)

    def with_derivatives(
        self, *, window: int, order: int = 3, smooth: bool = False, uniform_rtol: float = UNIFORM_RTOL
    ) -> Dataset:
        r"""Velocities and accelerations by Savitzky–Golay differentiation of `q`
        ([`differentiate`][]; the sampling must be uniform by the rule of
        [`uniform_spacing`][], `uniform_rtol` being its `rtol`, by default the same as
        [`Dataset.dt`][]'s).

        Returns a `Dataset` whose `qd`, `qdd` are replaced by the filtered derivatives (any
        previous values are discarded); `q` is replaced by the smoothed angles when `smooth`
        is true and kept as logged otherwise; `t`, `tau` and `torque_hold` are unchanged. The
        filter is zero phase, so it adds no lag of its own; but a torque that a digital
        controller held over each sample interval (`torque_hold="zoh"`) leads the smooth
        derivatives at $t_k$ by half a sample (they answer to the mean of the torques held on
        either side). [`identify`][] pairs them with $(\tau_{k-1} + \tau_k)/2$ for that
        reason; when fitting these derivatives yourself, do the same. A batch of logs is
        filtered log by log (`vmap`; the uniform-sampling check is then skipped).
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
        """The exact `t`, `q`, `qd`, `tau` and the `torque_hold` of one simulated run
        ([`Trajectory`][]), with optional accelerations `qdd (n, 2)` (e.g. from the forward
        dynamics at the saved states). For noisy, quantized logs use [`measure`][] instead."""
        if not isinstance(traj, Trajectory):
            raise ValueError(f"Dataset.from_trajectory: traj must be a Trajectory; got {type(traj).__name__}")
        if jnp.ndim(traj.q) != 2:
            raise ValueError(
                f"Dataset.from_trajectory: traj holds a batch of runs (q has shape {jnp.shape(traj.q)}); "
                "pass one run, e.g. Dataset(traj.t, traj.q[i], traj.tau[i], traj.qd[i])"
            )
        return cls(t=traj.t, q=traj.q, tau=traj.tau, qd=traj.qd, qdd=qdd, torque_hold=traj.torque_hold)

    # ---------------------------------------------------------------------------------------
    @classmethod
    def from_csv(cls, path: str | os.PathLike) -> Dataset:
        """Read a CSV log (format in the module docstring).

        Raises `ValueError` naming the file, the 1-based line (comment lines counted) and the
        column for: a `# torque_hold:` comment with a value other than `zoh` or `sample`, or
        given twice; a missing header or required column, half of an optional pair, a
        duplicated column name, a line with the wrong number of cells, an empty, non-numeric,
        non-finite or out-of-limits cell (`MAX_ABS_Q` etc.), a time not greater than the
        previous line's, or fewer than 2 data lines.
        """
        name = os.fspath(path)
        with open(path, "rb") as raw:
            text = decode_text(raw.read(), name)
        with io.StringIO(text, newline="") as f:
            hold, first, n_comments = _read_comments(f, name)
            if first is None:
                if n_comments == 0:
                    raise ValueError(
                        f"{name}: the file is empty; expected a header line naming the columns "
                        f"{','.join(_REQUIRED_COLUMNS)}"
                    )
                raise ValueError(
                    f"{name}: no header line after the {n_comments} comment line(s); expected a header "
                    f"naming the columns {','.join(_REQUIRED_COLUMNS)}"
                )
            header_line = n_comments + 1
            reader = csv.reader(itertools.chain([first], f))

            def line_no() -> int:  # the line in the file of the reader's last line
                return n_comments + reader.line_num

            try:
                header = next(reader)
                cols = _parse_header(header, name, header_line)
                fields = {k: [] for k in cols}
                ncell = len(header)
                index = {c: j for j, c in enumerate(h.strip() for h in header)}
                prev_t, prev_line = -math.inf, None
                for row in reader:
                    line = line_no()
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
                raise ValueError(f"{name}: line {line_no()}: malformed CSV ({err})") from err
        n = len(fields["t"])
        if n < 2:
            raise ValueError(
                f"{name}: a log needs at least 2 data lines after the header on line {header_line}; got {n}"
            )
        arrays = {
            field: np.array([fields[c] for c in columns], dtype=np.float64).T.reshape(n, len(columns))
            for field, columns in _COLUMNS.items()
            if columns[0] in fields
        }
        arrays["t"] = arrays["t"][:, 0]
        return cls(**arrays, torque_hold=hold)

    def to_csv(self, path: str | os.PathLike) -> None:
        """Write the log as CSV: the line `# torque_hold: <zoh|sample>` when the convention is
        known (nothing when it is `None`), the header `t,q1,q2,tau1,tau2[,qd1,qd2][,qdd1,qdd2]`,
        then one line per sample, every value as `repr(float(x))` (reads back exactly)."""
        self._require_single("to_csv")
        fields = ["t", "q", "tau"] + [f for f in ("qd", "qdd") if getattr(self, f) is not None]
        header = [c for f in fields for c in _COLUMNS[f]]
        columns = [np.asarray(self.t)[:, None]] + [np.asarray(getattr(self, f)) for f in fields[1:]]
        table = np.concatenate(columns, axis=1).tolist()
        with open(path, "w", newline="", encoding="utf-8") as f:
            if self.torque_hold is not None:
                f.write(f"# torque_hold: {self.torque_hold}\n")
            writer = csv.writer(f, lineterminator="\n")
            writer.writerow(header)
            writer.writerows([repr(float(v)) for v in row] for row in table)

    # ---------------------------------------------------------------------------------------
    @classmethod
    def from_npz(cls, path: str | os.PathLike) -> Dataset:
        """Read an NPZ log with keys `t, q, tau`, optional `qd, qdd` and optional
        `torque_hold` (a 0-d string array, `"zoh"` or `"sample"`); other keys are ignored.

        Raises `ValueError` naming the file and key for: an unreadable or non-`.npz` file, a
        missing key, a non-numeric array, wrong shapes, a non-finite or out-of-limits value
        (`MAX_ABS_Q` etc., with its 0-based row and column), a non-increasing `t` (with the
        row), or a `torque_hold` that is not a 0-d string `"zoh"` or `"sample"`.
        """
        name = os.fspath(path)
        try:
            archive = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise
        except _NPZ_ERRORS as err:
            raise ValueError(f"{name}: not a readable .npz archive ({type(err).__name__}: {err})") from err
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
                except _NPZ_ERRORS as err:
                    raise ValueError(f"{name}: key '{k}' cannot be read (a corrupt archive? {err})") from err
                if v.dtype.kind not in "iuf":
                    raise ValueError(f"{name}: key '{k}' must hold real numbers; got dtype {v.dtype}")
                values[k] = v.astype(np.float64) if v.dtype.kind != "f" else v
            hold = _npz_torque_hold(archive, name) if "torque_hold" in keys else None
        owner = f"Dataset.from_npz: {name}"
        _check_shapes({k: v.shape for k, v in values.items()}, owner, "key")
        _check_values(values, owner, "key")
        return cls(**values, torque_hold=hold)

    def to_npz(self, path: str | os.PathLike) -> None:
        """Write the log as an uncompressed `.npz` archive at exactly `path` (no suffix is
        added), with keys `t, q, tau`, `qd, qdd` when present and `torque_hold` (a 0-d string
        array) when known."""
        self._require_single("to_npz")
        arrays = {f: np.asarray(getattr(self, f)) for f in _FIELDS if getattr(self, f) is not None}
        if self.torque_hold is not None:
            arrays["torque_hold"] = np.array(self.torque_hold)
        with open(path, "wb") as f:
            np.savez(f, **arrays)

    # ---------------------------------------------------------------------------------------
    @classmethod
    def from_rosbag(
        cls,
        path: str | os.PathLike,
        *,
        topic: str | None = None,
        joints: Sequence[str] | None = None,
        torque_hold: TorqueHold | None = None,
    ) -> Dataset:
        r"""Read the `sensor_msgs/msg/JointState` messages of a ROS 2 bag: a bag directory
        (with its `metadata.yaml`, sqlite3 or MCAP storage), or a single `.mcap` or `.db3`
        file; or of a ROS 1 bag (a `.bag` file, format 2.0, the message definitions it stores);
        through the `rosbags` package (`pip install "scarajax[ros]"`). Both kinds are read,
        checked and reported alike: the messages below are the same for either.

        **Arguments:**
        - `path`: the bag.
        - `topic`: the topic to read; by default the bag's only `JointState` topic.
        - `joints`: the names of the two joints, in the order `(q1, q2)`; by default the first
          two names of the first message. Each message is read by name, so the order of the
          names may change from message to message.
        - `torque_hold`: the torque convention (a bag does not record it; see [`Dataset`][]).

        **What is read.** `q` from `position` (rad), `tau` from `effort` (N m), `qd` from
        `velocity` (rad/s) when every message has it (an empty `velocity` in every message
        gives `qd = None`). The time of a sample is its header stamp; when every header stamp
        is zero (a publisher that does not stamp), the bag's receive time of each message
        instead (a zero stamp among others is a time like any other, e.g. that of a log that
        starts at 0). `t` is in seconds from the first sample's time (`t[0] = 0`): the times
        are integer nanoseconds, subtracted as integers and then rounded once to float, which
        keeps every nanosecond; absolute Unix-epoch times in float64 seconds would keep only
        ~0.2 us.

        Raises `ValueError` naming the file, the topic, the 0-based message index (in the
        bag's order) and the joint for: a path that is not a bag, a bag `rosbags` cannot read,
        a missing topic or a topic of another type (listing the bag's topics), a message that
        cannot be decoded, a requested joint the message does not name (listing the names it
        has), a name given twice, an empty `position` or `effort` array (identification needs
        the torques), an array whose length differs from the names', `velocity` in some
        messages but not in others, a time not after the previous message's (unsorted or
        duplicate stamps, or a zero stamp after non-zero ones), a non-finite or
        out-of-limits value (`MAX_ABS_Q` etc.), or fewer than 2 messages. As for the other
        formats, uniform sampling is checked by [`Dataset.dt`][] and by
        `scarajax.files.read_log` (the command line), not here.
        """
        name = os.fspath(path)
        try:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
        except ImportError as err:
            raise ImportError(
                "Dataset.from_rosbag needs the optional package rosbags: pip install 'scarajax[ros]'"
            ) from err
        check_torque_hold(torque_hold, "Dataset.from_rosbag")
        if topic is not None and not isinstance(topic, str):
            raise ValueError(f"Dataset.from_rosbag: topic must be a string or None; got {topic!r}")
        joints = _check_joint_names(joints)
        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(errno.ENOENT, "no such file or directory", name)
        if p.is_dir():
            if not (p / "metadata.yaml").is_file():
                raise ValueError(f"{name}: a directory without metadata.yaml, not a ROS 2 bag")
        elif p.suffix.lower() not in (".mcap", ".db3", ".bag"):
            raise ValueError(
                f"{name}: expected a ROS 2 bag (a directory, an .mcap or a .db3 file) or a ROS 1 .bag file; got "
                f"the suffix {p.suffix or '(none)'!r}"
            )
        if p.suffix.lower() == ".bag" and p.suffix != ".bag":
            # rosbags' AnyReader takes only a lower-case `.bag` for a ROS 1 bag (anything else as ROS 2)
            raise ValueError(
                f"{name}: a ROS 1 bag must end in lower-case '.bag' to be read (rosbags' reader); got the suffix "
                f"{p.suffix!r}: rename or link it"
            )
        # rosbags raises many kinds of exceptions for a damaged bag (its own reader errors, YAML,
        # sqlite, struct and decompression errors), as numpy does for a damaged NPZ; each `try`
        # below holds nothing but rosbags calls, so every exception there is the file's
        unreadable = f"{name}: not a readable ROS {1 if p.suffix.lower() == '.bag' else 2} bag"
        try:
            # AnyReader takes a `.bag` path for ROS 1 (its rosbag1 reader), anything else for ROS 2;
            # a ROS 1 bag stores its message definitions, the typestore serves bags that do not
            reader = AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            reader.open()
        except Exception as err:  # (see above)
            raise ValueError(f"{unreadable} ({type(err).__name__}: {err})") from err
        try:
            topic, connections = _joint_state_connections(reader.connections, topic, name)
            where = f"{name}: topic {topic!r}"
            try:
                raw = list(reader.messages(connections=connections))
            except Exception as err:  # (see above)
                raise ValueError(f"{unreadable} ({type(err).__name__}: {err})") from err
            messages = []
            for i, (connection, received, data) in enumerate(raw):
                try:
                    msg = reader.deserialize(data, connection.msgtype)
                except Exception as err:  # (see above)
                    raise ValueError(
                        f"{where}, message {i}: cannot be decoded as {_JOINT_STATE} ({type(err).__name__}: {err})"
                    ) from None
                messages.append((received, msg))
        finally:
            reader.close()
        return cls(**_joint_state_arrays(messages, joints, where), torque_hold=torque_hold)

    def to_rosbag(
        self, path: str | os.PathLike, *, topic: str = "/joint_states", joints: Sequence[str] = ("joint1", "joint2")
    ) -> None:
        r"""Write the log as a single MCAP file of a ROS 2 bag (`path` must end in `.mcap`; an
        existing file is replaced), one `sensor_msgs/msg/JointState` message per sample on
        `topic`, through `rosbags` (`pip install "scarajax[ros]"`).

        Each message names `joints` and has `position = q`, `effort = tau`, `velocity = qd`
        (empty when `qd` is `None`); its header stamp and its receive time are `t` in integer
        nanoseconds, so `t` must lie in `[0, 9.2e9)` s. `qdd` and `torque_hold` are not
        written (JointState has no place for them: give `torque_hold` to
        [`Dataset.from_rosbag`][] when reading). Reading back gives the same `q`, `qd`, `tau`
        and `t - t[0]` to the nanosecond rounding of the stamps.
        """
        self._require_single("to_rosbag")
        name = os.fspath(path)
        try:
            from rosbags.rosbag2 import StoragePlugin, Writer
            from rosbags.typesys import Stores, get_typestore
        except ImportError as err:
            raise ImportError(
                "Dataset.to_rosbag needs the optional package rosbags: pip install 'scarajax[ros]'"
            ) from err
        if Path(name).suffix.lower() != ".mcap":
            raise ValueError(f"Dataset.to_rosbag: {name}: the file name must end in .mcap")
        if not isinstance(topic, str) or not topic.startswith("/"):
            raise ValueError(f"Dataset.to_rosbag: topic must be a string starting with '/'; got {topic!r}")
        if joints is None:
            raise ValueError("Dataset.to_rosbag: joints must be the names of two joints; got None")
        joints = _check_joint_names(joints, "Dataset.to_rosbag")
        t = np.asarray(self.t, dtype=np.float64)
        if not (t[0] >= 0 and t[-1] < _MAX_STAMP_S):
            raise ValueError(
                f"Dataset.to_rosbag: the times must lie in [0, {_MAX_STAMP_S:g}) s to be stamped in nanoseconds; "
                f"t runs from {float(t[0])!r} to {float(t[-1])!r}"
            )
        stamps = np.round(t * 1e9).astype(np.int64)
        q, tau = np.asarray(self.q, dtype=np.float64), np.asarray(self.tau, dtype=np.float64)
        qd = None if self.qd is None else np.asarray(self.qd, dtype=np.float64)
        store = get_typestore(Stores.ROS2_HUMBLE)
        types = store.types
        joint_state, header, time = (
            types[_JOINT_STATE],
            types["std_msgs/msg/Header"],
            types["builtin_interfaces/msg/Time"],
        )
        target = Path(name)
        # rosbags writes a bag directory; its one storage file is the .mcap wanted
        with tempfile.TemporaryDirectory(dir=target.parent, prefix=f".{target.name}.") as tmp:
            bag = Path(tmp) / "bag"
            with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
                connection = writer.add_connection(topic, _JOINT_STATE, typestore=store)
                for k, stamp in enumerate(stamps.tolist()):
                    sec, nanosec = divmod(stamp, 1_000_000_000)
                    msg = joint_state(
                        header=header(stamp=time(sec=sec, nanosec=nanosec), frame_id=""),
                        name=list(joints),
                        position=q[k],
                        velocity=np.zeros(0) if qd is None else qd[k],
                        effort=tau[k],
                    )
                    writer.write(connection, stamp, store.serialize_cdr(msg, _JOINT_STATE))
            (storage,) = bag.glob("*.mcap")
            os.replace(storage, target)

    def _require_single(self, func: str) -> None:
        if jnp.ndim(self.t) != 1:
            raise ValueError(
                f"Dataset.{func}: this Dataset is a batch of logs (t has shape {jnp.shape(self.t)}); "
                "write one log at a time"
            )


_TORQUE_HOLD_COMMENT = re.compile(r"torque_hold\b\s*(:?)(.*)", re.IGNORECASE)


def _read_comments(f, name: str) -> tuple[str | None, str | None, int]:
    """Consume the comment lines (`#...`) before the header: `(torque_hold, the first
    non-comment line or None at the end of the file, the number of comment lines)`."""
    hold, hold_line, n = None, None, 0
    for raw in f:
        text = raw.strip()
        if not text.startswith("#"):
            return hold, raw, n
        n += 1
        m = _TORQUE_HOLD_COMMENT.match(text[1:].strip())
        if m is None:
            continue  # any other comment
        value = m.group(2).strip()
        if not m.group(1):
            raise ValueError(
                f"{name}: line {n}: malformed torque_hold comment {text!r}; write '# torque_hold: zoh' "
                "or '# torque_hold: sample'"
            )
        if value not in TORQUE_HOLDS:
            raise ValueError(f"{name}: line {n}: torque_hold must be 'zoh' or 'sample'; got {value!r}")
        if hold_line is not None:
            raise ValueError(f"{name}: line {n}: torque_hold is given twice (lines {hold_line} and {n})")
        hold, hold_line = value, n
    return hold, None, n


def _npz_torque_hold(archive, name: str) -> str:
    try:
        v = archive["torque_hold"]
    except _NPZ_ERRORS as err:
        raise ValueError(
            f"{name}: key 'torque_hold' cannot be read ({err}); it must be a 0-d string array such as np.array('zoh')"
        ) from err
    if v.ndim != 0 or v.dtype.kind != "U":
        raise ValueError(
            f"{name}: key 'torque_hold' must be a 0-d string array such as np.array('zoh'); got dtype {v.dtype}, "
            f"shape {v.shape}"
        )
    value = str(v[()])
    if value not in TORQUE_HOLDS:
        raise ValueError(f"{name}: key 'torque_hold' must be 'zoh' or 'sample'; got {value!r}")
    return value


def _parse_header(header: list[str], name: str, line: int) -> list[str]:
    """The used column names, after checking the header line (line `line` of the file)."""
    names = [h.strip() for h in header]

    def numeric(s):
        try:
            parse_number(s)
        except ValueError:
            return False
        return True

    if names and all(numeric(s) for s in names):
        raise ValueError(
            f"{name}: line {line} must be a header naming the columns ({','.join(_REQUIRED_COLUMNS)}, optional "
            f"qd1,qd2,qdd1,qdd2); got a line of numbers: {','.join(header)}"
        )
    seen: dict[str, int] = {}
    for j, c in enumerate(names):
        if c in seen and c:
            raise ValueError(
                f"{name}: line {line}: column name '{c}' appears twice (columns {seen[c] + 1} and {j + 1})"
            )
        seen[c] = j
    for c in _REQUIRED_COLUMNS:
        if c not in seen:
            raise ValueError(
                f"{name}: line {line}: missing required column '{c}' "
                f"(the header has columns {', '.join(map(repr, names))})"
            )
    used = list(_REQUIRED_COLUMNS)
    for _, (c1, c2) in _PAIRS:
        if (c1 in seen) != (c2 in seen):
            have, lack = (c1, c2) if c1 in seen else (c2, c1)
            raise ValueError(
                f"{name}: line {line}, column '{have}' (column {seen[have] + 1}): its pair '{lack}' is missing "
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
        v = parse_number(s)
    except ValueError:
        raise ValueError(f"{where}: not a number: {cell!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{where}: non-finite value {cell!r}")
    field = _FIELD_OF_COLUMN[col]
    if field in _LIMITS and abs(v) > _LIMITS[field][0]:
        raise ValueError(f"{where}: the value {s} is {_limit_text(field)}")
    return v


# --------------------------------------------------------------------------------------------
# ROS 2 and ROS 1 bags (Dataset.from_rosbag)

_JOINT_STATE = "sensor_msgs/msg/JointState"
_MAX_STAMP_S = 9.2e9  # s: int64 nanoseconds reach 9.22e18
# JointState's arrays -> the Dataset field they fill
_JOINT_STATE_FIELDS = (("position", "q"), ("velocity", "qd"), ("effort", "tau"))


def _check_joint_names(joints, owner: str = "Dataset.from_rosbag") -> tuple[str, str] | None:
    if joints is None:
        return None
    if not isinstance(joints, (list, tuple)) or len(joints) != 2 or not all(isinstance(j, str) and j for j in joints):
        raise ValueError(f"{owner}: joints must be the names of two joints, e.g. ('joint1', 'joint2'); got {joints!r}")
    if joints[0] == joints[1]:
        raise ValueError(f"{owner}: joints must name two different joints; got {tuple(joints)!r}")
    return tuple(joints)


def _joint_state_connections(connections, topic: str | None, name: str):
    """`(topic, its connections)`: the given topic, which must be a JointState topic, or the
    bag's only JointState topic."""
    types = {}
    for c in connections:
        types.setdefault(c.topic, set()).add(c.msgtype)
    listing = ", ".join(f"{t!r} ({', '.join(sorted(m))})" for t, m in sorted(types.items())) or "none"
    if topic is None:
        found = sorted(t for t, m in types.items() if _JOINT_STATE in m)
        if len(found) != 1:
            what = (
                f"{len(found)} {_JOINT_STATE} topics; name one with topic= (--topic)"
                if found
                else f"no {_JOINT_STATE} topic"
            )
            raise ValueError(f"{name}: the bag has {what} (its topics: {listing})")
        topic = found[0]
    elif topic not in types:
        raise ValueError(f"{name}: no topic {topic!r} in the bag (its topics: {listing})")
    elif types[topic] != {_JOINT_STATE}:
        raise ValueError(
            f"{name}: topic {topic!r} has messages of type {', '.join(sorted(types[topic]))}, not {_JOINT_STATE}"
        )
    return topic, [c for c in connections if c.topic == topic]


def _joint_state_arrays(messages, joints: tuple[str, str] | None, where: str) -> dict[str, np.ndarray | None]:
    """The fields `t, q, qd, tau` of the Dataset from `(receive time in ns, JointState)`
    pairs, each message checked; `ValueError` starting with `where` (file and topic)."""
    n = len(messages)
    if n == 0:
        raise ValueError(f"{where}: a log needs at least 2 messages; the topic has none")
    if joints is None:
        first = list(messages[0][1].name)
        if len(first) < 2:
            raise ValueError(
                f"{where}, message 0: names {len(first)} joint(s) {first!r}; a log needs two (give joints=)"
            )
        joints = (first[0], first[1])
    values = {field: np.empty((n, 2)) for _, field in _JOINT_STATE_FIELDS}
    has_velocity = None
    stamps = np.empty(n, dtype=np.int64)
    received = np.empty(n, dtype=np.int64)
    for i, (recv, msg) in enumerate(messages):
        at = f"{where}, message {i}"
        names = list(msg.name)
        index = {}
        for k, joint in enumerate(names):
            if joint in index:
                raise ValueError(f"{at}: the joint name {joint!r} appears twice in {names!r}")
            index[joint] = k
        for joint in joints:
            if joint not in index:
                raise ValueError(f"{at}: no joint named {joint!r}; the message names the joints {names!r}")
        for array, field in _JOINT_STATE_FIELDS:
            v = np.asarray(getattr(msg, array), dtype=np.float64)
            if array == "velocity":
                if has_velocity is None:
                    has_velocity = v.size > 0
                if (v.size > 0) != has_velocity:
                    state = "has" if v.size else "has an empty"
                    before = "none of" if not has_velocity else "all"
                    raise ValueError(
                        f"{at}: {state} velocity array while {before} the messages before it have one; "
                        "give velocity in every message or in none"
                    )
                if not has_velocity:
                    continue
            if v.size == 0:
                need = "the joint angles" if array == "position" else "the joint torques (N m)"
                raise ValueError(f"{at}: empty {array} array; identification needs {need}")
            if v.shape != (len(names),):
                raise ValueError(
                    f"{at}: the {array} array has {v.size} value(s) for the {len(names)} joint names {names!r}"
                )
            for j, joint in enumerate(joints):
                x = float(v[index[joint]])
                if not math.isfinite(x):
                    raise ValueError(f"{at}, joint {joint!r}: non-finite {array} {x!r}")
                limit = _LIMITS[field][0]
                if abs(x) > limit:
                    raise ValueError(f"{at}, joint {joint!r}: the {array} {x!r} is {_limit_text(field)}")
                values[field][i, j] = x
        stamps[i] = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        received[i] = recv
    if n < 2:
        raise ValueError(f"{where}: a log needs at least 2 messages; the topic has {n}")
    # every stamp zero: a publisher that does not stamp, so the bag's receive times; otherwise a
    # zero stamp is a time like any other (a log that starts at t = 0), and one after a positive
    # stamp fails the order check below
    unstamped = bool(np.all(stamps == 0))
    times, kind = (received, "receive time") if unstamped else (stamps, "header stamp")
    bad = ~(np.diff(times) > 0)
    if np.any(bad):
        i = int(np.argmax(bad)) + 1
        hint = " (an unstamped message among stamped ones?)" if times[i] == 0 else ""
        raise ValueError(
            f"{where}, message {i}: {kind} {_stamp_text(times[i])} s is not after message {i - 1}'s "
            f"{_stamp_text(times[i - 1])} s; the times must strictly increase{hint}"
        )
    # integer differences first, then one rounding each (see from_rosbag's docstring)
    t = (times - times[0]).astype(np.float64) / 1e9
    return dict(t=t, q=values["q"], tau=values["tau"], qd=values["qd"] if has_velocity else None)


def _stamp_text(ns) -> str:
    """Integer nanoseconds as exact decimal seconds, e.g. `12.000000500`."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return f"{sec}.{nsec:09d}"
