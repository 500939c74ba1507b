import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scarajax as sj
from scarajax.references import mujoco_rollout

# Our RK4 and MuJoCo's RK4 are the same method in float64: only rounding differs.
_MUJOCO_TOL = 1e-9


def test_passive_rollouts_agree_with_mujoco():
    P = sj.random_arm(jax.random.key(5), (6,))
    arms = [sj.default_arm(), *sj.unstack_params(P)]
    batch = sj.stack_params(arms)
    rng = np.random.default_rng(0)
    q0, qd0 = rng.uniform(-2, 2, (len(arms), 2)), rng.uniform(-3, 3, (len(arms), 2))
    tr = sj.simulate_batch(batch, None, q0, qd0, t1=2.0, dt=1e-3, save_every=100, in_axes=(0, None, 0, 0))
    qp, qv = mujoco_rollout(arms, q0, qd0, 2000, 1e-3)
    np.testing.assert_allclose(tr.q[:, -1], qp[:, -1], atol=_MUJOCO_TOL, rtol=0)
    np.testing.assert_allclose(tr.qd[:, -1], qv[:, -1], atol=_MUJOCO_TOL, rtol=0)
    np.testing.assert_allclose(tr.q[:, 1], qp[:, 99], atol=_MUJOCO_TOL, rtol=0)  # saved every 100 steps
    assert not bool(tr.diverged.any()) and bool(tr.solver_ok.all())


def test_open_loop_torque_matches_mujoco():
    """A constant torque through the controller interface equals MuJoCo's ctrl."""

    class Constant(sj.Controller):
        tau: jax.Array

        def __call__(self, t, q, qd, z):
            return self.tau, z

    p = sj.default_arm()
    tau = np.array([3.0, -1.0])
    tr = sj.simulate(p, Constant(jnp.asarray(tau)), np.zeros(2), np.zeros(2), t1=0.5, dt=1e-3)
    qp, qv = mujoco_rollout(p, np.zeros(2), np.zeros(2), 500, 1e-3, tau=np.tile(tau, (500, 1)))
    np.testing.assert_allclose(tr.q[-1], qp[0, -1], atol=_MUJOCO_TOL)
    np.testing.assert_allclose(tr.tau[3], tau)


def test_batch_equals_vmap_of_single_and_traces_once():
    P = sj.random_arm(jax.random.key(1), (5,))
    ctrl = sj.GravityPD(
        np.array([0.4, 0.3]), sj.base_parameters(sj.default_arm()), Kp=np.array([30.0, 10.0]), Kd=np.array([5.0, 2.0])
    )

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def run(P, c, q0):
        return sj.simulate_batch(P, c, q0, jnp.zeros(2), t1=0.5, dt=1e-3, save_every=50, in_axes=(0, None, None, None))

    a = run(P, ctrl, jnp.zeros(2))
    a2 = run(sj.random_arm(jax.random.key(2), (5,)), ctrl, jnp.ones(2))  # new values, no retrace
    assert a2.q.shape == a.q.shape
    v = jax.vmap(lambda p: sj.simulate(p, ctrl, jnp.zeros(2), jnp.zeros(2), t1=0.5, dt=1e-3, save_every=50))(P)
    np.testing.assert_allclose(a.q, v.q, atol=1e-13)
    np.testing.assert_allclose(a.tau, v.tau, atol=1e-12)


