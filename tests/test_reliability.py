"""Failure modes found by fuzzing the library: diverged runs reported as failures, batches that
isolate a stiff member, inverse kinematics that says when it is wrong, clear errors for bad
arguments, and draws that do not depend on the precision."""

import json
import os
import subprocess
import sys

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scarajax as sj
from scarajax.metrics import METRICS, summarize, trajectory_metrics
from scarajax.montecarlo import monte_carlo
from scarajax.sweep import sweep

T1, DT = 0.1, 1e-3


def _ct(Kp=100.0, T=0.15):
    nom = sj.default_arm()
    ref = sj.Quintic(np.zeros(2), np.array([0.6, -0.4]), T)
    return sj.ComputedTorque(ref, nom, Kp=jnp.full(2, Kp), Kd=jnp.full(2, 2 * jnp.sqrt(Kp)))


# --------------------------------------------------------------------------------------------
# 1. A diverged run is a failure, never a perfect run


def test_sweep_diverged_points_are_nan_and_flagged():
    """Kp = 1e12 at dt = 1 ms blows up in the first step: the zero error of the first sample
    used to be reported as the run's error."""
    res = sweep(_ct(), sj.default_arm(), {"Kp": [100.0, 1e12, 1e13]}, t1=T1, dt=DT)
    assert res.metrics["diverged"].tolist() == [False, True, True]
    assert np.isfinite(res.values[0]) and res.values[0] > 0
    for k in METRICS:
        assert np.all(np.isnan(res.metrics[k][1:])), k
    assert np.isnan(res.metrics["t_diverged"][0])
    np.testing.assert_allclose(res.metrics["t_diverged"][1:], DT)  # left the bound in the first step
    assert not res.metrics["success"][1:].any()
    assert res.summary["n_diverged"] == 2 and res.summary["n_failed"] == 2
    d = json.loads(json.dumps(res.as_dict(), allow_nan=False))
    assert d["values"][1:] == [None, None] and d["metrics"]["diverged"] == [False, True, True]
    assert d["metrics"]["t_diverged"][0] is None and d["summary"]["n_diverged"] == 2


@pytest.mark.slow
def test_monte_carlo_diverged_sample_is_nan_flagged_and_counted():
    nom = sj.default_arm()
    tiny = nom.replace(m1=nom.m1 * 1e-3, m2=nom.m2 * 1e-3, I1=nom.I1 * 1e-3, I2=nom.I2 * 1e-3)
    plants = sj.stack_params([nom, tiny, nom.replace(m2=3.3)])
    kw = dict(t1=T1, dt=DT, progress=False, q0=np.zeros(2), qd0=np.zeros(2), plants=plants, tolerance=1.0)
    r = monte_carlo(_ct(900.0), nom, None, 3, jax.random.key(0), **kw)
    s = r.samples
    assert s["diverged"].tolist() == [False, True, False]
    for k in METRICS:
        assert np.isnan(s[k][1]) and np.all(np.isfinite(s[k][[0, 2]])), k
    assert np.isfinite(s["t_diverged"][1]) and np.isnan(s["t_diverged"][[0, 2]]).all()
    summ = r.summary
    assert summ["n_diverged"] == 1 and summ["n_failed"] == 1 and summ["metrics_n"] == 2
    assert summ["n_success"] == 2 and summ["success_rate"] == pytest.approx(2 / 3)  # the diverged one failed
    assert summ["metrics"]["rms_error"]["n"] == 2
    np.testing.assert_allclose(summ["metrics"]["rms_error"]["mean"], np.mean(s["rms_error"][[0, 2]]))
    d = json.loads(json.dumps(r.as_dict(samples=True), allow_nan=False))
    assert d["samples"]["rms_error"][1] is None and d["samples"]["diverged"][1] is True


def test_summary_never_averages_a_nan():
    s = {k: np.array([0.1, np.nan, 0.3]) for k in METRICS}
    s.update(diverged=np.array([False, False, True]), solver_ok=np.ones(3, bool))
    summ = summarize(s, tolerance=1.0)
    assert summ["metrics"]["rms_error"]["mean"] == pytest.approx(0.1) and summ["metrics"]["rms_error"]["n"] == 1
    assert summ["n_success"] == 1 and summ["n_diverged"] == 1 and summ["n_failed"] == 1


