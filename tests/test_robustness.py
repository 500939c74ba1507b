"""Monte Carlo robustness: the draws, the payload, chunking, sharding, divergence, the summary.

The Monte Carlo runs are tiny (0.2 s at 1 ms, n = 24) and share compiled chunks where they can:
compiling one chunk takes seconds, running it milliseconds.
"""

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import scarajax as sj
from scarajax import montecarlo
from scarajax.metrics import METRICS, summarize
from scarajax.montecarlo import MonteCarloResult, monte_carlo
from scarajax.uncertainty import UNCERTAIN_FIELDS, Uncertainty, sample_plants, with_payload

# MuJoCo's mass matrix and bias forces are formed by a different recursion: they agree with the
# closed form to rounding, relative to the size of the entries.
_MUJOCO_RTOL = 1e-12
# Per-sample results of runs that differ only in chunking or devices: the same operations on
# every sample, but XLA's CPU code for a batch of another size (per device) may round one
# operation differently (vector loop or remainder), and the closed loop carries that last-bit
# difference along the run. Measured: most samples bit for bit, the others within 1e-13.
_SAME_RUN_RTOL = 1e-12

T1, DT = 0.2, 1e-3
N, CHUNK = 24, 8
ROOT = Path(__file__).resolve().parents[1]


def make_case():
    """The Monte Carlo case shared by this process and the sharded subprocess."""
    nominal = sj.default_arm()
    ref = sj.Quintic(np.zeros(2), np.array([0.6, -0.4]), 0.15)
    Kp, Kd = sj.ComputedTorque.critically_damped(30.0)
    ct = sj.ComputedTorque(ref, nominal, Kp=Kp, Kd=Kd)
    sensor = sj.Sensor(counts_per_rev=2**14, noise_std=2e-4)
    unc = Uncertainty.all(0.2, payload_max=0.5, sensor=sensor)
    kwargs = dict(t1=T1, dt=DT, tolerance=0.05, progress=False)
    return ct, nominal, unc, jax.random.key(7), kwargs


def _assert_samples_equal(a: dict, b: dict, rtol: float = _SAME_RUN_RTOL):
    assert set(a) == set(b)
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.shape == y.shape, k
        if x.dtype == bool:
            np.testing.assert_array_equal(x, y, err_msg=k)
        else:
            np.testing.assert_allclose(x, y, rtol=rtol, atol=0, err_msg=k)


# --------------------------------------------------------------------------------------------
# Draws


def test_draws_reproducible_and_chunk_independent():
    nom = sj.default_arm()
    unc = Uncertainty.all(0.2, payload_max=0.4)
    key = jax.random.key(3)
    a, info = sample_plants(nom, unc, key, 8, return_info=True)
    b = sample_plants(nom, unc, key, 8)
    head = sample_plants(nom, unc, key, 4)
    tail = sample_plants(nom, unc, key, 4, start=4)
    other = sample_plants(nom, unc, jax.random.key(4), 8)
    for f in sj.PHYSICAL_FIELDS:
        x = np.asarray(getattr(a, f))
        assert x.shape == (8,)
        np.testing.assert_array_equal(x, getattr(b, f))
        np.testing.assert_array_equal(x, np.concatenate([getattr(head, f), getattr(tail, f)]))
        if f in UNCERTAIN_FIELDS:
            assert not np.array_equal(x, getattr(other, f)), f
    assert np.all(np.asarray(a.g) == float(nom.g))  # g is not perturbed
    # fields untouched by the payload stay within +-20 % of nominal; the payload is in [0, 0.4]
    for f in ("l1", "l2", "d1", "m1", "I1", "D1", "D2"):
        ratio = np.asarray(getattr(a, f)) / float(getattr(nom, f))
        assert np.all(np.abs(ratio - 1) <= 0.2), f
    mp = np.asarray(info["payload"])
    assert np.all((mp >= 0) & (mp <= 0.4)) and np.ptp(mp) > 0
    assert np.all(np.asarray(sj.params_ok(a)))
    assert not np.any(info["resampled"]) and not np.any(info["clipped"])