@pytest.mark.slow  # long: kept in the slow set
def test_batch_over_gains():
    a = sj.base_parameters(sj.default_arm())
    ctrls = [
        sj.ComputedTorque(np.array([0.5, 0.5]), a, Kp=np.array([w**2, w**2 / 2]), Kd=np.array([2 * w, w]))
        for w in (3.0, 6.0, 9.0)
    ]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *ctrls)  # every leaf batched
    # or batch the gains only: a prefix tree of axes, and the shared leaves unbatched
    ctrl = eqx.tree_at(lambda c: (c.reference, c.a_hat), stacked, (ctrls[0].reference, ctrls[0].a_hat))
    axes = jax.tree.map(lambda _: None, ctrl)
    axes = eqx.tree_at(lambda c: (c.Kp, c.Kd), axes, (0, 0), is_leaf=lambda x: x is None)
    full = sj.simulate_batch(
        sj.default_arm(),
        stacked,
        np.zeros(2),
        np.zeros(2),
        t1=1.0,
        dt=1e-3,
        save_every=100,
        in_axes=(None, 0, None, None),
    )
    tr = sj.simulate_batch(
        sj.default_arm(),
        ctrl,
        np.zeros(2),
        np.zeros(2),
        t1=1.0,
        dt=1e-3,
        save_every=100,
        in_axes=(None, axes, None, None),
    )
    np.testing.assert_allclose(tr.q, full.q, atol=1e-14)
    err = jnp.abs(tr.q[:, -1] - 0.5).max(axis=1)
    assert err.shape == (3,) and bool(err[2] < err[1] < err[0])


def test_one_diverging_member_is_flagged_and_others_intact():
    arms = [sj.default_arm()] * 4
    P = sj.stack_params(arms)
    q0 = np.zeros((4, 2))
    qd0 = np.zeros((4, 2))
    qd0[2] = [1e5, 0.0]  # beyond the state bound from the start
    a = sj.base_parameters(sj.default_arm())
    # an unstable "controller": positive feedback makes member 3 blow up
    Kp_bad = jnp.array([[30.0, 10.0], [30.0, 10.0], [30.0, 10.0], [-1e4, -1e4]])

    class PD(sj.Controller):
        Kp: jax.Array

        def __call__(self, t, q, qd, z):
            return -self.Kp * (q - 0.3) - 5.0 * qd + sj.gravity_torque(a, q), z

    tr = sj.simulate_batch(P, PD(Kp_bad), q0, qd0, t1=2.0, dt=1e-3, save_every=100, in_axes=(0, 0, 0, 0))
    np.testing.assert_array_equal(tr.diverged, [False, False, True, True])
    assert bool(jnp.all(jnp.isfinite(tr.q))) and bool(jnp.all(jnp.isfinite(tr.tau)))
    ref = sj.simulate(sj.default_arm(), PD(Kp_bad[0]), np.zeros(2), np.zeros(2), t1=2.0, dt=1e-3, save_every=100)
    # the batch and the single run are two programs: equal to the last bits they round differently
    np.testing.assert_allclose(tr.q[0], ref.q, rtol=0, atol=1e-15)
    np.testing.assert_allclose(tr.q[1], ref.q, rtol=0, atol=1e-15)
    assert not bool(ref.diverged)


def test_gradients_through_simulate_match_finite_differences():
    p = sj.default_arm()
    a = sj.base_parameters(p)
    ref = sj.Quintic(np.zeros(2), np.array([0.6, -0.4]), 0.5)

    def loss(m2, kp, q0):
        plant = p.replace(m2=m2)
        c = sj.ComputedTorque(ref, a, Kp=kp, Kd=2 * jnp.sqrt(kp))
        tr = sj.simulate(plant, c, q0, jnp.zeros(2), t1=0.6, dt=2e-3, save_every=10)
        return jnp.sum((tr.q - tr.info["q_d"]) ** 2)

    args = (jnp.asarray(3.3), jnp.array([40.0, 30.0]), jnp.array([0.05, -0.02]))
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(*args)
    f = jax.jit(loss)
    eps = 1e-6
    fd_m2 = (f(args[0] + eps, *args[1:]) - f(args[0] - eps, *args[1:])) / (2 * eps)
    np.testing.assert_allclose(grads[0], fd_m2, rtol=1e-5)
    for i in range(2):
        d = jnp.zeros(2).at[i].set(eps)
        fd_k = (f(args[0], args[1] + d, args[2]) - f(args[0], args[1] - d, args[2])) / (2 * eps)
        fd_q = (f(args[0], args[1], args[2] + d) - f(args[0], args[1], args[2] - d)) / (2 * eps)
        np.testing.assert_allclose(grads[1][i], fd_k, rtol=1e-5)
        np.testing.assert_allclose(grads[2][i], fd_q, rtol=1e-5)


