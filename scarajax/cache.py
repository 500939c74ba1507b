r"""A persistent compilation cache: compiled programs kept on disk, so a second run of the
same computation loads instead of compiling (the command line's start-up is mostly
compilation: `scarajax demo --quick` compiles for most of its minute).

This is JAX's own persistent cache (`jax_compilation_cache_dir`), pointed at a directory of
the user's cache (`$XDG_CACHE_HOME/scarajax/jax`, by default `~/.cache/scarajax/jax`); JAX keys
every entry by the program, the jax/jaxlib versions, the backend and the flags, so a stale
entry is never used. Its keys also hold the directory's absolute path (the directory is
resolved first, so a relative name and an absolute one share entries): a cache copied or
moved elsewhere is not reused. The command line turns it on by default; library users call
[`enable_compilation_cache`][] once, before their first jitted call.

Turn it off with the environment variable `SCARAJAX_CACHE=off` (or the command line's
`scarajax --no-cache ...`); `SCARAJAX_CACHE=DIR` puts it in `DIR` instead.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "SCARAJAX_CACHE"
"""The environment variable: `off` (also `0`, `no`, `false`) disables the cache, a path moves it."""

_OFF = ("off", "0", "no", "false")


def default_cache_dir() -> Path | None:
    """Where the cache goes: `$SCARAJAX_CACHE` if it names a directory, `None` if it says
    `off`, else `$XDG_CACHE_HOME/scarajax/jax` (default `~/.cache/scarajax/jax`)."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() in _OFF:
        return None
    if value:
        return Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(base) if base else Path.home() / ".cache") / "scarajax" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None, *, min_compile_time_s: float = 0.0) -> Path | None:
    """Keep compiled programs that took longer than `min_compile_time_s` (s) to compile in
    `path` (default [`default_cache_dir`][]), and load them in later runs.

    The default keeps every program: a command-line run compiles about a hundred small ones
    (`scarajax simulate` measured here: 104 entries, a few MB), which together cost more than the
    few large ones, so JAX's own default threshold (1 s) would keep almost nothing.

    Returns the directory used (absolute), or `None` when `SCARAJAX_CACHE=off` and no `path` is given
    (nothing is changed then). A directory that cannot be created is a clear `OSError`. Call it
    before the first jitted computation: JAX reads the setting when it first compiles."""
    import jax

    if isinstance(min_compile_time_s, bool) or not isinstance(min_compile_time_s, int | float):
        raise ValueError(f"enable_compilation_cache: min_compile_time_s must be a number; got {min_compile_time_s!r}")
    if not min_compile_time_s >= 0:
        raise ValueError(f"enable_compilation_cache: min_compile_time_s must be >= 0; got {min_compile_time_s!r}")
    where = Path(path).expanduser() if path is not None else default_cache_dir()
    if where is None:
        return None
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        msg = f"enable_compilation_cache: cannot create the cache directory {where}: {err.strerror or err}"
        raise OSError(msg) from None
    # absolute: JAX's keys include the directory as named (through XLA's autotuning-cache option,
    # found in the entries), so "cache" and "/home/me/cache" would not share their programs
    where = where.resolve()
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    return where
