r"""Provenance of a results file: what wrote it, from which inputs, with which software.

Every JSON results file of the command line and the demo carries a `provenance` object made
by [`provenance`][]:

- `command`: the command line (`sys.argv`, or the argument list given to `scarajax.cli.main`);
- `seed`: the PRNG seed;
- `versions`: scarajax, jax, jaxlib, diffrax, equinox, optax, numpy and python;
- `platform`: the operating system, the machine, and JAX's backend and device count;
- `utc`: the time the file was written (ISO 8601, UTC);
- `inputs`: every input file by its flag (`--data`, `--model`, `--gains`, `--config`), with
  its path and the SHA-256 of its bytes (of its files' hashes for a directory, see [`sha256`][]);
- `used`: what the run actually used (the controller, its gains, the model and where it came
  from), so that a results file can be traced without the files it was made from.

The readers of results files (`scarajax.files.read_gains`, `read_model`) read only their own
keys, so a file with a `provenance` object reads as before.
"""

from __future__ import annotations

import datetime
import hashlib
import importlib.metadata
import os
import platform
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .files import jsonable

PathLike = str | os.PathLike

# The packages whose versions a results file records (python is added beside them).
PACKAGES = ("scarajax", "jax", "jaxlib", "diffrax", "equinox", "optax", "numpy")


def sha256(path: PathLike) -> str:
    """The SHA-256 of the bytes of the file `path`, as 64 hexadecimal digits. For a directory
    (a ROS 2 bag is one), the SHA-256 of the list of its files, each as its path relative to the
    directory, a NUL byte, the SHA-256 of its bytes and a newline, sorted by path."""
    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.rglob("*") if f.is_file())
        listing = "".join(f"{f.relative_to(p).as_posix()}\0{sha256(f)}\n" for f in files)
        return hashlib.sha256(listing.encode("utf-8")).hexdigest()
    with open(p, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def versions() -> dict[str, str | None]:
    """The installed versions of `PACKAGES` and of python (`None` for a package not installed)."""
    out: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    out["python"] = platform.python_version()
    return out


def provenance(
    *,
    command: Sequence[str] | None = None,
    seed: int | None = None,
    inputs: Mapping[str, PathLike | None] | None = None,
    used: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The `provenance` object of a results file (see the module docstring), as JSON values.

    **Arguments:**
    - `command`: the command line as a list of words (default `sys.argv`).
    - `seed`: the run's PRNG seed (`None`: the run draws nothing).
    - `inputs`: flag -> path of every file the run read; `None` paths are skipped. A path that
      cannot be read raises `ValueError` naming the flag.
    - `used`: what the run used (gains, model, ...), converted by [`scarajax.files.jsonable`][].
    """
    import jax

    files = {}
    for flag, path in (inputs or {}).items():
        if path is None:
            continue
        try:
            digest = sha256(path)
        except OSError as err:
            raise ValueError(f"provenance: {flag} {os.fspath(path)}: cannot be read ({err.strerror or err})") from None
        files[flag] = dict(path=os.fspath(path), sha256=digest)
    return jsonable(
        dict(
            command=[str(x) for x in (sys.argv if command is None else command)],
            seed=seed,
            versions=versions(),
            platform=dict(
                system=platform.platform(),
                machine=platform.machine(),
                jax_backend=jax.default_backend(),
                jax_devices=jax.device_count(),
            ),
            utc=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            inputs=files,
            used=dict(used or {}),
        )
    )
