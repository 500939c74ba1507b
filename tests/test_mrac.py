"""Model reference adaptive control on random arms with a 30 % model error: the arm follows
the reference model's output, the Lyapunov function of the docstring's proof is
non-increasing and its closed-form derivative is the derivative along the run, the estimate
stays in the ellipsoid the proof bounds it to; the reference model against scipy.signal;
exact model following; batching, gradients, float32, tuning, the CLI and bad gains."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import signal

import scarajax as sj
from scarajax.cli import main
from scarajax.control import mrac_V, mrac_Vdot
from scarajax.tuning import default_gains

N_ARMS = 4  # random arms with a wrong model; the batch also holds the two runs below
MODEL_ERROR = 0.3  # every base parameter of the initial estimate 30 % off, random sign
E0 = 0.05  # those arms start this far (rad, per joint) off the reference model's start
T1, DT = 5.0, 1e-3  # saved at every step, for the finite differences of V
# V between saves may rise by RK4's local error only: relative to V(0)
_V_RISE_RTOL = 1e-6
# dV/dt by the five-point central difference on the 1 ms grid against -s^T K_D s, relative
# to the largest |dV/dt|: the stencil's truncation error h^4 V^(5) / 30 on the fast start
# (measured up to 5e-4 on these arms; the three-point difference, h^2, gives 1e-2)
_VDOT_RTOL = 2e-3
# the reference model is linear: RK4 with 1 ms steps against lsim's linear-interpolation
# solution on a 0.1 ms grid
_LSIM_ATOL = 2e-5
COMMAND = sj.FourierSeries(
    q0=jnp.array([0.3, 0.8]),
    a=jnp.array([[0.4, 0.1], [0.3, -0.2]]),
    b=jnp.array([[0.0, 0.1], [0.2, 0.0]]),
    omega=2.0,
)
EXACT, LSIM = N_ARMS, N_ARMS + 1  # batch members: exact model; reference model vs lsim
LSIM_OMEGA, LSIM_ZETA, LSIM_Q0 = np.array([4.0, 7.0]), np.array([0.5, 1.3]), np.array([-0.2, 0.1])


def wrong_model(a, key):
    """The true base parameters with each entry 30 % off (random sign)."""
    sign = jnp.where(jax.random.bernoulli(key, 0.5, a.shape), 1.0, -1.0)
    return a * (1.0 + MODEL_ERROR * sign)


def controller(a_hat0, command=COMMAND, omega_m=5.0, zeta_m=1.0):
    """Gains scaled by the controller's own model (never the truth): K_D by its inertias,
    Gamma by its parameters squared (relative adaptation rates)."""
    return sj.ModelReferenceAdaptive(
        command,
        a_hat0,
        omega_m=jnp.broadcast_to(jnp.asarray(omega_m, float), (2,)),
        zeta_m=jnp.broadcast_to(jnp.asarray(zeta_m, float), (2,)),
        Lambda=jnp.full(2, 5.0),
        K_D=20.0 * jnp.stack([a_hat0[1], a_hat0[2]]),
        Gamma=20.0 * a_hat0**2,
    )


def stack(trees):
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


@pytest.fixture(scope="module")
def runs():
    """One vmapped compiled run of the whole batch, V and its closed-form derivative along each:
    N_ARMS random arms, each with its own wrong model, starting E0 off the reference model;
    a random arm with the exact model (the model starting where the arm starts); the default
    arm with another reference model, for the comparison with lsim."""
    arms = sj.unstack_params(sj.random_arm(jax.random.key(7), (N_ARMS + 1,))) + [sj.default_arm()]
    a = jnp.stack([sj.base_parameters(p) for p in arms])
    keys = jax.random.split(jax.random.key(8), N_ARMS)
    a_hat0 = [wrong_model(a[i], keys[i]) for i in range(N_ARMS)] + [a[EXACT], a[LSIM]]
    ctrls = [controller(x) for x in a_hat0[:-1]] + [controller(a_hat0[-1], omega_m=LSIM_OMEGA, zeta_m=LSIM_ZETA)]
    r0 = COMMAND(0.0)
    q0 = [r0.q + jnp.array([E0, -E0])] * (N_ARMS + 1) + [jnp.asarray(LSIM_Q0)]
    qd0 = [r0.qd] * (N_ARMS + 1) + [jnp.zeros(2)]
    z0 = [sj.ModelReferenceState(q_m=r0.q, qd_m=r0.qd, a_hat=x) for x in a_hat0[:N_ARMS]]
    z0 += [c.init_state(x, v) for c, x, v in zip(ctrls[N_ARMS:], q0[N_ARMS:], qd0[N_ARMS:], strict=True)]

    def one(p, c, q0, qd0, z0):
        tr = sj.simulate(p, c, q0, qd0, t1=T1, dt=DT, save_every=1, z0=z0)
        V = jax.vmap(lambda t, q, qd, z: mrac_V(p, c, t, q, qd, z))(tr.t, tr.q, tr.qd, tr.z)
        Vdot = jax.vmap(lambda t, q, qd, z: mrac_Vdot(p, c, t, q, qd, z))(tr.t, tr.q, tr.qd, tr.z)
        return tr, V, Vdot

    tr, V, Vdot = jax.jit(jax.vmap(one))(stack(arms), stack(ctrls), stack(q0), stack(qd0), stack(z0))
    return dict(a=a, a_hat0=jnp.stack(a_hat0), ctrls=stack(ctrls), tr=tr, V=V, Vdot=Vdot)


def test_arms_really_differ_and_the_model_is_wrong(runs):
    a, a_hat0, tr = runs["a"][:N_ARMS], runs["a_hat0"][:N_ARMS], runs["tr"]
    np.testing.assert_allclose(np.abs(a_hat0 / a - 1.0), MODEL_ERROR, rtol=1e-12)
    assert float(jnp.std(a[:, 1]) / jnp.mean(a[:, 1])) > 0.2  # inertias spread across the arms
    assert not bool(jnp.any(tr.diverged))


def test_lyapunov_function_is_non_increasing(runs):
    V, Vdot = runs["V"][:N_ARMS], runs["Vdot"][:N_ARMS]
    rise = jnp.diff(V, axis=1).max(axis=1)
    assert bool(jnp.all(rise <= _V_RISE_RTOL * V[:, 0])), (rise, V[:, 0])
    assert bool(jnp.all(Vdot <= 0))
    assert bool(jnp.all(V[:, -1] < 0.5 * V[:, 0]))  # and it really decreases


def test_vdot_formula_is_the_derivative_along_the_run(runs):
    tr, V, Vdot = runs["tr"], runs["V"], runs["Vdot"]
    for i in range(N_ARMS):
        t, v, vd = np.asarray(tr.t[i]), np.asarray(V[i]), np.asarray(Vdot[i])
        h = t[1] - t[0]
        num = (v[:-4] - 8 * v[1:-3] + 8 * v[3:-1] - v[4:]) / (12 * h)
        gap = np.abs(num - vd[2:-2]).max() / np.abs(vd).max()
        assert gap < _VDOT_RTOL, (i, gap)


def test_error_to_the_reference_model_decreases(runs):
    tr = runs["tr"]
    t = np.asarray(tr.t[0])
    e_m = np.linalg.norm(np.asarray(tr.info["e_m"][:N_ARMS]), axis=-1)
    np.testing.assert_allclose(e_m[:, 0], np.hypot(E0, E0), rtol=1e-12)  # it starts off the model
    first = np.sqrt(np.mean(e_m[:, t <= 1.0] ** 2, axis=1))
    last = np.sqrt(np.mean(e_m[:, t >= T1 - 1.0] ** 2, axis=1))
    assert np.all(last < 0.25 * first), (first, last)
    # the reference model itself moves with the command
    assert float(jnp.ptp(tr.info["q_m"][:N_ARMS], axis=1).min()) > 0.3


def test_estimate_stays_in_the_lyapunov_ellipsoid(runs):
    """a~^T Gamma^-1 a~ <= 2 V(0) at every time (the proof's bound on the estimate)."""
    a, tr, V = runs["a"][:N_ARMS], runs["tr"], runs["V"][:N_ARMS]
    G = runs["ctrls"].Gamma[:N_ARMS]
    a_err = tr.z.a_hat[:N_ARMS] - a[:, None, :]
    quad = jnp.sum(a_err**2 / G[:, None, :], axis=-1)
    assert bool(jnp.all(quad <= 2 * V[:, :1] * (1 + 1e-9)))
    assert bool(jnp.all(jnp.isfinite(tr.z.a_hat)))
    moved = jnp.abs(tr.z.a_hat[:N_ARMS, -1] - runs["a_hat0"][:N_ARMS]) / jnp.abs(a)
    assert float(moved.max()) > 0.05  # the estimate did move


def test_exact_model_follows_the_reference_model_exactly(runs):
    """With a_hat = a and the model starting where the arm starts (s(0) = 0), the closed loop
    is M s_dot = -(K_D + C) s: the arm reproduces the reference model's output to
    integration error, and a_hat does not move."""
    tr, a = runs["tr"], runs["a"][EXACT]
    assert float(jnp.abs(tr.info["e_m"][EXACT]).max()) < 1e-8
    assert float(jnp.abs(tr.z.a_hat[EXACT] - a).max()) < 1e-8 * float(jnp.abs(a).max())
    # the simulator's tracking error is the error to the command, not to the model: the lag
    # of omega_m = 5 rad/s behind a 2 rad/s command
    np.testing.assert_allclose(tr.e[EXACT], tr.q[EXACT] - tr.target.q[EXACT], atol=1e-15)
    assert float(jnp.abs(tr.e[EXACT][-1000:]).max()) > 0.1


def test_reference_model_matches_scipy_lsim(runs):
    """The model state integrated with the arm against the response of
    omega^2 / (s^2 + 2 zeta omega s + omega^2) to the same command (scipy.signal.lsim)."""
    tr = runs["tr"]
    t = np.asarray(tr.t[LSIM])
    tf = np.linspace(0.0, T1, 10 * (len(t) - 1) + 1)
    r = np.asarray(jax.vmap(lambda s: COMMAND(s).q)(jnp.asarray(tf)))
    for j in range(2):
        w, zeta = LSIM_OMEGA[j], LSIM_ZETA[j]
        sys = signal.StateSpace([[0.0, 1.0], [-(w**2), -2 * zeta * w]], [[0.0], [w**2]], [[1.0, 0.0]], [[0.0]])
        rf = r[:, j]
        _, y, _ = signal.lsim(sys, rf, tf, X0=[LSIM_Q0[j], 0.0])
        np.testing.assert_allclose(np.asarray(tr.info["q_m"][LSIM, :, j]), y[::10], atol=_LSIM_ATOL)
        assert np.abs(rf[::10] - y[::10]).max() > 0.05  # the model really filters the command


@pytest.mark.slow  # compiles the gradient of a rollout
def test_gradient_wrt_model_bandwidth_matches_finite_differences():
    p = sj.default_arm()
    a = sj.base_parameters(p)
    c0 = controller(wrong_model(a, jax.random.key(1)), command=sj.SetPoint(jnp.array([0.5, -0.3])))

    def loss(w):
        c = eqx.tree_at(lambda c: c.omega_m, c0, w)
        tr = sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), t1=0.5, dt=2e-3, save_every=5)
        return jnp.mean(tr.e**2)

    w = jnp.array([5.0, 7.0])
    g = jax.jit(jax.grad(loss))(w)
    f = jax.jit(loss)
    h = 1e-5
    fd = jnp.stack([(f(w + h * jnp.eye(2)[k]) - f(w - h * jnp.eye(2)[k])) / (2 * h) for k in range(2)])
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    assert bool(jnp.all(g < 0))  # a faster model lags the command less


