"""`configure_cpu`: one JAX device per core and wider vectors, and `simulate_batch` sharding its
batch over those devices with the numbers of the unsharded run.

The settings take effect only before JAX's first computation, so each case runs in a fresh
subprocess; the refusals run here, where JAX has long been started."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scarajax as sj

ROOT = Path(__file__).resolve().parents[1]
# a shard's compiled loops can differ from the whole batch's in their last bits (remainder
# loops, contraction into FMAs): a few ulp of the states, after 300 steps
_AGREE = 1e-12
W = "--xla_backend_extra_options=-vectorize-memory-check-threshold=100000"

_SCRIPT = """
import json, os, sys
import jax
import scarajax as sj

n = sj.configure_cpu(2)
jax.config.update("jax_enable_x64", True)
import equinox as eqx
import jax.numpy as jnp
import numpy as np

out = dict(n=n, devices=len(jax.devices()), flags=os.environ.get("XLA_FLAGS", ""), wide=sj.cpu.vectorizes_wide_loops())
B = 100
P = sj.random_arm(jax.random.key(0), (B,))
q0 = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (B, 2)))
ref = sj.Quintic(np.zeros(2), np.array([0.8, -0.6]), 0.2)
Kp, Kd = sj.ComputedTorque.critically_damped(20.0)
ct = sj.ComputedTorque(ref, jax.vmap(sj.base_parameters)(P) * 1.05, Kp=Kp, Kd=Kd)
axes = eqx.tree_at(lambda c: c.a_hat, jax.tree.map(lambda _: None, ct), 0, is_leaf=lambda x: x is None)
one = jax.devices()[:1]
kw = dict(in_axes=(0, None, 0, None), t1=0.3, dt=1e-3, save_every=10)  # passive; computed torque: the gradient
a = jax.jit(lambda P, q: sj.simulate_batch(P, None, q, jnp.zeros(2), **kw))(P, q0)
b = jax.jit(lambda P, q: sj.simulate_batch(P, None, q, jnp.zeros(2), devices=one, **kw))(P, q0)
out["passive"] = dict(
    sharded=len(a.q.sharding.device_set), unsharded=len(b.q.sharding.device_set),
    dq=float(jnp.abs(a.q - b.q).max()), dqd=float(jnp.abs(a.qd - b.qd).max()),
    diverged=int(jnp.sum(a.diverged != b.diverged)),
)
if sys.argv[1] == "gradient":  # reverse mode w.r.t. shared gains (broadcast to the batch when sharded)
    def loss(g, devices):
        c = eqx.tree_at(lambda c: (c.Kp, c.Kd), ct, (g[:2], g[2:]))
        tr = sj.simulate_batch(P, c, q0, jnp.zeros(2), in_axes=(0, axes, 0, None), t1=0.2, dt=1e-3, save_every=10,
                               devices=devices)
        return jnp.mean(jnp.sum(tr.e**2, axis=(-1, -2)))
    g0 = jnp.concatenate([Kp, Kd])
    la, ga = jax.jit(jax.value_and_grad(lambda g: loss(g, None)))(g0)
    lb, gb = jax.jit(jax.value_and_grad(lambda g: loss(g, one)))(g0)
    out["grad_rel"] = float(jnp.max(jnp.abs(ga - gb)) / jnp.max(jnp.abs(gb)))
    out["loss_rel"] = float(abs(la - lb) / abs(lb))
    # w.r.t. the reference's end point: a reference stays shared when sharded (its cotangent
    # summed across the devices), the same gradient either way
    def loss_ref(q1, devices):
        c = eqx.tree_at(lambda c: c.reference.q1, ct, q1)
        tr = sj.simulate_batch(P, c, q0, jnp.zeros(2), in_axes=(0, axes, 0, None), t1=0.2, dt=1e-3, save_every=10,
                               devices=devices)
        return jnp.mean(jnp.sum(tr.e**2, axis=(-1, -2)))
    ra = jax.jit(jax.grad(lambda r: loss_ref(r, None)))(ct.reference.q1)
    rb = jax.jit(jax.grad(lambda r: loss_ref(r, one)))(ct.reference.q1)
    out["ref_grad_rel"] = float(jnp.max(jnp.abs(ra - rb)) / jnp.max(jnp.abs(rb)))
listed = sj.simulate_batch(P, None, [0.1, 0.2], (0.0, 0.0), t1=0.02, dt=1e-3)  # shared q0, qd0 as a list, a tuple
alone = sj.simulate_batch(P, None, [0.1, 0.2], (0.0, 0.0), t1=0.02, dt=1e-3, devices=one)
out["listed"] = dict(sharded=len(listed.q.sharding.device_set), dq=float(jnp.abs(listed.q - alone.q).max()))
small = sj.simulate_batch(jax.tree.map(lambda v: v[:10], P), None, q0[:10], jnp.zeros(2),
                          in_axes=(0, None, 0, None), t1=0.05, dt=1e-3)