def test_simulate_refuses_a_nan_initial_state():
    P, c = sj.default_arm(), _ct()
    with pytest.raises(ValueError, match=r"simulate: q0 must be finite; got q0=\[nan, 0.0\]"):
        sj.simulate(P, c, jnp.array([jnp.nan, 0.0]), jnp.zeros(2), t1=T1, dt=DT)
    with pytest.raises(ValueError, match="simulate: qd0 must be finite"):
        sj.simulate(P, c, jnp.zeros(2), jnp.array([0.0, jnp.inf]), t1=T1, dt=DT)
    with pytest.raises(ValueError, match="simulate_batch: q0 must be finite"):
        sj.simulate_batch(
            sj.stack_params([P, P]),
            c,
            jnp.array([[0.0, 0.0], [jnp.nan, 0.0]]),
            jnp.zeros(2),
            in_axes=(0, None, 0, None),
            t1=T1,
            dt=DT,
        )


def test_nan_initial_state_or_target_under_jit_diverges_at_t0():
    P = sj.default_arm()

    @jax.jit
    def run(q0, target):
        c = sj.GravityPD(sj.SetPoint(target), P, Kp=100.0, Kd=20.0)
        tr = sj.simulate(P, c, q0, jnp.zeros(2), t1=T1, dt=DT)
        return tr.diverged, trajectory_metrics(tr)

    good = jnp.array([0.3, 0.2])
    for q0, target in ((jnp.array([jnp.nan, 0.0]), good), (jnp.zeros(2), jnp.array([jnp.nan, 0.2]))):
        diverged, m = run(q0, target)
        assert bool(diverged) and bool(m["diverged"])
        assert float(m["t_diverged"]) == 0.0
        for k in METRICS:
            assert np.isnan(m[k]), k
    diverged, m = run(jnp.zeros(2), good)
    assert not bool(diverged) and float(m["rms_error"]) > 0 and np.isnan(m["t_diverged"])


@pytest.mark.slow  # long: kept in the slow set
def test_metrics_gradient_is_nan_free_for_a_good_run():
    """The NaN of a failed run is a constant of a `where`: a good run's gradient stays finite."""
    tr = sj.simulate(sj.default_arm(), _ct(), jnp.full(2, 0.05), jnp.zeros(2), t1=0.02, dt=DT)

    def rms(scale):
        return trajectory_metrics(eqx.tree_at(lambda t: t.e, tr, tr.e * scale))["rms_error"]

    g = jax.grad(rms)(1.0)
    assert np.isfinite(g) and g != 0


# --------------------------------------------------------------------------------------------
# 2. One stiff member does not corrupt an adaptive-step batch


def _stacked(controllers):
    return jax.tree.map(lambda *x: jnp.stack(x), *controllers)


# Two compilations of the same adaptive run (jitted or not, batched or not) differ by up to
# ~2e-10 rad at rtol = 1e-8: the accept/reject decisions of the step-size controller carry the
# last bits of the error estimate along (measured). A member against its own run uses this.
_ADAPTIVE_TOL = 1e-9


