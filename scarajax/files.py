r"""The files of the command line: validated reading, guarded and atomic writing, JSON values.

Everything `scarajax` reads from a file passes through one of the readers below, which check
types, shapes, finiteness and physical ranges once and raise `ValueError` with one line naming
the file, the key (or line) and the offending value:

- [`read_text`][]: UTF-8 text (a leading byte-order mark is accepted); a file that is not
  UTF-8 names the file, the line and the byte.
- [`read_json`][], [`read_model`][] (the base parameters `a` of `scarajax identify --out`,
  finite and physically consistent), [`read_gains`][] (the gains of `scarajax tune --out`,
  finite and positive, a matrix gain symmetric positive definite), [`params_from_dict`][]
  (an `ArmParams` from a mapping of its eleven fields).
- [`read_config`][]: a TOML file of options, each value checked against the option's kind
  (booleans must be booleans, numbers must not be booleans, integers must be integers).
- [`read_log`][]: a CSV or NPZ log or a ROS 2 or ROS 1 bag ([`Dataset.from_csv`][],
  [`Dataset.from_npz`][], [`Dataset.from_rosbag`][]), checked
  to be uniformly sampled at a usable step, a bad step named by its file line or row.
- [`parse_number`][]: the one strict grammar of a number in a text cell or flag
  (`[+-]digits[.digits][e[+-]digits]`, `inf`, `nan`): no underscores (`1_0` is not 10), no
  non-ASCII digits.

Writing: [`check_outputs`][] refuses, before any work is done, an output path that resolves
(symlinks and `./x` followed, hard links by `os.path.samefile`) to an input or to another
output of the same command or lies inside an input directory (a ROS 2 bag), an output that
is an existing directory, and an existing file that is not of the kind that would be written
there (a log where a JSON result would go).
[`atomic_path`][] and [`write_atomic`][] write every output to a temporary file in the same
directory and move it into place with `os.replace`, so an interrupted run leaves either the
old file or the new one, never half of one. [`jsonable`][] turns results into JSON values
(non-finite numbers become `null`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

PathLike = str | os.PathLike

# The smallest sample step of a log that identification accepts: no arm controller logs faster
# than 1 MHz, and below it the second differences of the angles overflow the acceleration limit.
MIN_SAMPLE_STEP = 1e-6  # s

# The largest base parameter a model file may give (kg m^2, N m s/rad, N m): ~1e6 times a large
# industrial arm's, and small enough that the consistency check's products stay finite.
MAX_ABS_BASE = 1e12

_NUMBER = re.compile(r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|inf|infinity|nan)", re.IGNORECASE | re.ASCII)


# --------------------------------------------------------------------------------------------
# Values


def jsonable(x: Any) -> Any:
    """`x` with NumPy and JAX arrays, scalars and tuples turned into JSON values (lists, `bool`,
    `int`, `float`), recursively through dicts and lists; a non-finite float becomes `None` (`null`)."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if hasattr(x, "__array__") and hasattr(x, "dtype"):  # a JAX array
        return jsonable(np.asarray(x))
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    return x


def parse_number(text: str) -> float:
    """`text` (surrounding whitespace stripped) as a float, by the strict grammar of the module
    docstring; `ValueError` otherwise (Python's `float` also takes `1_0` and non-ASCII digits)."""
    s = text.strip()
    if not _NUMBER.fullmatch(s):
        raise ValueError(f"not a number: {text!r}")
    return float(s)


def is_number(x: Any) -> bool:
    """A real number that is not a `bool` (`True` is not 1 N m)."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _where(source: str, key: str) -> str:
    return f"{source}: key '{key}'" if key else source


def real(x: Any, source: str, key: str, *, positive: bool = False, minimum: float | None = None) -> float:
    """`x` as a finite float, or `ValueError` naming `source` and `key` and the value."""
    if not is_number(x):
        raise ValueError(f"{_where(source, key)} must be a number; got {x!r}")
    v = float(x)
    if not math.isfinite(v):
        raise ValueError(f"{_where(source, key)} must be finite; got {v!r}")
    if positive and not v > 0:
        raise ValueError(f"{_where(source, key)} must be positive; got {v!r}")
    if minimum is not None and not v >= minimum:
        raise ValueError(f"{_where(source, key)} must be at least {minimum:g}; got {v!r}")
    return v


def _mapping(x: Any, source: str, key: str, what: str) -> Mapping:
    if not isinstance(x, Mapping):
        raise ValueError(f"{_where(source, key)} must be {what}; got {type(x).__name__} {_short(x)}")
    return x


def _short(x: Any, n: int = 60) -> str:
    r = repr(x)
    return r if len(r) <= n else r[: n - 3] + "..."


# --------------------------------------------------------------------------------------------
# Reading


def read_bytes(path: PathLike, *, flag: str) -> bytes:
    """The bytes of `path`; `ValueError` naming `flag` and the path for a missing file, a
    directory or an unreadable file."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{flag} {os.fspath(path)}: no such file")
    if p.is_dir():
        raise ValueError(f"{flag} {os.fspath(path)}: is a directory, not a file")
    try:
        return p.read_bytes()
    except OSError as err:
        raise ValueError(f"{flag} {os.fspath(path)}: cannot be read ({err.strerror or err})") from None


