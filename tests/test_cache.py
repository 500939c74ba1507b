"""The persistent compilation cache of the command line and `enable_compilation_cache`."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from scarajax.cache import default_cache_dir, enable_compilation_cache


def test_default_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("SCARAJAX_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "scarajax" / "jax"
    monkeypatch.setenv("SCARAJAX_CACHE", str(tmp_path / "elsewhere"))
    assert default_cache_dir() == tmp_path / "elsewhere"
    for off in ("off", "OFF", "0", "no", "false"):
        monkeypatch.setenv("SCARAJAX_CACHE", off)
        assert default_cache_dir() is None


def test_enable_sets_jax_and_restores(monkeypatch, tmp_path):
    before = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    try:
        monkeypatch.setenv("SCARAJAX_CACHE", "off")
        assert enable_compilation_cache() is None
        assert jax.config.jax_compilation_cache_dir == before[0]  # off: nothing changed
        where = enable_compilation_cache(tmp_path / "c", min_compile_time_s=0.25)
        assert where == tmp_path / "c" and where.is_dir()
        assert jax.config.jax_compilation_cache_dir == str(where)
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.25
        monkeypatch.chdir(tmp_path)
        where = enable_compilation_cache("rel")  # a relative name: kept absolute
        assert where == tmp_path.resolve() / "rel" and jax.config.jax_compilation_cache_dir == str(where)
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])


def test_bad_arguments_are_named(tmp_path):
    with pytest.raises(ValueError, match=r"min_compile_time_s must be >= 0; got -1"):
        enable_compilation_cache(tmp_path, min_compile_time_s=-1)
    with pytest.raises(ValueError, match=r"min_compile_time_s must be a number; got True"):
        enable_compilation_cache(tmp_path, min_compile_time_s=True)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OSError, match=r"cannot create the cache directory .*file/sub"):
        enable_compilation_cache(blocker / "sub")


def _cli(args, home: Path, cwd=None, **env):
    exe = Path(sys.executable).with_name("scarajax")
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "SCARAJAX_"))}
    return subprocess.run(
        [str(exe), *args], capture_output=True, text=True, env={**clean, "HOME": str(home), **env}, timeout=600, cwd=cwd
    )


@pytest.mark.slow
def test_the_command_line_keeps_its_programs_in_the_user_cache(tmp_path):
    """A fresh HOME: the first run fills ~/.cache/scarajax/jax; `--no-cache` and
    `SCARAJAX_CACHE=off` leave it untouched; an unusable cache directory is a note, not a failure."""
    args = ["simulate", "--controller", "gravity_pd", "--t1", "0.05"]
    r = _cli(["--no-cache", *args], tmp_path)
    assert r.returncode == 0, r.stderr
    assert not (tmp_path / ".cache" / "scarajax").exists()
    r = _cli(args, tmp_path, SCARAJAX_CACHE="off")
    assert r.returncode == 0, r.stderr
    assert not (tmp_path / ".cache" / "scarajax").exists()
    r = _cli(args, tmp_path)
    assert r.returncode == 0, r.stderr
    entries = list((tmp_path / ".cache" / "scarajax" / "jax").iterdir())
    assert len(entries) > 5, entries
    # the same directory named relatively: every program loaded, none compiled and added (JAX's
    # keys hold the directory's path, which is resolved first)
    r = _cli(args, tmp_path, cwd=tmp_path, SCARAJAX_CACHE=".cache/scarajax/jax")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / ".cache" / "scarajax" / "jax").iterdir()) == sorted(
        p.name for p in entries
    )
    (tmp_path / "blocked").write_text("x")
    r = _cli(args, tmp_path, SCARAJAX_CACHE=str(tmp_path / "blocked" / "c"))
    assert r.returncode == 0 and "note: no compilation cache" in r.stderr, r.stderr


@pytest.mark.slow  # 10 s
def test_fixed_step_rollouts_carry_no_host_callback():
    """JAX's persistent cache never stores a program with a host callback: a fixed-step
    rollout (continuous, sampled-data, batched; what tuning and Monte Carlo run) has none, so
    a second run loads it. Given a `dt0`, diffrax checks its sign through one at run time."""
    import diffrax
    import jax.numpy as jnp

    import scarajax as sj

    a = sj.base_parameters(sj.random_arm(jax.random.key(4)))
    Kp, Kd = sj.ComputedTorque.critically_damped(5.0)
    c = sj.ComputedTorque(sj.Quintic(jnp.zeros(2), jnp.array([0.8, -0.6]), 0.2), a, Kp=Kp, Kd=Kd)
    z = jnp.zeros(2)
    runs = {
        "continuous": lambda a: sj.simulate(a, c, z, z, t1=0.3, dt=1e-3, save_every=10).q,
        "sampled": lambda a: sj.simulate(a, c, z, z, t1=0.3, dt=1e-3, sensor=sj.Sensor(noise_std=1e-4)).q,
        "batch": lambda a: sj.simulate_batch(jnp.stack([a, 1.1 * a]), c, z, z, t1=0.3, dt=1e-3).q,
        "gradient": jax.grad(lambda a: jnp.sum(sj.simulate(a, c, z, z, t1=0.3, dt=1e-3, save_every=10).q ** 2)),
    }
    for name, f in runs.items():
        assert "callback" not in str(jax.make_jaxpr(f)(a)), name
    # an adaptive controller keeps diffrax's own check (and the program is compiled each run)
    pid = diffrax.PIDController(rtol=1e-6, atol=1e-8)
    f = lambda a: sj.simulate(a, c, z, z, t1=0.3, dt=1e-3, stepsize_controller=pid).q  # noqa: E731
    assert "callback" in str(jax.make_jaxpr(f)(a))


def test_the_held_step_is_a_size_in_both_directions():
    """The fixed-step grid holds its step (`dt0=None`) as a size: a solve backwards in time (as
    `BacksolveAdjoint`'s backward pass runs) takes the same steps as diffrax's own constant step
    with `dt0 = -dt` (a held step flipped by the direction gave one step in all)."""
    import diffrax
    import jax.numpy as jnp

    from scarajax import simulation

    term = diffrax.ODETerm(lambda t, y, args: -y * (1.0 + t))
    for t0, t1 in ((0.0, 1.0), (1.0, 0.0)):
        held = diffrax.diffeqsolve(
            term,
            simulation.RK4(),
            t0,
            t1,
            None,
            jnp.asarray(1.0),
            stepsize_controller=simulation._ConstantSteps(jnp.asarray(0.1)),
            max_steps=20,
        )
        own = diffrax.diffeqsolve(
            term, simulation.RK4(), t0, t1, 0.1 if t1 > t0 else -0.1, jnp.asarray(1.0), max_steps=20
        )
        assert int(held.stats["num_steps"]) == int(own.stats["num_steps"]) == 10, (t0, held.stats["num_steps"])
        assert abs(float(held.ys[-1] - own.ys[-1])) <= 1e-14, (t0, held.ys, own.ys)