def test_adaptive_batch_isolates_a_stiff_member():
    """One solve over the batch took the error norm over all members: the member with Kp = 1e12
    set everyone's steps and failed them all (member 0 ended 0.55 rad from its own run)."""
    P = sj.default_arm()
    gains = (100.0, 1e12, 400.0)
    batch = _stacked([_ct(k) for k in gains])
    kw = dict(
        t1=0.2,
        dt=1e-3,
        save_every=20,
        solver=diffrax.Tsit5(),
        stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-8),
    )
    q0 = jnp.full(2, 0.05)
    tr = sj.simulate_batch(P, batch, q0, jnp.zeros(2), in_axes=(None, 0, None, None), **kw)
    assert tr.t.shape == (11,) and tr.q.shape == (3, 11, 2)
    # the stiff member is flagged (diverged or failed in the solver), the others are not
    assert tr.ok.tolist() == [True, False, True]
    assert tr.solver_ok.tolist()[::2] == [True, True] and tr.diverged.tolist()[::2] == [False, False]
    mapped = jax.vmap(lambda c: sj.simulate(P, c, q0, jnp.zeros(2), **kw))(batch)
    # two compilations of the same adaptive runs (one program, or vmap's): within the solver's
    # tolerance (rtol 1e-8; measured up to 6e-9 rad/s apart in the velocities)
    for i in (0, 2):
        np.testing.assert_allclose(tr.q[i], mapped.q[i], rtol=0, atol=_ADAPTIVE_TOL)
        np.testing.assert_allclose(tr.qd[i], mapped.qd[i], rtol=1e-7, atol=_ADAPTIVE_TOL)
    alone = sj.simulate(P, _ct(gains[0]), q0, jnp.zeros(2), **kw)
    assert bool(alone.ok)
    np.testing.assert_allclose(tr.q[0], alone.q, rtol=0, atol=_ADAPTIVE_TOL)
    np.testing.assert_array_equal(tr.t, alone.t)


# --------------------------------------------------------------------------------------------
# 3. Inverse kinematics: ok means the tip is on the target


_TIP_TOL = 1e-12  # m: the folded pose at the origin, float64
# ok's tolerance, relative to the reach l1 + l2 (16 sqrt(eps), scarajax.kinematics): the arccos
# form loses ~sqrt(eps) of the angle where its argument nears +-1, at the workspace boundaries
_IK_TOL = 16 * np.sqrt(np.finfo(np.float64).eps)


@pytest.mark.parametrize("ik", [sj.inverse_kinematics, sj.inverse_kinematics_circles])
@pytest.mark.parametrize("elbow", [1, -1])
def test_ik_equal_links_at_the_origin(ik, elbow):
    p = sj.default_arm().replace(l2=0.4)
    q, ok = ik(p, jnp.zeros(2), elbow)
    assert bool(ok)
    np.testing.assert_allclose(sj.forward_kinematics(p, q), [0.0, 0.0], atol=_TIP_TOL)
    assert abs(abs(float(q[1])) - np.pi) < 1e-12  # folded
    if ik is sj.inverse_kinematics:
        np.testing.assert_allclose(q, [0.0, elbow * np.pi], atol=1e-15)  # the documented choice
    _, ok_jit = jax.jit(lambda xy: ik(p, xy, elbow))(jnp.zeros(2))
    assert bool(ok_jit)


@pytest.mark.parametrize("ik", [sj.inverse_kinematics, sj.inverse_kinematics_circles])
def test_ik_ok_only_when_the_tip_is_on_the_target(ik):
    """Under vmap nothing raises: ok must then say whether the returned pose reaches the target."""
    for l2 in (0.3, 0.4):
        p = sj.default_arm().replace(l2=l2)
        k1, k2 = jax.random.split(jax.random.key(0))
        xy = jax.random.uniform(k1, (400, 2), minval=-0.8, maxval=0.8)
        xy = jnp.concatenate([xy, jnp.array([[0.0, 0.0], [0.7, 0.0], [0.0, 0.1], [0.8, 0.0], [1e-9, 0.0]])])
        for elbow in (1, -1):
            q, ok = jax.vmap(lambda x, e=elbow, p=p: ik(p, x, e))(xy)
            tip = jax.vmap(lambda q, p=p: sj.forward_kinematics(p, q))(q)
            miss = np.linalg.norm(np.asarray(tip - xy), axis=-1)
            ok = np.asarray(ok)
            tol = _IK_TOL * (0.4 + l2)
            assert np.all(miss[ok] <= tol), (l2, elbow, miss[ok].max())
            assert np.all(miss[~ok] > tol), (l2, elbow)
            reach = np.asarray(jax.vmap(lambda x, p=p: sj.reachable(p, x))(xy))
            np.testing.assert_array_equal(ok, reach)


