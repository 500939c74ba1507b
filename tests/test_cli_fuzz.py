"""Fuzzing the command line: random malformed files, flag values and configs for every subcommand.

Each case must end with exit status 0 (finite or flagged results), 1 (a run that diverged,
reported as such) or 2 with exactly one error line on stderr naming the problem; never a
traceback, and never a changed input file. The default run is short (few examples, tiny
horizons); the long run is marked slow.
"""

import contextlib
import hashlib
import io
import json
import subprocess
import sys

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import scarajax as sj
from scarajax.cli import main

COMMANDS = ("info", "simulate", "identify", "tune", "montecarlo", "sweep")
# What keeps a run that passes validation short: a tiny horizon, a coarse step, few samples.
FAST = ["--quick", "--t1", "0.01", "--dt", "0.005"]
FAST_FLAGS = {
    "info": [],
    "simulate": FAST,
    "identify": ["--quick"],
    "tune": [*FAST, "--steps", "1", "--models", "1"],
    "montecarlo": [*FAST, "--n", "2", "--chunk", "2"],
    "sweep": [*FAST, "--param", "m2=1:2:2"],
}
# The default run draws only invalid values (each case ends at the validation, in milliseconds);
# the long run also draws valid ones, so that runs are compiled and simulated.
SHORT = settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
LONG = settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck))

BAD_NUMBER_TEXT = st.sampled_from(["nan", "inf", "-inf", "-1", "1_0", "abc", "", " ", "0x1", "١", "1e400", "-1e30"])
NUMBER_TEXT = st.one_of(
    BAD_NUMBER_TEXT,
    st.sampled_from(["0", "1e6", "1e300", "1,2,3", "0.5,0.5"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**25), 10**25).map(str),
)
FLAGS = {
    "info": ["--mjcf"],
    "simulate": ["--target", "--start", "--omega", "--t1", "--dt", "--seed", "--model-error", "--torque-noise",
                 "--tau-max", "--save-every", "--counts", "--angle-noise", "--move-time", "--gains", "--model"],
    "identify": ["--seconds", "--seed", "--window", "--order", "--cutoff", "--data", "--segment", "--steps"],
    "tune": ["--effort", "--lr", "--models", "--steps", "--spread", "--alpha", "--clip", "--model", "--truncate"],
    "montecarlo": ["--n", "--chunk", "--uncertainty", "--payload", "--tolerance", "--gains", "--seed"],
    "sweep": ["--param", "--metric", "--omega", "--target", "--model"],
}  # fmt: skip
VALID_A = dict(zip(sj.BASE_PARAMETER_NAMES, map(float, sj.base_parameters(sj.default_arm())), strict=True))


def _files(d):
    """Malformed input files of every kind the command line reads."""
    good_t = [0.01 * i for i in range(30)]
    f = {
        "model_nan.json": '{"a": ' + json.dumps(VALID_A).replace(repr(VALID_A["m22"]), "NaN") + "}",
        "model_str.json": json.dumps({"a": {**VALID_A, "m11": "abc"}}),
        "model_neg.json": json.dumps({"a": {**VALID_A, "D1": -1.0}}),
        "model_list.json": json.dumps({"a": [1, 2, 3]}),
        "gains_neg.json": json.dumps({"gains": {"Kp": [-1.0, 1.0]}}),
        "gains_null.json": json.dumps({"gains": {"Kp": None}}),
        "gains_list.json": json.dumps({"gains": [1, 2]}),
        "gains_shape.json": json.dumps({"gains": {"Kp": [1.0, 2.0, 3.0]}}),
        "not_json.json": "{",
        "latin1.json": b'{"a": "\xe9"}',
        "empty.csv": "",
        "short.csv": "t,q1,q2,tau1,tau2\n0,0,0,0,0\n",
        "underscore.csv": "t,q1,q2,tau1,tau2\n0,0,0,0,0\n1_0,0,0,0,0\n",
        "gap.csv": "t,q1,q2,tau1,tau2\n" + "".join(f"{t + 0.05 * (i > 20)!r},0,0,0,0\n" for i, t in enumerate(good_t)),
        "tiny.csv": "t,q1,q2,tau1,tau2\n" + "".join(f"{i * 1e-300!r},{i % 2}.0,0,0,0\n" for i in range(30)),
        "latin1.csv": b"# caf\xe9\nt,q1,q2,tau1,tau2\n",
        "corrupt.npz": b"PK\x03\x04" + b"\x00garbage" * 20,
        "not_npz.npz": "t,q1\n",
        "bad.toml": "t1 = = 1",
        "types.toml": 'quick = "no"\nseed = 1.5\n',
    }
    for name, content in f.items():
        (d / name).write_bytes(content if isinstance(content, bytes) else content.encode())
    return sorted(f)


FILE_NAMES = [
    "model_nan.json", "model_str.json", "model_neg.json", "model_list.json", "gains_neg.json", "gains_null.json",
    "gains_list.json", "gains_shape.json", "not_json.json", "latin1.json", "empty.csv", "short.csv",
    "underscore.csv", "gap.csv", "tiny.csv", "latin1.csv", "corrupt.npz", "not_npz.npz", "bad.toml", "types.toml",
    "missing.csv", ".",
]  # fmt: skip
FILE_FLAGS = {"--model", "--gains", "--data", "--mjcf"}

