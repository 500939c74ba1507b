"""scarajax.files: validated readers, the output guard, atomic writing, with property-based cases."""

import json
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import scarajax as sj
from scarajax import files

PROPERTY = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

# Values a hand-edited or corrupted file may hold where a number is expected.
ANY_VALUE = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.lists(st.floats(allow_nan=True), max_size=3),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


def _model(**a):
    d = dict(zip(sj.BASE_PARAMETER_NAMES, map(float, sj.base_parameters(sj.default_arm())), strict=True))
    d.update(a)
    return {"a": d}


# --------------------------------------------------------------------------------------------
# Numbers


@pytest.mark.parametrize("text", ["1_0", "1__0", "١", "0x10", "1e", "", " ", "--1", "1.0.0", "nan1"])
def test_parse_number_refuses_what_float_may_accept(text):
    with pytest.raises(ValueError, match="not a number"):
        files.parse_number(text)


@given(st.floats(allow_nan=False))
def test_parse_number_reads_every_repr(x):
    assert files.parse_number(repr(x)) == x


def test_jsonable_turns_non_finite_into_null():
    assert files.jsonable({"a": np.array([1.0, np.nan]), "b": (np.int64(2), np.bool_(True))}) == {
        "a": [1.0, None],
        "b": [2, True],
    }


# --------------------------------------------------------------------------------------------
# Text, JSON, model, gains


def test_read_text_names_the_file_line_and_byte(tmp_path):
    p = tmp_path / "x.json"
    p.write_bytes(b'{\n"a": "\xe9"}')
    with pytest.raises(ValueError, match=r"--model .*x\.json: not UTF-8 text: byte 0xe9 at line 2"):
        files.read_text(p, flag="--model")
    p.write_bytes("\ufeff{}".encode())
    assert files.read_json(p, flag="--model") == {}


@pytest.mark.parametrize(
    "a, match",
    [
        (dict(M12=float("nan")), r"key 'a\.M12' must be finite; got nan"),
        (dict(m11=float("inf")), r"key 'a\.m11' must be finite; got inf"),
        (dict(m22=-1.0), r"key 'a'.*m22=-1\.0 must be > 0"),
        (dict(D2=-0.5), r"key 'a'.*D2=-0\.5 < 0"),
        (dict(M12=100.0), r"key 'a'.*not positive definite"),
        (dict(g1="abc"), r"key 'a\.g1' must be a number; got 'abc'"),
        (dict(g2=True), r"key 'a\.g2' must be a number; got True"),
        (dict(D1=None), r"key 'a\.D1' must be a number; got None"),
    ],
)
def test_read_model_refuses_bad_values(tmp_path, a, match):
    p = tmp_path / "m.json"
    p.write_text(json.dumps(_model(**a)))
    with pytest.raises(ValueError, match=match) as err:
        files.read_model(p)
    assert "m.json" in str(err.value) and "\n" not in str(err.value)


def test_read_model_reads_identify_output(tmp_path):
    p = tmp_path / "m.json"
    p.write_text(json.dumps(_model()))
    np.testing.assert_array_equal(files.read_model(p), np.asarray(sj.base_parameters(sj.default_arm())))


@pytest.mark.parametrize(
    "text, match",
    [
        ('{"gains": {"Kp": [NaN, 100]}}', r"'gains\.Kp\[0\]' must be finite"),
        ('{"gains": {"Kp": [-100, 100]}}', r"'gains\.Kp\[0\]' must be positive; got -100\.0"),
        ('{"gains": {"Kp": "100"}}', r"'gains\.Kp' must be a number; got '100'"),
        ('{"gains": [1, 2]}', r"key 'gains' must be an object"),
        ('{"gains": {"Kp": null}}', r"'gains\.Kp' must be a number; got None"),
        ('{"gains": {"Kp": [[1, 0], [0, -1]]}}', r"'gains\.Kp' must be symmetric positive definite"),
        ('{"gains": {"Kp": [[1], [2, 3]]}}', r"'gains\.Kp' must be a number, a list of numbers or a square matrix"),
        ('{"gains": {}}', r"key 'gains' is empty"),
        ("[1]", r"must be the JSON object of `scarajax tune --out`"),
        ('{"gains": ', r"not valid JSON at line 1"),
    ],
)
def test_read_gains_refuses_bad_values(tmp_path, text, match):
    p = tmp_path / "g.json"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        files.read_gains(p)


