"""The closed-loop vector field is traced once per run: a rollout traces its controller twice
(the field and the saved torques) instead of once per diffrax probe and RK4 stage, the numbers
are the ones traced inline, and a later run never reuses an earlier run's trace (a controller
whose behaviour changed between runs while its static part compares equal)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scarajax as sj
from scarajax import simulation
from scarajax.control.base import Controller

T1, DT = 0.1, 5e-3
TRACES = {"n": 0}


class CountingPD(Controller):
    """A PD law whose trace count is kept (every call of `__call__` under `jit` is a trace);
    `sign` is static, so two values are two structures."""

    Kp: jax.Array
    Kd: jax.Array
    sign: float = eqx.field(static=True, default=1.0)

    def __call__(self, t, q, qd, z):
        TRACES["n"] += 1
        return self.sign * (self.Kp * (jnp.array([0.5, -0.3]) - q) - self.Kd * qd), z


class Unhashable:
    __hash__ = None

    def __init__(self, target):
        self.target = target


class UnhashablePD(Controller):
    """A controller with an unhashable non-array leaf: traced the old way, still right."""

    Kp: jax.Array
    where: Unhashable

    def __call__(self, t, q, qd, z):
        TRACES["n"] += 1
        return self.Kp * (jnp.asarray(self.where.target, q.dtype) - q) - 3.0 * qd, z


def final_angle(p, c):
    return eqx.filter_jit(lambda p, c: sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), t1=T1, dt=DT).q[-1])(p, c)


def test_a_rollout_traces_its_controller_twice():
    p = sj.default_arm()
    TRACES["n"] = 0
    c = CountingPD(jnp.array([40.0, 30.0]), jnp.array([6.0, 5.0]))
    q1 = final_angle(p, c)
    assert TRACES["n"] == 2  # the vector field (all probes and stages) and the saved torques
    q2 = final_angle(sj.random_arm(jax.random.key(3)), CountingPD(jnp.array([20.0, 10.0]), jnp.array([3.0, 2.0])))
    assert TRACES["n"] == 4  # another run: traced anew (its own cache), twice
    assert not np.allclose(q1, q2)
    # a static field acts
    q3 = final_angle(p, CountingPD(c.Kp, c.Kd, sign=-1.0))
    assert TRACES["n"] == 6 and not np.allclose(q1, q3)
    # an unhashable static part is traced as before (once per probe and stage) and works
    TRACES["n"] = 0
    c = UnhashablePD(jnp.array([40.0, 30.0]), Unhashable([0.5, -0.3]))
    q4 = jax.jit(lambda: sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), t1=T1, dt=DT).q[-1])()
    assert TRACES["n"] > 2 and np.all(np.isfinite(q4))


DAMPING = {"d": 3.0}


def damping(qd):
    return DAMPING["d"] * qd


class LawPD(Controller):
    """A PD law whose damping is a plain function: a static leaf whose behaviour can change."""

    law: object = eqx.field(static=True)

    def __call__(self, t, q, qd, z):
        return 40.0 * (jnp.array([0.5, -0.3]) - q) - self.law(qd), z


@pytest.mark.parametrize("static", [pytest.param(False, marks=pytest.mark.slow), True])
def test_a_later_run_never_reuses_a_stale_trace(static):
    """The same controller, its damping function reading a setting changed between two runs, or
    a static 0.0 then -0.0 (equal, yet `copysign` tells them apart): each run gives what a run
    traced afresh gives (a cache shared across runs returned the first run's numbers)."""
    p = sj.default_arm()

    def run(c):
        return np.asarray(sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), t1=T1, dt=DT).q[-1])

    if not static:
        c = LawPD(damping)
        DAMPING["d"] = 3.0
        first = run(c)
        DAMPING["d"] = 12.0
        second = run(c)
        fresh = run(LawPD(lambda qd: 12.0 * qd))
    else:

        class Signed(CountingPD):
            def __call__(self, t, q, qd, z):
                tau, z = super().__call__(t, q, qd, z)
                return tau + jnp.copysign(5.0, self.sign), z

        first = run(Signed(jnp.array([40.0, 30.0]), jnp.array([6.0, 5.0]), sign=0.0))
        second = run(Signed(jnp.array([40.0, 30.0]), jnp.array([6.0, 5.0]), sign=-0.0))
        fresh = np.asarray(
            jax.jit(lambda: sj.simulate(p, Signed(jnp.array([40.0, 30.0]), jnp.array([6.0, 5.0]), sign=-0.0),
                                        jnp.zeros(2), jnp.zeros(2), t1=T1, dt=DT).q[-1])()
        )  # fmt: skip
    assert not np.allclose(first, second)
    np.testing.assert_allclose(second, fresh, rtol=1e-12, atol=1e-14)


