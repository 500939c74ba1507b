"""The notes' second-order sliding-mode example (scarajax.control.sliding_example)."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scarajax.control.sliding_example import SecondOrderSlidingExample

A, K, ALPHA = 1.0, 4.0, 0.8  # a^2 < 4k: region I is a focus; |lambda_s| = 1.56 > alpha
DT = 1e-3
X0S = jnp.array([[1.0, 0.5], [-1.0, 2.0], [0.2, -3.0], [-0.5, -0.5], [0.0, 1.0]])


def _run(ex, x0s, t1, gains=None, save_every=1):
    """Runs from each initial state, switched (`gains=None`) or with one fixed gain per run."""
    if gains is None:
        return jax.jit(jax.vmap(lambda x0: ex.simulate_phase(x0, t1=t1, dt=DT, save_every=save_every)))(x0s)
    f = jax.vmap(lambda x0, g: ex.simulate_phase(x0, t1=t1, dt=DT, save_every=save_every, gain=g))
    return jax.jit(f)(x0s, gains)


@pytest.fixture(scope="module")
def ex():
    return SecondOrderSlidingExample(A, K, ALPHA)


@pytest.fixture(scope="module")
def switched(ex):
    return _run(ex, X0S, 12.0)


def test_region_I_is_an_unstable_focus_and_II_a_saddle(ex):
    e = ex.eigen()
    A_I, A_II = (np.asarray(m) for m in ex.matrices())
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(A_I)), np.sort_complex(np.asarray(e.region_I)))
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(A_II)), np.sort_complex(np.asarray(e.region_II)))
    ev_I = np.asarray(e.region_I)
    assert np.all(ev_I.real > 0) and np.all(np.abs(ev_I.imag) > 0)  # unstable focus
    ev_II = np.asarray(e.region_II)
    assert np.all(ev_II.imag == 0) and ev_II.real.min() < 0 < ev_II.real.max()  # saddle
    lam_s, v_s = float(e.lambda_stable), np.asarray(e.v_stable)
    np.testing.assert_allclose(lam_s, (A - np.sqrt(A**2 + 4 * K)) / 2)
    np.testing.assert_allclose(A_II @ v_s, lam_s * v_s, atol=1e-14)
    np.testing.assert_allclose(A_II @ np.asarray(e.v_unstable), float(e.lambda_unstable) * np.asarray(e.v_unstable))
    # a^2 > 4k: region I becomes an unstable node (real, positive eigenvalues)
    node = SecondOrderSlidingExample(5.0, 4.0, 0.5).eigen().region_I
    assert np.all(np.asarray(node).imag == 0) and np.all(np.asarray(node).real > 0)


def test_region_signs(ex):
    x = jnp.array([[1.0, 0.0], [1.0, -2.0], [-1.0, 0.0], [-1.0, 2.0], [0.0, 1.0], [1.0, -ALPHA]])
    np.testing.assert_array_equal(np.asarray(ex.region(x)), [1, -1, 1, -1, 0, 0])
    np.testing.assert_allclose(ex.vector_field(0.0, jnp.array([1.0, 0.0])), [0.0, -K])  # phi = +k
    np.testing.assert_allclose(ex.vector_field(0.0, jnp.array([1.0, -2.0])), [-2.0, -2 * A + K])  # phi = -k


def test_sliding_condition():
    ex = SecondOrderSlidingExample(A, K, ALPHA)
    assert bool(ex.sliding_condition())
    lam = float(ex.max_alpha())
    assert not bool(SecondOrderSlidingExample(A, K, 1.01 * lam).sliding_condition())
    assert bool(SecondOrderSlidingExample(A, K, 0.99 * lam).sliding_condition())
    # S Sdot < 0 on both sides of the line, near it, exactly when the condition holds
    for alpha, slides in ((ALPHA, True), (1.2 * lam, False)):
        e = SecondOrderSlidingExample(A, K, alpha)
        prods = []
        for x1 in (-1.0, 0.5, 2.0):
            for dS in (-1e-6, 1e-6):
                x = jnp.array([x1, -alpha * x1 + dS])
                f = e.vector_field(0.0, x)
                prods.append(float(e.S(x) * (alpha * f[0] + f[1])))
        assert (max(prods) < 0) == slides, (alpha, prods)


def test_switched_system_converges_to_the_origin(switched):
    x = np.asarray(switched.x)
    n0 = np.linalg.norm(x[:, 0], axis=1)
    nT = np.linalg.norm(x[:, -1], axis=1)
    assert np.all(np.isfinite(x))
    assert np.all(nT < 1e-3 * n0), nT / n0


def test_state_stays_on_the_line_and_slides_along_it(switched):
    t, x, S = np.asarray(switched.t[0]), np.asarray(switched.x), np.asarray(switched.S)
    for i in range(len(X0S)):
        reached = np.nonzero(np.abs(S[i]) <= 1e-9 + 10 * DT * np.abs(x[i, :, 0]))[0]
        assert reached.size, f"run {i} never reached S = 0"
        r = reached[0]
        assert t[r] < 3.0
        x1 = x[i, r:, 0]
        # |S| stays within a few steps' worth of |Sdot| ~ (k + alpha (alpha + a)) |x1|
        bound = 3 * DT * (K + ALPHA * (ALPHA + A)) * np.abs(x1) + 1e-12
        assert np.all(np.abs(S[i, r:]) <= bound), np.max(np.abs(S[i, r:]) / bound)
        # on the line: x2 = -alpha x1 and x1(t) = x1(t_r) exp(-alpha (t - t_r))
        np.testing.assert_allclose(x[i, r:, 1], -ALPHA * x1, atol=0, rtol=3e-2)
        pred = x1[0] * np.exp(-ALPHA * (t[r:] - t[r]))
        assert np.max(np.abs(x1 - pred)) <= 1e-2 * np.abs(x1[0])
        assert np.all(np.diff(np.abs(x1)) < 0)


def test_boundary_layer_keeps_the_state_in_the_sector_and_converges():
    phi = 0.1
    ex = SecondOrderSlidingExample(A, K, ALPHA, boundary_layer=phi)
    tr = _run(ex, X0S, 12.0, save_every=5)
    x, S = np.asarray(tr.x), np.asarray(tr.S)
    for i in range(len(X0S)):
        inside = np.abs(S[i]) <= phi * np.abs(x[i, :, 0])
        r = np.nonzero(inside)[0][0]
        assert np.all(inside[r:]), f"run {i} left the layer"
        # inside the sector the slope x2 / x1 is within alpha -+ phi
        assert np.all(np.abs(x[i, r:, 1] / x[i, r:, 0] + ALPHA) <= phi + 1e-12)
        assert np.linalg.norm(x[i, -1]) < 1e-3 * np.linalg.norm(x[i, 0])
        # no chattering: inside the layer S crosses zero at most once (a linear, overdamped
        # motion), where the pure switching law crosses it at almost every step
        assert np.count_nonzero(np.diff(np.sign(S[i, r:]))) <= 1


def test_switching_chatters_at_the_step_rate(switched):
    """With fixed RK4 steps the step ends stay just on the region-II side of the line (the
    inner stages switch), and S / x1 zig-zags from step to step: chattering at the step rate."""
    x, S = np.asarray(switched.x[0]), np.asarray(switched.S[0])
    r = np.nonzero(np.diff(np.sign(S)))[0][0] + 1  # first crossing of the line
    ratio = S[r : r + 1000] / x[r : r + 1000, 0]
    zigzags = np.count_nonzero(np.diff(np.sign(np.diff(ratio))))
    assert zigzags > 500
    assert np.all(np.abs(ratio) < 3 * DT * (K + ALPHA * (ALPHA + A)))


def test_fixed_gain_diverges(ex):
    # phi = +k: region I's unstable focus everywhere; phi = -k: region II's saddle, which
    # diverges except along its stable eigenvector
    v_s = ex.eigen().v_stable
    x0s = jnp.concatenate([X0S[:3], X0S[:3], v_s[None]])
    gains = jnp.array([K] * 3 + [-K] * 3 + [-K])
    tr = _run(ex, x0s, 8.0, gains, save_every=100)
    n = np.linalg.norm(np.asarray(tr.x), axis=-1)
    assert np.all(n[:6, -1] > 20 * n[:6, 0]), n[:, -1]
    # the saddle's stable eigenvector: x(t) = v_s exp(lambda_s t) (for a while: rounding
    # excites the unstable direction, growing as exp(lambda_u t))
    lam_s = float(ex.eigen().lambda_stable)
    np.testing.assert_allclose(tr.x[6, 10], v_s * np.exp(lam_s * float(tr.t[6, 10])), rtol=1e-6)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(a=0.0, k=4.0, alpha=0.8), "a must be positive"),
        (dict(a=-1.0, k=4.0, alpha=0.8), "a must be positive"),
        (dict(a=1.0, k=0.0, alpha=0.8), "k must be positive"),
        (dict(a=1.0, k=4.0, alpha=-0.1), "alpha must be positive"),
        (dict(a=1.0, k=4.0, alpha=0.8, boundary_layer=-0.1), "boundary_layer must be non-negative"),
    ],
)
def test_invalid_parameters(kw, match):
    with pytest.raises(ValueError, match=match):
        SecondOrderSlidingExample(**kw)


def test_invalid_simulation_arguments(ex):
    with pytest.raises(ValueError, match="dt must be positive"):
        ex.simulate_phase(jnp.ones(2), t1=1.0, dt=0.0)
    with pytest.raises(ValueError, match="x0 must have shape"):
        ex.simulate_phase(jnp.ones(3), t1=1.0, dt=0.01)


def test_gradients_through_the_smooth_version():
    """The smooth law is differentiable through the simulation (forward mode: its compile is
    cheaper here than the reverse-mode checkpointed adjoint's)."""

    def final_norm(alpha):
        e = SecondOrderSlidingExample(A, K, alpha, boundary_layer=0.1)
        tr = e.simulate_phase(jnp.array([1.0, 0.5]), t1=2.0, dt=2e-2, save_every=100, adjoint=diffrax.ForwardMode())
        return jnp.sum(tr.x[-1] ** 2)

    f = jax.jit(final_norm)
    g = jax.jit(lambda a: jax.jvp(final_norm, (a,), (jnp.ones_like(a),))[1])(jnp.asarray(ALPHA))
    h = 1e-5
    fd = (f(ALPHA + h) - f(ALPHA - h)) / (2 * h)
    assert np.isfinite(float(g)) and float(g) < 0  # a steeper line slides faster
    np.testing.assert_allclose(g, fd, rtol=1e-4)


def _rk4_on_the_grid(ex, x0, gain, dt, n):
    """Classical RK4 with n steps of exactly dt, in NumPy."""
    f = lambda t, x: np.asarray(ex.vector_field(t, jnp.asarray(x), jnp.asarray(gain)))  # noqa: E731
    x, xs = np.asarray(x0, float), [np.asarray(x0, float)]
    for k in range(n):
        t = k * dt
        k1 = f(t, x)
        k2 = f(t + dt / 2, x + dt / 2 * k1)
        k3 = f(t + dt / 2, x + dt / 2 * k2)
        k4 = f(t + dt, x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        xs.append(x)
    return np.array(xs)


@pytest.mark.parametrize("dt, save_every, n", [(0.01, 3, 99), (1e-3, 7, 350), (0.02, 1, 50)])
def test_phase_runs_take_equal_steps_of_dt(ex, dt, save_every, n):
    # diffrax's ConstantStepSize gave some intervals n + 1 unequal steps (t1 - t0 a few ulps
    # above n dt): 2.8e-9 off the grid's RK4 at dt = 0.01, save_every = 3
    x0 = jnp.array([1.0, 0.5])
    tr = ex.simulate_phase(x0, t1=n * dt, dt=dt, save_every=save_every, gain=K)
    want = _rk4_on_the_grid(ex, x0, K, dt, n)[::save_every]
    assert np.abs(np.asarray(tr.x) - want).max() <= 1e-13


def test_phase_runs_carry_no_host_callback(ex):
    # a host callback keeps JAX's persistent cache from storing the program
    jaxpr = jax.make_jaxpr(lambda x0: ex.simulate_phase(x0, t1=0.1, dt=0.01, save_every=2).x)(jnp.ones(2))
    assert "callback" not in str(jaxpr)
