import json
import subprocess
import sys

import pytest

import scarajax as sj
from scarajax.cli import main


def test_info_prints_default_arm(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert "M12" in out and "consistent" in out and "NOT" not in out


def test_info_json_matches_library(capsys, tmp_path):
    mjcf = tmp_path / "arm.xml"
    assert main(["info", "--json", "--mjcf", str(mjcf)]) == 0
    data = json.loads(capsys.readouterr().out)
    a = sj.base_parameters(sj.default_arm())
    assert [data["base"][k] for k in sj.BASE_PARAMETER_NAMES] == [float(x) for x in a]
    assert data["consistent"] is True
    assert "<mujoco" in mjcf.read_text()


def test_bad_arguments_exit_nonzero_without_traceback(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "scarajax.cli", "info", "--mjcf", str(tmp_path / "no" / "x.xml")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "error" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "scarajax.cli", "nosuchcommand"], capture_output=True, text=True)
    assert r.returncode != 0 and "Traceback" not in r.stderr


def test_console_script_entry_point():
    r = subprocess.run([sys.executable, "-m", "scarajax.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "info" in r.stdout


def _write_log(path):
    import jax
    import jax.numpy as jnp

    p = sj.default_arm()
    ref = sj.FourierSeries(
        q0=jnp.array([0.3, 0.8]),
        a=jnp.array([[0.8, 0.3], [0.9, -0.4]]),
        b=jnp.array([[0.2, 0.3], [0.4, 0.1]]),
        omega=1.5,
    )
    ctrl = sj.ComputedTorque(ref, sj.base_parameters(p), Kp=jnp.array([100.0, 100.0]), Kd=jnp.array([20.0, 20.0]))
    tr = jax.jit(
        lambda: sj.simulate(p, ctrl, ref(0.0).q, ref(0.0).qd, t1=3.0, dt=1e-3, sensor=sj.Sensor(velocity="exact"))
    )()
    sj.measure(tr, jax.random.key(0), torque_noise=0.0).to_csv(path)


def test_identify_command(tmp_path, capsys):
    log, out = tmp_path / "log.csv", tmp_path / "est.json"
    _write_log(log)
    assert main(["identify", "--data", str(log), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "M12" in printed and "+-" in printed and "verdict:" in printed
    data = json.loads(out.read_text())
    a = sj.base_parameters(sj.default_arm())
    for k, v in zip(sj.BASE_PARAMETER_NAMES, a, strict=True):
        assert abs(data["a"][k] - float(v)) < 0.02 * abs(float(v))
    assert data["consistent"] is True


def test_identify_bad_inputs_exit_2(tmp_path, capsys):
    assert main(["identify", "--data", str(tmp_path / "missing.csv")]) == 2
    bad = tmp_path / "bad.csv"
    bad.write_text("t,q1,q2,tau1\n0,0,0,0\n")
    assert main(["identify", "--data", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.csv" in err and "tau2" in err
    assert main(["identify", "--data", str(bad), "--window", "40"]) == 2


# --- the pipeline subcommands, each with --quick ----------------------------------------------------


def test_simulate_tune_montecarlo_chain(tmp_path, capsys):
    """simulate -> log -> identify -> tune on the identified model -> Monte Carlo with the tuned gains."""
    log, est, gains, mc, sim = (tmp_path / n for n in ("log.npz", "id.json", "tune.json", "mc.json", "sim.json"))
    assert (
        main(["simulate", "--quick", "--controller", "adaptive", "--out", str(sim), "--plot", str(tmp_path / "s.png")])
        == 0
    )
    s = json.loads(sim.read_text())
    assert s["controller"] == "adaptive" and not s["diverged"] and s["metrics"]["rms_error"] < 0.05
    assert (tmp_path / "s.png").stat().st_size > 0

    assert main(["identify", "--quick", "--out", str(est)]) == 0  # a simulated log of the default arm
    a = json.loads(est.read_text())["a"]
    truth = sj.base_parameters(sj.default_arm())
    assert all(abs(a[k] - float(v)) < 0.05 * abs(float(v)) for k, v in zip(sj.BASE_PARAMETER_NAMES, truth, strict=True))

    assert main(["tune", "--quick", "--model", str(est), "--out", str(gains), "--quiet"]) == 0
    t = json.loads(gains.read_text())
    assert t["final_loss"] < t["initial_loss"] and all(x > 0 for v in t["gains"].values() for x in v)

    assert main(["montecarlo", "--quick", "--model", str(est), "--gains", str(gains), "--out", str(mc), "--quiet"]) == 0
    m = json.loads(mc.read_text())
    assert m["summary"]["n"] == 64 and m["config"]
    printed = capsys.readouterr().out
    assert "success" in printed and "results written" in printed


def test_sweep_and_config_file(tmp_path, capsys):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text('[sweep]\nparam = ["Kp=25:400:3", "m2=2:4:2"]\nmetric = "final_error"\nt1 = 0.3\n')
    out = tmp_path / "sw"
    assert main(["sweep", "--config", str(cfg), "--out", str(out), "--dt", "0.004"]) == 0
    data = json.loads((out / "sweep.json").read_text())
    assert (out / "sweep.png").stat().st_size > 0
    assert json.dumps(data).count("final_error") >= 1
    bad = tmp_path / "bad.toml"
    bad.write_text("no_such_option = 1\n")
    assert main(["sweep", "--config", str(bad)]) == 2
    assert "no_such_option" in capsys.readouterr().err


def test_subcommands_reject_bad_arguments(tmp_path, capsys):
    cases = [
        ["simulate", "--target", "1,2,3"],
        ["simulate", "--dt", "-1"],
        ["tune", "--controller", "ff"],
        ["tune", "--steps", "0"],
        ["montecarlo", "--n", "0"],
        ["montecarlo", "--gains", str(tmp_path / "missing.json")],
        ["sweep", "--param", "m2"],
        ["tune", "--model", str(tmp_path / "missing.json")],
        ["demo", "--float32", "--out", str(tmp_path / "d")],
    ]
    import jax

    for argv in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "error" in err and "Traceback" not in err, (argv, err)
        assert jax.config.jax_enable_x64  # main() leaves the caller's precision as it was


def test_every_subcommand_has_help(capsys):
    for cmd in ("demo", "info", "simulate", "identify", "tune", "montecarlo", "sweep"):
        with pytest.raises(SystemExit) as exit_:
            main([cmd, "--help"])
        assert exit_.value.code == 0 and "usage" in capsys.readouterr().out, cmd
