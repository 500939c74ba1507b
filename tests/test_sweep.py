"""Parameter sweeps: grid values against individual simulations, relative axes, divergence, plots."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scarajax as sj
from scarajax.metrics import METRICS
from scarajax.sweep import SweepResult, plot_heatmap, sweep

# A grid point against a separate `simulate` of the same plant and controller: the same
# operations, jitted separately (the batch may vectorize them differently).
_DIRECT_RTOL = 1e-12

T1, DT = 0.2, 1e-3
Q0 = np.array([0.05, -0.05])  # an initial error for the gains to act on
M2 = np.array([2.0, 3.0, 4.5])
KP = np.array([100.0, 900.0])


def _controller():
    nom = sj.default_arm()
    ref = sj.Quintic(np.zeros(2), np.array([0.6, -0.4]), 0.15)
    return sj.ComputedTorque(ref, nom, Kp=400.0 * jnp.ones(2), Kd=40.0 * jnp.ones(2))


@pytest.fixture(scope="module")
def grid_2d():
    return sweep(_controller(), sj.default_arm(), {"m2": M2, "Kp": KP}, t1=T1, dt=DT, q0=Q0)


@jax.jit
def _direct(plant, controller):
    traj = sj.simulate(plant, controller, Q0, jnp.zeros(2), t1=T1, dt=DT)
    return traj.q, traj.info["q_d"], traj.tau, traj.diverged


def test_sweep_grid_matches_individual_simulations(grid_2d):
    res = grid_2d
    assert isinstance(res, SweepResult)
    assert res.names == ("m2", "Kp") and res.shape == (3, 2) and res.metric == "rms_error"
    np.testing.assert_array_equal(res.axes["m2"], M2)
    ct, nom = _controller(), sj.default_arm()
    for i, m2 in enumerate(M2):
        for j, kp in enumerate(KP):
            c = eqx.tree_at(lambda c: c.Kp, ct, jnp.full(2, kp))  # a scalar grid value fills the gain
            q, q_d, tau, diverged = _direct(nom.replace(m2=m2), c)
            e = np.linalg.norm(np.asarray(q) - np.asarray(q_d), axis=-1)
            got = {k: res.metrics[k][i, j] for k in (*METRICS, "diverged")}
            np.testing.assert_allclose(got["rms_error"], np.sqrt(np.mean(e**2)), rtol=_DIRECT_RTOL)
            np.testing.assert_allclose(got["max_error"], e.max(), rtol=_DIRECT_RTOL)
            np.testing.assert_allclose(got["final_error"], e[-1], rtol=_DIRECT_RTOL)
            np.testing.assert_allclose(got["peak_torque"], np.abs(np.asarray(tau)).max(), rtol=_DIRECT_RTOL)
            assert got["diverged"] == bool(diverged) is False
    np.testing.assert_array_equal(res.values, res.metrics["rms_error"])
    # the controller's model is exact at m2 = 3: stiffer gains correct the initial error faster,
    # and model error costs accuracy
    assert res.values[1, 1] < res.values[1, 0]
    assert res.values[1, 1] < res.values[0, 1] and res.values[1, 1] < res.values[2, 1]


def test_sweep_as_dict_and_heatmap(grid_2d, tmp_path):
    d = json.loads(json.dumps(grid_2d.as_dict(), allow_nan=False))
    assert d["axes"]["Kp"] == KP.tolist() and np.shape(d["values"]) == (3, 2)
    assert set(d["metrics"]) >= {*METRICS, "diverged", "success"}
    path = plot_heatmap(grid_2d, tmp_path / "heat.png", metric="peak_torque", log=True)
    assert path.stat().st_size > 5_000


def test_sweep_1d_relative_gain_with_an_unstable_point(tmp_path):
    """Kd scaled by -40 makes the computed-torque error dynamics unstable: that grid point is
    flagged, the others are the stable runs."""
    res = sweep(_controller(), sj.default_arm(), {"Kd": [0.5, 1.0, -40.0]}, relative=True, t1=T1, dt=DT, q0=Q0)
    assert res.shape == (3,) and res.relative == ("Kd",)
    assert res.metrics["diverged"].tolist() == [False, False, True]
    assert np.all(np.isfinite(res.values[:2])) and np.isnan(res.values[2])  # the diverged run has no error
    assert 0 < res.metrics["t_diverged"][2] <= T1 and res.summary["n_diverged"] == 1
    # critical damping settles closer than half of it (which overshoots)
    assert res.metrics["final_error"][1] < res.metrics["final_error"][0]
    assert not res.metrics["success"][2]
    path = plot_heatmap(res, tmp_path / "line.png")
    assert path.stat().st_size > 5_000


def test_plot_heatmap_line_plot_without_simulation(tmp_path):
    z = np.array([0.3, 0.1, 0.2])
    res = SweepResult(
        axes={"D1": np.array([0.1, 0.5, 1.0])},
        metric="rms_error",
        values=z,
        metrics={"rms_error": z, "diverged": np.array([False, False, True])},
        relative=(),
        config={},
    )
    assert plot_heatmap(res, tmp_path / "d1.png", title="D1").stat().st_size > 5_000
    with pytest.raises(ValueError, match="metric"):
        plot_heatmap(res, tmp_path / "x.png", metric="settling_time")


def test_sweep_bad_input():
    ct, nom = _controller(), sj.default_arm()
    kw = dict(t1=T1, dt=DT, q0=Q0)
    with pytest.raises(ValueError, match="unknown grid name 'm3'"):
        sweep(ct, nom, {"m3": [1.0]}, **kw)
    with pytest.raises(ValueError, match="unknown grid name 'plant.Kp'"):
        sweep(ct, nom, {"plant.Kp": [1.0]}, **kw)
    with pytest.raises(ValueError, match="not a float array"):
        sweep(ct, nom, {"reference": [1.0]}, **kw)
    with pytest.raises(ValueError, match="one or two axes"):
        sweep(ct, nom, {"m1": [1.0], "m2": [1.0], "Kp": [1.0]}, **kw)
    with pytest.raises(ValueError, match="m2"):
        sweep(ct, nom, {"m2": [1.0, -1.0]}, **kw)
    with pytest.raises(ValueError, match="1-D"):
        sweep(ct, nom, {"Kd": []}, **kw)
    with pytest.raises(ValueError, match="metric"):
        sweep(ct, nom, {"Kd": [1.0]}, metric="overshoot", **kw)
    with pytest.raises(ValueError, match="relative"):
        sweep(ct, nom, {"Kd": [1.0]}, relative=["Kp"], **kw)
    with pytest.raises(ValueError, match="same field"):
        sweep(ct, nom, {"Kd": [1.0], "controller.Kd": [2.0]}, **kw)
    with pytest.raises(ValueError, match="plant"):
        sweep(ct, sj.random_arm(jax.random.key(0), (2,)), {"Kd": [1.0]}, **kw)