def _uncached(monkeypatch):
    monkeypatch.setattr(simulation, "_traced_once", lambda fn: fn)


@pytest.mark.parametrize("mode", ["continuous", pytest.param("sampled", marks=pytest.mark.slow)])
def test_the_cached_trace_gives_the_inline_numbers(monkeypatch, mode):
    # random arms and an adaptive law (a controller state), on both paths
    plants = jax.vmap(sj.random_arm)(jax.random.split(jax.random.key(11), 3))
    a = sj.base_parameters(sj.default_arm())
    ref = sj.Quintic(jnp.zeros(2), jnp.array([0.6, -0.4]), 0.08)
    c = sj.Adaptive(ref, 0.7 * a, Lambda=jnp.array([3.0, 4.0]), K_D=jnp.array([5.0, 2.0]), Gamma=0.5)
    sensor = sj.Sensor(counts_per_rev=4096.0, noise_std=1e-4, key=jax.random.key(2)) if mode == "sampled" else None
    run = sj.RunConfig(t1=T1, dt=DT, save_every=2, tau_max=jnp.array([60.0, 30.0]), sensor=sensor)

    def results():
        tr = jax.jit(jax.vmap(lambda p: sj.simulate(p, c, jnp.array([0.1, 0.0]), jnp.zeros(2), run)))(plants)
        return jax.tree.map(np.asarray, (tr.q, tr.qd, tr.tau, tr.z, tr.info))

    cached = results()
    _uncached(monkeypatch)
    inline = results()
    for x, y in zip(jax.tree.leaves(cached), jax.tree.leaves(inline), strict=True):
        np.testing.assert_array_equal(x, y)  # bit-identical: the same program


@pytest.mark.slow  # two reverse-mode compilations
def test_the_cached_trace_gives_the_inline_gradient(monkeypatch):
    p = sj.random_arm(jax.random.key(5))
    ref = sj.Quintic(jnp.zeros(2), jnp.array([0.6, -0.4]), 0.08)
    c = sj.ComputedTorque(ref, 0.8 * sj.base_parameters(p), Kp=jnp.array([30.0, 20.0]), Kd=jnp.array([8.0, 6.0]))

    def gradient():
        def loss(Kp):
            tr = sj.simulate(p, eqx.tree_at(lambda k: k.Kp, c, Kp), jnp.zeros(2), jnp.zeros(2), t1=T1, dt=DT)
            return jnp.sum((tr.q - tr.target.q) ** 2) + 1e-4 * jnp.sum(tr.tau**2)

        return np.asarray(jax.jit(jax.grad(loss))(c.Kp))

    cached = gradient()
    _uncached(monkeypatch)
    np.testing.assert_array_equal(cached, gradient())


