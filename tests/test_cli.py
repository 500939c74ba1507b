import json
import subprocess
import sys
from pathlib import Path

import numpy as np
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
    # the script pip installed beside this interpreter, not `python -m scarajax.cli`
    script = Path(sys.executable).with_name("scarajax")
    assert script.exists(), f"the console script is not installed at {script}"
    r = subprocess.run([str(script), "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "Traceback" not in r.stderr
    for cmd in ("demo", "info", "simulate", "identify", "tune", "montecarlo", "sweep"):
        assert cmd in r.stdout, cmd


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


@pytest.mark.slow  # long: kept in the slow set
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


@pytest.mark.slow  # ~50 s; each command also runs in the default suite (test_cli_fuzz, tiny settings)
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
    # the TOML's metric, grid and horizon were used, and the flag overrode its step
    assert data["metric"] == "final_error"
    assert np.asarray(data["values"], float).shape == (3, 2)
    assert list(data["axes"]) == ["Kp", "m2"] and data["axes"]["m2"] == [2.0, 4.0]
    assert data["config"]["t1"] == 0.3 and data["config"]["dt"] == 0.004
    values = np.asarray(data["values"], float)
    assert np.all(np.isfinite(values)) and np.array_equal(values, np.asarray(data["metrics"]["final_error"], float))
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


# --- reliability: inputs never overwritten, diverged runs reported, invalid values refused --------


def _run(argv, capsys):
    """main(argv) -> (status, stdout, stderr)."""
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _one_line_error(rc, err, *words):
    lines = [x for x in err.splitlines() if "error" in x]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], (w, lines[0])


def _good_files(d):
    import numpy as np

    t = np.arange(40) * 0.01
    (d / "run.csv").write_text(
        "t,q1,q2,tau1,tau2\n" + "".join(f"{x!r},{np.sin(x)!r},{np.cos(x)!r},1.0,2.0\n" for x in t)
    )
    a = dict(zip(sj.BASE_PARAMETER_NAMES, map(float, sj.base_parameters(sj.default_arm())), strict=True))
    (d / "m.json").write_text(json.dumps({"a": a}))
    (d / "g.json").write_text(json.dumps({"gains": {"Kp": [100.0, 100.0], "Kd": [20.0, 20.0]}}))
    (d / "x.csv").write_text("")
    (d / "existing.csv").write_text("t,q1\n1,2\n")


@pytest.mark.parametrize(
    "argv, words",
    [
        (["identify", "--data", "run.csv", "--out", "run.csv"], ["--out run.csv", "input --data"]),
        (["identify", "--data", "run.csv", "--out", "./run.csv"], ["--out ./run.csv", "input --data"]),
        (["identify", "--data", "link.csv", "--out", "run.csv"], ["--out run.csv", "input --data link.csv"]),
        (["tune", "--model", "m.json", "--out", "m.json"], ["--out m.json", "input --model"]),
        (["montecarlo", "--gains", "g.json", "--out", "g.json"], ["--out g.json", "input --gains"]),
        (["simulate", "--log", "x.csv", "--out", "x.csv"], ["--log x.csv", "same file"]),
        (["simulate", "--model", "m.json", "--log", "m.json"], ["--log m.json"]),
        (["info", "--mjcf", "existing.csv"], ["--mjcf existing.csv", "not an MJCF model"]),
        (["sweep", "--model", "m.json", "--out", "."], []),
    ],
)
def test_outputs_never_overwrite_inputs(tmp_path, monkeypatch, capsys, argv, words):
    import hashlib

    monkeypatch.chdir(tmp_path)
    _good_files(tmp_path)
    (tmp_path / "link.csv").symlink_to("run.csv")
    if argv[0] == "sweep":  # an output inside the output directory that is an input
        (tmp_path / "sweep.json").write_text(json.dumps({"a": {}}))
        argv = ["sweep", "--model", "sweep.json", "--out", "."]
        words = ["--out sweep.json", "input --model sweep.json"]
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in tmp_path.iterdir() if p.is_file()}
    rc, _, err = _run(argv, capsys)
    _one_line_error(rc, err, *words)
    after = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in tmp_path.iterdir() if p.is_file()}
    assert after == before