@PROPERTY
@given(key=st.sampled_from(sj.BASE_PARAMETER_NAMES), value=ANY_VALUE)
def test_read_model_property(tmp_path, key, value):
    """Any value in the file: a consistent finite model, or a ValueError naming the key."""
    p = tmp_path / "m.json"
    p.write_text(json.dumps(_model(**{key: value})))
    try:
        a = files.read_model(p)
    except ValueError as err:
        assert "m.json" in str(err) and "key 'a" in str(err), err
    else:
        assert np.all(np.isfinite(a)) and bool(sj.is_physically_consistent(a))


@PROPERTY
@given(gains=st.dictionaries(st.sampled_from(["Kp", "Kd", "K"]), ANY_VALUE, max_size=3))
def test_read_gains_property(tmp_path, gains):
    p = tmp_path / "g.json"
    p.write_text(json.dumps({"gains": gains}))
    try:
        g = files.read_gains(p)
    except ValueError as err:
        assert "g.json" in str(err) and "key 'gains" in str(err), err
    else:
        assert all(np.all(np.isfinite(v)) and v.size > 0 for v in g.values())


# --------------------------------------------------------------------------------------------
# ArmParams from a dict


@PROPERTY
@given(
    d=st.dictionaries(
        st.sampled_from([*sj.PHYSICAL_FIELDS, "m3", "x"]),
        st.one_of(st.floats(min_value=-2, max_value=10), ANY_VALUE),
        max_size=13,
    ),
    complete=st.booleans(),
)
def test_params_from_dict_property(d, complete):
    """A valid arm, or a ValueError naming the key; never a TypeError from the constructor."""
    if complete:
        d = {**sj.default_arm().as_dict(), **{k: v for k, v in d.items() if k in sj.PHYSICAL_FIELDS}}
        d = {k: (float(v) if isinstance(v, np.ndarray) else v) for k, v in d.items()}
    try:
        p = files.params_from_dict(d, source="arm.json")
    except ValueError as err:
        assert str(err).startswith("arm.json"), err
    else:
        assert isinstance(p, sj.ArmParams) and bool(sj.params_ok(p))


def test_params_from_dict_names_the_key():
    d = {k: float(v) for k, v in sj.default_arm().as_dict().items()}
    with pytest.raises(ValueError, match=r"arm\.json: key 'm2'.*m2=-1\.0"):
        files.params_from_dict({**d, "m2": -1.0}, source="arm.json")
    with pytest.raises(ValueError, match=r"arm\.json: missing key\(s\) g"):
        files.params_from_dict({k: v for k, v in d.items() if k != "g"}, source="arm.json")


# --------------------------------------------------------------------------------------------
# Config


OPTIONS = dict(quick="bool", seed="int", t1="float", out="path", target="vector", param="strings", method=("a", "b"))
COMMANDS = ("simulate", "tune")