def test_normal_draws_resample_or_clip_to_valid_plants():
    nom = sj.default_arm()
    key = jax.random.key(0)
    n = 400
    # a normal factor 1 + 0.8 z is <= 0 with probability ~0.1 per field: many draws need a redraw
    resampled, info = sample_plants(nom, Uncertainty.all(0.8, distribution="normal"), key, n, return_info=True)
    assert np.all(np.asarray(sj.params_ok(resampled)))
    assert 0.3 * n < int(np.sum(info["resampled"])) < n and not np.any(info["clipped"])
    for f in ("l1", "m1", "I2"):
        assert np.all(np.asarray(getattr(resampled, f)) > 0)
    clipped, cinfo = sample_plants(
        nom, Uncertainty.all(0.8, distribution="normal", invalid="clip", min_factor=0.05), key, n, return_info=True
    )
    assert np.all(np.asarray(sj.params_ok(clipped)))
    assert int(np.sum(cinfo["clipped"])) > 0 and not np.any(cinfo["resampled"])
    ratio = np.asarray(clipped.m1) / float(nom.m1)
    assert ratio.min() == pytest.approx(0.05) and np.sum(ratio == ratio.min()) > 1
    assert np.asarray(clipped.d1).min() >= 0
    # the first attempt is the same draw under both policies (where neither redrew nor clipped:
    # a factor in [0.01, 0.05) is valid for the first and clipped by the second's min_factor)
    keep = ~np.asarray(info["resampled"]) & ~np.asarray(cinfo["clipped"])
    assert keep.sum() > 0.1 * n
    np.testing.assert_array_equal(np.asarray(resampled.m2)[keep], np.asarray(clipped.m2)[keep])


def test_normal_draw_statistics():
    nom = sj.default_arm()
    n = 400  # the size (and structure) of the resampling test: the same compiled draw
    p = sample_plants(nom, Uncertainty(m1=0.1, I2=0.05, distribution="normal"), jax.random.key(1), n)
    for f, r in (("m1", 0.1), ("I2", 0.05)):
        ratio = np.asarray(getattr(p, f)) / float(getattr(nom, f))
        # sample mean and standard deviation of n normal draws: 5 standard errors
        assert abs(ratio.mean() - 1) < 5 * r / np.sqrt(n), f
        assert abs(ratio.std() / r - 1) < 5 / np.sqrt(2 * n), f
    np.testing.assert_array_equal(np.asarray(p.m2), float(nom.m2))


# --------------------------------------------------------------------------------------------
# Payload


def _mujoco_with_payload(p: sj.ArmParams, m_payload: float):
    """The exported arm plus a separate point-mass body at the tip of link 2."""
    xml = sj.to_mjcf(p)
    tip = re.search(r'\s*<site name="tip"[^>]*/>', xml).group(0)
    body = (
        f'\n        <body name="payload" pos="{float(p.l2)!r} 0 0">'
        f'<inertial pos="0 0 0" mass="{m_payload!r}" diaginertia="0 0 0"/></body>'
    )
    assert xml.count(tip) == 1
    return mujoco.MjModel.from_xml_string(xml.replace(tip, tip + body))


@jax.jit
def _terms(p, q, qd):
    return sj.mass_matrix(p, q), sj.coriolis_centrifugal(p, q, qd) + sj.gravity_torque(p, q), sj.friction_torque(p, qd)