@pytest.mark.parametrize(
    "argv, words",
    [
        (["simulate", "--target", "nan,0"], ["--target", "nan,0"]),
        (["simulate", "--start", "nan,nan"], ["--start", "nan,nan"]),
        (["simulate", "--target", "0.8"], ["--target", "'0.8'"]),
        (["simulate", "--target", "inf,0"], ["--target"]),
        (["simulate", "--model-error", "nan"], ["--model-error", "nan"]),
        (["simulate", "--model-error", "-2"], ["--model-error", "-2"]),
        (["tune", "--effort", "nan"], ["--effort", "nan"]),
        (["simulate", "--torque-noise", "-1", "--log", "a.csv"], ["--torque-noise", "-1"]),
        (["simulate", "--dt", "-1", "--quick"], ["--dt", "-1"]),
        (["simulate", "--omega", "1_0"], ["--omega", "1_0"]),
        (["simulate", "--omega", "1e300"], ["--omega", "1e+300", "finite"]),  # omega^2 overflowed
        (["simulate", "--controller", "mrac", "--reference-omega", "1e200"], ["--reference-omega", "1e+200"]),
        (["identify", "--seconds", "0"], ["--seconds", "0"]),
        (["simulate", "--seed", "99999999999999999999999"], ["--seed", "99999999999999999999999"]),
        (["simulate", "--seed", "-1"], ["--seed", "-1"]),
        (["sweep", "--param", "m2=1:2:3", "--param", "m2=3:4:2"], ["--param", "m2"]),
        (["sweep", "--param", "m2=1:2:100000000"], ["--param", "GiB", "MAX_BATCH_BYTES"]),
        (["sweep", "--param", "m2=nan,1"], ["--param", "m2=nan,1"]),
        (["simulate", "--tau-max", "80,-1"], ["--tau-max", "80,-1"]),
        (["simulate", "--controller", "bogus"], ["--controller", "bogus", "see `scarajax simulate --help`"]),
        (["simulate", "--no-such-flag"], ["--no-such-flag", "scarajax simulate --help"]),
    ],
)
def test_invalid_flag_values_exit_2_naming_the_flag(tmp_path, monkeypatch, capsys, argv, words):
    monkeypatch.chdir(tmp_path)
    rc, out, err = _run(argv, capsys)
    _one_line_error(rc, err, *words)
    assert not (tmp_path / "a.csv").exists()


@pytest.mark.parametrize(
    "text, argv, words",
    [
        ('quick = "no"\n', ["simulate"], ["key 'quick'", "'no'"]),
        ("tau_max = true\n", ["simulate"], ["key 'tau_max'", "True"]),
        ("seed = 1.5\n", ["simulate"], ["key 'seed'", "1.5"]),
        ("out = 5\n", ["simulate"], ["key 'out'", "5"]),
        ("data = 5\n", ["identify"], ["key 'data'", "5"]),
        ("models = 2.0\n", ["tune"], ["key 'models'", "2.0"]),
        ("target = [[0.5], 0.2]\n", ["simulate"], ["key 'target'", "[[0.5], 0.2]"]),
        ("t1 = nan\n", ["simulate"], ["key 't1'", "nan"]),
        ("[tune]\nsteps = 3\n", ["simulate"], ["[tune]", "scarajax simulate"]),
        ("nope = 1\n", ["simulate"], ["'nope'", "valid keys:", "t1"]),
        (b"t1 = 0.5\n# \xff\n", ["simulate"], ["c.toml", "not UTF-8", "line 2"]),
    ],
)
def test_invalid_config_values_exit_2_naming_the_key(tmp_path, capsys, text, argv, words):
    cfg = tmp_path / "c.toml"
    cfg.write_bytes(text if isinstance(text, bytes) else text.encode())
    rc, _, err = _run([*argv, "--config", str(cfg)], capsys)
    _one_line_error(rc, err, "--config", *words)