BAD_TOML_VALUES = st.sampled_from(['"no"', "nan", "inf", "-inf", "-1", "[[0.5], 0.2]", "{}", "[]"])
TOML_VALUES = st.one_of(
    BAD_TOML_VALUES,
    st.sampled_from(["true", "1.5", "5", '"m2=1:2:3"', '"x"']),
    st.integers(-(10**20), 10**20).map(str),
)
BAD_TOML_KEYS = st.sampled_from(
    ["quick", "seed", "t1", "dt", "models", "target", "tau_max", "omega", "n", "steps", "x"]
)
TOML_KEYS = st.one_of(BAD_TOML_KEYS, st.sampled_from(["out", "data", "param"]))


@st.composite
def cases(draw, files, bad_only=True):
    """One random invocation: a subcommand, its fast flags, then one to three malformed values
    (with `bad_only`, values invalid for any flag or key they are drawn for)."""
    cmd = draw(st.sampled_from(COMMANDS))
    argv = [cmd, *FAST_FLAGS[cmd]]
    for _ in range(draw(st.integers(1, 3))):
        flag = draw(st.sampled_from(FLAGS[cmd] + ["--config"] * (cmd != "info")))
        if flag == "--config":
            keys, values = (BAD_TOML_KEYS, BAD_TOML_VALUES) if bad_only else (TOML_KEYS, TOML_VALUES)
            lines = draw(st.lists(st.tuples(keys, values), min_size=1, max_size=3))
            table = draw(st.sampled_from(["", f"[{cmd}]\n", "[tune]\n", "[nope]\n"]))
            text = table + "".join(f"{k} = {v}\n" for k, v in lines)
            name = f"cfg{draw(st.integers(0, 3))}.toml"
            (files / name).write_text(text)
            argv += ["--config", str(files / name)]
        elif flag in FILE_FLAGS:
            names = [n for n in FILE_NAMES if not (bad_only and flag == "--mjcf" and n == "missing.csv")]
            argv += [flag, str(files / draw(st.sampled_from(names)))]
        elif flag == "--param":
            argv += [flag, draw(st.sampled_from(["m2", "m2=", "=1:2:3", "m2=1:2", "m2=1:2:0", "Kp=1:2:1e9"]))]
        else:
            argv += [flag, draw(BAD_NUMBER_TEXT if bad_only else NUMBER_TEXT)]
    return argv


def _digests(d):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in d.iterdir() if p.is_file()}


def _check(argv, files, out_dir):
    before = _digests(files)
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        rc = main([*argv, "--out", str(out_dir / "r.json")] if argv[0] in ("simulate", "tune") else argv)
    text = err.getvalue()
    assert "Traceback" not in text, (argv, text)
    assert rc in (0, 1, 2), (argv, rc, text)
    if rc == 2:
        errors = [x for x in text.splitlines() if ": error: " in x]
        assert len(errors) == 1 and errors[0].startswith("scarajax"), (argv, text)
    if rc == 0 and (out_dir / "r.json").exists():
        json.loads((out_dir / "r.json").read_text())  # complete JSON, never half a file
    after = _digests(files)
    assert all(after.get(k) == v for k, v in before.items()), argv  # (--mjcf may add a new file)
    return rc


def _fuzz(tmp_path_factory, data, bad_only):
    files = tmp_path_factory.mktemp("inputs")
    out_dir = tmp_path_factory.mktemp("outputs")
    _files(files)
    argv = data.draw(cases(files, bad_only))
    rc = _check(argv, files, out_dir)
    assert rc == 2 or not bad_only, argv


@SHORT
@given(data=st.data())
def test_cli_fuzz(tmp_path_factory, monkeypatch, data):
    monkeypatch.chdir(tmp_path_factory.getbasetemp())
    _fuzz(tmp_path_factory, data, bad_only=True)


@pytest.mark.slow
@LONG
@given(data=st.data())
def test_cli_fuzz_long(tmp_path_factory, monkeypatch, data):
    monkeypatch.chdir(tmp_path_factory.getbasetemp())
    _fuzz(tmp_path_factory, data, bad_only=False)


@pytest.mark.parametrize("name", FILE_NAMES)
def test_every_malformed_file_is_refused(tmp_path, name):
    """Each malformed file through the command that reads it: exit 2, one line, file unchanged."""
    _files(tmp_path)
    if name.endswith(".json"):
        argv = ["simulate", *FAST, "--gains" if name.startswith("gains") else "--model", str(tmp_path / name)]
    elif name.endswith(".toml"):
        argv = ["simulate", *FAST, "--config", str(tmp_path / name)]
    else:
        argv = ["identify", "--data", str(tmp_path / name)]
    before = _digests(tmp_path)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(argv)
    lines = err.getvalue().splitlines()
    assert rc == 2 and len([x for x in lines if ": error: " in x]) == 1, (argv, lines)
    assert name.rstrip(".") in next(x for x in lines if ": error: " in x) or name == ".", lines
    assert _digests(tmp_path) == before


def test_installed_script_refuses_an_input_as_output(tmp_path):
    """One case through the installed `scarajax` script, in a subprocess."""
    import shutil

    exe = shutil.which("scarajax") or str(__import__("pathlib").Path(sys.executable).with_name("scarajax"))
    log = tmp_path / "run.csv"
    log.write_text("t,q1,q2,tau1,tau2\n0,0,0,0,0\n0.01,0,0,0,0\n")
    before = log.read_bytes()
    r = subprocess.run([exe, "identify", "--data", str(log), "--out", str(log)], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1 and "refusing to overwrite an input" in r.stderr, r.stderr
    assert log.read_bytes() == before
