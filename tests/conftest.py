"""Shared fixtures. Tests run in float64 (the library itself never flips this switch).

The command-line runs the tests start in subprocesses keep their compiled programs in a
persistent cache in the user's cache directory (never the repository, never the command
line's own cache), so every subprocess after the first loads instead of compiling. Set
`SCARAJAX_TEST_CACHE=off` to compile everything afresh, or to a directory to use that one.

The test processes themselves compile afresh. With programs loaded from such a cache, a test
process that had run the MuJoCo-log identification tests crashed now and then in native code
(segmentation fault, or abort) while running a loaded identification program, with a second
test process busy beside it: in CI, in a slow-set run, and here in 2 of 22 processes running
those tests two at a time (one crash with a cache shared by both, one with a cache each),
against none of 12 with the cache off. Two pytest workers are always that. Loading also cost
the suite time: 5 min 13 s without it, 7 min 5 s with a warm cache and 6 min 17 s filling an
empty one. The cache is not the only cause: one crash of the same kind came later without it
(a segmentation fault inside XLA while compiling an identification program, in a slow-set run
beside other jobs); its native cause is not known.
"""

import os
from pathlib import Path

import jax  # before the cache's variables below: this process must not read them

_cache = os.environ.get("SCARAJAX_TEST_CACHE", "")
if _cache.lower() != "off":  # for the subprocesses only
    _dir = Path(_cache) if _cache else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "scarajax-tests"
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_dir / "jax"))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
# no test process, and no subprocess without the variables above, turns on the command line's
# own cache (the user's; `main(argv)` called in a test process would otherwise enable it there,
# also a cache the developer's own SCARAJAX_CACHE names); tests that check it set their own
os.environ["SCARAJAX_CACHE"] = "off"

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", None)  # even where jax was imported before this file

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import scarajax as sj  # noqa: E402

N_RANDOM = 50  # random arms x random states per cross-check


def random_states(seed: int, n: int, scale: float = 3.0) -> tuple[np.ndarray, ...]:
    """Random joint angles, velocities and accelerations, shape (n, 2) each."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (n, 2))
    qd = rng.uniform(-scale, scale, (n, 2))
    qdd = rng.uniform(-3 * scale, 3 * scale, (n, 2))
    return q, qd, qdd


@pytest.fixture(scope="session")
def arms() -> list[sj.ArmParams]:
    """The default arm, its horizontal variant, and random arms."""
    batch = sj.random_arm(jax.random.key(0), (N_RANDOM,))
    return [sj.default_arm(), sj.default_arm().replace(g=0.0), *sj.unstack_params(batch)]


@pytest.fixture(scope="session")
def states():
    return random_states(1, N_RANDOM + 2)


def assert_rel_close(actual, desired, rtol, *, err_msg=""):
    """max |actual - desired| <= rtol * max(|desired|), i.e. relative to the quantity's size."""
    actual, desired = np.asarray(actual), np.asarray(desired)
    assert actual.shape == desired.shape, (actual.shape, desired.shape)
    scale = max(float(np.max(np.abs(desired))), np.finfo(float).tiny)
    err = float(np.max(np.abs(actual - desired)))
    assert err <= rtol * scale, f"{err_msg} max abs error {err:.3e} > {rtol:.0e} * {scale:.3e}"


@pytest.fixture
def key():
    return jax.random.key(42)


__all__ = ["assert_rel_close", "random_states", "jnp"]