@pytest.mark.slow  # long: kept in the slow set
def test_adaptive_solver_and_saturation():
    p = sj.default_arm()
    ctrl = sj.GravityPD(
        np.array([0.5, 0.5]), sj.base_parameters(p), Kp=np.array([300.0, 100.0]), Kd=np.array([20.0, 5.0])
    )
    fixed = sj.simulate(p, ctrl, np.zeros(2), np.zeros(2), t1=1.0, dt=1e-4, save_every=1000)
    adapt = sj.simulate(
        p,
        ctrl,
        np.zeros(2),
        np.zeros(2),
        t1=1.0,
        dt=1e-3,
        save_every=100,
        solver=diffrax.Tsit5(),
        stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-10),
    )
    assert bool(adapt.solver_ok)
    np.testing.assert_allclose(adapt.q[-1], fixed.q[-1], atol=1e-8)
    sat = sj.simulate(p, ctrl, np.zeros(2), np.zeros(2), t1=1.0, dt=1e-3, save_every=10, tau_max=np.array([30.0, 8.0]))
    assert float(jnp.abs(sat.tau[:, 0]).max()) <= 30.0 and float(jnp.abs(sat.tau[:, 1]).max()) <= 8.0
    assert float(jnp.abs(fixed.tau[:, 0]).max()) > 30.0  # the limit was active


@pytest.mark.slow  # long: kept in the slow set
def test_sensor_model_is_reproducible_and_realistic():
    p = sj.default_arm()
    ctrl = sj.GravityPD(np.array([0.5, 0.5]), sj.base_parameters(p), Kp=np.array([50.0, 20.0]), Kd=np.array([8.0, 3.0]))
    run = jax.jit(lambda s: sj.simulate(p, ctrl, np.zeros(2), np.zeros(2), t1=2.0, dt=1e-3, save_every=10, sensor=s))
    s1 = sj.Sensor(counts_per_rev=2**12, noise_std=1e-4, key=jax.random.key(1))
    a, b = run(s1), run(s1)
    np.testing.assert_array_equal(a.q, b.q)
    c = run(sj.Sensor(counts_per_rev=2**12, noise_std=1e-4, key=jax.random.key(2)))
    assert float(jnp.abs(c.q - a.q).max()) > 0
    ideal = run(sj.Sensor(velocity="exact"))
    cont = sj.simulate(p, ctrl, np.zeros(2), np.zeros(2), t1=2.0, dt=1e-3, save_every=10)
    # zero-order hold at 1 kHz changes little; quantization + noise + differencing more, but bounded
    assert float(jnp.abs(ideal.q - cont.q).max()) < 2e-3  # one-sample delay during the transient
    assert float(jnp.abs(ideal.q[-1] - cont.q[-1]).max()) < 5e-5
    assert 1e-6 < float(jnp.abs(a.q[-1] - 0.5).max()) < 5e-3
    # the measured angles are on the encoder grid
    res = 2 * np.pi / 2**12
    q_meas = s1.measure_angle(jnp.array([0.123456, -1.0]), 3)
    np.testing.assert_allclose(np.round(np.asarray(q_meas) / res) * res, q_meas, atol=1e-15)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(t1=1.0, dt=0.0), "dt must be positive"),
        (dict(t1=1.0, dt=-1e-3), "dt must be positive"),
        (dict(t1=1e-4, dt=1e-3), "t1 must be at least dt"),
        (dict(t1=1.0, dt=1e-3, save_every=0), "save_every"),
        (dict(t1=1.0, dt=1e-3, tau_max=np.array([-1.0, 1.0])), "tau_max"),
        (
            dict(t1=0.1, dt=1e-3, stepsize_controller=diffrax.StepTo(ts=np.linspace(0, 0.1, 11))),
            r"simulate: stepsize_controller diffrax.StepTo is not supported",
        ),
    ],
)
def test_bad_simulation_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sj.simulate(sj.default_arm(), None, np.zeros(2), np.zeros(2), **kwargs)


