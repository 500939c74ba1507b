"""Identification that is right or says it is not: the cases an outside check measured
(the README chain, a 100 Hz log, a MuJoCo log with a start-up transient, a locked joint, an arm
at rest, float32 and epoch time stamps). Each asserts the claim: the estimate is within its
error bars, or the result carries a warning."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scarajax as sj
from scarajax.cli import main
from scarajax.identification import IdentificationWarning, identify
from scarajax.references import mujoco_log

P = sj.default_arm()
A_TRUE = np.asarray(sj.base_parameters(P))
COVER = 3.0  # standard errors within which an unflagged estimate must fall


def _quiet(ds, method="least_squares", **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        return identify(ds, method, **kw)


def _honest(r, truth):
    """Accurate within COVER standard errors, or flagged."""
    z = np.abs(np.asarray(r.a) - truth) / np.asarray(r.std)
    return bool(r.warnings) or bool(np.all(z <= COVER)), z


def test_readme_chain_identifies_within_half_a_percent(tmp_path, capsys):
    log = tmp_path / "run.csv"
    assert main(["simulate", "--controller", "computed_torque", "--target", "0.8,-0.6", "--log", str(log)]) == 0
    ds = sj.Dataset.from_csv(log)
    assert ds.torque_hold == "sample"  # the log says how its torque was made
    r = _quiet(ds)
    assert np.max(np.abs(np.asarray(r.a) / A_TRUE - 1)) < 0.005, r.a
    ok, z = _honest(r, A_TRUE)
    assert ok, z
    capsys.readouterr()
    assert main(["identify", "--data", str(log)]) == 0
    out = capsys.readouterr().out
    assert "verdict:" in out and "torque convention: sample" in out


@pytest.mark.slow  # long: kept in the slow set
def test_100hz_log_is_right_or_flagged():
    ref = sj.FourierSeries(
        q0=jnp.array([0.3, 0.8]),
        a=jnp.array([[0.4, 0.1], [0.3, -0.2]]),
        b=jnp.array([[0.0, 0.1], [0.2, 0.0]]),
        omega=2.0,
    )
    Kp, Kd = sj.ComputedTorque.critically_damped(10.0)
    ctrl = sj.ComputedTorque(ref, jnp.asarray(A_TRUE), Kp=Kp, Kd=Kd)
    tr = sj.simulate(P, ctrl, ref(0.0).q, ref(0.0).qd, t1=4.0, dt=1e-3, save_every=10)
    ds = sj.measure(tr, jax.random.key(0), counts_per_rev=2**16, torque_noise=0.01)
    assert ds.torque_hold == "sample"
    r = _quiet(ds)
    # was: D1 +30 %, M12 +12.7 % with no warning
    assert np.max(np.abs(np.asarray(r.a) / A_TRUE - 1)[:3]) < 0.02, r.a
    ok, z = _honest(r, A_TRUE)
    assert ok, z


@pytest.mark.slow  # long: kept in the slow set
@pytest.mark.parametrize("transient", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_mujoco_closed_loop_log_is_right_or_flagged(transient):
    p = sj.random_arm(jax.random.key(0))
    ds, truth = mujoco_log(p, duration=10.0, transient=transient, seed=3)
    a_true = np.asarray(truth["a"]) if "a" in truth else np.asarray(sj.base_parameters(p))
    r = _quiet(ds)
    ok, z = _honest(r, a_true)
    assert ok, (z, r.warnings)


@pytest.mark.slow  # long: kept in the slow set
def test_locked_joint_and_rest_name_the_unexcited_directions():
    n = 2000
    t = np.arange(n) * 1e-3
    q1 = 0.5 * np.sin(2 * np.pi * 0.7 * t) + 0.2 * np.sin(2 * np.pi * 1.9 * t)
    q = np.stack([q1, np.full(n, 0.7)], axis=1)
    res = 2 * np.pi / 2**16
    qq = jnp.asarray(np.round(q / res) * res)
    qd = np.gradient(q, t, axis=0)
    qdd = np.gradient(qd, t, axis=0)
    tau = jax.vmap(lambda a, b, c: sj.inverse_dynamics(P, a, b, c))(jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd))
    ds = sj.Dataset(t=t, q=qq, tau=tau, torque_hold="sample")
    with pytest.raises(ValueError, match="do not excite") as err:
        identify(ds)
    assert "D2" in str(err.value)
    # at rest: every dynamic combination is unexcited, only gravity is identified
    q_rest = jnp.tile(jnp.array([[-1.0, 0.3]]), (n, 1))
    tau_rest = jax.vmap(lambda qq: sj.gravity_torque(P, qq))(q_rest)
    rest = sj.Dataset(t=t, q=q_rest, tau=tau_rest, torque_hold="zoh")
    with pytest.raises(ValueError, match="do not excite") as err:
        identify(rest)
    assert str(err.value).count("signal/noise") == 5
    with pytest.warns(UserWarning, match="do not excite"):
        r = identify(rest, on_unidentifiable="warn")
    np.testing.assert_array_equal(np.asarray(r.identifiable), [False] * 5 + [True] * 2)
    assert bool(jnp.all(jnp.isinf(r.std[:5])))
    np.testing.assert_allclose(np.asarray(r.a[5:]), A_TRUE[5:], rtol=1e-8)
    assert not r.trusted


def _short_log():
    ref = sj.FourierSeries(
        q0=jnp.array([0.3, 0.8]),
        a=jnp.array([[0.8, 0.3], [0.9, -0.4]]),
        b=jnp.array([[0.2, 0.3], [0.4, 0.1]]),
        omega=1.5,
    )
    ctrl = sj.ComputedTorque(ref, jnp.asarray(A_TRUE), Kp=jnp.array([100.0, 100.0]), Kd=jnp.array([20.0, 20.0]))
    tr = sj.simulate(P, ctrl, ref(0.0).q, ref(0.0).qd, t1=1.0, dt=1e-3, sensor=sj.Sensor(velocity="exact"))
    return sj.measure(tr, jax.random.key(0), counts_per_rev=None, torque_noise=0.0)


@pytest.mark.slow  # long: kept in the slow set
def test_output_error_accepts_epoch_time_stamps():
    ds = _short_log()
    epoch = ds.replace(t=np.asarray(ds.t) + 1.7e9)
    r = _quiet(epoch, "output_error", steps=4)
    assert np.max(np.abs(np.asarray(r.a) / A_TRUE - 1)) < 1e-3


@pytest.mark.slow  # long: kept in the slow set
def test_output_error_accepts_float32_logs():
    ds = _short_log()
    f32 = sj.Dataset(
        t=np.asarray(ds.t, np.float32),
        q=np.asarray(ds.q, np.float32),
        tau=np.asarray(ds.tau, np.float32),
        torque_hold="zoh",
    )
    r = _quiet(f32, "output_error", steps=4)
    assert np.all(np.isfinite(np.asarray(r.a)))
    assert np.max(np.abs(np.asarray(r.a) / A_TRUE - 1)) < 0.05


def test_absurd_torque_is_refused(tmp_path):
    ds = _short_log()
    path = tmp_path / "log.csv"
    ds.to_csv(path)
    lines = path.read_text().splitlines()
    cells = lines[5].split(",")
    cells[3] = "1e300"
    lines[5] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"line 6.*tau1"):
        sj.Dataset.from_csv(path)


def _exc_log(t1=4.0, **measure_kw):
    ref = sj.FourierSeries(
        q0=jnp.array([0.3, 0.8]),
        a=jnp.array([[0.8, 0.3], [0.9, -0.4]]),
        b=jnp.array([[0.2, 0.3], [0.4, 0.1]]),
        omega=1.5,
    )
    ctrl = sj.ComputedTorque(ref, jnp.asarray(A_TRUE) * 1.1, Kp=jnp.array([100.0, 100.0]), Kd=jnp.array([20.0, 20.0]))
    tr = sj.simulate(P, ctrl, ref(0.0).q, ref(0.0).qd, t1=t1, dt=1e-3, sensor=sj.Sensor(velocity="exact"))
    return sj.measure(tr, jax.random.key(1), **measure_kw)


@pytest.mark.slow  # long: kept in the slow set
def test_a_log_that_does_not_say_its_convention_is_flagged():
    ds = _exc_log(counts_per_rev=2**16, torque_noise=0.01)
    assert ds.torque_hold == "zoh"
    unknown = ds.replace(torque_hold=None)
    with pytest.warns(IdentificationWarning, match="does not say"):
        r = identify(unknown)
    assert not r.trusted and r.info["torque_hold_assumed"]


@pytest.mark.slow  # long: kept in the slow set
def test_an_unlogged_disturbance_is_located_in_time():
    ds = _exc_log(counts_per_rev=2**16, torque_noise=0.01)
    t = np.asarray(ds.t)
    tau = np.asarray(ds.tau).copy()
    tau[(t >= 2.0) & (t < 2.5), 1] += 2.0  # the log's torque is 2 N m off for half a second
    r = _quiet(ds.replace(tau=tau))
    assert not r.trusted
    spans = [(j, t0, t1) for j, t0, t1, _ in r.info["over_floor"]]
    assert any(j == 1 and 1.8 <= t0 <= 2.2 and 2.3 <= t1 <= 2.8 for j, t0, t1 in spans), spans
    assert any("t = " in w and "noise floor" in w for w in r.warnings)


@pytest.mark.slow  # long: kept in the slow set
def test_saturated_torque_is_flagged():
    ds = _exc_log(counts_per_rev=2**16, torque_noise=0.0)
    tau = np.asarray(ds.tau).copy()
    lim = 0.8 * np.max(np.abs(tau[:, 0]))
    tau[:, 0] = np.clip(tau[:, 0], -lim, lim)
    r = _quiet(ds.replace(tau=tau))
    assert any("saturation" in w for w in r.warnings), r.warnings


# calibration on MuJoCo logs: would the error bars have covered the truth? 20 seeds of one run,
# each with its own encoder offset and torque noise; 2-sigma coverage of a calibrated std is
# 95 %, and with 20 seeds below 80 % happens with probability < 3e-3 (the README's table,
# from experiments/identification_coverage.py, has 100-150 seeds per cell)
N_CAL = 20
MIN_COVERAGE = 0.8


@pytest.mark.slow  # 20 identifications of 10 s logs (about 45 s, the default set's longest case); the
# default set keeps the README chain within 3 standard errors or flagged (above) and the noise
# levels the covariance stands on, on a closed-loop MuJoCo log (tests/test_identification_noise.py)
def test_least_squares_error_bars_cover_the_truth_on_mujoco_logs():
    p = sj.random_arm(jax.random.key(0))
    a_true = np.asarray(sj.base_parameters(p))
    _, truth = mujoco_log(p, duration=10.0, transient=True, seed=0, counts_per_rev=2**16, torque_noise=0.0)
    delta = 2 * np.pi / 2**16
    rng = np.random.default_rng(0)
    est, std = [], []
    for _ in range(N_CAL):
        off = rng.uniform(0, delta, 2)
        q = delta * np.round((truth["q"] + off) / delta) - off
        tau = truth["tau"] + 0.01 * np.sqrt(np.mean(truth["tau"] ** 2, 0)) * rng.standard_normal(truth["tau"].shape)
        r = _quiet(sj.Dataset(t=truth["t"], q=q, tau=tau, torque_hold="zoh"))
        est.append(np.asarray(r.a))
        std.append(np.asarray(r.std))
    est, std = np.array(est), np.array(std)
    coverage = np.mean(np.abs(est - a_true) <= 2 * std, axis=0)
    assert np.all(coverage >= MIN_COVERAGE), coverage
    # and the error bars are not inflated either: the spread is at least half the reported std
    assert np.all(est.std(axis=0, ddof=1) >= 0.5 * np.median(std, axis=0)), (est.std(0), np.median(std, 0))
