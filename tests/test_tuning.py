"""Gain tuning through rollouts: the loss goes down, gains stay positive, the gradient is the
finite-difference one, truncated backpropagation leaves the forward run alone, robust
reductions, the random-search baseline, and bad input."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import scarajax as sj
from scarajax import losses, tuning

DT = 2e-3
T1 = 0.3  # short horizons keep the compiled gradients small
SAVE = 5
FD_RTOL = 1e-5  # central differences with h = 1e-5 on log-gains (truncation ~h^2, rounding ~1e-11/h)


@pytest.fixture(scope="module")
def setup():
    p = sj.default_arm()
    a = sj.base_parameters(p)
    ref = sj.Quintic(jnp.zeros(2), jnp.array([0.6, -0.4]), 0.2)
    return p, a, ref


LOSS = losses.TrackingError() + 1e-7 * losses.Effort()


def controllers(a, ref):
    return {
        "GravityPD": sj.GravityPD(sj.SetPoint(jnp.array([0.6, -0.4])), a, Kp=jnp.array([30.0, 30.0]), Kd=5.0),
        "ComputedTorque": sj.ComputedTorque(ref, 0.9 * a, Kp=jnp.array([25.0, 25.0]), Kd=jnp.array([4.0, 4.0])),
        "SlidingMode": sj.SlidingMode(
            ref, 0.9 * a, Lambda=jnp.array([3.0, 3.0]), K=jnp.array([2.0, 1.0]), boundary_layer=0.05
        ),
        "Adaptive": sj.Adaptive(ref, 0.8 * a, Lambda=jnp.array([3.0, 3.0]), K_D=jnp.array([2.0, 1.0]), Gamma=0.5),
    }


# ComputedTorque by default; the other laws in the slow set (each compiles its own tuning step)
@pytest.mark.parametrize(
    "name",
    [
        pytest.param("GravityPD", marks=pytest.mark.slow),
        "ComputedTorque",
        pytest.param("SlidingMode", marks=pytest.mark.slow),
        pytest.param("Adaptive", marks=pytest.mark.slow),
    ],
)
def test_tuning_lowers_the_loss_and_keeps_gains_positive(setup, name):
    p, a, ref = setup
    c = controllers(a, ref)[name]
    r = tuning.tune(c, p, LOSS, optax.adam(0.2), steps=4, t1=T1, dt=DT, q0=jnp.zeros(2), save_every=SAVE)
    assert r.final_loss < 0.9 * r.initial_loss, r.loss_history
    assert r.loss_history.shape == (5,) and r.grad_norm_history.shape == (4,)
    for g, v in r.gains.items():
        assert np.all(np.asarray(v) > 0), (g, v)
        assert np.shape(v) == np.shape(getattr(c, g))
    if name == "Adaptive":
        assert "Gamma" in r.gains and not np.allclose(r.gains["Gamma"], c.Gamma)
    assert r.final_loss == pytest.approx(np.min(r.loss_history), rel=0)


def test_gradient_matches_finite_differences(setup):
    p, a, ref = setup
    c = controllers(a, ref)["ComputedTorque"]

    def f(theta):
        cc = tuning.with_gains(c, {"Kp": jnp.exp(theta[:2]), "Kd": jnp.exp(theta[2:])})
        return tuning.batch_loss(cc, p, LOSS, jnp.zeros(2), jnp.zeros(2), t1=T1, dt=DT, save_every=SAVE)

    theta = jnp.log(jnp.array([25.0, 25.0, 4.0, 4.0]))
    g = np.asarray(jax.jit(jax.grad(f))(theta))
    fj = jax.jit(f)
    h = 1e-5
    fd = np.array([(fj(theta.at[i].add(h)) - fj(theta.at[i].add(-h))) / (2 * h) for i in range(4)])
    np.testing.assert_allclose(g, fd, rtol=FD_RTOL, atol=FD_RTOL * np.abs(fd).max())


def test_matrix_gain_parameterization_is_positive_definite():
    K = np.array([[40.0, 5.0], [5.0, 20.0]])
    theta = tuning.to_theta(K, "K")
    np.testing.assert_allclose(tuning.from_theta(theta), K, rtol=1e-13)
    for seed in range(5):
        t = jax.random.normal(jax.random.key(seed), (2, 2)) * 3
        Kt = np.asarray(tuning.from_theta(t))
        assert np.allclose(Kt, Kt.T) and np.all(np.linalg.eigvalsh(Kt) > 0)
    with pytest.raises(ValueError, match="positive definite"):
        tuning.to_theta(np.array([[1.0, 2.0], [2.0, 1.0]]), "K")


@pytest.mark.slow  # long: kept in the slow set
def test_truncated_backpropagation(setup):
    p, a, ref = setup
    c = controllers(a, ref)["Adaptive"]  # a controller with a state handed between segments
    kw = dict(t1=0.1, dt=DT, save_every=SAVE)
    full = tuning.rollout(p, c, jnp.zeros(2), jnp.zeros(2), **kw)
    seg = tuning.rollout(p, c, jnp.zeros(2), jnp.zeros(2), truncate=10, **kw)
    assert seg.q.shape == full.q.shape
    np.testing.assert_allclose(seg.t, full.t, rtol=0, atol=1e-15)
    np.testing.assert_allclose(seg.q, full.q, rtol=0, atol=1e-13)  # the forward run is the same
    np.testing.assert_allclose(seg.z, full.z, rtol=0, atol=1e-13)

    def grad(truncate):
        def f(K_D):
            cc = tuning.with_gains(c, {"K_D": K_D})
            return LOSS(tuning.rollout(p, cc, jnp.zeros(2), jnp.zeros(2), truncate=truncate, **kw))

        return np.asarray(jax.jit(jax.grad(f))(c.K_D))

    g_full, g_trunc = grad(None), grad(10)
    assert np.all(np.isfinite(g_trunc)) and not np.allclose(g_trunc, g_full, rtol=1e-3)
    with pytest.raises(ValueError, match="divide"):
        tuning.rollout(p, c, jnp.zeros(2), jnp.zeros(2), truncate=15, **kw)


def test_robust_reductions():
    x = jnp.arange(10.0)
    assert float(tuning._reduce(x, "mean", 0.9)) == pytest.approx(4.5)
    assert float(tuning._reduce(x, "max", 0.9)) == 9.0
    assert float(tuning._reduce(x, "cvar", 0.8)) == pytest.approx(8.5)  # mean of the worst 2


@pytest.mark.slow  # long: kept in the slow set
def test_robust_tuning_over_a_batch_and_random_search(setup):
    p, a, ref = setup
    c = controllers(a, ref)["ComputedTorque"]
    plants = jax.vmap(lambda s: p.replace(m2=p.m2 * s))(jnp.array([0.7, 1.0, 1.5]))
    r = tuning.tune(
        c,
        plants,
        LOSS,
        optax.adam(0.2),
        steps=3,
        t1=T1,
        dt=DT,
        q0=jnp.zeros(2),
        save_every=SAVE,
        risk="cvar",
        alpha=0.5,
    )
    per = tuning.batch_loss(r.controller, plants, LOSS, jnp.zeros(2), jnp.zeros(2), t1=T1, dt=DT, save_every=SAVE)
    assert per.shape == (3,)
    assert r.final_loss == pytest.approx(float(jnp.sort(per)[-2:].mean()), rel=1e-12)  # CVaR_0.5 of 3: worst 2
    assert r.final_loss < r.initial_loss and r.rollouts == 3 * 4

    rs = tuning.random_search(
        c,
        p,
        LOSS,
        {"Kp": (10.0, 400.0), "Kd": (2.0, 40.0)},
        12,
        jax.random.key(1),
        t1=T1,
        dt=DT,
        q0=jnp.zeros(2),
        save_every=SAVE,
        batch_size=8,
    )
    assert rs.rollouts == 12 and rs.rollouts_history.tolist() == [8, 12]
    assert np.all(np.diff(rs.loss_history) <= 0)
    for v, (lo, hi) in ((rs.gains["Kp"], (10, 400)), (rs.gains["Kd"], (2, 40))):
        assert np.all((np.asarray(v) >= lo) & (np.asarray(v) <= hi))
    assert rs.final_loss == rs.loss_history[-1] and np.isfinite(rs.initial_loss)


@pytest.mark.slow
def test_gradient_norm_diagnostic(setup, capsys):
    p, a, ref = setup
    c = controllers(a, ref)["ComputedTorque"]
    d = tuning.gradient_norm_vs_horizon(c, p, LOSS, [0.1, 0.3], dt=DT, q0=jnp.zeros(2), save_every=SAVE)
    assert d["horizon"] == [0.1, 0.3] and all(np.isfinite(d["grad_norm"]))
    assert "|grad|" in capsys.readouterr().out


def test_bad_input(setup):
    p, a, ref = setup
    c = controllers(a, ref)
    kw = dict(steps=1, t1=T1, dt=DT, q0=jnp.zeros(2))
    sgn = sj.SlidingMode(ref, a, Lambda=3.0, K=1.0)
    with pytest.raises(ValueError, match="boundary_layer"):
        tuning.tune(sgn, p, LOSS, optax.adam(0.1), **kw)
    with pytest.raises(ValueError, match="steps"):
        tuning.tune(c["ComputedTorque"], p, LOSS, optax.adam(0.1), **{**kw, "steps": 0})
    with pytest.raises(ValueError, match="risk"):
        tuning.tune(c["ComputedTorque"], p, LOSS, optax.adam(0.1), risk="median", **kw)
    with pytest.raises(ValueError, match="not an array field"):
        tuning.tune(c["ComputedTorque"], p, LOSS, optax.adam(0.1), gains=("reference",), **kw)
    with pytest.raises(ValueError, match="optimizer"):
        tuning.tune(c["ComputedTorque"], p, LOSS, "adam", **kw)
    with pytest.raises(ValueError, match="q0"):
        tuning.tune(c["ComputedTorque"], p, LOSS, optax.adam(0.1), **{**kw, "q0": jnp.zeros(3)})
    with pytest.raises(ValueError, match="box"):
        tuning.random_search(
            c["ComputedTorque"], p, LOSS, {"Kp": (0.0, 1.0)}, 4, jax.random.key(0), t1=T1, dt=DT, q0=jnp.zeros(2)
        )


def test_a_second_call_with_the_same_structure_does_not_retrace(setup, caplog):
    # the structure of test_tuning_lowers_the_loss_and_keeps_gains_positive (one arm): in the
    # same process its compiled step is reused here
    p, a, ref = setup
    kw = dict(steps=2, t1=T1, dt=DT, q0=jnp.zeros(2), save_every=SAVE)
    p_b = p.replace(m2=p.m2 * 1.3, D1=p.D1 * 0.7)
    c_a = controllers(a, ref)["ComputedTorque"]
    c_b = sj.ComputedTorque(ref, 1.1 * a, Kp=jnp.array([40.0, 30.0]), Kd=jnp.array([6.0, 5.0]))
    r1 = tuning.tune(c_a, p, LOSS, optax.adam(0.1), **kw)
    traces = dict(tuning.TRACES)
    # another plant, gains, model and a new optimizer object of the same kind: nothing compiled
    with jax.log_compiles(), caplog.at_level("WARNING"):
        caplog.clear()
        r2 = tuning.tune(c_b, p_b, LOSS, optax.adam(0.1), **kw)
        compiled = [r.getMessage() for r in caplog.records if "ompil" in r.getMessage()]
    assert compiled == [] and r2.compile_seconds == 0.0
    assert dict(tuning.TRACES) == traces
    # ... and the cached step computes the new problem, not the old one
    direct = tuning.batch_loss(c_b, p_b, LOSS, jnp.zeros(2), jnp.zeros(2), t1=T1, dt=DT, save_every=SAVE)
    assert r2.initial_loss == pytest.approx(float(direct), rel=1e-12)
    # the first call's inputs again: the same history, bit for bit
    r3 = tuning.tune(c_a, p, LOSS, optax.adam(0.1), **kw)
    np.testing.assert_array_equal(r3.loss_history, r1.loss_history)
    # another learning rate is another optimizer: only its update is compiled, and it is used
    r4 = tuning.tune(c_a, p, LOSS, optax.adam(0.37), **kw)
    assert tuning.TRACES["gradient"] == traces["gradient"] and r4.compile_seconds > 0
    assert r4.loss_history[0] == r1.loss_history[0] and r4.loss_history[1] != r1.loss_history[1]
    # a budget of rollouts stops early; every entry keeps its gains and its time
    r5 = tuning.tune(c_a, p, LOSS, optax.adam(0.1), **{**kw, "steps": 10}, max_rollouts=3)
    assert r5.rollouts == 3 and r5.rollouts_history.tolist() == [1, 2, 3]
    np.testing.assert_array_equal(r5.loss_history, r3.loss_history)  # the same first two steps
    assert len(r5.gains_history) == 3 and len(r5.seconds_history) == 3
    np.testing.assert_allclose(r5.gains_history[0]["Kp"], c_a.Kp, rtol=1e-14)
    assert np.all(np.diff(r5.seconds_history) >= 0)


def test_fingerprint_tells_optimizers_apart():
    fp = tuning._fingerprint
    assert fp(optax.adam(0.1)) == fp(optax.adam(0.1))
    for other in (optax.adam(0.2), optax.sgd(0.1), optax.adam(0.1, b1=0.8), optax.lbfgs()):
        assert fp(optax.adam(0.1)) != fp(other)
    sched = [optax.exponential_decay(0.1, 10, r) for r in (0.5, 0.5, 0.6)]
    assert fp(optax.adam(sched[0])) == fp(optax.adam(sched[1])) != fp(optax.adam(sched[2]))


@pytest.mark.slow  # compiles the line-search step
def test_lbfgs_through_tune_counts_its_line_search(setup):
    p, a, ref = setup
    c = controllers(a, ref)["ComputedTorque"]
    plants = jax.vmap(lambda s: p.replace(m2=p.m2 * s))(jnp.array([0.8, 1.2]))
    r = tuning.tune(c, plants, LOSS, optax.lbfgs(), steps=3, t1=T1, dt=DT, q0=jnp.zeros(2), save_every=SAVE)
    assert r.final_loss < 0.9 * r.initial_loss
    # every loss-and-gradient the line search evaluated is counted, 2 plants each
    steps = np.diff(r.rollouts_history)
    assert r.rollouts_history[0] == 2 and np.all(steps >= 2) and np.all(steps % 2 == 0)
    per = tuning.batch_loss(r.controller, plants, LOSS, jnp.zeros(2), jnp.zeros(2), t1=T1, dt=DT, save_every=SAVE)
    assert r.final_loss == pytest.approx(float(jnp.mean(per)), rel=1e-10)
    with pytest.raises(ValueError, match="clip_norm"):
        tuning.tune(c, plants, LOSS, optax.lbfgs(), steps=1, clip_norm=1.0, t1=T1, dt=DT, q0=jnp.zeros(2))


@pytest.mark.slow  # compiles a population evaluation and a plain rollout
def test_population_loss_is_the_batch_loss_of_each_candidate(setup):
    p, a, ref = setup
    c = sj.ComputedTorque(ref, 0.9 * a, Kp=jnp.array([[25.0, 3.0], [3.0, 20.0]]), Kd=jnp.array([4.0, 4.0]))
    plants = jax.vmap(lambda s: p.replace(m2=p.m2 * s, I2=p.I2 * s))(jnp.array([0.7, 1.0, 1.4]))
    rng = np.random.default_rng(5)
    Kp = [np.asarray(tuning.from_theta(jnp.asarray(np.tril(rng.normal(size=(2, 2)) + 3.0)))) for _ in range(3)]
    values = {"Kp": np.stack(Kp), "Kd": np.exp(rng.uniform(0.5, 2.5, (3, 2)))}
    kw = dict(t1=T1, dt=DT, save_every=SAVE)
    got = tuning.population_loss(c, plants, LOSS, values, q0=jnp.zeros(2), risk="max", **kw)
    for i in range(3):
        ci = tuning.with_gains(c, {"Kp": values["Kp"][i], "Kd": values["Kd"][i]})
        per = tuning.batch_loss(ci, plants, LOSS, jnp.zeros(2), jnp.zeros(2), **kw)
        assert got[i] == pytest.approx(float(jnp.max(per)), rel=1e-12)
    with pytest.raises(ValueError, match="shape"):
        tuning.population_loss(c, plants, LOSS, {"Kp": np.ones((3, 2))}, q0=jnp.zeros(2), **kw)


def test_forward_mode_gives_the_reverse_gradient(setup):
    p, a, ref = setup
    c = controllers(a, ref)["ComputedTorque"]
    kw = dict(steps=2, t1=T1, dt=DT, q0=jnp.zeros(2), save_every=SAVE)
    rev = tuning.tune(c, p, LOSS, optax.adam(0.2), **kw)
    fwd = tuning.tune(c, p, LOSS, optax.adam(0.2), mode="forward", **kw)
    np.testing.assert_allclose(fwd.loss_history, rev.loss_history, rtol=1e-10)
    np.testing.assert_allclose(fwd.grad_norm_history, rev.grad_norm_history, rtol=1e-8)
    with pytest.raises(ValueError, match="mode"):
        tuning.tune(c, p, LOSS, optax.adam(0.2), mode="central", **kw)
    with pytest.raises(ValueError, match="line-search"):
        tuning.tune(c, p, LOSS, optax.lbfgs(), mode="forward", **kw)


# --- diverged runs and the compiled-step cache (found by review) -------------------------------


def _hold_problem():
    P = sj.default_arm()
    c = sj.ComputedTorque(
        sj.SetPoint(jnp.array([0.6, -0.4])), sj.base_parameters(P), Kp=jnp.full(2, 25.0), Kd=jnp.full(2, 10.0)
    )
    return c, sj.models_around(sj.base_parameters(P), 0.1, 2, jax.random.key(0))


def test_a_diverged_candidate_is_nan_never_a_small_loss():
    """The simulator freezes a diverged state, so the loss of what was saved used to be finite
    (often 0): diverged gains read as the best ones."""
    c, plants = _hold_problem()
    cand = {"Kp": jnp.array([[25.0, 25.0], [1e9, 1e9]]), "Kd": jnp.array([[10.0, 10.0], [1e5, 1e5]])}
    r = tuning.population_loss(c, plants, sj.TrackingError(), cand, q0=jnp.zeros(2), t1=0.3, dt=1e-2)
    assert np.isfinite(r[0]) and np.isnan(r[1]), r
    res = sj.tune(c, plants, sj.TrackingError(), optax.adam(800.0), steps=3, q0=jnp.zeros(2), t1=0.3, dt=1e-2)
    assert np.isnan(res.loss_history[1:]).all()  # the first step already diverges
    assert res.final_loss == pytest.approx(res.loss_history[0])  # the gains kept: the initial ones
    kept = sj.simulate(sj.default_arm(), res.controller, np.zeros(2), np.zeros(2), t1=0.3, dt=1e-2)
    assert not bool(kept.diverged) and np.all(np.isfinite([np.asarray(v) for v in res.gains.values()]))


def test_a_loss_rebuilt_with_another_weight_is_compiled_anew():
    c, plants = _hold_problem()
    out = []
    for w in (1.0, 1000.0):
        globals()["_W"] = w

        def loss(traj):
            return _W * jnp.mean(traj.e**2)  # noqa: F821  (a module-level weight, read at trace time)

        out.append(
            tuning.population_loss(c, plants, loss, {"Kp": jnp.array([[25.0, 25.0]])}, q0=jnp.zeros(2), t1=0.3, dt=1e-2)
        )
    np.testing.assert_allclose(out[1], 1000.0 * out[0], rtol=1e-12)


def test_max_rollouts_below_one_evaluation_is_refused():
    c, plants = _hold_problem()
    kw = dict(steps=3, q0=jnp.zeros(2), t1=0.3, dt=1e-2)
    with pytest.raises(ValueError, match=r"max_rollouts=1 is below one evaluation of the batch \(2 runs\)"):
        sj.tune(c, plants, sj.TrackingError(), optax.adam(0.1), max_rollouts=1, **kw)
    with pytest.raises(ValueError, match=r"max_rollouts must be a positive integer; got True"):
        sj.tune(c, plants, sj.TrackingError(), optax.adam(0.1), max_rollouts=True, **kw)


def test_parameter_count_and_the_automatic_mode(setup, monkeypatch):
    p, a, ref = setup
    ct = controllers(a, ref)["ComputedTorque"]
    assert tuning.parameter_count(ct) == 4
    full = sj.ComputedTorque(ref, a, Kp=25.0 * jnp.eye(2), Kd=4.0 * jnp.eye(2))
    assert tuning.parameter_count(full) == 6  # a 2x2 gain's factor: its lower triangle
    ad = sj.Adaptive(ref, a, Lambda=jnp.ones(2), K_D=jnp.ones(2), Gamma=jnp.eye(7))
    assert tuning.parameter_count(ad) == 2 + 2 + 28
    ff = sj.FourierFeedforward.zeros(ct, 2, 1.0)  # a, b are 2x2 but signed: every entry counts
    assert tuning.parameter_count(ff) == 2 * (1 + 2 * 2)
    assert tuning.parameter_count(ff, free=()) == 2 + 3 + 3
    n = tuning.FORWARD_MAX_PARAMETERS
    run = sj.RunConfig(t1=T1, dt=DT)
    assert tuning._auto_mode(n, False, run) == "forward"
    assert tuning._auto_mode(n + 1, False, run) == "reverse"
    assert tuning._auto_mode(1, True, run) == "reverse"  # a line search runs in reverse mode
    reverse_adjoint = sj.RunConfig(t1=T1, dt=DT, adjoint=diffrax.RecursiveCheckpointAdjoint())
    assert tuning._auto_mode(1, False, reverse_adjoint) == "reverse"


@pytest.mark.slow  # compiles a forward and a reverse tuning step (the reverse one about 15 s)
def test_the_automatic_mode_through_tune(setup, monkeypatch):
    # through tune: the 4 gains in forward mode by default, in reverse above a lower threshold,
    # the same run either way
    p, a, ref = setup
    ct = controllers(a, ref)["ComputedTorque"]
    kw = dict(steps=2, t1=T1, dt=DT, q0=jnp.zeros(2), save_every=SAVE)
    r = tuning.tune(ct, p, LOSS, optax.adam(0.2), **kw)
    monkeypatch.setattr(tuning, "FORWARD_MAX_PARAMETERS", 3)
    r_rev = tuning.tune(ct, p, LOSS, optax.adam(0.2), **kw)
    assert (r.mode, r_rev.mode) == ("forward", "reverse")
    np.testing.assert_allclose(r.loss_history, r_rev.loss_history, rtol=1e-10)


@pytest.mark.slow  # compiles a forward and a reverse step for full matrix gains
def test_forward_mode_gives_the_reverse_gradient_for_matrix_gains(setup):
    # the forward step pushes tangents along the lower triangle of each factor only
    p, a, ref = setup
    Kp = jnp.array([[25.0, 4.0], [4.0, 20.0]])
    c = sj.ComputedTorque(ref, 0.9 * a, Kp=Kp, Kd=jnp.array([[4.0, -0.5], [-0.5, 3.0]]))
    kw = dict(steps=3, t1=T1, dt=DT, q0=jnp.zeros(2), save_every=SAVE)
    rev = tuning.tune(c, p, LOSS, optax.adam(0.2), mode="reverse", **kw)
    fwd = tuning.tune(c, p, LOSS, optax.adam(0.2), mode="forward", **kw)
    assert rev.final_loss < rev.initial_loss
    np.testing.assert_allclose(fwd.grad_norm_history, rev.grad_norm_history, rtol=1e-8)
    np.testing.assert_allclose(fwd.loss_history, rev.loss_history, rtol=1e-10)
    for n in ("Kp", "Kd"):
        np.testing.assert_allclose(fwd.gains[n], rev.gains[n], rtol=1e-8)