def test_payload_folding_matches_mujoco_with_a_tip_body():
    arms = [sj.default_arm(), *sj.unstack_params(sj.random_arm(jax.random.key(5), (4,)))]
    rng = np.random.default_rng(0)
    for p in arms:
        mp = float(rng.uniform(0.1, 3.0))
        folded = with_payload(p, mp)
        m = _mujoco_with_payload(p, mp)
        d = mujoco.MjData(m)
        for _ in range(3):
            q, qd = rng.uniform(-np.pi, np.pi, 2), rng.uniform(-3, 3, 2)
            d.qpos[:], d.qvel[:] = q, qd
            mujoco.mj_forward(m, d)
            M = np.zeros((2, 2))
            mujoco.mj_fullM(m, d, M)
            M_ours, bias, friction = (np.asarray(x) for x in _terms(folded, q, qd))
            np.testing.assert_allclose(M_ours, M, rtol=0, atol=_MUJOCO_RTOL * np.abs(M).max())
            np.testing.assert_allclose(bias, d.qfrc_bias, rtol=0, atol=_MUJOCO_RTOL * max(1.0, np.abs(bias).max()))
            np.testing.assert_allclose(-friction, d.qfrc_passive, rtol=1e-14)


def test_payload_folding_closed_form():
    p = sj.default_arm()
    mp = 0.8
    f = with_payload(p, mp)
    m2, d2, I2, l1, l2 = (float(getattr(p, k)) for k in ("m2", "d2", "I2", "l1", "l2"))
    # mass, first and second moment of link 2 + point mass about joint 2
    assert float(f.m2) == pytest.approx(m2 + mp, rel=1e-15)
    assert float(f.m2 * f.d2) == pytest.approx(m2 * d2 + mp * l2, rel=1e-15)
    assert float(f.m2 * f.d2**2 + f.I2) == pytest.approx(m2 * d2**2 + I2 + mp * l2**2, rel=1e-14)
    a, a0 = np.asarray(sj.base_parameters(f)), np.asarray(sj.base_parameters(p))
    np.testing.assert_allclose(a[0], a0[0] + mp * l1 * l2, rtol=1e-14)  # M12
    np.testing.assert_allclose(a[2], a0[2] + mp * l2**2, rtol=1e-14)  # m22
    np.testing.assert_allclose(a[1], a0[1] + mp * (l1**2 + l2**2), rtol=1e-14)  # m11
    np.testing.assert_allclose(a[6], a0[6] + mp * l2 * float(p.g), rtol=1e-14)  # g2
    # no payload: the same arm bit for bit; batched payloads broadcast
    for k in sj.PHYSICAL_FIELDS:
        assert float(getattr(with_payload(p, 0.0), k)) == float(getattr(p, k))
    batch = with_payload(p, jnp.array([0.0, 0.8]))
    assert float(batch.m2[1]) == float(f.m2) and float(batch.I2[0]) == I2
    with pytest.raises(ValueError, match="m_payload"):
        with_payload(p, -0.1)


def test_uncertainty_validation():
    with pytest.raises(ValueError, match="m2"):
        Uncertainty(m2=-0.1)
    with pytest.raises(ValueError, match="payload_max"):
        Uncertainty(payload_max=-1.0)
    with pytest.raises(ValueError, match="distribution"):
        Uncertainty(distribution="cauchy")
    with pytest.raises(ValueError, match="invalid"):
        Uncertainty(invalid="ignore")
    with pytest.raises(ValueError, match="fields"):
        Uncertainty.all(0.1, fields=("m3",))
    with pytest.raises(ValueError, match="sensor"):
        Uncertainty(sensor="encoder")
    u = Uncertainty.all(0.1, fields=("m1", "m2"), payload_max=0.2)
    assert float(u.m1) == 0.1 and float(u.I1) == 0.0
    assert json.loads(json.dumps(u.as_dict()))["payload_max"] == 0.2


# --------------------------------------------------------------------------------------------
# Monte Carlo


_SHARDED_SCRIPT = """
import jax
jax.config.update("jax_enable_x64", True)
import importlib.util, json, sys
import numpy as np
spec = importlib.util.spec_from_file_location("case", sys.argv[1])
case = importlib.util.module_from_spec(spec)
spec.loader.exec_module(case)
assert len(jax.devices()) == 4, jax.devices()
ct, nom, unc, key, kw = case.make_case()
res = case.monte_carlo(ct, nom, unc, case.N, key, chunk_size=case.CHUNK, **kw)
np.savez(sys.argv[2], **res.samples)
json.dump(dict(summary=res.summary, config=res.config), open(sys.argv[3], "w"))
"""