out["small_sharded"] = len(small.q.sharding.device_set)
try:
    sj.configure_cpu(2)
    out["late"] = "accepted"
except RuntimeError as err:
    out["late"] = str(err)
print(json.dumps(out))
"""


# the fresh processes get their own settings, and do not write programs compiled for several
# devices and other vector widths into the tests' shared compilation cache
_NOT_INHERITED = (
    "XLA_FLAGS",
    "SCARAJAX_CPU",
    "JAX_COMPILATION_CACHE_DIR",
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
)


def _run(env_extra: dict[str, str], mode: str = "plain") -> dict:
    env = {k: v for k, v in os.environ.items() if k not in _NOT_INHERITED}
    env.update(env_extra, JAX_PLATFORMS="cpu")
    r = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(_SCRIPT), mode], env=env, cwd=ROOT, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # a fresh process compiling sharded and unsharded batches (about 20 s); sharded Monte
# Carlo against unsharded stays in the default set (tests/test_robustness.py)
def test_configured_devices_shard_the_batch_with_the_unsharded_numbers():
    out = _run({})
    assert out["n"] == 2 and out["devices"] == 2
    assert "--xla_cpu_prefer_vector_width=512" in out["flags"]
    assert "--xla_cpu_opt_preset" not in out["flags"]  # the fast-compile preset only when asked for
    assert W in out["flags"] and out["wide"] is True
    r = out["passive"]
    assert r["sharded"] == 2 and r["unsharded"] == 1, r
    assert r["dq"] <= _AGREE and r["dqd"] <= _AGREE * 100 and r["diverged"] == 0, r
    assert out["listed"]["sharded"] == 2 and out["listed"]["dq"] <= _AGREE, out["listed"]
    # 10 arms: fewer than MIN_SHARD per device, so not sharded
    assert out["small_sharded"] == 1
    assert "already run a computation" in out["late"]


@pytest.mark.slow  # a fresh process compiling a gradient (~25 s)
def test_gradients_of_a_sharded_batch_are_those_of_the_unsharded_one():
    out = _run({}, "gradient")
    # computed torque with its gains shared (broadcast to the batch when sharded), reverse mode
    assert out["loss_rel"] <= 1e-12 and out["grad_rel"] <= 1e-10, (out["loss_rel"], out["grad_rel"])
    assert out["ref_grad_rel"] <= 1e-10, out["ref_grad_rel"]  # the reference's leaves, kept shared


@pytest.mark.slow  # two more fresh processes (~17 s)
def test_off_and_settings_of_the_callers_own_are_kept():
    out = _run({"SCARAJAX_CPU": "off"})
    assert out["n"] == 1 and out["devices"] == 1 and out["flags"] == "" and out["wide"] is False
    assert out["passive"]["sharded"] == 1  # configure_cpu did nothing, so nothing is sharded
    out = _run({"XLA_FLAGS": "--xla_force_host_platform_device_count=3 --xla_cpu_prefer_vector_width=256"})
    assert out["n"] == 3 and out["devices"] == 3
    # the caller's own device count and vector width kept, the LLVM bound of wide_loops added
    assert out["flags"] == f"--xla_force_host_platform_device_count=3 --xla_cpu_prefer_vector_width=256 {W}"
    assert out["wide"] is True
    # 100 arms over 3 devices: the most devices that divide the batch evenly, 2
    assert out["passive"]["sharded"] == 2 and out["passive"]["dq"] <= _AGREE
    assert out["listed"]["sharded"] == 2  # eager (concrete arrays): an uneven sharding would be refused


def test_refusals_name_the_argument():
    jax.block_until_ready(jnp.ones(1) + 1)  # JAX has computed in this process (whatever ran before)
    with pytest.raises(RuntimeError, match="already run a computation"):
        sj.configure_cpu()  # this process computed long ago
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="devices must be a positive integer"):
            sj.configure_cpu(bad)
    with pytest.raises(ValueError, match="vector_width must be 128, 256, 512 or None; got 300"):
        sj.configure_cpu(vector_width=300)
    for bad in ("yes", 1, None):
        with pytest.raises(ValueError, match=f"fast_compile must be True or False; got {bad!r}"):
            sj.configure_cpu(fast_compile=bad)
        with pytest.raises(ValueError, match=f"wide_loops must be True or False; got {bad!r}"):
            sj.configure_cpu(wide_loops=bad)
    P = sj.random_arm(jax.random.key(0), (4,))
    for bad in ([], ["cpu"], [0]):
        with pytest.raises(ValueError, match="simulate_batch: devices must be a non-empty sequence of jax devices"):
            sj.simulate_batch(P, None, jnp.zeros(2), jnp.zeros(2), t1=0.01, dt=1e-3, devices=bad)
    # one device: nothing to shard over, the run goes on
    tr = sj.simulate_batch(P, None, jnp.zeros(2), jnp.zeros(2), t1=0.01, dt=1e-3, devices=jax.devices()[:1])
    assert np.all(np.isfinite(np.asarray(tr.q)))
    assert sj.cpu.batch_devices() is None  # configure_cpu was not called in this process


def test_the_bound_on_overlap_checks_comes_in_a_flag_of_its_own(monkeypatch):
    """`configure_cpu`'s LLVM option comes as a `--xla_backend_extra_options` flag of its own
    (XLA adds every such flag's options to one set), a caller's own bound is kept, and
    `vectorizes_wide_loops` reads the bound. JAX has long started in this process, so the
    check that refuses a late call is bypassed: only the flags are composed, nothing starts."""
    from scarajax import cpu

    monkeypatch.delenv("SCARAJAX_CPU", raising=False)
    monkeypatch.setattr(cpu, "_configured", cpu._configured)  # restored afterwards
    monkeypatch.setattr(cpu, "_backend_started", lambda jax: False)
    monkeypatch.setattr(jax.config, "update", lambda *a: None)  # the device count stays as it is
    mine = "--xla_backend_extra_options=-foo=1 --x=2"
    for before, after in (("", W), (mine, f"{mine} {W}"), (W.replace("100000", "500"), W.replace("100000", "500"))):
        monkeypatch.setenv("XLA_FLAGS", before)
        cpu.configure_cpu(1, vector_width=None)
        assert os.environ["XLA_FLAGS"] == after, (before, os.environ["XLA_FLAGS"])
        assert cpu.vectorizes_wide_loops() is ("500" not in after)
    monkeypatch.setenv("XLA_FLAGS", "")
    cpu.configure_cpu(1, vector_width=None, wide_loops=False)
    assert os.environ["XLA_FLAGS"] == "" and cpu.vectorizes_wide_loops() is False


@pytest.mark.slow  # 11 s: two fresh processes
def test_the_command_line_configures_its_own_process_only():
    """`scarajax ...` (main() of the program) configures the CPU, with XLA's fast-compile preset
    (a caller's own preset is kept); `main(argv)` called in a process of the caller's (as the
    tests do) leaves that process's settings alone."""
    code = (
        "import os, sys, jax; from scarajax.cli import main; "
        "sys.argv = ['scarajax', 'info', '--json']; rc = main(); "
        "print('DEVICES', rc, jax.device_count()); print('FLAGS', os.environ.get('XLA_FLAGS', ''))"
    )
    env = {k: v for k, v in os.environ.items() if k not in _NOT_INHERITED}
    r = subprocess.run(
        [sys.executable, "-c", code], env=dict(env, JAX_PLATFORMS="cpu"), cwd=ROOT, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.strip().splitlines()
    assert lines[-2] == f"DEVICES 0 {sj.cpu.cores()}"
    assert lines[-1] == (
        f"FLAGS --xla_cpu_prefer_vector_width=512 --xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_COMPILE {W}"
    )
    mine = "--xla_cpu_opt_preset=CPU_OPT_PRESET_DEFAULT"
    r = subprocess.run(
        [sys.executable, "-c", code],
        env=dict(env, JAX_PLATFORMS="cpu", XLA_FLAGS=mine),
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == f"FLAGS {mine} --xla_cpu_prefer_vector_width=512 {W}"
    from scarajax import cli

    assert cli.main(["info", "--json"]) == 0  # in this process: JAX long started, nothing changes
    assert jax.device_count() == 1 and sj.cpu.batch_devices() is None


def test_512_bit_vectors_are_read_from_the_cpu_flags():
    from scarajax.cpu import has_512_bit_vectors

    avx512 = "processor\t: 0\nflags\t\t: fpu sse2 avx avx2 avx512f avx512dq\n"
    avx2 = "processor\t: 0\nflags\t\t: fpu sse2 avx avx2 avx512_bf16_unrelated\n"
    assert has_512_bit_vectors(avx512) and not has_512_bit_vectors(avx2)
    assert not has_512_bit_vectors("")  # no flags line (another system's text)
    from scarajax import simulation

    assert simulation._GROUP == (8 if has_512_bit_vectors() else 4)
