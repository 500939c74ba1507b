import json
import subprocess
import sys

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
    assert main(["identify", "--data", str(log), "--out", str(out), "--window", "41"]) == 0
    printed = capsys.readouterr().out
    assert "M12" in printed and "+-" in printed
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