@pytest.mark.slow  # compiles its own closed loop
def test_batched_over_arms_and_gains_matches_single_runs():
    plants = sj.random_arm(jax.random.key(5), (3,))
    a = sj.base_parameters(plants)
    a0 = a * 1.3
    ws = jnp.array([3.0, 5.0, 8.0])
    cs = jax.vmap(lambda a0, w: controller(a0, command=sj.SetPoint(jnp.array([0.5, 0.2])), omega_m=w))(a0, ws)

    def run(p, c):
        return sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), t1=0.5, dt=2e-3, save_every=25)

    batched = jax.jit(jax.vmap(run))(plants, cs)
    one = jax.jit(run)
    for i, p in enumerate(sj.unstack_params(plants)):
        single = one(p, controller(a0[i], command=sj.SetPoint(jnp.array([0.5, 0.2])), omega_m=ws[i]))
        np.testing.assert_allclose(batched.q[i], single.q, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(batched.z.a_hat[i], single.z.a_hat, rtol=1e-10)
    assert float(jnp.abs(batched.q[0] - batched.q[2]).max()) > 1e-2  # the gains matter


@pytest.mark.slow  # compiles its own closed loop
def test_float32_run_stays_float32_and_agrees_with_float64():
    f32 = jnp.float32
    p = sj.default_arm(dtype=f32)
    a = sj.base_parameters(p)
    cmd = sj.SetPoint(jnp.array([0.5, -0.3], f32))

    def make(a0, dtype):
        return sj.ModelReferenceAdaptive(
            cmd,
            a0.astype(dtype),
            omega_m=jnp.full(2, 5.0, dtype),
            zeta_m=jnp.ones(2, dtype),
            Lambda=jnp.full(2, 5.0, dtype),
            K_D=jnp.full(2, 5.0, dtype),
            Gamma=(0.5 * a0**2).astype(dtype),
        )

    run = jax.jit(lambda p, c, q0: sj.simulate(p, c, q0, jnp.zeros_like(q0), t1=1.0, dt=1e-3, save_every=50))
    tr32 = run(p, make(a * 1.3, f32), jnp.zeros(2, f32))
    assert tr32.q.dtype == f32 and tr32.z.a_hat.dtype == f32 and tr32.tau.dtype == f32
    p64 = sj.default_arm(dtype=jnp.float64)
    tr64 = run(p64, make(sj.base_parameters(p64) * 1.3, jnp.float64), jnp.zeros(2))
    np.testing.assert_allclose(np.asarray(tr32.q), np.asarray(tr64.q), atol=1e-4)


@pytest.mark.slow  # compiles its own closed loop
def test_tune_lowers_the_loss_of_its_gains():
    """scarajax.tuning.tune on the default gains (Lambda, K_D, Gamma) and on the reference
    model's bandwidth."""
    import optax

    p = sj.default_arm()
    a = sj.base_parameters(p)
    c = controller(a * 1.3, command=sj.Quintic(jnp.zeros(2), jnp.array([0.6, -0.4]), 0.4))
    assert default_gains(c) == ("Lambda", "K_D", "Gamma")
    r = sj.tune(
        c,
        p,
        sj.TrackingError(),
        optax.adam(0.1),
        steps=4,
        q0=jnp.zeros(2),
        t1=0.6,
        dt=2e-3,
        save_every=5,
        gains=("Lambda", "K_D", "omega_m"),
    )
    assert r.final_loss < r.initial_loss
    assert float(r.gains["omega_m"].min()) > 5.0  # a faster model, a smaller error to the command


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(omega_m=jnp.array([5.0, -1.0])), "omega_m"),
        (dict(omega_m=jnp.eye(2)), "omega_m"),
        (dict(zeta_m=0.0), "zeta_m"),
        (dict(Lambda=jnp.array([1.0, 0.0])), "Lambda"),
        (dict(K_D=jnp.array([[1.0, 2.0], [0.0, 1.0]])), "K_D"),
        (dict(Gamma=-1.0), "Gamma"),
        (dict(Gamma=jnp.ones(3)), "Gamma"),
        (dict(a_hat0=jnp.ones(5)), "a_hat"),
        (dict(a_hat0=jnp.full(7, jnp.nan)), "a_hat0"),
    ],
)
def test_bad_gains_raise_naming_the_argument(kw, match):
    args = dict(a_hat0=jnp.ones(7), omega_m=5.0, zeta_m=1.0, Lambda=jnp.ones(2), K_D=jnp.ones(2), Gamma=1.0)
    args.update(kw)
    a_hat0 = args.pop("a_hat0")
    with pytest.raises(ValueError, match=match):
        sj.ModelReferenceAdaptive(COMMAND, a_hat0, **args)


