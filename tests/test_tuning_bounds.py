"""Bounded gains in `tune`: the bounded map keeps gains (a matrix's eigenvalues) inside the
bounds on random parameters and inverts `to_theta`, its derivative is the finite-difference
one in forward and reverse mode, tuning stays inside bounds that unbounded tuning leaves (Adam
in forward mode, L-BFGS with its line search), and bad bounds are refused by name."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.test_util import check_grads

import scarajax as sj
from scarajax import losses, tuning

DT, T1, SAVE = 2e-3, 0.3, 5  # as in test_tuning: short runs keep the compiled steps small
LOSS = losses.TrackingError() + 1e-7 * losses.Effort()
ROUNDING = 1e-12  # bounds hold to rounding (a few ulps at saturation), float64
FD_RTOL = 1e-5  # central differences with h = 1e-5 (truncation ~h^2, rounding ~1e-11 / h)
BOUNDS = {"Kp": (5.0, 60.0), "Kd": (1.0, 12.0)}


def inside(K, lo, hi, matrix=False):
    v = np.linalg.eigvalsh(np.asarray(K)) if matrix else np.asarray(K)
    return bool(np.all(v >= lo * (1 - ROUNDING)) and np.all(v <= hi * (1 + ROUNDING)))


def test_the_bounded_map_stays_inside_and_inverts_to_theta():
    rng = np.random.default_rng(0)
    for _ in range(50):
        lo = float(np.exp(rng.uniform(-3, 2)))
        hi = lo * float(np.exp(rng.uniform(0.1, 8)))
        scale = rng.choice([0.1, 3.0, 100.0])  # near the centre, across it, deep in saturation
        v = tuning.from_theta(jnp.asarray(scale * rng.normal(size=2)), bounds=(lo, hi))
        M = tuning.from_theta(jnp.asarray(scale * rng.normal(size=(3, 3))), bounds=(lo, hi))
        s = tuning.from_theta(jnp.asarray(scale * rng.normal(size=4)), bounds=(-lo, hi), signed=True)
        assert inside(v, lo, hi) and inside(M, lo, hi, matrix=True), (lo, hi, v, np.linalg.eigvalsh(M))
        tol = ROUNDING * max(lo, hi)
        assert np.all((-lo - tol <= np.asarray(s)) & (np.asarray(s) <= hi + tol)), (lo, hi, s)
        np.testing.assert_allclose(M, np.asarray(M).T, rtol=0, atol=1e-14 * hi)
        # round trip from random gains strictly inside
        K = np.exp(rng.uniform(np.log(lo), np.log(hi), 2))
        np.testing.assert_allclose(tuning.from_theta(tuning.to_theta(K, bounds=(lo, hi)), bounds=(lo, hi)), K, 1e-12)
        Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        S = (Q * np.exp(rng.uniform(np.log(lo), np.log(hi), 3))) @ Q.T
        back = tuning.from_theta(tuning.to_theta(S, bounds=(lo, hi)), bounds=(lo, hi))
        np.testing.assert_allclose(back, S, rtol=1e-10, atol=1e-10 * hi)
    # per-entry bounds of a vector gain
    th = tuning.to_theta(np.array([3.0, 300.0]), bounds=(np.array([1.0, 100.0]), np.array([10.0, 1000.0])))
    np.testing.assert_allclose(
        tuning.from_theta(th, bounds=(np.array([1.0, 100.0]), np.array([10.0, 1000.0]))), [3.0, 300.0], 1e-13
    )


@pytest.mark.slow  # 8 s; the gradient through the map is checked against finite differences in the default set
def test_the_bounded_map_has_the_finite_difference_derivative():
    # forward and reverse, at random points and where a matrix's eigenvalues coincide (a gain
    # started as a multiple of the identity, where the derivative through eigh is infinite)
    rng = np.random.default_rng(1)
    b = (0.5, 400.0)
    points = [
        tuning.to_theta(16.0 * np.eye(2), bounds=b),
        tuning.to_theta(np.diag([3.0, 3.0 + 1e-7]), bounds=b),
        jnp.asarray(rng.normal(size=(2, 2)) * 2.0),
        jnp.asarray(rng.normal(size=(3, 3))),
    ]
    weights = jnp.asarray(rng.normal(size=(3, 3)))
    # one jitted function for all points (points of one shape share its compiled programs)
    matrix = jax.jit(
        lambda x: jnp.sum(weights[: x.shape[0], : x.shape[0]] * jnp.sin(tuning.from_theta(x, bounds=b) / 10))
    )
    for th in points:
        check_grads(matrix, (th,), order=1, modes=["fwd", "rev"])
    vector = jax.jit(lambda x: jnp.sum(jnp.sin(tuning.from_theta(x, bounds=b))))
    signed = jax.jit(lambda x: jnp.sum(tuning.from_theta(x, bounds=(-1.0, 2.0), signed=True) ** 3))
    for th in (jnp.asarray(rng.normal(size=2)), jnp.asarray(5 * rng.normal(size=2))):
        check_grads(vector, (th,), order=2, modes=["fwd", "rev"])
        check_grads(signed, (th,), order=2, modes=["fwd", "rev"])


@pytest.fixture(scope="module")
def setup():
    p = sj.default_arm()
    a = sj.base_parameters(p)
    ref = sj.Quintic(jnp.zeros(2), jnp.array([0.6, -0.4]), 0.2)
    return p, sj.ComputedTorque(ref, 0.9 * a, Kp=jnp.array([25.0, 25.0]), Kd=jnp.array([4.0, 4.0]))


def tune(c, p, optimizer, steps, **kw):
    return tuning.tune(c, p, LOSS, optimizer, steps=steps, t1=T1, dt=DT, q0=jnp.zeros(2), save_every=SAVE, **kw)


def test_gradient_through_the_bounded_map_matches_finite_differences(setup):
    # tune's gradient (forward mode for these 4 gains) at a random start inside the bounds, read
    # off one plain gradient step, against central differences of the same loss through the
    # public pieces (reverse mode through the bounds: the L-BFGS test and the map's own test)
    p, c = setup
    rng = np.random.default_rng(2)
    Kp, Kd = rng.uniform(10, 50, 2), rng.uniform(2, 10, 2)
    names = ("Kp", "Kd")

    def f(theta):
        gains = {n: tuning.from_theta(theta[2 * i : 2 * i + 2], bounds=BOUNDS[n]) for i, n in enumerate(names)}
        cc = tuning.with_gains(c, gains)
        return tuning.batch_loss(cc, p, LOSS, jnp.zeros(2), jnp.zeros(2), t1=T1, dt=DT, save_every=SAVE)

    def theta_of(gains):
        return np.concatenate([np.asarray(tuning.to_theta(gains[n], bounds=BOUNDS[n])) for n in names])

    theta = jnp.asarray(theta_of({"Kp": Kp, "Kd": Kd}))
    fj = jax.jit(f)
    h = 1e-5
    fd = np.array([(fj(theta.at[i].add(h)) - fj(theta.at[i].add(-h))) / (2 * h) for i in range(4)])
    lr = 1e-4
    start = tuning.with_gains(c, {"Kp": jnp.asarray(Kp), "Kd": jnp.asarray(Kd)})
    r = tune(start, p, optax.sgd(lr), 1, bounds=BOUNDS)
    assert r.mode == "forward"
    g = (theta_of(r.gains_history[0]) - theta_of(r.gains_history[1])) / lr
    np.testing.assert_allclose(g, fd, rtol=FD_RTOL, atol=FD_RTOL * np.abs(fd).max())
    assert r.grad_norm_history[0] == pytest.approx(np.linalg.norm(fd), rel=FD_RTOL)


@pytest.mark.parametrize(
    "optimizer, steps",
    [(optax.adam(0.4), 6), pytest.param(optax.lbfgs(), 4, marks=pytest.mark.slow)],
    ids=["adam-forward", "lbfgs"],
)
def test_tuned_gains_stay_inside_bounds_that_unbounded_tuning_leaves(setup, optimizer, steps):
    p, c = setup
    free = tune(c, p, optimizer, steps)
    assert not all(inside(free.gains[n], *BOUNDS[n]) for n in BOUNDS), free.gains  # the problem leaves them
    bounded = tune(c, p, optimizer, steps, bounds=BOUNDS)
    assert bounded.final_loss < bounded.initial_loss
    for n, (lo, hi) in BOUNDS.items():
        assert inside(bounded.gains[n], lo, hi), (n, bounded.gains[n])
        for g in bounded.gains_history:  # every iterate, not only the one kept
            assert inside(g[n], lo, hi), (n, g[n])
    # other bounds of the same names are data: nothing is traced again
    before = dict(tuning.TRACES)
    tune(c, p, optimizer, 1, bounds={"Kp": (1.0, 80.0), "Kd": (0.5, 20.0)})
    assert dict(tuning.TRACES) == before


def test_a_matrix_gain_keeps_its_eigenvalues_inside(setup):
    p, c = setup
    cm = sj.ComputedTorque(c.reference, c.a_hat, Kp=25.0 * jnp.eye(2), Kd=jnp.array([[4.0, 0.5], [0.5, 4.0]]))
    r = tune(cm, p, optax.adam(0.4), 6, bounds=BOUNDS)
    for n, (lo, hi) in BOUNDS.items():
        for g in r.gains_history:
            assert inside(g[n], lo, hi, matrix=True), (n, g[n])
    assert r.final_loss < r.initial_loss


@pytest.mark.parametrize(
    "bounds, words",
    [
        ({"Kd": (5.0, 2.0)}, ["bounds['Kd']", "low < high", "5.0", "2.0"]),
        ({"Kd": (3.0, 3.0)}, ["bounds['Kd']", "low < high"]),
        ({"Kd": (0.0, 10.0)}, ["bounds['Kd']", "positive", "log space", "0.0"]),
        ({"Kd": (-1.0, 10.0)}, ["bounds['Kd']", "positive", "-1.0"]),
        ({"Ki": (1.0, 10.0)}, ["'Ki'", "not among the tuned gains", "Kp", "Kd"]),
        ({"Kd": (5.0, 10.0)}, ["gain Kd", "outside its bounds", "4.0", "5.0", "10.0"]),
        ({"Kd": (1.0, 3.0)}, ["gain Kd", "outside its bounds", "4.0", "3.0"]),
        ({"Kd": (1.0, 4.0)}, ["gain Kd", "strictly"]),  # on the bound is not inside
        ({"Kd": (1.0, np.inf)}, ["bounds['Kd']", "finite"]),
        ({"Kd": (1.0, 10.0, 20.0)}, ["bounds['Kd']", "pair"]),
        ({"Kd": ("a", "b")}, ["bounds['Kd']", "numbers"]),
        ({"Kd": (np.ones(3), 10.0)}, ["bounds['Kd']", "broadcast", "(2,)"]),
        ([("Kd", (1.0, 10.0))], ["bounds must be a dict"]),
    ],
)
def test_bad_bounds_are_refused_by_name(setup, bounds, words):
    p, c = setup
    with pytest.raises(ValueError) as err:
        tune(c, p, optax.adam(0.1), 1, bounds=bounds)
    for w in words:
        assert w in str(err.value), (w, str(err.value))


def test_a_matrix_gain_takes_scalar_bounds_on_its_eigenvalues(setup):
    p, c = setup
    cm = sj.ComputedTorque(c.reference, c.a_hat, Kp=25.0 * jnp.eye(2), Kd=4.0 * jnp.eye(2))
    with pytest.raises(ValueError, match=r"bounds\['Kp'\] of a matrix gain bound its eigenvalues"):
        tune(cm, p, optax.adam(0.1), 1, bounds={"Kp": (np.ones(2), 50.0)})
    with pytest.raises(ValueError, match=r"gain Kp starts outside its bounds: its eigenvalues \[25.0, 25.0\]"):
        tune(cm, p, optax.adam(0.1), 1, bounds={"Kp": (30.0, 50.0)})


@pytest.mark.parametrize(
    "bound, words",
    [
        ("Kd=5", ["--bound", "GAIN=LOW:HIGH", "'Kd=5'"]),
        ("Kd=a:b", ["--bound", "'Kd=a:b'"]),
        ("Ki=1:5", ["'Ki'", "not among the tuned gains"]),
        ("Kd=5:2", ["bounds['Kd']", "low < high"]),
        ("Kd=1:inf", ["--bound needs finite LOW and HIGH", "'Kd=1:inf'"]),
        ("Kp=nan:5", ["--bound needs finite LOW and HIGH", "'Kp=nan:5'"]),
    ],
)
def test_scarajax_tune_refuses_a_bad_bound_by_name(tmp_path, monkeypatch, capsys, bound, words):
    from scarajax import cli

    monkeypatch.chdir(tmp_path)
    assert cli.main(["tune", "--quick", "--bound", bound]) == 2
    captured = capsys.readouterr()
    for w in words:
        assert w in captured.err, (w, captured.err)
    if "finite" in words[0]:  # refused before anything starts: no tuning or compiling notice
        assert "compiling" not in captured.err + captured.out, captured


@pytest.mark.slow  # compiles a tuning step
def test_scarajax_tune_keeps_the_gains_inside_its_bounds(tmp_path, monkeypatch):
    import json

    from scarajax import cli

    monkeypatch.chdir(tmp_path)
    argv = ["tune", "--quick", "--bound", "Kd=1:25", "--bound", "Kp=10:150", "--out", "b.json"]
    assert cli.main(argv) == 0
    d = json.loads((tmp_path / "b.json").read_text())
    assert d["bounds"] == {"Kd": [1.0, 25.0], "Kp": [10.0, 150.0]}
    for n, (lo, hi) in d["bounds"].items():
        assert all(lo < g < hi for g in d["gains"][n]), (n, d["gains"][n])
    assert d["final_loss"] < d["initial_loss"]