def test_bad_state_shapes_and_types():
    p = sj.default_arm()
    with pytest.raises(ValueError, match=r"q0 must have shape \(2,\)"):
        sj.simulate(p, None, np.zeros(3), np.zeros(2), t1=1.0, dt=1e-3)
    with pytest.raises(ValueError, match=r"qd0 must have shape \(2,\)"):
        sj.simulate(p, None, np.zeros(2), np.zeros((2, 2)), t1=1.0, dt=1e-3)
    with pytest.raises(ValueError, match="simulate_batch"):
        sj.simulate(sj.stack_params([p, p]), None, np.zeros(2), np.zeros(2), t1=1.0, dt=1e-3)
    with pytest.raises(ValueError, match="share one batch size"):
        sj.simulate_batch(
            sj.stack_params([p, p]), None, np.zeros((3, 2)), np.zeros(2), t1=1.0, dt=1e-3, in_axes=(0, None, 0, None)
        )
    with pytest.raises(ValueError, match="controller must be"):
        sj.simulate(p, "pd", np.zeros(2), np.zeros(2), t1=1.0, dt=1e-3)


def test_float32_simulation():
    p = sj.default_arm(dtype=jnp.float32)
    tr = sj.simulate(
        p, None, jnp.array([0.3, 0.2], jnp.float32), jnp.zeros(2, jnp.float32), t1=0.5, dt=1e-3, save_every=50
    )
    assert tr.q.dtype == jnp.float32
    ref = sj.simulate(sj.default_arm(), None, np.array([0.3, 0.2]), np.zeros(2), t1=0.5, dt=1e-3, save_every=50)
    np.testing.assert_allclose(tr.q, ref.q, atol=1e-4)


@pytest.mark.slow  # long: kept in the slow set
def test_saving_does_not_change_the_step_grid():
    # regression: with diffrax's ConstantStepSize an interval of n steps away from t = 0 could
    # get n + 1 unequal steps (float t1 - t0 a few ulps above n dt), so a run saved every 5
    # steps drifted from the same run saved every step (1e-5 rad under adaptive control)
    p = sj.default_arm()
    a = sj.base_parameters(p)
    ref = sj.Quintic(jnp.zeros(2), jnp.array([0.6, -0.4]), 0.2)
    c = sj.Adaptive(ref, 0.8 * a, Lambda=jnp.array([3.0, 3.0]), K_D=jnp.array([2.0, 1.0]), Gamma=0.5)
    every = sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), t1=0.3, dt=2e-3, save_every=1)
    for save in (5,):
        tr = sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), t1=0.3, dt=2e-3, save_every=save)
        np.testing.assert_allclose(tr.q, every.q[::save], rtol=0, atol=1e-14)
        np.testing.assert_allclose(tr.z, every.z[::save], rtol=0, atol=1e-13)


# --------------------------------------------------------------------------------------------
# The torque convention of a run (Trajectory.torque_hold)


def _pd():
    p = sj.default_arm()
    return p, sj.GravityPD(
        np.array([0.4, 0.3]), sj.base_parameters(p), Kp=np.array([30.0, 10.0]), Kd=np.array([5.0, 2.0])
    )


@pytest.mark.slow  # long: kept in the slow set
def test_torque_hold_of_continuous_and_sampled_runs():
    """Continuous control logs the torque at the saved times ("sample"); sampled-data control
    holds it over each step ("zoh"), which is a held interval of the log only when every
    step is saved."""
    p, c = _pd()
    z = np.zeros(2)
    run = dict(t1=0.05, dt=1e-3)
    assert sj.simulate(p, c, z, z, **run).torque_hold == "sample"
    assert sj.simulate(p, c, z, z, save_every=5, **run).torque_hold == "sample"
    assert sj.simulate(p, None, z, z, **run).torque_hold == "sample"
    sampled = sj.simulate(p, c, z, z, sensor=sj.Sensor(), **run)
    assert sampled.torque_hold == "zoh"
    coarse = sj.simulate(p, c, z, z, sensor=sj.Sensor(), save_every=5, **run)
    assert coarse.torque_hold == "sample"
    # why: saved every 5 steps, tau[j] is the torque held over the first of the 5 steps only
    # (the held torque changes within the saved interval), so at the coarse rate it is a sample
    np.testing.assert_array_equal(coarse.tau[:-1], sampled.tau[:-1:5])
    within = np.asarray(sampled.tau[:-1]).reshape(-1, 5, 2)
    assert np.all(np.any(within != within[:, :1], axis=(1, 2)))
    # jit, batches and vmap keep it (a static field)
    jitted = eqx.filter_jit(lambda s: sj.simulate(p, c, z, z, sensor=s, **run))(sj.Sensor())
    assert jitted.torque_hold == "zoh"
    P = sj.stack_params([p, p])
    batch = sj.simulate_batch(P, c, z, z, in_axes=(0, None, None, None), sensor=sj.Sensor(), **run)
    assert batch.torque_hold == "zoh" and batch.q.shape[0] == 2
    assert sj.simulate_batch(P, c, z, z, in_axes=(0, None, None, None), **run).torque_hold == "sample"
    vm = jax.vmap(lambda p: sj.simulate(p, c, z, z, sensor=sj.Sensor(), **run))(P)
    assert vm.torque_hold == "zoh"