@pytest.fixture(scope="module")
def sharded_run(tmp_path_factory):
    """The shared case on 4 host-platform devices, in a subprocess (started now, awaited by its test)."""
    tmp = tmp_path_factory.mktemp("sharded")
    script = tmp / "sharded.py"
    script.write_text(textwrap.dedent(_SHARDED_SCRIPT))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    npz, js = tmp / "samples.npz", tmp / "summary.json"
    cmd = [sys.executable, str(script), __file__, str(npz), str(js)]
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    yield proc, npz, js
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


@pytest.fixture(scope="module")
def mc_chunked(sharded_run):
    """The shared case in 3 chunks of 8, its chunk function traced exactly once."""
    ct, nom, unc, key, kw = make_case()
    traces = []

    def counted(*args):
        traces.append(1)
        return impl(*args)

    impl = montecarlo._chunk_impl
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(montecarlo, "_chunk_impl", eqx.debug.assert_max_traces(counted, max_traces=1))
        res = monte_carlo(ct, nom, unc, N, key, chunk_size=CHUNK, **kw)
    return res, len(traces)


def test_monte_carlo_compiles_once_across_chunks(mc_chunked):
    res, n_traces = mc_chunked
    assert res.config["n_chunks"] == 3 and res.config["chunk_size"] == CHUNK
    assert n_traces == 1


def test_monte_carlo_results_and_summary(mc_chunked):
    res, _ = mc_chunked
    assert isinstance(res, MonteCarloResult) and res.n == N
    s = res.samples
    for k in (*METRICS, "diverged", "solver_ok", "success", "payload", "resampled", "clipped"):
        assert s[k].shape == (N,), k
    for k in METRICS:
        assert np.all(np.isfinite(s[k])) and np.all(s[k] >= 0), k
        assert np.ptp(s[k]) > 0, k  # the plants differ
    assert np.all(s["max_error"] >= s["rms_error"]) and np.all(s["max_error"] >= s["final_error"])
    assert not s["diverged"].any() and s["solver_ok"].all()
    # the payloads are those of sample_plants with the same key: the same draws
    ct, nom, unc, key, kw = make_case()
    _, info = sample_plants(nom, unc, key, N, return_info=True)
    np.testing.assert_array_equal(s["payload"], np.asarray(info["payload"]))
    summ = res.summary
    assert summ["n"] == N and summ["n_diverged"] == 0 and summ["metrics_n"] == N
    np.testing.assert_allclose(summ["success_rate"], np.mean(s["final_error"] < kw["tolerance"]))
    split = float(np.median(s["final_error"]))  # a tolerance inside the spread splits the case
    assert 0 < summarize(s, tolerance=split)["success_rate"] < 1
    for k in METRICS:
        st = summ["metrics"][k]
        np.testing.assert_allclose(st["mean"], s[k].mean(), rtol=1e-14)
        np.testing.assert_allclose(st["q95"], np.quantile(s[k], 0.95), rtol=1e-14)
        assert st["min"] <= st["q5"] <= st["q50"] <= st["q95"] <= st["q99"] <= st["max"] == s[k].max()
    d = json.loads(json.dumps(res.as_dict(samples=True)))
    assert d["summary"]["n"] == N and len(d["samples"]["rms_error"]) == N
    assert d["config"]["uncertainty"]["sensor"]["noise_std"] == 2e-4
    assert "samples" not in res.as_dict()


def test_monte_carlo_chunked_equals_unchunked(mc_chunked):
    res, _ = mc_chunked
    ct, nom, unc, key, kw = make_case()
    whole = monte_carlo(ct, nom, unc, N, key, chunk_size=N, **kw)
    assert whole.config["n_chunks"] == 1
    _assert_samples_equal(res.samples, whole.samples)
    # fewer samples: the first ones are the same (a padded last chunk, same compiled shape)
    part = monte_carlo(ct, nom, unc, N - 5, key, chunk_size=CHUNK, **kw)
    _assert_samples_equal({k: v[: N - 5] for k, v in res.samples.items()}, part.samples)