def decode_text(data: bytes, source: str) -> str:
    """UTF-8 `data` as text (a leading byte-order mark dropped); `ValueError` naming `source`,
    the 1-based line and the first byte that is not UTF-8."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        raise ValueError(
            f"{source}: not UTF-8 text: byte 0x{data[err.start]:02x} at line {line} (byte offset {err.start}); "
            "save the file as UTF-8"
        ) from None


def read_text(path: PathLike, *, flag: str) -> str:
    """The text of a UTF-8 file (see [`decode_text`][]); errors name `flag` and the file."""
    return decode_text(read_bytes(path, flag=flag), f"{flag} {os.fspath(path)}")


def read_json(path: PathLike, *, flag: str, expected: str = "a JSON object") -> dict:
    """A JSON object from `path`. `NaN` and `Infinity` are read (they are refused where a key
    is checked, which names the key). `ValueError` naming the file and the line for invalid
    JSON, or when the top level is not an object."""
    source = f"{flag} {os.fspath(path)}"
    text = read_text(path, flag=flag)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{source}: not valid JSON at line {err.lineno}, column {err.colno} ({err.msg})") from None
    except RecursionError:
        raise ValueError(f"{source}: JSON nested too deeply") from None
    return dict(_mapping(data, source, "", expected))


def read_model(path: PathLike, *, flag: str = "--model") -> np.ndarray:
    """The base parameters `a = [M12, m11, m22, D1, D2, g1, g2]` of a `scarajax identify --out`
    JSON (key `a`, an object of the seven names), as a float64 array of shape (7,).

    Each value must be a finite number (not a string, `null`, `NaN` or a boolean) of at most
    `MAX_ABS_BASE` in magnitude, and `a` physically consistent: `m22 > 0`,
    `m22 (m11 - m22) > M12^2`, `D1, D2 >= 0`. `ValueError` naming the file, the key and the
    value otherwise."""
    from .params import BASE_PARAMETER_NAMES, check_base_parameters

    source = f"{flag} {os.fspath(path)}"
    d = read_json(path, flag=flag, expected="the JSON object of `scarajax identify --out`")
    if "a" not in d:
        raise ValueError(f"{source}: missing key 'a' (the base parameters of `scarajax identify --out`)")
    a = _mapping(d["a"], source, "a", f"an object with the keys {', '.join(BASE_PARAMETER_NAMES)}")
    missing = [k for k in BASE_PARAMETER_NAMES if k not in a]
    if missing:
        raise ValueError(f"{source}: key 'a' lacks {', '.join(missing)} (needs {', '.join(BASE_PARAMETER_NAMES)})")
    unknown = sorted(set(a) - set(BASE_PARAMETER_NAMES))
    if unknown:
        raise ValueError(f"{source}: key 'a' has unknown name(s) {unknown}; names are {list(BASE_PARAMETER_NAMES)}")
    values = np.array([real(a[k], source, f"a.{k}") for k in BASE_PARAMETER_NAMES], dtype=np.float64)
    for k, v in zip(BASE_PARAMETER_NAMES, values, strict=True):
        if abs(v) > MAX_ABS_BASE:
            raise ValueError(
                f"{source}: key 'a.{k}' = {float(v)!r} is beyond |a| <= {MAX_ABS_BASE:g} "
                "(scarajax.files.MAX_ABS_BASE); no real arm has such a base parameter"
            )
    try:
        check_base_parameters(values)
    except (ValueError, OverflowError) as err:
        raise ValueError(f"{source}: key 'a': {err}") from None
    return values


def gain_value(x: Any, source: str, key: str) -> np.ndarray:
    """One gain as a float64 array: a positive finite number, a list of them, or a symmetric
    positive definite square matrix (list of lists); `ValueError` naming `key` otherwise."""

    def numbers(v, k):
        if isinstance(v, list):
            return [numbers(e, f"{k}[{i}]") for i, e in enumerate(v)]
        return real(v, source, k)

    v = numbers(x, key)
    try:
        arr = np.array(v, dtype=np.float64)
    except ValueError:  # ragged
        raise ValueError(
            f"{_where(source, key)} must be a number, a list of numbers or a square matrix; got {_short(x)}"
        ) from None
    if arr.ndim > 2 or (arr.ndim == 2 and arr.shape[0] != arr.shape[1]) or arr.size == 0:
        raise ValueError(
            f"{_where(source, key)} must be a number, a list of numbers or a square matrix; got {_short(x)}"
        )
    if arr.ndim <= 1:
        bad = np.flatnonzero(~(arr > 0))
        if bad.size:
            at = "" if arr.ndim == 0 else f"[{int(bad[0])}]"
            raise ValueError(f"{_where(source, key + at)} must be positive; got {float(arr.reshape(-1)[bad[0]])!r}")
    elif not (np.allclose(arr, arr.T) and np.all(np.linalg.eigvalsh((arr + arr.T) / 2) > 0)):
        raise ValueError(f"{_where(source, key)} must be symmetric positive definite; got {arr.tolist()}")
    return arr


def read_gains(path: PathLike, *, flag: str = "--gains") -> dict[str, np.ndarray]:
    """The gains of a `scarajax tune --out` JSON (key `gains`, an object name -> value), each
    checked by [`gain_value`][]; `ValueError` naming the file, the key and the value."""
    source = f"{flag} {os.fspath(path)}"
    d = read_json(path, flag=flag, expected="the JSON object of `scarajax tune --out`")
    if "gains" not in d:
        raise ValueError(f"{source}: missing key 'gains' (the gains of `scarajax tune --out`)")
    gains = _mapping(d["gains"], source, "gains", 'an object such as {"Kp": [100, 100], "Kd": [20, 20]}')
    if not gains:
        raise ValueError(f"{source}: key 'gains' is empty")
    return {str(k): gain_value(v, source, f"gains.{k}") for k, v in gains.items()}


def params_from_dict(d: Any, *, source: str = "ArmParams"):
    """An `ArmParams` from a mapping of its eleven fields `l1 l2 d1 d2 m1 m2 I1 I2 D1 D2 g`,
    each a finite number; `ValueError` naming `source` and the key for a missing or unknown
    key, a value that is not a number, or a physically invalid value (a mass `<= 0`, ...)."""
    from .params import PHYSICAL_FIELDS, ArmParams

    d = _mapping(d, source, "", f"an object with the keys {', '.join(PHYSICAL_FIELDS)}")
    missing = [k for k in PHYSICAL_FIELDS if k not in d]
    if missing:
        raise ValueError(f"{source}: missing key(s) {', '.join(missing)}")
    unknown = sorted(map(str, set(d) - set(PHYSICAL_FIELDS)))
    if unknown:
        raise ValueError(f"{source}: unknown key(s) {unknown}; keys are {list(PHYSICAL_FIELDS)}")
    values = {k: real(d[k], source, k) for k in PHYSICAL_FIELDS}
    try:
        return ArmParams(**{k: np.float64(v) for k, v in values.items()})
    except ValueError as err:
        m = re.match(r"ArmParams\.(\w+) ", str(err))
        key = m.group(1) if m else ""
        raise ValueError(f"{_where(source, key)}: {err}") from None


# Kinds of option values in a config file (see read_config).
OPTION_KINDS = ("bool", "int", "float", "str", "path", "vector", "strings")


def config_value(value: Any, kind: str | tuple[str, ...], source: str, key: str) -> Any:
    """One config value checked against its option's kind: `"bool"`, `"int"` (not a bool or a
    float), `"float"` (finite, not a bool), `"str"`, `"path"` (a non-empty string), `"vector"`
    (a string `"0.8,-0.6"` or a list of numbers), `"strings"` (a list of strings; a single
    string is a list of one), or a tuple of allowed strings. Returns the value as the option
    takes it; `ValueError` naming the key and the value otherwise."""
    where = _where(source, key)
    if isinstance(kind, tuple):
        if not (isinstance(value, str) and value in kind):
            raise ValueError(f"{where} must be one of {', '.join(kind)}; got {_short(value)}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{where} must be true or false; got {_short(value)}")
        return value
    if kind == "int":
        if not (isinstance(value, int) and not isinstance(value, bool)):
            raise ValueError(f"{where} must be an integer; got {_short(value)}")
        return value
    if kind == "float":
        return real(value, source, key)
    if kind in ("str", "path"):
        if not isinstance(value, str) or (kind == "path" and not value):
            raise ValueError(f"{where} must be a {'file name' if kind == 'path' else 'string'}; got {_short(value)}")
        return value
    if kind == "vector":
        if isinstance(value, str):
            return value
        if isinstance(value, list) and value and all(is_number(v) for v in value):
            return ",".join(repr(real(v, source, key)) for v in value)
        raise ValueError(f'{where} must be a list of numbers such as [0.8, -0.6] or a string "0.8,-0.6"; got {value!r}')
    if kind == "strings":
        if isinstance(value, str):
            return [value]
        if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
            return list(value)
        raise ValueError(f"{where} must be a string or a list of strings; got {_short(value)}")
    raise ValueError(f"config_value: unknown kind {kind!r}; kinds are {OPTION_KINDS} or a tuple of choices")


def read_config(
    path: PathLike, *, flag: str = "--config", command: str, commands: tuple[str, ...], options: Mapping[str, Any]
) -> dict[str, Any]:
    """The options for `scarajax <command>` in a TOML file.

    Keys are option names (dashes or underscores) at the top level or in a table named after
    the command (`[tune]`); a file may hold the tables of several commands, and the command's
    table overrides the top-level keys. `options` maps each option's name to its kind (see
    [`config_value`][]). `ValueError` naming the file and the key for invalid TOML, an unknown
    key (listing the valid ones), a table that is not a command's, a file whose command tables
    do not include this one, or a value of the wrong kind."""
    import tomllib

    source = f"{flag} {os.fspath(path)}"
    text = read_text(path, flag=flag)
    try:
        cfg = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{source}: not valid TOML ({err})") from None
    tables = {k: v for k, v in cfg.items() if isinstance(v, dict) and k.replace("-", "_") not in options}
    for k in tables:
        if k not in commands:
            raise ValueError(
                f"{source}: table [{k}] is not supported; write options as `key = value` at the top level or in a "
                f"table named after a command ({', '.join(f'[{c}]' for c in commands)})"
            )
    if tables and command not in tables and not (set(cfg) - set(tables)):
        raise ValueError(
            f"{source}: holds option tables for {', '.join(f'[{c}]' for c in tables)} only, none for "
            f"`scarajax {command}`; add a [{command}] table or top-level keys"
        )
    merged = {k: v for k, v in cfg.items() if k not in tables}
    table = tables.get(command, {})
    for k, v in table.items():
        if isinstance(v, dict) and k.replace("-", "_") not in options:
            raise ValueError(f"{source}: table [{command}.{k}] is not supported; options are `key = value`")
    merged.update(table)
    out = {}
    for key, value in merged.items():
        name = key.replace("-", "_")
        if name not in options:
            raise ValueError(
                f"{source}: unknown option {key!r} for `scarajax {command}`; valid keys: {', '.join(sorted(options))}"
            )
        out[name] = config_value(value, options[name], source, key)
    return out


def read_log(
    path: PathLike,
    *,
    flag: str = "--data",
    rtol: float | None = None,
    topic: str | None = None,
    joints: tuple[str, str] | None = None,
):
    """A log for identification: [`Dataset.from_csv`][] for `.csv`, [`Dataset.from_npz`][] for
    `.npz`, [`Dataset.from_rosbag`][] (with `topic` and `joints`, which only a bag takes) for a
    ROS 2 bag directory (one with a `metadata.yaml`), an `.mcap` or a `.db3` file, or a ROS 1
    `.bag` file; then checked to be uniformly sampled at a step of at least `MIN_SAMPLE_STEP`.

    A step off the log's median step by more than `rtol` (the package's `UNIFORM_RTOL`) is
    named by its file line (CSV), row (NPZ) or message (bag, 0-based). `ValueError` naming
    `flag` and the file."""
    from .dataset import Dataset
    from .filtering import UNIFORM_RTOL

    rtol = UNIFORM_RTOL if rtol is None else rtol
    name = os.fspath(path)
    source = f"{flag} {name}"
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{source}: no such file")
    suffix = p.suffix.lower()
    bag = p.is_dir() or suffix in (".mcap", ".db3", ".bag")
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        raise ValueError(f"{source}: is a directory, not a file (nor a ROS 2 bag: it has no metadata.yaml)")
    if not bag and (topic is not None or joints is not None):
        raise ValueError(
            f"{source}: --topic and --joints apply only to a ROS bag (a ROS 2 bag directory, .mcap or .db3, or a "
            f"ROS 1 .bag); this is a {suffix or 'suffix-less'} file"
        )
    if bag:
        try:
            ds = Dataset.from_rosbag(path, topic=topic, joints=joints)
        except ImportError as err:
            raise ValueError(f"{source}: {err}") from err

        def where(i: int) -> str:
            return f"message {i}" if topic is None else f"topic {topic!r}, message {i}"
    elif suffix == ".csv":
        ds = Dataset.from_csv(path)
        lines = read_text(path, flag=flag).splitlines()
        n_comments = next((i for i, s in enumerate(lines) if not s.strip().startswith("#")), len(lines))
        first_data_line = n_comments + 2  # 1-based: the comments, the header, then the samples

        def where(i: int) -> str:
            return f"line {first_data_line + i}"
    elif suffix == ".npz":
        ds = Dataset.from_npz(path)

        def where(i: int) -> str:
            return f"key 't', row {i}"
    else:
        raise ValueError(
            f"{source}: expected a .csv or .npz file, a ROS 2 bag (a directory, .mcap or .db3) or a ROS 1 .bag; got "
            f"the suffix {p.suffix or '(none)'!r}"
        )
    t = np.asarray(ds.t, dtype=np.float64)
    steps = np.diff(t)
    h = float(np.median(steps))
    if not h >= MIN_SAMPLE_STEP:
        raise ValueError(
            f"{source}: the time step {h!r} s is too small (below scarajax.files.MIN_SAMPLE_STEP = "
            f"{MIN_SAMPLE_STEP:g} s): are the times in seconds and increasing?"
        )
    tol = rtol * h + 4 * float(np.spacing(np.max(np.abs(t))))
    bad = np.flatnonzero(~(np.abs(steps - h) <= tol))
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(
            f"{source}: {where(i)}: not uniformly sampled: t = {float(t[i])!r} is {float(steps[i - 1])!r} s after "
            f"the previous sample, the log's step is {h!r} s (relative tolerance {rtol:g})"
        )
    return ds


# --------------------------------------------------------------------------------------------
# Writing


def _real_path(path: PathLike) -> str:
    return os.path.realpath(os.path.abspath(os.fspath(path)))


def _same(a: PathLike, b: PathLike) -> bool:
    if _real_path(a) == _real_path(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _inside(path: PathLike, directory: PathLike) -> bool:
    """Whether `path` lies inside the existing directory `directory` (symlinks followed), or is a
    hard link to one of the files directly in it (those of a ROS 2 bag)."""
    d = Path(directory)
    if not d.is_dir():
        return False
    if Path(_real_path(path)).is_relative_to(_real_path(d)):
        return True
    p = Path(path)
    if not p.is_file():
        return False
    return any(f.is_file() and _same(p, f) for f in d.iterdir())


_SUFFIXES = {
    "json": (".json",),
    "mjcf": (".xml", ".mjcf"),
    "urdf": (".urdf", ".xml"),
    "log": (".csv", ".npz", ".mcap"),
    "figure": (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".gif"),
}


def _looks_like(path: Path, kind: str) -> bool:
    """Whether the existing file `path` is of the kind `kind` ("json", "mjcf", "urdf", "log", "figure",
    "text"), so that writing a new one over it replaces a file of the same kind. An empty file
    is of the kind its suffix names (or of any kind without a suffix)."""
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return False
    if not head.strip():  # an empty file loses nothing, if its name is of the kind
        suffixes = _SUFFIXES.get(kind)
        return suffixes is None or path.suffix.lower() in suffixes or not path.suffix
    if kind == "json":
        try:
            json.loads(path.read_bytes().decode("utf-8-sig"))
        except (ValueError, OSError):
            return False
        return True
    if kind == "mjcf":
        return b"<mujoco" in head
    if kind == "urdf":
        return b"<robot" in head
    if kind == "log":
        if path.suffix.lower() == ".npz":
            return head.startswith(b"PK")
        if path.suffix.lower() == ".mcap":
            return head.startswith(b"\x89MCAP")
        text = head.decode("utf-8-sig", errors="replace")
        lines = [s for s in text.splitlines() if not s.strip().startswith("#")]
        cols = {c.strip() for c in lines[0].split(",")} if lines else set()
        return {"t", "q1", "q2", "tau1", "tau2"} <= cols
    if kind == "figure":
        magic = {
            ".png": b"\x89PNG",
            ".pdf": b"%PDF",
            ".svg": b"<",
            ".jpg": b"\xff\xd8",
            ".jpeg": b"\xff\xd8",
            ".gif": b"GIF8",
        }
        m = magic.get(path.suffix.lower())
        return m is None or head.lstrip().startswith(m)
    return True


_KIND_NAMES = {
    "json": "a JSON file",
    "mjcf": "an MJCF model",
    "urdf": "a URDF model",
    "log": "a CSV, NPZ or MCAP log",
    "figure": "a figure",
}


def check_outputs(*, inputs: Mapping[str, PathLike | None], outputs: Mapping[str, tuple[PathLike | None, str]]) -> None:
    """Refuse, with a `ValueError` naming both flags, an output that resolves to an input or to
    another output, or that lies inside an input directory (a ROS 2 bag: a file written there
    changes the bag); refuse an output that is a directory, whose parent directory does not exist
    (kind `"dir"` outputs are directories and may be created), or an existing file that is not
    of the kind that would be written there (see the module docstring).

    `inputs`: flag -> path (`None` skipped); `outputs`: flag -> `(path, kind)`, `kind` one of
    `"json"`, `"mjcf"`, `"urdf"`, `"log"`, `"figure"`, `"dir"`. A flag may name a file inside a directory
    output (`"--out sweep.json"`)."""
    given_in = {k: v for k, v in inputs.items() if v is not None}
    given_out = {k: v for k, v in outputs.items() if v[0] is not None}
    made = {_real_path(p) for p, kind in given_out.values() if kind == "dir"}
    for flag, (path, _) in given_out.items():
        for iflag, ipath in given_in.items():
            if _same(path, ipath):
                raise ValueError(
                    f"{flag} {os.fspath(path)}: is the input {iflag} {os.fspath(ipath)}; refusing to overwrite an input"
                )
            if _inside(path, ipath):
                raise ValueError(
                    f"{flag} {os.fspath(path)}: is inside the input {iflag} {os.fspath(ipath)} (a directory, e.g. a "
                    "ROS 2 bag: writing into it changes the input); give a path outside it"
                )
    items = list(given_out.items())
    for i, (flag, (path, _)) in enumerate(items):
        for flag2, (path2, _) in items[i + 1 :]:
            if _same(path, path2):
                raise ValueError(
                    f"{flag} {os.fspath(path)} and {flag2} {os.fspath(path2)}: the same file; give two names"
                )
    for flag, (path, kind) in given_out.items():
        p = Path(path)
        if kind == "dir":
            if p.exists() and not p.is_dir():
                raise ValueError(f"{flag} {os.fspath(path)}: exists and is not a directory")
            continue
        if p.is_dir():
            raise ValueError(f"{flag} {os.fspath(path)}: is a directory; give a file name")
        creatable = (flag == "--out" and kind == "json") or _real_path(p.parent) in made
        if not p.parent.is_dir() and not creatable:
            raise ValueError(f"{flag} {os.fspath(path)}: the directory {os.fspath(p.parent)} does not exist")
        if p.exists() and not _looks_like(p, kind):
            raise ValueError(
                f"{flag} {os.fspath(path)}: exists and is not {_KIND_NAMES.get(kind, kind)}; refusing to overwrite "
                "it (remove it or choose another name)"
            )


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[str]:
    """A temporary path in the directory of `path`, with the same suffix (writers that choose
    the format by the suffix choose the same one), moved onto `path` by `os.replace` when the
    block ends without an exception and removed otherwise."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=p.suffix)
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # as a plain open() would create it, not mkstemp's 0600
        yield tmp
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_atomic(path: PathLike, data: str | bytes) -> None:
    """Write `data` (text as UTF-8) to `path` atomically (see [`atomic_path`][])."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
