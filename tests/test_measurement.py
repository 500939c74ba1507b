"""measure(): the torque convention of the run travels into the log."""

import dataclasses

import jax
import numpy as np
import pytest

import scarajax as sj


@pytest.fixture(scope="module")
def runs():
    """0.2 s at 1 kHz of gravity-compensated PD control, sampled-data (zoh) and continuous."""
    p = sj.default_arm()
    c = sj.GravityPD(np.array([0.4, 0.3]), sj.base_parameters(p), Kp=np.array([30.0, 10.0]), Kd=np.array([5.0, 2.0]))
    z = np.zeros(2)
    held = sj.simulate(p, c, z, z, t1=0.2, dt=1e-3, sensor=sj.Sensor())
    cont = sj.simulate(p, c, z, z, t1=0.2, dt=1e-3)
    assert held.torque_hold == "zoh" and cont.torque_hold == "sample"
    return held, cont


def test_measure_keeps_the_convention(runs):
    held, cont = runs
    key = jax.random.key(0)
    assert sj.measure(held, key).torque_hold == "zoh"
    assert sj.measure(cont, key).torque_hold == "sample"
    unknown = dataclasses.replace(held, torque_hold=None)
    assert sj.measure(unknown, key).torque_hold is None
    # over many noise draws (vmap over keys) as well
    batch = jax.vmap(lambda k: sj.measure(held, k))(jax.random.split(key, 3))
    assert batch.tau.shape[0] == 3 and batch.torque_hold == "zoh"


def test_measure_rate_turns_a_held_torque_into_a_sample(runs):
    """Keeping every k-th sample (k > 1) of a held torque leaves a sample at t_k: the torque
    was held for one step from t_k, not over the kept interval."""
    held, cont = runs
    key = jax.random.key(1)
    coarse = sj.measure(held, key, rate=250.0)  # every 4th sample
    assert coarse.n == 51 and coarse.torque_hold == "sample"
    np.testing.assert_array_equal(coarse.t, held.t[::4])
    # the held torque changes inside the kept intervals: it is not held at the coarse rate
    tau = np.asarray(held.tau[:-1]).reshape(-1, 4, 2)
    assert np.all(np.any(tau != tau[:, :1], axis=(1, 2)))
    assert sj.measure(held, key, rate=1000.0).torque_hold == "zoh"  # stride 1: still held
    assert sj.measure(cont, key, rate=250.0).torque_hold == "sample"
    assert sj.measure(dataclasses.replace(held, torque_hold=None), key, rate=250.0).torque_hold is None


def test_measured_convention_round_trips_through_files(runs, tmp_path):
    held, _ = runs
    d = sj.measure(held, jax.random.key(2))
    d.to_csv(tmp_path / "log.csv")
    assert (tmp_path / "log.csv").read_text().splitlines()[0] == "# torque_hold: zoh"
    assert sj.Dataset.from_csv(tmp_path / "log.csv").torque_hold == "zoh"
    d.to_npz(tmp_path / "log.npz")
    assert sj.Dataset.from_npz(tmp_path / "log.npz").torque_hold == "zoh"