def test_monte_carlo_progress_bar(mc_chunked, capsys):
    res, _ = mc_chunked
    ct, nom, unc, key, kw = make_case()
    # compiled already; the memory analysis shares that compilation
    again = monte_carlo(ct, nom, unc, N, key, chunk_size=CHUNK, memory_analysis=True, **dict(kw, progress=True))
    err = capsys.readouterr().err
    assert "3/3 chunks" in err and f"{N}/{N} samples" in err
    _assert_samples_equal(res.samples, again.samples, rtol=0)
    mem = again.resources["xla_chunk_memory"]
    assert mem["temp_size_in_bytes"] > 0 and mem["argument_size_in_bytes"] > 0
    assert again.resources["per_sample_host_bytes"] >= N * (8 * len(METRICS) + 2)


def _assert_nested_close(a, b, rtol, path=""):
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _assert_nested_close(a[k], b[k], rtol, f"{path}.{k}")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=rtol, abs=0), path
    else:
        assert a == b, path


def test_monte_carlo_sharded_equals_unsharded(mc_chunked, sharded_run):
    """The same call on 4 (host-platform) devices: every chunk's batch sharded 2 per device."""
    res, _ = mc_chunked
    proc, npz, js = sharded_run
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-4000:]
    sharded = dict(np.load(npz))
    out = json.loads(js.read_text())
    assert out["config"]["devices"] == 4 and out["config"]["chunk_size"] == CHUNK
    _assert_samples_equal(res.samples, sharded)
    # the summaries: the same statistics of per-sample values equal to rounding
    _assert_nested_close(out["summary"], json.loads(json.dumps(res.as_dict()["summary"])), _SAME_RUN_RTOL)


_TWO_PROCESS_SCRIPT = """
import sys
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_collectives_implementation", "gloo")
pid, port = int(sys.argv[2]), sys.argv[3]
jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=2, process_id=pid)
import importlib.util
import numpy as np
spec = importlib.util.spec_from_file_location("case", sys.argv[1])
case = importlib.util.module_from_spec(spec)
spec.loader.exec_module(case)
assert jax.process_count() == 2 and len(jax.devices()) == 4 and len(jax.local_devices()) == 2
ct, nom, unc, key, kw = case.make_case()
res = case.monte_carlo(ct, nom, unc, case.N, key, chunk_size=case.CHUNK, **kw)
assert res.config["processes"] == 2 and res.config["devices"] == 4
np.savez(sys.argv[4], **res.samples)
"""


@pytest.mark.slow
def test_monte_carlo_two_processes(mc_chunked, tmp_path):
    """The multi-host path on one machine: two processes (jax.distributed, gloo collectives on
    CPU) of two devices each run the same call; each ends with all the per-sample results."""
    import socket

    res, _ = mc_chunked
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = str(s.getsockname()[1])
    script = tmp_path / "two.py"
    script.write_text(textwrap.dedent(_TWO_PROCESS_SCRIPT))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    outs = [tmp_path / f"p{i}.npz" for i in range(2)]
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), __file__, str(i), port, str(outs[i])],
            env=env,
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-4000:]
    a, b = (dict(np.load(o)) for o in outs)
    _assert_samples_equal(a, b, rtol=0)
    _assert_samples_equal(res.samples, a)