@pytest.mark.slow  # long: kept in the slow set
def test_torque_hold_survives_tree_operations_and_default_construction():
    p, c = _pd()
    z = np.zeros(2)
    tr = sj.simulate(p, c, z, z, t1=0.05, dt=1e-3, sensor=sj.Sensor())
    assert eqx.tree_at(lambda t: t.diverged, tr, jnp.asarray(True)).torque_hold == "zoh"
    assert jax.tree.map(lambda a: jnp.stack([a, a]), tr).torque_hold == "zoh"
    # positional construction as before (8 fields): the default is the continuous "sample"
    hand = sj.Trajectory(tr.t, tr.q, tr.qd, tr.tau, tr.z, {}, tr.diverged, tr.solver_ok)
    assert hand.torque_hold == "sample"
    assert sj.Trajectory(tr.t, tr.q, tr.qd, tr.tau, tr.z, {}, tr.diverged, tr.solver_ok, None).torque_hold is None
    with pytest.raises(ValueError, match=r"Trajectory: field 'torque_hold' must be None, 'zoh' or 'sample'; got 'ZOH'"):
        sj.Trajectory(tr.t, tr.q, tr.qd, tr.tau, tr.z, {}, tr.diverged, tr.solver_ok, torque_hold="ZOH")
    # the truncated-backpropagation rollout stitches continuous segments: still "sample"
    from scarajax.tuning import rollout

    assert rollout(p, c, z, z, t1=0.04, dt=1e-3, truncate=10).torque_hold == "sample"
    # and a Dataset built from a run carries the run's convention
    assert sj.Dataset.from_trajectory(tr).torque_hold == "zoh"
    assert sj.Dataset.from_trajectory(hand).torque_hold == "sample"


