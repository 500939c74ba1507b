"""Provenance in every results file: the helper itself, and the command line's files carry it
(command line, seed, versions, input files with their SHA-256, the gains and model used) while
the readers of those files keep reading them."""

import hashlib
import json
import sys

import numpy as np
import pytest

import scarajax as sj
from scarajax.cli import main
from scarajax.files import read_gains, read_model
from scarajax.provenance import PACKAGES, provenance, sha256, versions


def test_sha256_is_that_of_the_bytes(tmp_path):
    rng = np.random.default_rng(3)
    for n in (0, 1, 1000, 1 << 17):  # empty, tiny, and larger than one read buffer
        f = tmp_path / f"x{n}.bin"
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        f.write_bytes(data)
        assert sha256(f) == hashlib.sha256(data).hexdigest()


def test_sha256_of_a_directory(tmp_path):
    """A directory input (a ROS 2 bag): the hash of its sorted (relative path, file hash) list;
    it changes when a file's bytes, or its name, change."""
    bag = tmp_path / "bag"
    (bag / "sub").mkdir(parents=True)
    (bag / "metadata.yaml").write_text("a: 1\n")
    (bag / "sub" / "x.mcap").write_bytes(b"\x00\x01")
    listing = "".join(
        f"{name}\0{hashlib.sha256(data).hexdigest()}\n"
        for name, data in sorted([("metadata.yaml", b"a: 1\n"), ("sub/x.mcap", b"\x00\x01")])
    )
    assert sha256(bag) == hashlib.sha256(listing.encode()).hexdigest()
    before = sha256(bag)
    (bag / "sub" / "x.mcap").write_bytes(b"\x00\x02")
    assert sha256(bag) != before
    changed = sha256(bag)
    (bag / "sub" / "x.mcap").rename(bag / "sub" / "y.mcap")
    assert sha256(bag) != changed
    assert provenance(inputs={"--data": bag})["inputs"]["--data"]["sha256"] == sha256(bag)


def test_provenance_object(tmp_path):
    model = tmp_path / "m.json"
    model.write_text('{"a": {}}')
    p = provenance(
        command=["scarajax", "x", "--seed", "4"],
        seed=4,
        inputs={"--model": model, "--gains": None},
        used=dict(gains={"Kp": np.array([1.0, 2.0])}, k=np.int64(3)),
    )
    assert p["command"] == ["scarajax", "x", "--seed", "4"] and p["seed"] == 4
    assert set(p["versions"]) == {*PACKAGES, "python"}
    assert p["versions"]["numpy"] == np.__version__ and p["versions"]["python"].startswith(f"{sys.version_info[0]}.")
    assert p["inputs"] == {"--model": {"path": str(model), "sha256": hashlib.sha256(b'{"a": {}}').hexdigest()}}
    assert p["used"] == {"gains": {"Kp": [1.0, 2.0]}, "k": 3}
    assert p["utc"].endswith("+00:00") and p["platform"]["jax_devices"] >= 1
    json.dumps(p, allow_nan=False)  # plain JSON values
    assert provenance()["command"] == sys.argv  # the default command line
    assert versions()["scarajax"] is not None


def test_unreadable_input_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"--data .*missing\.csv"):
        provenance(inputs={"--data": tmp_path / "missing.csv"})