@pytest.mark.parametrize(
    "flag,value", [("--reference-omega", "-1"), ("--reference-zeta", "0"), ("--reference-omega", "x")]
)
def test_cli_refuses_a_bad_reference_model(flag, value, capsys):
    assert main(["simulate", "--controller", "mrac", flag, value]) == 2
    err = capsys.readouterr().err
    assert flag in err and "Traceback" not in err


@pytest.mark.slow  # four commands, each compiling its own closed loop
def test_cli_commands_run_mrac(tmp_path):
    base = ["--controller", "mrac", "--model-error", "0.3", "--t1", "0.4", "--quiet"]
    assert main(["simulate", *base, "--reference-omega", "25", "--out", str(tmp_path / "sim.json")]) == 0
    sim = json.loads((tmp_path / "sim.json").read_text())
    assert sim["controller"] == "mrac" and not sim["diverged"] and np.isfinite(sim["metrics"]["rms_error"])
    tune = ["tune", *base, "--steps", "2", "--models", "2", "--out", str(tmp_path / "tune.json")]
    assert main(tune) == 0
    tuned = json.loads((tmp_path / "tune.json").read_text())
    assert set(tuned["gains"]) == {"Lambda", "K_D", "Gamma"} and tuned["finite"]
    mc = ["montecarlo", *base, "--n", "4", "--gains", str(tmp_path / "tune.json"), "--out", str(tmp_path / "mc.json")]
    assert main(mc) == 0
    summary = json.loads((tmp_path / "mc.json").read_text())["summary"]
    assert summary["n"] == 4 and summary["n_failed"] == 0
    sweep = ["sweep", *base, "--param", "omega_m=5,20", "--out", str(tmp_path / "sweep")]
    assert main(sweep) == 0
    cells = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert cells["axes"] == {"omega_m": [5.0, 20.0]} and not cells["failed_cells"]
    assert cells["values"][1] < cells["values"][0]  # a faster reference model lags the command less