@pytest.mark.slow  # 12 s
def test_a_run_resumed_with_t0_and_z0_equals_the_whole_run():
    """The public seam for composing rollouts: the second half started from the first half's
    end state, time and controller state reproduces the whole run (adaptive law: z matters)."""
    p = sj.default_arm()
    ref = sj.FourierSeries(q0=jnp.array([0.3, 0.5]), a=jnp.array([[0.3], [0.2]]), b=jnp.zeros((2, 1)), omega=2.0)
    c = sj.Adaptive(ref, sj.base_parameters(p) * 0.8, Lambda=5.0, K_D=20.0, Gamma=1.0)
    whole = sj.simulate(p, c, ref(0.0).q, ref(0.0).qd, t1=0.4, dt=1e-3)
    # the first half given its start time (strongly typed, as a saved time is) and state as arrays
    # too: the halves are one program
    z_start = c.init_state(ref(0.0).q, ref(0.0).qd)
    first = sj.simulate(p, c, ref(0.0).q, ref(0.0).qd, t1=0.2, dt=1e-3, t0=jnp.asarray(0.0, whole.t.dtype), z0=z_start)
    second = sj.simulate(p, c, first.q[-1], first.qd[-1], t1=0.2, dt=1e-3, t0=first.t[-1], z0=first.z[-1])
    np.testing.assert_allclose(first.q, whole.q[:201], rtol=0, atol=1e-13)
    np.testing.assert_allclose(second.t, whole.t[200:], rtol=0, atol=1e-15)
    np.testing.assert_allclose(second.q, whole.q[200:], rtol=0, atol=1e-13)
    np.testing.assert_allclose(second.z, whole.z[200:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(second.e, whole.e[200:], rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="sampled-data run .* starts at t0 = 0"):
        sj.simulate(p, c, ref(0.0).q, ref(0.0).qd, t1=0.2, dt=1e-3, t0=0.1, sensor=sj.Sensor())
    with pytest.raises(ValueError, match="z0 must have the structure"):
        sj.simulate(p, c, ref(0.0).q, ref(0.0).qd, t1=0.2, dt=1e-3, z0=(1.0, 2.0))


def test_horizon_is_the_public_step_grid_check():
    h = sj.horizon(1.0, 1e-3, 10)
    assert (h.n_steps, h.n_saves, h.t1, h.dt) == (1000, 100, 1.0, 1e-3)
    with pytest.raises(ValueError, match="tune: dt must be positive"):
        sj.horizon(1.0, -1e-3, func="tune")
    with pytest.raises(ValueError, match="save_every"):
        sj.horizon(1.0, 1e-3, True)


@pytest.mark.slow  # 16 s: six functions compiled twice
def test_run_config_is_the_one_options_object():
    """Every function that simulates takes a RunConfig or its fields as keywords, with the same
    result; both at once, unknown options or a bad horizon are clear errors naming the caller."""
    p = sj.default_arm()
    c = sj.ComputedTorque(sj.SetPoint(jnp.array([0.4, -0.2])), p, Kp=[100.0, 100.0], Kd=[20.0, 20.0])
    kw = dict(t1=0.2, dt=2e-3, save_every=5, tau_max=jnp.array([50.0, 20.0]))
    run = sj.RunConfig(**kw)
    a = sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), run)
    b = sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), **kw)
    np.testing.assert_array_equal(a.q, b.q)
    s1 = sj.sweep(c, p, {"Kp": [50.0, 100.0]}, run, q0=jnp.zeros(2))
    s2 = sj.sweep(c, p, {"Kp": [50.0, 100.0]}, q0=jnp.zeros(2), **kw)
    np.testing.assert_array_equal(s1.values, s2.values)
    loss = sj.TrackingError()
    l1 = sj.batch_loss(c, p, loss, jnp.zeros(2), jnp.zeros(2), run)
    l2 = sj.batch_loss(c, p, loss, jnp.zeros(2), jnp.zeros(2), **kw)
    assert float(l1) == float(l2) > 0
    with pytest.raises(ValueError, match="simulate: give the run options as run=RunConfig"):
        sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), run, dt=1e-3)
    with pytest.raises(TypeError, match="sweep: unexpected keyword argument.*'t_1'"):
        sj.sweep(c, p, {"Kp": [50.0]}, t_1=0.2, dt=1e-3, q0=jnp.zeros(2))
    with pytest.raises(TypeError, match="monte_carlo: missing dt"):
        sj.monte_carlo(c, p, None, 4, jax.random.key(0), t1=0.2, progress=False)
    with pytest.raises(ValueError, match="RunConfig: t1 must be at least dt"):
        sj.RunConfig(t1=1e-4, dt=1e-3)
    with pytest.raises(ValueError, match="batch_loss: tau_max must be a scalar or have shape \\(2,\\)"):
        sj.batch_loss(c, p, loss, jnp.zeros(2), jnp.zeros(2), t1=0.2, dt=1e-3, tau_max=jnp.ones(3))


