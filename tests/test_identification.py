"""Identification: least squares, gradient and output-error fitting, sequential tests,
excitation design, and a log produced by MuJoCo (an engine no one here wrote)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scarajax as sj
from scarajax.equation_error import choose_band
from scarajax.excitation import optimize_excitation, random_excitation, regressor_condition
from scarajax.identification import fit_least_squares, identify
from scarajax.params import consistent_from_theta, theta_from_consistent
from scarajax.references import mujoco_model

P = sj.default_arm()
A_TRUE = sj.base_parameters(P)
REF = sj.FourierSeries(
    q0=jnp.array([0.3, 0.8]),
    a=jnp.array([[0.8, 0.3], [0.9, -0.4]]),
    b=jnp.array([[0.2, 0.3], [0.4, 0.1]]),
    omega=1.5,
)


def _log(t1=3.0, plant=P):
    ctrl = sj.ComputedTorque(REF, A_TRUE, Kp=jnp.array([100.0, 100.0]), Kd=jnp.array([20.0, 20.0]))
    tr = jax.jit(
        lambda p: sj.simulate(p, ctrl, REF(0.0).q, REF(0.0).qd, t1=t1, dt=1e-3, sensor=sj.Sensor(velocity="exact"))
    )(plant)
    qdd = jax.vmap(lambda q, qd, tau: sj.forward_dynamics(plant, q, qd, tau))(tr.q, tr.qd, tr.tau)
    return tr, sj.Dataset(t=tr.t, q=tr.q, tau=tr.tau, qd=tr.qd, qdd=qdd)


@pytest.fixture(scope="module")
def clean():
    return _log()


def rel_err(a):
    return float(jnp.max(jnp.abs((a - A_TRUE) / A_TRUE)))


def test_least_squares_is_exact_on_noise_free_data(clean):
    r = identify(clean[1], "least_squares")
    assert rel_err(r.a) < 1e-10
    assert bool(r.consistent) and bool(r.identifiable.all())
    assert float(r.condition_number) > 1 and bool(jnp.all(jnp.isfinite(r.std)))
    assert float(r.residual_rms.max()) < 1e-9


def test_gradient_fitting_reaches_the_least_squares_answer(clean):
    ls = identify(clean[1], "least_squares")
    gr = identify(clean[1], "gradient")
    assert float(gr.info["loss"][0]) > 1e3 * float(gr.info["loss"][-1])  # it really optimized
    np.testing.assert_allclose(gr.a, ls.a, rtol=1e-8)
    ph = identify(clean[1], "gradient", physical=True)
    np.testing.assert_allclose(ph.a, ls.a, rtol=1e-6)


@pytest.mark.slow  # long: kept in the slow set
def test_output_error_recovers_a_from_a_short_clean_log():
    _, ds = _log(t1=1.0)
    noisy_start = A_TRUE * jnp.array([1.2, 0.8, 1.15, 0.7, 1.3, 0.9, 1.1])
    r = identify(ds.replace(qd=None, qdd=None), "output_error", a0=noisy_start, segment=250, steps=50, window=21)
    assert rel_err(r.a) < 1e-6, r.a
    assert float(r.residual_rms.max()) < 1e-8


@pytest.mark.slow  # long: kept in the slow set
def test_least_squares_with_filtered_derivatives_from_measured_log(clean):
    tr, _ = clean
    ds = sj.measure(tr, jax.random.key(0), counts_per_rev=2**16, torque_noise=0.0)
    r = identify(ds, "least_squares")
    assert rel_err(r.a) < 0.005
    np.testing.assert_allclose(fit_least_squares(ds), r.a, rtol=1e-10)


@pytest.mark.slow  # long: kept in the slow set
def test_vmapped_fit_over_noise_seeds(clean):
    tr, _ = clean
    keys = jax.random.split(jax.random.key(1), 4)
    band = choose_band(sj.measure(tr, keys[0], torque_noise=0.01))  # one band for the batch
    est = jax.jit(jax.vmap(lambda k: fit_least_squares(sj.measure(tr, k, torque_noise=0.01), band=band)))(keys)
    assert est.shape == (4, 7)
    assert float(jnp.max(jnp.abs(est - A_TRUE) / jnp.abs(A_TRUE))) < 0.1
    assert float(jnp.abs(est[0] - est[1]).max()) > 0  # different noise, different estimates


# Half a sample of lag between the held torque and the filtered motion biases the friction
# by about -m w^2 dt / 2: for this heavy arm (m11 = 5, m22 = 0.54, D = 0.2) and the 1.5-3 rad/s
# harmonics of REF, about 6 % of D1 and 4.5 % of D2. A quintic Savitzky-Golay fit keeps the
# filter's own error far below that (measured: 4e-5), so what the centring leaves is small.
LAG_BIAS_SEEN = (0.05, 0.03)
ALIGNED_TOL = 2e-4


@pytest.mark.slow  # long: kept in the slow set
def test_centred_torque_removes_the_half_sample_friction_bias():
    p = P.replace(m1=P.m1 * 6, m2=P.m2 * 6, I1=P.I1 * 6, I2=P.I2 * 6, D1=0.2, D2=0.2)
    a_true = np.asarray(sj.base_parameters(p))
    tr, exact_log = _log(plant=p)
    ds = sj.measure(tr, jax.random.key(0), counts_per_rev=None, torque_noise=0.0)  # exact samples
    raw = identify(ds, window=31, order=5, torque_hold="sample")
    centred = identify(ds, window=31, order=5)  # torque_hold="zoh", the default
    err_raw = np.asarray(raw.a) / a_true - 1
    err_centred = np.abs(np.asarray(centred.a) / a_true - 1)
    # without the centring the friction is too low, by the predicted order
    assert err_raw[3] < -LAG_BIAS_SEEN[0] and err_raw[4] < -LAG_BIAS_SEEN[1], err_raw
    assert err_centred.max() < ALIGNED_TOL, err_centred
    band = choose_band(ds, window=31, order=5)
    np.testing.assert_allclose(fit_least_squares(ds, band=band, torque_hold="zoh"), centred.a, rtol=1e-10)
    # a log's own qd, qdd are instantaneous values: paired with tau_k, not centred
    assert float(np.max(np.abs(np.asarray(identify(exact_log).a) / a_true - 1))) < 1e-9


# Standard errors against the spread over noise seeds: 48 seeds give the empirical std to
# about 10 %, so a correct prediction lands within 0.75-1.35 of it.
N_SEEDS = 48
STD_RATIO = (0.75, 1.35)


@pytest.mark.slow  # long: kept in the slow set
def test_standard_errors_match_the_spread_over_noise_seeds(clean):
    """1 % torque noise is 1 % of each joint's RMS torque, so joint 1's noise is about 5 times
    joint 2's: the noise-model standard errors of `identify` match the spread over seeds, and
    per-joint weighting is efficient."""
    tr, _ = clean
    keys = jax.random.split(jax.random.key(5), N_SEEDS)
    logs = [sj.measure(tr, k, counts_per_rev=None, torque_noise=0.01) for k in keys]
    fits = [identify(d) for d in logs]
    a = np.array([np.asarray(r.a) for r in fits])
    s = np.array([np.asarray(r.std) for r in fits])
    emp = a.std(axis=0, ddof=1)
    ratio = np.median(s, axis=0) / emp
    assert np.all((ratio > STD_RATIO[0]) & (ratio < STD_RATIO[1])), ratio
    assert np.mean(np.abs(a - A_TRUE) <= 2 * s) >= 0.9
    band = choose_band(logs[0])
    fw = jax.jit(
        jax.vmap(
            lambda k: fit_least_squares(
                sj.measure(tr, k, counts_per_rev=None, torque_noise=0.01), band=band, weights="per_joint"
            )
        )
    )(keys)
    emp_fw = np.asarray(fw).std(axis=0, ddof=1)
    # weighting by the per-joint noise is efficient: joint 2's parameters scatter less
    assert emp_fw[2] < 0.8 * emp[2] and emp_fw[6] < 0.8 * emp[6]


def test_option_errors():
    ds = sj.Dataset(t=jnp.arange(60) * 1e-3, q=jnp.zeros((60, 2)), tau=jnp.zeros((60, 2)))
    with pytest.raises(ValueError, match="torque_hold"):
        identify(ds, torque_hold="foh")
    with pytest.raises(ValueError, match="variance"):
        identify(ds, variance="robust")
    with pytest.raises(ValueError, match="weights"):
        identify(ds, weights="per_sample")
    with pytest.raises(ValueError, match="hac_lag"):
        sj.least_squares(jnp.ones((4, 7)), jnp.ones(4), hac_lag=-1)


def test_under_exciting_data_is_reported_not_estimated():
    """At rest (the static test) only g1, g2 are excited: identify refuses, naming the rest."""
    n = 50
    q = jnp.tile(jnp.array([[-1.0, 0.3]]), (n, 1)) + jnp.linspace(0, 0.5, n)[:, None] * jnp.array([1.0, 0.0])
    tau = jax.vmap(lambda qq: sj.gravity_torque(P, qq))(q)
    z = jnp.zeros_like(q)
    ds = sj.Dataset(t=jnp.arange(n) * 0.1, q=q, tau=tau, qd=z, qdd=z)
    with pytest.raises(ValueError, match="do not excite") as err:
        identify(ds, "least_squares")
    for name in ("M12", "m11", "m22", "D1", "D2"):
        assert name in str(err.value)
    with pytest.warns(UserWarning, match="do not excite"):
        r = identify(ds, "least_squares", on_unidentifiable="warn")
    np.testing.assert_array_equal(r.identifiable, [False] * 5 + [True] * 2)
    np.testing.assert_allclose(r.a[5:], A_TRUE[5:], rtol=1e-10)
    assert bool(jnp.all(jnp.isinf(r.std[:5])))


def test_consistency_reparameterization_round_trip():
    theta = theta_from_consistent(A_TRUE)
    np.testing.assert_allclose(consistent_from_theta(theta), A_TRUE, rtol=1e-12)
    for k in jax.random.split(jax.random.key(3), 20):
        assert bool(sj.is_physically_consistent(consistent_from_theta(3 * jax.random.normal(k, (7,)))))


@pytest.mark.slow
def test_output_error_with_noisy_torque_is_unbiased_and_its_std_holds():
    """1 % torque noise, 2^16-count encoders, 4 s logs, 16 seeds: the input-noise output error
    is free of the errors-in-variables bias that the same whitening without the correction
    shows, and its (segment-clustered) std matches the spread; the white model's Gauss-Newton
    std does not (its residual is the integrated torque noise, not white)."""
    from scarajax.output_error import output_error_fit as _output_error

    tr, _ = _log(t1=4.0)
    keys = jax.random.split(jax.random.key(8), 16)
    band = sj.choose_band(sj.measure(tr, keys[0], torque_noise=0.01))  # one band for every seed (under vmap)

    def one(k):
        ds = sj.measure(tr, k, torque_noise=0.01)
        a_ls = fit_least_squares(ds, band=band)
        kw = dict(window=41, order=3, optimizer=None, steps=8, segment=200, torque_hold="zoh", physical=False)
        oe = _output_error(ds, a_ls, dt=1e-3, options=sj.OutputErrorOptions(residual_model="input_noise", **kw))
        white = _output_error(ds, a_ls, dt=1e-3, options=sj.OutputErrorOptions(residual_model="white", **kw))
        return oe["a"], oe["std"], white["a"], white["std_gauss_newton"]

    a_oe, s_oe, a_w, s_w = (np.asarray(x) for x in jax.jit(jax.vmap(one))(keys))
    rel = a_oe / np.asarray(A_TRUE) - 1
    emp = rel.std(axis=0, ddof=1)
    assert np.all(np.abs(rel.mean(axis=0)) < 3 * emp / np.sqrt(len(keys)) + 2e-4), rel.mean(axis=0)
    ratio = np.median(s_oe, axis=0) / np.asarray(A_TRUE) / emp
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio  # 16 seeds: the spread itself is known to ~20 %
    emp_w = (a_w / np.asarray(A_TRUE) - 1).std(axis=0, ddof=1)
    assert np.all(np.median(s_w, axis=0) / np.asarray(A_TRUE) < 0.5 * emp_w)


@pytest.mark.slow
def test_sequential_identification_recovers_a():
    from scarajax.sequential import identify_sequential, sequential_tests

    tests = sequential_tests(P, jax.random.key(0))
    a, details = identify_sequential(tests)
    assert rel_err(a) < 0.01, a
    assert bool(details["consistent"])


@pytest.mark.slow  # long: kept in the slow set
def test_sequential_identification_quick():
    from scarajax.sequential import identify_sequential, sequential_tests

    tests = sequential_tests(P, jax.random.key(0), velocities=(1.5, 3.0), run_time=2.0, sine_time=3.0)
    a, _ = identify_sequential(tests)
    assert rel_err(a) < 0.02, a


@pytest.mark.slow  # long: kept in the slow set
def test_optimized_excitation_beats_random():
    r0 = random_excitation(jax.random.key(0), q_center=(-1.2, 0.5))
    t = jnp.linspace(0, 10, 200)
    opt, conds = optimize_excitation(r0, duration=10.0, n_samples=200, q_limits=((-1.2, 0.5), (2.0, 2.0)), steps=100)
    assert float(regressor_condition(opt, t)) < 0.7 * float(regressor_condition(r0, t))
    s = jax.vmap(opt)(t)
    assert float(jnp.abs(s.qd).max()) < 3.3  # the velocity limit holds (soft penalty)


@pytest.mark.slow  # long: kept in the slow set
def test_log_from_mujoco_is_identified():
    """Torques applied in MuJoCo to the MJCF of the arm, angles recorded by MuJoCo: the
    independent engine's log identifies the base parameters."""
    import mujoco

    m = mujoco_model(P, timestep=1e-3, integrator="RK4")
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = np.asarray(REF(0.0).q), np.asarray(REF(0.0).qd)
    ctrl = sj.ComputedTorque(REF, A_TRUE, Kp=jnp.array([100.0, 100.0]), Kd=jnp.array([20.0, 20.0]))
    law = jax.jit(lambda t, q, qd: ctrl(t, q, qd, None)[0])
    n = 3000
    t, q, tau = np.zeros(n), np.zeros((n, 2)), np.zeros((n, 2))
    for k in range(n):  # the controller in the loop, MuJoCo integrating; torque held each step
        u = np.asarray(law(d.time, d.qpos, d.qvel))
        t[k], q[k], tau[k] = d.time, d.qpos, u
        d.ctrl[:] = u
        mujoco.mj_step(m, d)
    res = 2 * np.pi / 2**16
    ds = sj.Dataset(t=t, q=np.round(q / res) * res, tau=tau)
    r = identify(ds, "least_squares")
    assert rel_err(r.a) < 0.005, r.a