@pytest.mark.parametrize("ik", [sj.inverse_kinematics, sj.inverse_kinematics_circles])
def test_ik_elbow_is_checked_even_under_jit(ik):
    p, xy = sj.default_arm(), jnp.array([0.3, 0.2])
    name = ik.__name__
    for bad in (0, 3, 0.5, -2):
        with pytest.raises(ValueError, match=rf"{name}: elbow must be \+1 .* got elbow={bad!r}"):
            ik(p, xy, bad)
        with pytest.raises(ValueError, match=rf"{name}: elbow must be \+1 .* got elbow={bad!r}"):
            eqx.filter_jit(ik)(p, xy, bad)  # a Python number stays static, so it is checked at trace time
    with pytest.raises(ValueError, match="elbow must be .* a scalar"):
        ik(p, xy, jnp.array([1, -1]))
    with pytest.raises(Exception, match=rf"{name}: elbow must be \+1"):  # traced: eqx.error_if at run time
        jax.block_until_ready(jax.jit(ik)(p, xy, 0))
    q, ok = jax.vmap(lambda e: ik(p, xy, e))(jnp.array([1, -1]))  # a traced elbow of +-1 is fine
    assert bool(ok.all()) and float(q[0, 1]) > 0 > float(q[1, 1])


def test_ik_unreachable_under_grad_jacfwd_and_jit_returns_not_ok():
    p, far = sj.default_arm(), jnp.array([3.0, 0.2])
    with pytest.raises(ValueError, match=r"inverse_kinematics: target xy=\[3.0, 0.2\] is unreachable"):
        sj.inverse_kinematics(p, far)

    def theta(xy):
        return sj.inverse_kinematics(p, xy)[0]

    g = jax.grad(lambda xy: theta(xy)[0])(far)
    J, ok_fwd = jax.jacfwd(lambda xy: sj.inverse_kinematics(p, xy), has_aux=True)(far)  # (q, ok): ok is aux
    assert np.all(np.isfinite(g)) and np.all(np.isfinite(J)) and not bool(ok_fwd)
    q, ok = jax.jit(sj.inverse_kinematics)(p, far)
    assert not bool(ok) and np.all(np.isfinite(q))
    # the stretched pose points at the target
    np.testing.assert_allclose(q, [np.arctan2(0.2, 3.0), 0.0], atol=1e-12)


@pytest.mark.slow  # 11 s; the flags themselves are checked by the divergence tests of the default set
def test_failure_reason_says_when_and_why_as_the_metrics_do():
    """One test of a failed run: `failure_reason`'s words and `trajectory_metrics`' flags and
    `t_diverged` agree (a stiff gain, a failed solve, a good run, a passive run)."""
    stiff = sj.simulate(sj.default_arm(), _ct(Kp=1e12), np.zeros(2), np.zeros(2), t1=T1, dt=DT)
    m = trajectory_metrics(stiff)
    assert bool(m["diverged"]) and float(m["t_diverged"]) == pytest.approx(DT)
    assert sj.failure_reason(stiff) == f"diverged at t = {DT:g} s: the state left the bound |q|, |qd| <= 10000"
    good = sj.simulate(sj.default_arm(), _ct(), np.zeros(2), np.zeros(2), t1=T1, dt=DT)
    assert sj.failure_reason(good) is None and not bool(trajectory_metrics(good)["diverged"])
    assert sj.failure_reason(eqx.tree_at(lambda t: t.solver_ok, good, jnp.asarray(False))) == "the ODE solver failed"
    blown = eqx.tree_at(lambda t: t.diverged, good, jnp.asarray(True))
    assert sj.failure_reason(blown).startswith("diverged: the run flagged it, with no saved state beyond")
    tight = sj.simulate(sj.default_arm(), _ct(Kp=400.0), np.zeros(2), np.zeros(2), t1=T1, dt=DT, max_state=0.5)
    assert bool(tight.diverged)  # the bound of the run, not the default one
    assert sj.failure_reason(tight).startswith("diverged: the run flagged it")
    assert sj.failure_reason(tight, max_state=0.5).startswith("diverged at t = ")
    passive = sj.simulate(sj.default_arm(), None, np.zeros(2), np.zeros(2), t1=T1, dt=DT)
    assert sj.failure_reason(passive) is None