@pytest.mark.slow  # two compiled command-line runs (about a minute on 2 cores)
def test_tune_then_montecarlo_round_trip(tmp_path, capsys):
    """`tune --out g.json` then `montecarlo --gains g.json --model m.json`: the readers accept
    files with a provenance object, and mc.json records the gains and model it used."""
    names = sj.BASE_PARAMETER_NAMES
    a = np.asarray(sj.base_parameters(sj.default_arm())) * 1.05
    model = tmp_path / "m.json"
    # a model file that itself has a provenance object (as `identify --out` writes)
    model.write_text(json.dumps(dict(a=dict(zip(names, a.tolist(), strict=True)), provenance=provenance(seed=1))))
    assert np.allclose(read_model(model), a)
    cfg = tmp_path / "c.toml"
    cfg.write_text("t1 = 0.1\ndt = 0.01\n")
    gains = tmp_path / "g.json"
    common = ["--quick", "--quiet", "--config", str(cfg), "--model", str(model)]
    argv = ["tune", *common, "--steps", "1", "--models", "2", "--seed", "7", "--out", str(gains)]
    assert main(argv) == 0
    assert "compiling" not in capsys.readouterr().err  # --quiet
    g = json.loads(gains.read_text())
    p = g["provenance"]
    assert p["command"] == ["scarajax", *argv] and p["seed"] == 7
    assert p["inputs"]["--model"]["sha256"] == hashlib.sha256(model.read_bytes()).hexdigest()
    assert p["inputs"]["--config"]["sha256"] == hashlib.sha256(cfg.read_bytes()).hexdigest()
    assert p["used"]["model"]["source"] == str(model)
    assert np.allclose([p["used"]["model"]["a"][k] for k in names], a)
    assert p["used"]["initial_gains"]["Kp"] == [100.0, 100.0]  # --omega 10: the starting gains
    tuned = read_gains(gains)  # the reader ignores the provenance
    assert set(tuned) == set(g["gains"])

    mc = tmp_path / "mc.json"
    argv = ["montecarlo", *common, "--gains", str(gains), "--n", "3", "--chunk", "3", "--out", str(mc)]
    argv.remove("--quiet")
    assert main(argv) == 0
    err = capsys.readouterr().err  # the compile notice comes before the progress bar
    assert "compiling the Monte Carlo batch" in err and err.index("compiling") < err.index("monte_carlo [")
    p = json.loads(mc.read_text())["provenance"]
    assert p["inputs"]["--gains"] == {"path": str(gains), "sha256": hashlib.sha256(gains.read_bytes()).hexdigest()}
    assert p["used"]["gains_file"] == str(gains) and p["used"]["model"]["source"] == str(model)
    for k, v in tuned.items():  # the gains it ran are those of the file
        assert np.allclose(p["used"]["gains"][k], v)
    assert p["seed"] == 0 and p["command"][:2] == ["scarajax", "montecarlo"]


@pytest.mark.slow  # two compiled command-line runs
def test_simulate_log_then_identify(tmp_path):
    """`simulate --out --log` then `identify --data`: the log's SHA-256 and the simulated run's
    controller and gains are recorded."""
    log, sim, est = tmp_path / "run.csv", tmp_path / "s.json", tmp_path / "e.json"
    assert main(["simulate", "--quick", "--omega", "12", "--log", str(log), "--out", str(sim), "--seed", "5"]) == 0
    p = json.loads(sim.read_text())["provenance"]
    assert p["seed"] == 5 and p["used"]["controller"] == "computed_torque"
    assert p["used"]["gains"] == {"Kp": [144.0, 144.0], "Kd": [24.0, 24.0]}
    assert p["used"]["model"]["source"].startswith("the default arm")
    assert main(["identify", "--data", str(log), "--out", str(est)]) == 0
    p = json.loads(est.read_text())["provenance"]
    assert p["inputs"]["--data"]["sha256"] == hashlib.sha256(log.read_bytes()).hexdigest()
    assert p["used"]["method"] == "least_squares"
    assert np.allclose(read_model(est), [json.loads(est.read_text())["a"][k] for k in sj.BASE_PARAMETER_NAMES])


@pytest.mark.slow  # a compiled command-line run
def test_sweep_records_what_it_swept(tmp_path):
    out = tmp_path / "sw"
    argv = ["sweep", "--quick", "--quiet", "--param", "Kp=25,100", "--t1", "0.1", "--dt", "0.01", "--out", str(out)]
    assert main(argv) == 0
    p = json.loads((out / "sweep.json").read_text())["provenance"]
    assert p["used"]["swept"] == ["Kp"] and p["used"]["controller"] == "computed_torque"
    assert p["used"]["gains"]["Kd"] == [20.0, 20.0] and p["command"] == ["scarajax", *argv]