def test_default_adjoint_chooses_by_the_memory_of_its_checkpoints(monkeypatch):
    """A fixed-step run that chose no adjoint checkpoints every step of a save interval while
    its checkpoints fit the budget, and falls back to diffrax's recursive scheme above it or
    with adaptive steps; an adjoint the caller chose is kept."""
    from scarajax import simulation

    run = sj.RunConfig(t1=0.3, dt=1e-3, save_every=10)
    cols = tuple(jnp.zeros(8) for _ in range(4))
    assert simulation._default_adjoint(run, simulation._integration(run), cols, True).checkpoints == 11
    big = tuple(jnp.zeros(2**20) for _ in range(4))  # 30 x 11 checkpoints of 32 MiB each
    assert simulation._default_adjoint(run, simulation._integration(run), big, True).checkpoints is None
    mine = sj.RunConfig(t1=0.3, dt=1e-3, save_every=10, adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=3))
    assert simulation._default_adjoint(mine, simulation._integration(mine), cols, True).checkpoints == 3
    adaptive = sj.RunConfig(
        t1=0.3,
        dt=1e-3,
        save_every=10,
        solver=diffrax.Tsit5(),
        stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-8),
    )
    assert simulation._default_adjoint(adaptive, simulation._integration(adaptive), cols, True).checkpoints is None
    # one arm of a user's jax.vmap(simulate): no budget can be judged, the recursive scheme stays
    assert simulation._default_adjoint(run, simulation._integration(run), cols, False).checkpoints is None
    monkeypatch.setattr(simulation, "EVERY_STEP_CHECKPOINT_BYTES", 0)
    assert simulation._default_adjoint(run, simulation._integration(run), cols, True).checkpoints is None


@pytest.mark.slow
def test_default_adjoint_gives_the_recursive_schemes_gradient(monkeypatch):
    """On random arms, the gradient with the default adjoint equals that of an explicit
    `RecursiveCheckpointAdjoint()` on both sides of the memory budget."""
    from scarajax import simulation

    B = 8
    P = sj.random_arm(jax.random.key(11), (B,))
    a_hat = jax.vmap(sj.base_parameters)(P) * (1 + 0.1 * jax.random.uniform(jax.random.key(12), (B, 7)))
    ref = sj.Quintic(np.zeros(2), np.array([0.6, -0.4]), 0.25)
    ct = sj.ComputedTorque(ref, a_hat, Kp=jnp.array([90.0, 70.0]), Kd=jnp.array([18.0, 15.0]))
    axes = eqx.tree_at(lambda c: c.a_hat, jax.tree.map(lambda _: None, ct), 0, is_leaf=lambda x: x is None)
    q0 = 0.05 * jax.random.normal(jax.random.key(13), (B, 2))

    def loss(gains, adjoint=None):
        c = eqx.tree_at(lambda c: (c.Kp, c.Kd), ct, (gains[:2], gains[2:]))
        tr = sj.simulate_batch(
            P, c, q0, jnp.zeros_like(q0), t1=0.3, dt=1e-3, save_every=10, in_axes=(0, axes, 0, 0), adjoint=adjoint
        )
        return jnp.mean(tr.e**2)

    g0 = jnp.array([90.0, 70.0, 18.0, 15.0])
    want = jax.grad(lambda g: loss(g, diffrax.RecursiveCheckpointAdjoint()))(g0)
    np.testing.assert_allclose(jax.grad(loss)(g0), want, rtol=1e-10)
    monkeypatch.setattr(simulation, "EVERY_STEP_CHECKPOINT_BYTES", 0)
    np.testing.assert_allclose(jax.grad(loss)(g0), want, rtol=1e-10)


@pytest.mark.parametrize("dt", [0.0, -1e-3, float("nan"), float("inf"), True, "1e-3", [1e-3, 2e-3]])
def test_fixed_step_grid_refuses_a_bad_step(dt):
    with pytest.raises(ValueError, match=r"fixed_step_grid: dt must be a finite positive real scalar; got dt="):
        sj.fixed_step_grid(dt)


def test_fixed_step_grid_takes_n_equal_steps():
    # [0.24, 0.27] is a few ulps more than 3 steps of 0.01: diffrax's own constant step takes 4
    term = diffrax.ODETerm(lambda t, y, args: jnp.cos(t) * y)
    steps, dt0 = sj.fixed_step_grid(0.01, jnp.float64)
    assert dt0 is None
    t0 = jnp.float64(8 * 0.03)
    kw = dict(saveat=diffrax.SaveAt(t1=True), max_steps=8)
    ours = diffrax.diffeqsolve(term, sj.RK4(), t0, t0 + 0.03, dt0, jnp.float64(1.0), stepsize_controller=steps, **kw)
    theirs = diffrax.diffeqsolve(term, sj.RK4(), t0, t0 + 0.03, 0.01, jnp.float64(1.0), **kw)
    assert int(ours.stats["num_steps"]) == 3 and int(theirs.stats["num_steps"]) == 4