def _config(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return files.read_config(p, command="simulate", commands=COMMANDS, options=OPTIONS)


@pytest.mark.parametrize(
    "text, match",
    [
        ('quick = "no"', r"key 'quick' must be true or false; got 'no'"),
        ("seed = 1.5", r"key 'seed' must be an integer; got 1\.5"),
        ("seed = true", r"key 'seed' must be an integer; got True"),
        ("t1 = true", r"key 't1' must be a number; got True"),
        ("t1 = nan", r"key 't1' must be finite"),
        ("out = 5", r"key 'out' must be a file name; got 5"),
        ("target = [[0.5], 0.2]", r"key 'target' must be a list of numbers"),
        ("method = 'c'", r"key 'method' must be one of a, b"),
        ("nope = 1", r"unknown option 'nope' for `scarajax simulate`; valid keys: method, out, param"),
        ("[tune]\nseed = 1", r"option tables for \[tune\] only, none for `scarajax simulate`"),
        ("[other]\nseed = 1", r"table \[other\] is not supported"),
        ("seed = ", r"not valid TOML"),
    ],
)
def test_read_config_refuses(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        _config(tmp_path, text)


def test_read_config_tables_bom_and_single_string(tmp_path):
    assert _config(tmp_path, "\ufeffseed = 1\n[simulate]\nt1 = 2\n[tune]\nseed = 3\n") == dict(seed=1, t1=2.0)
    assert _config(tmp_path, 'param = "m2=1:2:3"\ntarget = [1, 2]') == dict(param=["m2=1:2:3"], target="1.0,2.0")


def _toml(v) -> str:
    """A TOML value (`None` has none: written as an empty inline table)."""
    if v is None:
        return "{}"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(map(_toml, v)) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {_toml(x)}" for k, x in v.items()) + "}"


@PROPERTY
@given(key=st.sampled_from(sorted(OPTIONS)), value=ANY_VALUE)
def test_read_config_property(tmp_path, key, value):
    """A value of the option's kind, or a ValueError naming the file and the key."""
    try:
        cfg = _config(tmp_path, f"{key} = {_toml(value)}\n")
    except ValueError as err:
        assert "c.toml" in str(err) and (f"'{key}'" in str(err) or "TOML" in str(err)), err
    else:
        kind, v = OPTIONS[key], cfg[key]
        if kind == "float":
            assert isinstance(v, float) and math.isfinite(v)
        elif kind in ("int", "bool"):
            assert type(v) is (int if kind == "int" else bool)
        elif kind == "strings":
            assert isinstance(v, list) and all(isinstance(x, str) for x in v)
        else:
            assert isinstance(v, str)


@PROPERTY
@given(text=st.text(max_size=60))
def test_read_config_on_any_text(tmp_path, text):
    try:
        cfg = _config(tmp_path, text)
    except ValueError as err:
        assert "c.toml" in str(err) and "\n" not in str(err).strip(), err
    else:
        assert set(cfg) <= set(OPTIONS)


# --------------------------------------------------------------------------------------------
# Outputs


def test_check_outputs_refuses_inputs_and_collisions(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "run.csv").write_text("t,q1,q2,tau1,tau2\n")
    os.symlink("run.csv", tmp_path / "link.csv")
    for out in ("run.csv", "./run.csv", str(tmp_path / "run.csv"), "link.csv", "sub/../run.csv"):
        (tmp_path / "sub").mkdir(exist_ok=True)
        with pytest.raises(ValueError, match="is the input --data"):
            files.check_outputs(inputs={"--data": "run.csv"}, outputs={"--out": (out, "json")})
    with pytest.raises(ValueError, match="the same file"):
        files.check_outputs(inputs={}, outputs={"--out": ("x.csv", "json"), "--log": ("./x.csv", "log")})
    (tmp_path / "existing.csv").write_text("t,q1\n1,2\n")
    with pytest.raises(ValueError, match="exists and is not an MJCF model"):
        files.check_outputs(inputs={}, outputs={"--mjcf": ("existing.csv", "mjcf")})
    with pytest.raises(ValueError, match="does not exist"):
        files.check_outputs(inputs={}, outputs={"--log": ("no/x.csv", "log")})
    files.check_outputs(
        inputs={"--data": "run.csv"}, outputs={"--out": ("new/r.json", "json"), "--log": ("y.csv", "log")}
    )


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path):
    p = tmp_path / "r.json"
    files.write_atomic(p, "old")
    assert p.read_text() == "old" and (p.stat().st_mode & 0o777) == 0o666 & ~files._umask()
    with pytest.raises(RuntimeError):
        with files.atomic_path(p) as tmp:
            with open(tmp, "w") as f:
                f.write("half")
            raise RuntimeError("interrupted")
    assert p.read_text() == "old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["r.json"]  # no temporary file left
    files.write_atomic(p, "new")
    assert p.read_text() == "new"


def test_read_log_names_the_line_of_a_gap_and_tiny_steps(tmp_path):
    rows = [f"{(0.01 * i if i < 20 else 0.01 * i + 0.05)!r},0,0,0,0" for i in range(40)]
    p = tmp_path / "gap.csv"
    p.write_text("# a comment\nt,q1,q2,tau1,tau2\n" + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"gap\.csv: line 23: not uniformly sampled: t = 0\.25"):
        files.read_log(p)
    p = tmp_path / "tiny.csv"
    p.write_text("t,q1,q2,tau1,tau2\n" + "\n".join(f"{i * 1e-300!r},{math.sin(i)!r},0,0,0" for i in range(40)) + "\n")
    with pytest.raises(ValueError, match=r"tiny\.csv: the time step .* is too small"):
        files.read_log(p)