def test_an_eager_run_of_the_same_program_is_not_compiled_again():
    """An eager `simulate` is traced every time (never stale) but compiled once per program:
    another arm, other gains or another start (the same structure) compile nothing; the
    numbers are those of a program compiled afresh; a static change is a new program."""
    from jax._src import monitoring

    from scarajax import _programs

    compiles = []

    def listen(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    monitoring.register_event_duration_secs_listener(listen)
    try:
        ref = sj.Quintic(jnp.zeros(2), jnp.array([0.6, -0.4]), 0.08)
        a = sj.base_parameters(sj.default_arm())

        def controller(Kp):
            return sj.ComputedTorque(ref, 0.9 * a, Kp=Kp, Kd=jnp.array([8.0, 6.0]))

        def run(p, c, q0):
            return sj.simulate(p, c, q0, jnp.zeros(2), t1=T1, dt=DT)

        run(sj.default_arm(), controller(jnp.array([30.0, 20.0])), jnp.zeros(2))
        args = (sj.random_arm(jax.random.key(4)), controller(jnp.array([50.0, 10.0])), jnp.array([0.1, -0.2]))
        jax.block_until_ready(args)
        before, n = _programs.program_counts(), len(compiles)
        tr = run(*args)
        after = _programs.program_counts()
        assert len(compiles) == n, compiles[n:]  # XLA compiled nothing
        assert after["reused"] == before["reused"] + 1 and after["compiled"] == before["compiled"]
        # the same numbers as a program of its own (the run under an outer jit: compiled anew)
        fresh = eqx.filter_jit(run)(*args)
        np.testing.assert_allclose(tr.q, fresh.q, rtol=0, atol=1e-13)
        np.testing.assert_allclose(tr.tau, fresh.tau, rtol=1e-13, atol=1e-12)
        assert len(compiles) > n  # (that one was compiled)
        # (a new program for another one: test_the_kept_programs_are_bounded, and the stale-trace
        # tests above, whose changed behaviour is a changed program)
    finally:
        monitoring.unregister_event_duration_listener(listen)


def test_the_kept_programs_are_bounded(monkeypatch):
    from scarajax import _programs

    monkeypatch.setattr(_programs, "PROGRAMS_KEPT", 2)
    before = _programs.program_counts()
    for k in (1.0, 2.0, 3.0, 1.0):  # three programs (the constant is in each), the first dropped
        np.testing.assert_array_equal(
            _programs.compiled_call(lambda x, k=k: x * k, jnp.arange(3.0)), jnp.arange(3.0) * k
        )
    after = _programs.program_counts()
    assert len(_programs._programs) == 2
    assert after["compiled"] - before["compiled"] == 4 and after["reused"] == before["reused"]
    _programs.compiled_call(lambda x: x * 3.0, jnp.arange(3.0))  # still kept
    assert _programs.program_counts()["reused"] == after["reused"] + 1
    # under a trace: the function itself, no program
    assert jax.jit(lambda x: _programs.compiled_call(lambda y: y * 5.0, x))(jnp.ones(2)).tolist() == [5.0, 5.0]
    assert _programs.program_counts()["compiled"] == after["compiled"]


class CallbackPD(Controller):
    """A PD law whose damping gain comes from Python through a host callback."""

    gain: object = eqx.field(static=True)

    def __call__(self, t, q, qd, z):
        d = jax.pure_callback(lambda: np.asarray(self.gain(), np.float64), jax.ShapeDtypeStruct((), jnp.float64))
        return 40.0 * (jnp.array([0.5, -0.3]) - q) - d * qd, z


@pytest.mark.slow  # 8 s
def test_a_program_with_a_host_callback_runs_its_own_function():
    """A callback's Python function is not in the program's text (only its index): two runs
    that differ only in it must not share a compiled program."""
    from scarajax import _programs

    p = sj.default_arm()

    def run(c):
        return np.asarray(sj.simulate(p, c, jnp.zeros(2), jnp.zeros(2), t1=T1, dt=DT).q[-1])

    before = _programs.program_counts()
    low, high = run(CallbackPD(lambda: 3.0)), run(CallbackPD(lambda: 12.0))
    assert _programs.program_counts()["reused"] == before["reused"]
    assert not np.allclose(low, high)
    np.testing.assert_allclose(high, run(LawPD(lambda qd: 12.0 * qd)), rtol=1e-12, atol=1e-14)