# --------------------------------------------------------------------------------------------
# 4. Clear errors instead of tracebacks


@pytest.fixture(scope="module")
def short_log():
    """A 0.3 s computed-torque run at 100 Hz with its exact velocity and acceleration."""
    P = sj.default_arm()
    ref = sj.Quintic(np.zeros(2), np.array([0.6, -0.4]), 0.3)
    c = sj.ComputedTorque(ref, P, Kp=jnp.full(2, 100.0), Kd=jnp.full(2, 20.0))
    tr = sj.simulate(P, c, np.zeros(2), np.zeros(2), t1=0.3, dt=1e-2)
    qdd = jax.vmap(lambda q, qd, tau: sj.forward_dynamics(P, q, qd, tau))(tr.q, tr.qd, tr.tau)
    return sj.Dataset(t=tr.t, q=tr.q, tau=tr.tau, qd=tr.qd, qdd=qdd, torque_hold="sample")


@pytest.mark.parametrize("method", ["gradient", "output_error"])
@pytest.mark.parametrize("steps", [-1, 0, 2.5, True])
def test_identify_refuses_bad_steps(short_log, method, steps):
    with pytest.raises(ValueError, match=rf"identify: steps must be a positive integer .* got steps={steps!r}"):
        sj.identify(short_log, method, steps=steps)


def test_identify_refuses_bad_a0_and_non_datasets(short_log):
    with pytest.raises(
        ValueError, match=r"identify: a0 must be a real vector of the 7 base parameters .* shape \(3,\)"
    ):
        sj.identify(short_log, "gradient", a0=np.ones(3))
    with pytest.raises(ValueError, match=r"identify: a0 must be finite; got a0=\[nan"):
        sj.identify(short_log, "gradient", a0=np.full(7, np.nan))
    with pytest.raises(ValueError, match="a_start must be finite"):
        sj.fit_output_error(short_log, np.full(7, np.inf), dt=1e-2)
    with pytest.raises(TypeError, match="identify: dataset must be a scarajax Dataset .* got dict"):
        sj.identify(dict(t=short_log.t, q=short_log.q, tau=short_log.tau))


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        (dict(window=40), r"fit_output_error: window must be odd and larger than order; got window=40"),
        (dict(segment=2), r"fit_output_error: segment must be an integer >= 3; got segment=2"),
        (dict(order=0), r"fit_output_error: order must be an integer >= 1; got order=0"),
        (dict(torque_hold="foh"), r"fit_output_error: torque_hold must be one of \('zoh', 'sample'\); got 'foh'"),
        (dict(residual_model="pink"), r"fit_output_error: residual_model must be one of .*'pink'"),
        (dict(physical="yes"), r"fit_output_error: physical must be True or False; got 'yes'"),
    ],
)
def test_output_error_settings_are_checked_naming_the_function(short_log, settings, message):
    """The settings of output error are one object, `OutputErrorOptions`, checked once; given
    as keywords, the message names the function they were given to."""
    with pytest.raises(ValueError, match=message):
        sj.fit_output_error(short_log, np.ones(7), dt=1e-2, **settings)
    with pytest.raises(ValueError, match=message.replace("fit_output_error:", "OutputErrorOptions:")):
        sj.OutputErrorOptions(**settings)


def test_output_error_options_or_keywords_not_both(short_log):
    both = r"fit_output_error: give the output-error settings as options=OutputErrorOptions.* not both; got \['steps'\]"
    with pytest.raises(ValueError, match=both):
        sj.fit_output_error(short_log, np.ones(7), dt=1e-2, options=sj.OutputErrorOptions(), steps=3)
    with pytest.raises(TypeError, match=r"fit_output_error: unexpected keyword argument\(s\) \['windw'\]"):
        sj.fit_output_error(short_log, np.ones(7), dt=1e-2, windw=41)
    with pytest.raises(ValueError, match=r"fit_output_error: options must be an OutputErrorOptions; got dict"):
        sj.fit_output_error(short_log, np.ones(7), dt=1e-2, options=dict(steps=3))
    with pytest.raises(ValueError, match=r"identify: segment must be an integer >= 3; got segment=1"):
        sj.identify(short_log, "output_error", segment=1)
    with pytest.raises(ValueError, match=r"fit_output_error: steps must be a positive integer .* got steps=0"):
        sj.fit_output_error(short_log, np.ones(7), dt=1e-2, steps=0)