def test_monte_carlo_diverged_member_is_flagged_and_others_intact():
    """Given plants, one with a thousandth of the nominal inertia: computed torque with the
    nominal model is then a ~1000x high-gain loop, unstable at this step."""
    nom = sj.default_arm()
    ref = sj.Quintic(np.zeros(2), np.array([0.6, -0.4]), 0.15)
    Kp, Kd = sj.ComputedTorque.critically_damped(30.0)
    # two gain sets of one law: stacked into one group, traced once
    controllers = {
        "ct": sj.ComputedTorque(ref, nom, Kp=Kp, Kd=Kd),
        "ct_soft": sj.ComputedTorque(ref, nom, Kp=Kp / 4, Kd=Kd / 2),
    }
    n, bad = 8, 5
    good = sample_plants(nom, Uncertainty.all(0.1), jax.random.key(2), n)
    tiny = {f: float(getattr(nom, f)) * (1e-3 if f in ("m1", "m2", "I1", "I2") else 1.0) for f in sj.PHYSICAL_FIELDS}
    plants = jax.tree.map(lambda x, t: x.at[bad].set(t), good, sj.ArmParams(**tiny))
    kw = dict(t1=T1, dt=DT, chunk_size=4, progress=False, q0=np.zeros(2), qd0=np.zeros(2))
    res = monte_carlo(controllers, nom, None, n, jax.random.key(0), plants=plants, **kw)
    ref_run = monte_carlo(controllers, nom, None, n, jax.random.key(0), plants=good, **kw)  # compiled already
    assert set(res) == set(controllers)
    r, r0 = res["ct"], ref_run["ct"]
    assert r.samples["diverged"].tolist() == [i == bad for i in range(n)]
    assert not r0.samples["diverged"].any()
    others = np.arange(n) != bad
    for k in METRICS:  # a diverged run did not track: NaN, never the error of its first samples
        assert np.all(np.isfinite(r.samples[k][others])) and np.isnan(r.samples[k][bad]), k
    assert np.isfinite(r.samples["t_diverged"][bad]) and np.all(np.isnan(r.samples["t_diverged"][others]))
    _assert_samples_equal({k: v[others] for k, v in r.samples.items()}, {k: v[others] for k, v in r0.samples.items()})
    soft, soft0 = res["ct_soft"].samples, ref_run["ct_soft"].samples
    assert soft["diverged"].tolist() == [i == bad for i in range(n)]
    _assert_samples_equal({k: v[others] for k, v in soft.items()}, {k: v[others] for k, v in soft0.items()})
    assert np.all(soft["rms_error"][others] > r.samples["rms_error"][others])  # softer gains track worse
    assert r.summary["n_diverged"] == 1 and r.summary["metrics_n"] == n - 1
    assert not r.samples["success"][bad]
    np.testing.assert_allclose(r.summary["metrics"]["rms_error"]["max"], r.samples["rms_error"][others].max())
    assert "payload" not in r.samples  # given plants: no draws to report


@pytest.mark.slow
def test_monte_carlo_dict_of_different_controllers():
    """Controllers of different classes share the draws; each equals its own run to rounding."""
    ct, nom, unc, key, kw = make_case()
    pd = sj.GravityPD(sj.SetPoint(np.array([0.6, -0.4])), nom, Kp=200.0, Kd=30.0)
    both = monte_carlo({"ct": ct, "pd": pd}, nom, unc, N, key, chunk_size=CHUNK, **kw)
    alone = monte_carlo(pd, nom, unc, N, key, chunk_size=CHUNK, **kw)
    np.testing.assert_array_equal(both["ct"].samples["payload"], both["pd"].samples["payload"])
    _assert_samples_equal(both["pd"].samples, alone.samples)
    assert not np.allclose(both["ct"].samples["rms_error"], both["pd"].samples["rms_error"])
    assert both["pd"].config["controller"] == "GravityPD"


def test_summary_of_all_diverged_is_json_ready():
    n = 3
    s = {k: np.zeros(n) for k in METRICS}
    s.update(diverged=np.ones(n, bool), solver_ok=np.ones(n, bool))
    summ = summarize(s, tolerance=0.1)
    assert summ["n_diverged"] == n and summ["success_rate"] == 0 and summ["metrics_n"] == 0
    assert summ["metrics"]["rms_error"]["mean"] is None
    json.dumps(summ, allow_nan=False)


class _NoReference(sj.Controller):
    def __call__(self, t, q, qd, z):
        return -q, z