def test_a_sharded_batch_keeps_its_reference_shared():
    # the gains get a batch axis (their cotangents summed once), the reference's leaves do not
    # (it is a function of time alone, evaluated once for the batch)
    from jax.sharding import Mesh

    from scarajax import simulation

    B = 8
    ref = sj.JointFromTask(sj.TaskLine(jnp.array([0.5, 0.2]), jnp.array([0.6, 0.3]), 1.0), sj.default_arm())
    ct = sj.ComputedTorque(ref, jnp.ones((B, 7)), Kp=jnp.ones(2), Kd=jnp.ones(2))
    axes = eqx.tree_at(lambda c: c.a_hat, jax.tree.map(lambda _: None, ct), 0, is_leaf=lambda x: x is None)
    mesh = Mesh(np.array(jax.devices()[:1]), ("batch",))
    placed, out_axes = simulation._shard(ct, axes, mesh, B)
    assert out_axes.Kp == 0 and out_axes.Kd == 0 and placed.Kp.shape == (B, 2)
    assert all(a is None for a in jax.tree.leaves(out_axes.reference, is_leaf=lambda x: x is None))
    assert jax.tree.map(jnp.shape, placed.reference) == jax.tree.map(jnp.shape, ref)


@pytest.mark.slow  # ~20 s each (compiling the backward solve): the default suite is near its 8 minutes
@pytest.mark.parametrize("batched", [False, True])
def test_backsolve_adjoint_takes_the_gradient_of_the_default_one(batched):
    # diffrax's BacksolveAdjoint needs everything it differentiates passed as `args`: the plant,
    # the controller and the torque limits reach the vector field so (closed over, it raised
    # CustomVJPException); the limits at 70 % of the unsaturated peak, so that they act
    P = sj.random_arm(jax.random.key(7), (3,))
    ref = sj.Quintic(np.zeros(2), np.array([0.5, -0.4]), 0.3)
    Kp, Kd = sj.ComputedTorque.critically_damped(12.0)
    a_hat = jax.vmap(sj.base_parameters)(P) * 1.1
    kw = dict(t1=0.3, dt=1e-3, save_every=10)
    one = jax.tree.map(lambda v: v[0], P)
    free = sj.simulate(one, sj.ComputedTorque(ref, a_hat[0], Kp=Kp, Kd=Kd), jnp.zeros(2), jnp.zeros(2), **kw)
    tm0 = 0.7 * jnp.max(jnp.abs(free.tau), axis=0)

    def loss(theta, adjoint):
        kp, scale, tm = theta
        plant = P.replace(m2=P.m2 * scale)
        if batched:
            c = sj.ComputedTorque(ref, a_hat, Kp=kp, Kd=Kd)
            axes = eqx.tree_at(lambda x: x.a_hat, jax.tree.map(lambda _: None, c), 0, is_leaf=lambda x: x is None)
            tr = sj.simulate_batch(
                plant,
                c,
                jnp.zeros(2),
                jnp.zeros(2),
                in_axes=(0, axes, None, None),
                adjoint=adjoint,
                tau_max=tm,
                **kw,
            )
        else:
            c = sj.ComputedTorque(ref, a_hat[0], Kp=kp, Kd=Kd)
            first = jax.tree.map(lambda v: v[0], plant)
            tr = sj.simulate(first, c, jnp.zeros(2), jnp.zeros(2), adjoint=adjoint, tau_max=tm, **kw)
        return jnp.sum(tr.e**2)

    theta = (Kp, jnp.asarray(1.0), tm0)
    want = jax.grad(loss)(theta, None)
    got = jax.grad(loss)(theta, diffrax.BacksolveAdjoint(solver=sj.RK4()))
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        assert np.all(np.isfinite(w)) and np.abs(w).max() > 0
        assert np.abs(g - w).max() <= 1e-6 * np.abs(w).max(), (g, w)