def test_config_with_bom_and_a_single_param_string(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_bytes('\ufeffparam = "m2=1:2:2"\nt1 = 0.01\ndt = 0.005\n'.encode())
    rc, out, err = _run(["sweep", "--config", str(cfg), "--out", str(tmp_path / "sw")], capsys)
    assert rc == 0, err
    assert list(json.loads((tmp_path / "sw" / "sweep.json").read_text())["axes"]) == ["m2"]


@pytest.mark.parametrize(
    "name, content, flag, words",
    [
        ("m.json", '{"a": {"M12": NaN}}', "--model", ["m.json", "a"]),
        ("m.json", "MODEL:M12=NaN", "--model", ["m.json", "a.M12", "nan"]),
        ("m.json", "MODEL:m22=-1.0", "--model", ["m.json", "m22=-1.0"]),
        ("m.json", "MODEL:M12=Infinity", "--model", ["m.json", "a.M12", "inf"]),
        ("m.json", "MODEL:M12=100", "--model", ["m.json", "positive definite"]),
        ("m.json", 'MODEL:g1="abc"', "--model", ["m.json", "a.g1", "'abc'"]),
        ("g.json", '{"gains": {"Kp": [NaN, 100]}}', "--gains", ["g.json", "gains.Kp[0]", "nan"]),
        ("g.json", '{"gains": {"Kp": [-100, 100]}}', "--gains", ["g.json", "gains.Kp[0]", "-100"]),
        ("g.json", '{"gains": {"Kp": "abc"}}', "--gains", ["g.json", "gains.Kp", "'abc'"]),
        ("g.json", '{"gains": [1, 2]}', "--gains", ["g.json", "gains", "[1, 2]"]),
        ("g.json", '{"gains": {"Kp": null}}', "--gains", ["g.json", "gains.Kp", "None"]),
        ("g.json", b'{"gains": "\xff"}', "--gains", ["g.json", "not UTF-8"]),
        # gains tuned for another controller with the same field names (ffpd: Kp, Kd)
        (
            "g.json",
            '{"controller": "ffpd", "gains": {"Kp": [100, 100], "Kd": [20, 20]}}',
            "--gains",
            ["g.json", "key 'controller' is 'ffpd'", "not for --controller computed_torque"],
        ),
    ],
)
def test_invalid_model_and_gains_files_exit_2(tmp_path, capsys, name, content, flag, words):
    if isinstance(content, str) and content.startswith("MODEL:"):
        key, value = content[6:].split("=")
        a = dict(zip(sj.BASE_PARAMETER_NAMES, map(float, sj.base_parameters(sj.default_arm())), strict=True))
        content = json.dumps({"a": a}).replace(f'"{key}": {a[key]!r}', f'"{key}": {value}')
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode())
    rc, _, err = _run(["simulate", "--quick", flag, str(p)], capsys)
    _one_line_error(rc, err, flag, *words)


@pytest.mark.parametrize(
    "name, content, words",
    [
        ("u.csv", b"t,q1,q2,tau1,tau2\n0,0,0,0,0\n1_0,0,0,0,0\n", ["u.csv", "line 3", "'1_0'"]),
        ("c.npz", b"PK\x03\x04" + b"garbage" * 10, ["c.npz", "npz"]),
        ("bad.csv", b"t,q1,q2,tau1,tau2\n0,0,0,0,0\n\xff1,0,0,0,0\n", ["bad.csv", "not UTF-8", "line 3"]),
        (
            "gap.csv",
            (
                "# c\nt,q1,q2,tau1,tau2\n" + "".join(f"{0.01 * i + 0.05 * (i >= 20)!r},0,0,0,0\n" for i in range(40))
            ).encode(),
            ["gap.csv", "line 23", "not uniformly sampled"],
        ),
        (
            "tiny.csv",
            ("t,q1,q2,tau1,tau2\n" + "".join(f"{i * 1e-300!r},{i % 3}.0,0,0,0\n" for i in range(40))).encode(),
            ["tiny.csv", "time step", "too small"],
        ),
    ],
)
def test_invalid_logs_exit_2_naming_file_and_line(tmp_path, capsys, name, content, words):
    p = tmp_path / name
    p.write_bytes(content)
    rc, _, err = _run(["identify", "--data", str(p)], capsys)
    _one_line_error(rc, err, *words)


def test_diverged_simulation_is_reported_with_exit_1(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc, printed, err = _run(
        ["simulate", "--quick", "--t1", "0.02", "--omega", "1e6", "--out", str(out), "--log", str(tmp_path / "l.csv")],
        capsys,
    )
    assert rc == 1, err
    assert "diverged at t = " in printed and "RMS 0" not in printed
    r = json.loads(out.read_text())
    assert r["diverged"] is True and r["failure"].startswith("diverged at t = ")
    assert all(v is None for v in r["metrics"].values())  # NaN, never 0
    assert not (tmp_path / "l.csv").exists()
    assert "Exit status" in sys.modules["scarajax.cli"].__doc__ and "1 (`EXIT_DIVERGED`)" in sj.cli.__doc__


def test_outputs_are_written_atomically(tmp_path, capsys, monkeypatch):
    """An interrupted write leaves the previous file and no temporary file."""
    import scarajax.files as files

    out = tmp_path / "r.json"
    out.write_text('{"old": true}')

    def interrupted(tmp, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(files.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        main(["info", "--mjcf", str(tmp_path / "arm.xml")])
    assert json.loads(out.read_text()) == {"old": True}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