@pytest.mark.parametrize("order", [7, 9, 11])
def test_a_high_differentiation_order_gets_a_band_or_a_clear_error(short_log, order):
    """`identify --order 9` divided by zero: the band's cap used a window of 7, too short for
    the order (found by the command-line fuzzer)."""
    try:
        band = sj.choose_band(short_log.replace(qd=None, qdd=None), order=order)
    except ValueError as err:
        assert f"order={order}" in str(err)
    else:
        assert band.cutoff is not None and band.cutoff > 0 and band.window > order


def test_identify_refuses_a_log_too_short(short_log):
    three = sj.Dataset(
        t=short_log.t[:3], q=short_log.q[:3], tau=short_log.tau[:3], qd=short_log.qd[:3], qdd=short_log.qdd[:3]
    )
    for kw in ({}, dict(cutoff=None), dict(cutoff=None, variance="pooled")):
        with pytest.raises(ValueError, match="identify: the log has 3 samples; .* needs at least 4"):
            sj.identify(three, torque_hold="sample", **kw)


def test_simulate_argument_errors():
    P, z = sj.default_arm(), np.zeros(2)
    with pytest.raises(
        ValueError, match=r"simulate: tau_max must be a scalar or have shape \(2,\) .* got shape \(3,\)"
    ):
        sj.simulate(P, _ct(), z, z, t1=0.01, dt=DT, tau_max=np.ones(3))
    with pytest.raises(ValueError, match=r"got float64 array of shape \(6,\)"):
        sj.simulate(jnp.ones(6), None, z, z, t1=0.01, dt=DT)
    a = sj.base_parameters(P)
    ints = jnp.round(a * 10).astype(jnp.int32)  # an integer plant vector is cast, as integer q0 is
    np.testing.assert_array_equal(
        sj.simulate(ints, None, z, z, t1=0.01, dt=DT).q, sj.simulate(ints.astype(float), None, z, z, t1=0.01, dt=DT).q
    )


@pytest.mark.parametrize("bad", ["0.4", None, 1 + 2j, object()])
def test_arm_params_refuses_non_numbers(bad):
    with pytest.raises(TypeError, match=r"ArmParams.l1 must be a number or a real array; got"):
        sj.default_arm().replace(l1=bad)
    fields = sj.default_arm().as_dict()
    fields["m2"] = bad
    with pytest.raises(TypeError, match=r"ArmParams.m2 must be a number"):
        sj.ArmParams(**fields)


# --------------------------------------------------------------------------------------------
# 5. One key, the same plants in float32 and float64

_DRAW_SCRIPT = """
import sys
import jax, numpy as np
import scarajax as sj
from scarajax.uncertainty import Uncertainty, sample_plants
assert not jax.config.jax_enable_x64
out = {}
for dist in ("uniform", "normal"):
    u = Uncertainty.all(0.3, distribution=dist, payload_max=0.5)
    plants, info = sample_plants(sj.default_arm(), u, jax.random.key(7), 64, return_info=True)
    assert plants.m2.dtype == np.float32
    for f, v in plants.as_dict().items():
        out[dist + "_" + f] = v
    out[dist + "_payload"] = np.asarray(info["payload"])
np.savez(sys.argv[1], **out)
"""
# float32 rounding of the nominal value times the factor, and of erf_inv in the normal draws
_DRAW_RTOL = 1e-5