def test_monte_carlo_bad_input():
    ct, nom, unc, key, kw = make_case()
    with pytest.raises(ValueError, match="n must"):
        monte_carlo(ct, nom, unc, 0, key, **kw)
    with pytest.raises(ValueError, match="chunk_size"):
        monte_carlo(ct, nom, unc, 4, key, chunk_size=0, **kw)
    with pytest.raises(ValueError, match="chunk_size"):
        monte_carlo(ct, nom, unc, 4, key, chunk_size=2.5, **kw)
    with pytest.raises(ValueError, match="m1"):
        monte_carlo(ct, nom, Uncertainty(m1=-0.2), 4, key, **kw)
    with pytest.raises(ValueError, match="tolerance"):
        monte_carlo(ct, nom, unc, 4, key, **dict(kw, tolerance=0.0))
    with pytest.raises(ValueError, match="key"):
        monte_carlo(ct, nom, unc, 4, 123, **kw)
    with pytest.raises(ValueError, match="plants"):
        monte_carlo(ct, nom, unc, 4, key, plants=jax.tree.map(lambda x: jnp.stack([x] * 3), nom), **kw)
    with pytest.raises(ValueError, match="nominal"):
        monte_carlo(ct, sj.random_arm(key, (2,)), unc, 4, key, **kw)
    with pytest.raises(ValueError, match="controller"):
        monte_carlo({"a": "pid"}, nom, unc, 4, key, **kw)
    with pytest.raises(ValueError, match="q0"):
        monte_carlo(_NoReference(), nom, unc, 4, key, **kw)
    with pytest.raises(ValueError, match="dt"):
        monte_carlo(ct, nom, unc, 4, key, **dict(kw, dt=-1.0))
    with pytest.raises(ValueError, match="n must"):
        sample_plants(nom, unc, key, -1)
    with pytest.raises(ValueError, match="uncertainty"):
        sample_plants(nom, {"m1": 0.1}, key, 4)


@pytest.mark.slow  # a sampled-data reverse-mode compilation (about 20 s); the default set checks a
# diverged member flagged without touching the others (test_simulation.py, above), its gradient only here
def test_sampled_data_gradient_ignores_a_member_started_with_nan():
    """Sampled-data control (a sensor): a member whose initial velocity is a traced NaN is
    flagged diverged and, masked out of the loss, leaves the shared gains' gradient finite and
    equal to that with the member diverging another way (its measured velocity was NaN and
    reached the controller's backward pass)."""
    import equinox as eqx

    B = 3
    P = sj.random_arm(jax.random.key(1), (B,))
    a1 = sj.base_parameters(jax.tree.map(lambda x: x[0], P))
    ref = sj.Quintic(np.zeros(2), np.array([0.6, -0.4]), 0.25)
    ct = sj.ComputedTorque(ref, a1 * 1.05, Kp=jnp.array([90.0, 70.0]), Kd=jnp.array([18.0, 15.0]))
    q0 = jnp.zeros((B, 2)) + 0.1

    @jax.jit
    def grad(g, qd):
        def loss(g):
            c = eqx.tree_at(lambda c: (c.Kp, c.Kd), ct, (g[:2], g[2:]))
            tr = sj.simulate_batch(
                P, c, q0, qd, in_axes=(0, None, 0, 0), sensor=sj.Sensor(), t1=0.1, dt=1e-3, save_every=10
            )
            return jnp.mean(jnp.where(tr.diverged[:, None, None], 0.0, tr.e) ** 2), tr.diverged

        return jax.grad(loss, has_aux=True)(g)

    g0 = jnp.array([90.0, 70.0, 18.0, 15.0])
    g_nan, div_nan = grad(g0, jnp.zeros((B, 2)).at[1].set(jnp.array([jnp.nan, 0.0])))
    g_big, div_big = grad(g0, jnp.zeros((B, 2)).at[1].set(jnp.array([9.9e3, -9.9e3])))
    assert np.asarray(div_nan).tolist() == np.asarray(div_big).tolist() == [False, True, False]
    assert np.all(np.isfinite(np.asarray(g_nan)))
    np.testing.assert_allclose(g_nan, g_big, rtol=1e-12)