def test_same_key_same_plants_with_x64_on_and_off(tmp_path):
    from scarajax.uncertainty import Uncertainty, sample_plants

    out = tmp_path / "f32.npz"
    env = dict(os.environ, JAX_ENABLE_X64="0", JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", _DRAW_SCRIPT, str(out)], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    f32 = dict(np.load(out))
    for dist in ("uniform", "normal"):
        u = Uncertainty.all(0.3, distribution=dist, payload_max=0.5)
        plants, info = sample_plants(sj.default_arm(), u, jax.random.key(7), 64, return_info=True)
        assert plants.m2.dtype == np.float64
        for f, v in plants.as_dict().items():
            np.testing.assert_allclose(v, f32[dist + "_" + f], rtol=_DRAW_RTOL, atol=1e-7, err_msg=f"{dist} {f}")
        np.testing.assert_allclose(info["payload"], f32[dist + "_payload"], rtol=_DRAW_RTOL, atol=1e-7)
        assert np.std(np.asarray(plants.m1)) > 0.05  # the draws do vary


@pytest.mark.slow  # two resolved-acceleration rollouts compiled (about 16 s)
def test_tip_error_on_a_base_parameter_plant_uses_the_controllers_kinematics():
    """A task-space controller run on an identified model (7,): the tip error is measured with
    the controller's own kinematic model, equal to the run on the full arm (same motion)."""
    p = sj.default_arm()
    a = sj.base_parameters(p)
    ref = sj.TaskFromJoint(sj.Quintic(q0=jnp.array([0.3, 0.8]), q1=jnp.array([0.6, 0.5]), T=0.2), p)
    c = sj.ResolvedAcceleration(ref, p, a, Kp=100.0, Kd=20.0)
    q0 = jnp.array([0.32, 0.78])
    on_arm = sj.simulate(p, c, q0, jnp.zeros(2), t1=0.2, dt=1e-3, save_every=10)
    on_model = sj.simulate(a, c, q0, jnp.zeros(2), t1=0.2, dt=1e-3, save_every=10)
    assert np.all(np.isfinite(on_model.e)) and float(np.max(np.abs(on_model.e))) > 1e-4
    np.testing.assert_allclose(on_model.e, on_arm.e, rtol=0, atol=1e-12)
    m = trajectory_metrics(on_model)
    assert not bool(m["diverged"]) and np.isfinite(m["rms_error"])


def test_resume_and_metrics_argument_errors():
    p = sj.default_arm()
    c = _ct()
    sensor = sj.Sensor(counts_per_rev=4096.0)
    # a zero start time given as an array is a zero start time (sampled mode starts at 0)
    tr = sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), t1=0.01, dt=1e-3, sensor=sensor, t0=jnp.asarray(0.0))
    assert float(tr.t[0]) == 0.0
    with pytest.raises(ValueError, match="sampled-data run .* starts at t0 = 0"):
        sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), t1=0.01, dt=1e-3, sensor=sensor, t0=0.5)
    ad = sj.Adaptive(sj.SetPoint(jnp.array([0.3, 0.2])), sj.base_parameters(p), Lambda=5.0, K_D=10.0, Gamma=1.0)
    with pytest.raises(ValueError, match=r"z0 must have the shapes of the controller's init_state \[\(7,\)\]"):
        sj.simulate(p, ad, jnp.zeros(2), jnp.zeros(2), t1=0.01, dt=1e-3, z0=jnp.zeros((3, 7)))
    batch = sj.simulate_batch(sj.random_arm(jax.random.key(0), (2,)), c, jnp.zeros(2), jnp.zeros(2), t1=0.01, dt=1e-3)
    with pytest.raises(ValueError, match="trajectory_metrics: expected one run .* use jax.vmap"):
        trajectory_metrics(batch)


@pytest.mark.slow  # 10 s
def test_sampled_runs_honour_max_steps():
    """max_steps bounds each sample interval's solve: a budget of one adaptive step fails the
    solver (flagged), the default budget does not."""
    import diffrax

    p = sj.default_arm()
    kw = dict(
        t1=0.02,
        dt=5e-3,
        sensor=sj.Sensor(),
        solver=diffrax.Tsit5(),
        stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-14),
    )
    ok = sj.simulate(p, _ct(), jnp.full(2, 0.1), jnp.zeros(2), **kw)
    starved = sj.simulate(p, _ct(), jnp.full(2, 0.1), jnp.zeros(2), max_steps=1, **kw)
    assert bool(ok.solver_ok) and not bool(starved.solver_ok)
