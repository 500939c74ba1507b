"""Identification data layer: Dataset (CSV/NPZ), Savitzky-Golay / Butterworth filters, measure()."""

import math
import re
from fractions import Fraction

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import scarajax as sj
from scarajax import filtering as sj_filtering
from scarajax.filtering import butter_coefficients, savgol_coefficients

scipy_signal = pytest.importorskip("scipy.signal")

RES16 = 2 * np.pi / 2**16


# --------------------------------------------------------------------------------------------
# Fixtures


def _random_dataset(seed=0, n=7, derivatives=True, torque_hold=None) -> sj.Dataset:
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(1e-4, 1e-2, n))
    arrays = dict(q=rng.normal(size=(n, 2)), tau=rng.normal(size=(n, 2)) * 10)
    if derivatives:
        arrays.update(qd=rng.normal(size=(n, 2)), qdd=rng.normal(size=(n, 2)))
    # awkward values: a third, tiny, large (near the limit) and negative zero must survive the
    # round trip
    arrays["q"][0] = [1 / 3, -0.0]
    arrays["tau"][1] = [1e-300, -9.876543210987654e7]
    return sj.Dataset(t=t, **arrays, torque_hold=torque_hold)


def _assert_same(a: sj.Dataset, b: sj.Dataset):
    assert a.torque_hold == b.torque_hold
    for f in ("t", "q", "tau", "qd", "qdd"):
        x, y = getattr(a, f), getattr(b, f)
        assert (x is None) == (y is None), f
        if x is not None:
            x, y = np.asarray(x), np.asarray(y)
            assert x.dtype == y.dtype and x.shape == y.shape, f
            np.testing.assert_array_equal(x, y, err_msg=f)
            assert np.array_equal(np.signbit(x), np.signbit(y)), f


@pytest.fixture(scope="module")
def run():
    """10 s at 1 kHz of the default arm tracking a Fourier excitation (computed torque)."""
    arm = sj.default_arm()
    ref = sj.FourierSeries(
        q0=[0.3, 0.8],
        a=[[0.5, 0.2, 0.1], [0.4, -0.2, 0.1]],
        b=[[0.0, 0.1, -0.05], [0.2, 0.0, 0.1]],
        omega=2 * jnp.pi * 0.2,
    )
    ctrl = sj.ComputedTorque(ref, sj.base_parameters(arm), Kp=100.0, Kd=20.0)
    r0 = ref(0.0)
    traj = eqx.filter_jit(lambda c: sj.simulate(arm, c, r0.q, r0.qd, t1=10.0, dt=1e-3))(ctrl)
    assert bool(traj.ok) and traj.t.shape == (10001,)
    qdd = jax.jit(jax.vmap(lambda q, qd, tau: sj.forward_dynamics(arm, q, qd, tau)))(traj.q, traj.qd, traj.tau)
    return traj, qdd


# --------------------------------------------------------------------------------------------
# Dataset construction


def test_dataset_fields_and_properties():
    d = sj.Dataset(t=np.arange(5) * 0.01, q=np.zeros((5, 2), int), tau=np.ones((5, 2)))
    assert jnp.issubdtype(d.q.dtype, jnp.floating)
    assert d.qd is None and d.qdd is None and d.n == 5
    np.testing.assert_allclose(d.dt, 0.01, rtol=1e-12)
    s = d.slice(1, 4)
    assert s.n == 3 and float(s.t[0]) == float(d.t[1])
    assert d.slice(-2).n == 2
    with pytest.raises(ValueError, match="at least 2 samples"):
        d.slice(0, 1)
    d2 = d.replace(qd=np.ones((5, 2)))
    assert d2.qd.shape == (5, 2) and d2.replace(qd=None).qd is None
    with pytest.raises(ValueError, match="unknown field"):
        d.replace(qdot=np.ones((5, 2)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(q=np.zeros((4, 2))), r"field 'q' must have shape \(n, 2\) = \(5, 2\).*got \(4, 2\)"),
        (dict(tau=np.zeros((5, 3))), r"field 'tau' must have shape \(n, 2\) = \(5, 2\).*got \(5, 3\)"),
        (dict(qd=np.zeros(5)), r"field 'qd' must have shape \(n, 2\).*got \(5,\)"),
        (dict(t=np.zeros((5, 1))), r"field 't' must have shape \(n,\)"),
        (dict(t=[0.0], q=np.zeros((1, 2)), tau=np.zeros((1, 2))), "at least 2 samples"),
    ],
)
def test_dataset_bad_shapes(kwargs, match):
    base = dict(t=np.arange(5.0), q=np.zeros((5, 2)), tau=np.zeros((5, 2)))
    with pytest.raises(ValueError, match=match):
        sj.Dataset(**(base | kwargs))


def test_dataset_bad_values():
    t, z = np.arange(6.0), np.zeros((6, 2))
    tau = z.copy()
    tau[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"field 'tau' has a non-finite value nan at row 3, column 1 \(tau2\)"):
        sj.Dataset(t, z, tau)
    qdd = z.copy()
    qdd[5, 0] = -np.inf
    with pytest.raises(ValueError, match=r"field 'qdd' has a non-finite value -inf at row 5, column 0 \(qdd1\)"):
        sj.Dataset(t, z, z, qdd=qdd)
    t_bad = t.copy()
    t_bad[4] = t_bad[3]
    with pytest.raises(ValueError, match=r"strictly increasing; t\[4\]=3\.0 <= t\[3\]=3\.0 at row 4"):
        sj.Dataset(t_bad, z, z)
    t_nan = t.copy()
    t_nan[2] = np.nan
    with pytest.raises(ValueError, match=r"field 't' has a non-finite value nan at row 2"):
        sj.Dataset(t_nan, z, z)


def test_dataset_under_jit_checks_shapes_only():
    @jax.jit
    def f(tau):
        return sj.Dataset(jnp.arange(3.0), jnp.zeros((3, 2)), tau).tau.sum()

    assert np.isnan(f(jnp.full((3, 2), jnp.nan)))  # values unknown under jit: no check


def test_dataset_torque_hold_field_travels():
    t, z = np.arange(8) * 1e-3, np.zeros((8, 2))
    assert sj.Dataset(t, z, z).torque_hold is None  # unknown unless said
    d = sj.Dataset(t, z, z, torque_hold="zoh")
    assert d.replace(tau=np.ones((8, 2))).torque_hold == "zoh"
    assert d.replace(torque_hold="sample").torque_hold == "sample"
    assert d.replace(torque_hold=None).torque_hold is None
    assert d.slice(2, 6).torque_hold == "zoh"
    assert d.with_derivatives(window=5, order=3).torque_hold == "zoh"
    assert eqx.filter_jit(lambda d: d)(d).torque_hold == "zoh"
    # a batch of logs (vmap over the logs) keeps it through the batch methods too
    taus = jnp.stack([jnp.full((8, 2), k, dtype=float) for k in range(3)])
    batch = jax.vmap(lambda tau: sj.Dataset(t, z, tau, torque_hold="sample"))(taus)
    assert batch.tau.shape == (3, 8, 2) and batch.torque_hold == "sample"
    assert batch.slice(1, 7).torque_hold == "sample"
    assert batch.with_derivatives(window=5, order=3).torque_hold == "sample"
    assert jax.tree.map(lambda x: x[:2], batch).torque_hold == "sample"


@pytest.mark.parametrize("bad", ["ZOH", "hold", "", 0, True])
def test_dataset_bad_torque_hold(bad):
    t, z = np.arange(4.0), np.zeros((4, 2))
    with pytest.raises(ValueError, match=r"Dataset: field 'torque_hold' must be None, 'zoh' or 'sample'; got "):
        sj.Dataset(t, z, z, torque_hold=bad)
    with pytest.raises(ValueError, match=re.escape(f"got {bad!r}")):
        sj.Dataset(t, z, z).replace(torque_hold=bad)


@pytest.mark.parametrize(
    "field, row, col, value, limit",
    [
        ("tau", 2, 1, 1e300, "|tau| <= 1e8 N m (scarajax.dataset.MAX_ABS_TAU)"),
        ("tau", 0, 0, -2e8, "|tau| <= 1e8 N m"),
        ("q", 3, 0, 1e6, "|q| <= 1e5 rad (scarajax.dataset.MAX_ABS_Q)"),
        ("qd", 1, 1, -3e5, "|qd| <= 1e5 rad/s (scarajax.dataset.MAX_ABS_QD)"),
        ("qdd", 4, 0, 1e9, "|qdd| <= 1e8 rad/s^2 (scarajax.dataset.MAX_ABS_QDD)"),
    ],
)
def test_dataset_refuses_absurd_values(field, row, col, value, limit):
    """Finite but physically absurd values are refused, naming field, row and column."""
    t = np.arange(5.0)
    arrays = {f: np.zeros((5, 2)) for f in ("q", "tau", "qd", "qdd")}
    arrays[field][row, col] = value
    with pytest.raises(ValueError) as err:
        sj.Dataset(t, **arrays)
    msg = str(err.value)
    assert f"field '{field}' has the value {value!r} at row {row}, column {col} ({field}{col + 1})" in msg, msg
    assert limit in msg, msg


def test_dataset_limits_are_generous():
    """At the limits and with Unix-epoch times: accepted (t has no magnitude limit)."""
    from scarajax import dataset

    t = 1.7e9 + np.arange(5) * 1e-3
    lim = np.ones((5, 2))
    d = sj.Dataset(
        t, dataset.MAX_ABS_Q * lim, -dataset.MAX_ABS_TAU * lim, dataset.MAX_ABS_QD * lim, dataset.MAX_ABS_QDD * lim
    )
    assert float(d.t[0]) == 1.7e9
    assert (dataset.MAX_ABS_Q, dataset.MAX_ABS_QD, dataset.MAX_ABS_QDD, dataset.MAX_ABS_TAU) == (1e5, 1e5, 1e8, 1e8)


def test_from_trajectory_exact(run):
    traj, qdd = run
    d = sj.Dataset.from_trajectory(traj)
    for f in ("t", "q", "qd", "tau"):
        np.testing.assert_array_equal(getattr(d, f), getattr(traj, f))
    assert d.qdd is None
    np.testing.assert_array_equal(sj.Dataset.from_trajectory(traj, qdd=qdd).qdd, qdd)
    with pytest.raises(ValueError, match="must be a Trajectory"):
        sj.Dataset.from_trajectory(d)


# --------------------------------------------------------------------------------------------
# CSV


@pytest.mark.parametrize("torque_hold", [None, "zoh", "sample"])
@pytest.mark.parametrize("derivatives", [True, False])
def test_csv_round_trip_exact(tmp_path, derivatives, torque_hold):
    d = _random_dataset(derivatives=derivatives, torque_hold=torque_hold)
    p = tmp_path / "log.csv"
    d.to_csv(p)
    lines = p.read_text().splitlines()
    if torque_hold is None:  # nothing is written for an unknown convention
        assert not any(line.startswith("#") for line in lines)
    else:
        assert lines.pop(0) == f"# torque_hold: {torque_hold}"
    assert lines[0] == ("t,q1,q2,tau1,tau2,qd1,qd2,qdd1,qdd2" if derivatives else "t,q1,q2,tau1,tau2")
    _assert_same(sj.Dataset.from_csv(p), d)
    _assert_same(sj.Dataset.from_csv(str(p)), d)


def test_csv_column_order_extra_columns_and_whitespace(tmp_path):
    p = tmp_path / "shuffled.csv"
    p.write_text("note,tau2, q2 ,t,tau1,q1,qdd2,qdd1\nfirst,4,2,0.0,3,1,6,5\n,  40 , 20,0.5,30,10,60,50\n")
    d = sj.Dataset.from_csv(p)
    np.testing.assert_array_equal(d.t, [0.0, 0.5])
    np.testing.assert_array_equal(d.q, [[1, 2], [10, 20]])
    np.testing.assert_array_equal(d.tau, [[3, 4], [30, 40]])
    np.testing.assert_array_equal(d.qdd, [[5, 6], [50, 60]])
    assert d.qd is None


GOOD_HEADER = "t,q1,q2,tau1,tau2\n"

BAD_CSV = [
    ("empty", "", r"the file is empty"),
    ("no_header", "0,1,2,3,4\n1,1,2,3,4\n", r"line 1 must be a header"),
    ("missing_column", "t,q1,q2,tau1\n0,1,2,3\n1,1,2,3\n", r"line 1: missing required column 'tau2'"),
    ("half_pair", "t,q1,q2,tau1,tau2,qd2\n0,1,2,3,4,5\n1,1,2,3,4,5\n", r"line 1, column 'qd2' \(column 6\).*'qd1'"),
    ("duplicate", "t,q1,q2,q1,tau1,tau2\n", r"line 1: column name 'q1' appears twice \(columns 2 and 4\)"),
    ("non_numeric", GOOD_HEADER + "0,1,2,3,4\n1,1,abc,3,4\n", r"line 3, column 'q2' \(column 3\): not a number: 'abc'"),
    ("empty_cell", GOOD_HEADER + "0,1,2,3,4\n1,1,2,,4\n2,1,2,3,4\n", r"line 3, column 'tau1' \(column 4\): empty cell"),
    (
        "nan_cell",
        GOOD_HEADER + "0,1,2,3,4\n1,1,2,3,nan\n",
        r"line 3, column 'tau2' \(column 5\): non-finite value 'nan'",
    ),
    ("inf_cell", GOOD_HEADER + "0,inf,2,3,4\n1,1,2,3,4\n", r"line 2, column 'q1' \(column 2\): non-finite value 'inf'"),
    ("short_row", GOOD_HEADER + "0,1,2,3,4\n1,1,2,3\n", r"line 3, column 'tau2' \(column 5\): missing; the line has 4"),
    ("long_row", GOOD_HEADER + "0,1,2,3,4\n1,1,2,3,4,5\n", r"line 3, column 6: extra cell '5'; the line has 6 cells"),
    ("blank_line", GOOD_HEADER + "0,1,2,3,4\n\n1,1,2,3,4\n", r"line 3: empty line; expected 5 cells"),
    (
        "repeated_time",
        GOOD_HEADER + "0,1,2,3,4\n0.1,1,2,3,4\n0.1,1,2,3,4\n",
        r"line 4, column 't' \(column 1\).*line 3",
    ),
    ("decreasing_time", GOOD_HEADER + "0,1,2,3,4\n-1,1,2,3,4\n", r"line 3, column 't' \(column 1\): time -1"),
    ("one_row", GOOD_HEADER + "0,1,2,3,4\n", r"at least 2 data lines.*got 1"),
    ("header_only", GOOD_HEADER, r"at least 2 data lines.*got 0"),
    ("bad_optional", "t,q1,q2,tau1,tau2,qd1,qd2\n0,1,2,3,4,5,6\n1,1,2,3,4,5,x\n", r"line 3, column 'qd2' \(column 7\)"),
]


@pytest.mark.parametrize("stem, text, match", BAD_CSV, ids=[b[0] for b in BAD_CSV])
def test_csv_bad_files_name_file_line_and_column(tmp_path, stem, text, match):
    p = tmp_path / f"{stem}.csv"
    p.write_text(text)
    with pytest.raises(ValueError, match=re.escape(str(p)) + ".*" + match):
        sj.Dataset.from_csv(p)


def test_csv_line_numbers_count_header(tmp_path):
    """The reported line is the file's line (the header is line 1), also with CRLF endings."""
    rows = [f"{k * 0.001!r},0,0,0,0" for k in range(10)]
    rows[6] = "0.006,0,0,oops,0"
    p = tmp_path / "crlf.csv"
    p.write_bytes(("t,q1,q2,tau1,tau2\r\n" + "\r\n".join(rows) + "\r\n").encode())
    with pytest.raises(ValueError, match=r"crlf\.csv: line 8, column 'tau1'"):
        sj.Dataset.from_csv(p)


def test_csv_comment_lines_and_line_numbers(tmp_path):
    """Comment lines before the header are read past; other errors keep the file's true lines."""
    comments = '# logged on rig 3, 2024-05-01\n#   TORQUE_HOLD :  sample  \n# a "quote, and commas\n#\n'
    rows = "".join(f"{k * 0.001!r},{k},0,0,0\n" for k in range(5))
    p = tmp_path / "commented.csv"
    p.write_text(comments + GOOD_HEADER + rows)
    d = sj.Dataset.from_csv(p)
    assert d.torque_hold == "sample" and d.n == 5
    np.testing.assert_array_equal(d.q[:, 0], np.arange(5.0))
    # an unrelated comment only: no convention
    p.write_text("# just a note\n" + GOOD_HEADER + rows)
    assert sj.Dataset.from_csv(p).torque_hold is None
    # 4 comment lines, header on line 5, first data line 6: a bad cell on the 4th data line is line 9
    bad_rows = rows.splitlines(keepends=True)
    bad_rows[3] = "0.003,3,0,oops,0\n"
    p.write_text(comments + GOOD_HEADER + "".join(bad_rows))
    with pytest.raises(ValueError, match=r"commented\.csv: line 9, column 'tau1' \(column 4\): not a number"):
        sj.Dataset.from_csv(p)
    p.write_text(comments + "t,q1,q2,tau1\n0,0,0,0\n")
    with pytest.raises(ValueError, match=r"commented\.csv: line 5: missing required column 'tau2'"):
        sj.Dataset.from_csv(p)
    p.write_text(comments + "0,1,2,3,4\n")
    with pytest.raises(ValueError, match=r"commented\.csv: line 5 must be a header"):
        sj.Dataset.from_csv(p)
    p.write_text(comments + GOOD_HEADER + "0,1,2,3,4\n")
    with pytest.raises(ValueError, match=r"at least 2 data lines after the header on line 5; got 1"):
        sj.Dataset.from_csv(p)
    p.write_text(comments + GOOD_HEADER + "0,1,2,3,4\n0,1,2,3,4\n")
    with pytest.raises(ValueError, match=r"line 7, column 't' \(column 1\).*\(line 6\)"):
        sj.Dataset.from_csv(p)
    p.write_text(comments + GOOD_HEADER + "0,1,2,3,4\n1,1,2,3\n")
    with pytest.raises(ValueError, match=r"line 7, column 'tau2' \(column 5\): missing"):
        sj.Dataset.from_csv(p)
    # comments are allowed only before the header: later, a '#' line is a short data line
    p.write_text(GOOD_HEADER + "0,1,2,3,4\n# late\n1,1,2,3,4\n")
    with pytest.raises(ValueError, match=r"line 3, column 'q1' \(column 2\): missing"):
        sj.Dataset.from_csv(p)
    # CRLF line endings count the same
    p.write_bytes((comments + GOOD_HEADER + "".join(bad_rows)).replace("\n", "\r\n").encode())
    with pytest.raises(ValueError, match=r"line 9, column 'tau1'"):
        sj.Dataset.from_csv(p)


BAD_TORQUE_HOLD_CSV = [
    ("bad_value", "# torque_hold: held\n", r"line 1: torque_hold must be 'zoh' or 'sample'; got 'held'"),
    ("upper_value", "# note\n# Torque_Hold: ZOH\n", r"line 2: torque_hold must be 'zoh' or 'sample'; got 'ZOH'"),
    ("empty_value", "#torque_hold:\n", r"line 1: torque_hold must be 'zoh' or 'sample'; got ''"),
    ("no_colon", "# torque_hold = zoh\n", r"line 1: malformed torque_hold comment"),
    ("twice", "# torque_hold: zoh\n# x\n# torque_hold: zoh\n", r"line 3: torque_hold is given twice \(lines 1 and 3\)"),
    ("only_comments", "# torque_hold: zoh\n# x\n", r"no header line after the 2 comment line\(s\)"),
]


@pytest.mark.parametrize("stem, comments, match", BAD_TORQUE_HOLD_CSV, ids=[b[0] for b in BAD_TORQUE_HOLD_CSV])
def test_csv_bad_torque_hold_comment(tmp_path, stem, comments, match):
    p = tmp_path / f"{stem}.csv"
    body = "" if stem == "only_comments" else GOOD_HEADER + "0,1,2,3,4\n1,1,2,3,4\n"
    p.write_text(comments + body)
    with pytest.raises(ValueError, match=re.escape(str(p)) + ": " + match):
        sj.Dataset.from_csv(p)


def test_csv_refuses_absurd_cells(tmp_path):
    """A finite but absurd cell (a 1e300 torque) is refused, naming file, line and column."""
    rows = [f"{k * 0.001!r},0.1,0.2,1.5,-2.0" for k in range(6)]
    rows[2] = "0.002,0.1,0.2,1.5,1e300"
    p = tmp_path / "absurd.csv"
    p.write_text("# torque_hold: zoh\n" + GOOD_HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError) as err:
        sj.Dataset.from_csv(p)
    msg = str(err.value)
    # comment on line 1, header on line 2, the third data line is line 5
    assert msg.startswith(f"{p}: line 5, column 'tau2' (column 5): the value 1e300 is beyond the limit"), msg
    assert "|tau| <= 1e8 N m (scarajax.dataset.MAX_ABS_TAU)" in msg
    p.write_text("t,q1,q2,tau1,tau2,qdd1,qdd2\n0,0,0,0,0,0,0\n1,0,-2e5,0,0,0,0\n")
    with pytest.raises(ValueError, match=r"line 3, column 'q2' \(column 3\): the value -2e5 is beyond .*\|q\| <= 1e5"):
        sj.Dataset.from_csv(p)
    p.write_text("t,q1,q2,tau1,tau2,qdd1,qdd2\n0,0,0,0,0,0,0\n1,0,0,0,0,5e8,0\n")
    with pytest.raises(ValueError, match=r"line 3, column 'qdd1' \(column 6\).*\|qdd\| <= 1e8 rad/s\^2"):
        sj.Dataset.from_csv(p)


def test_csv_unix_epoch_times(tmp_path):
    """Times are not limited: epoch stamps at 1 kHz read back exactly and give the 1 ms step."""
    t = 1.7e9 + np.arange(2001) * 1e-3
    d = sj.Dataset(t, np.zeros((2001, 2)), np.ones((2001, 2)), torque_hold="zoh")
    p = tmp_path / "epoch.csv"
    d.to_csv(p)
    back = sj.Dataset.from_csv(p)
    _assert_same(back, d)
    np.testing.assert_allclose(back.dt, 1e-3, rtol=1e-6)


def test_csv_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        sj.Dataset.from_csv(tmp_path / "nope.csv")


# --------------------------------------------------------------------------------------------
# NPZ


@pytest.mark.parametrize("torque_hold", [None, "zoh", "sample"])
@pytest.mark.parametrize("derivatives", [True, False])
def test_npz_round_trip_exact(tmp_path, derivatives, torque_hold):
    d = _random_dataset(seed=1, derivatives=derivatives, torque_hold=torque_hold)
    p = tmp_path / "log.data"  # no suffix is added
    d.to_npz(p)
    assert p.exists() and not (tmp_path / "log.data.npz").exists()
    with np.load(p, allow_pickle=False) as archive:  # a plain 0-d string, no pickle needed
        if torque_hold is None:
            assert "torque_hold" not in archive.files
        else:
            v = archive["torque_hold"]
            assert v.shape == () and v.dtype.kind == "U" and str(v) == torque_hold
    _assert_same(sj.Dataset.from_npz(p), d)


def _write_npz(path, **arrays):
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def test_npz_bad_files(tmp_path):
    t, z = np.arange(4.0), np.zeros((4, 2))
    p = _write_npz(tmp_path / "nokey.npz", t=t, q=z)
    with pytest.raises(ValueError, match=r"nokey\.npz: missing key 'tau'"):
        sj.Dataset.from_npz(p)
    p = _write_npz(tmp_path / "shape.npz", t=t, q=np.zeros((4, 3)), tau=z)
    with pytest.raises(ValueError, match=r"shape\.npz: key 'q' must have shape \(n, 2\) = \(4, 2\).*got \(4, 3\)"):
        sj.Dataset.from_npz(p)
    p = _write_npz(tmp_path / "tshape.npz", t=z, q=z, tau=z)
    with pytest.raises(ValueError, match=r"tshape\.npz: key 't' must have shape \(n,\)"):
        sj.Dataset.from_npz(p)
    bad = z.copy()
    bad[2, 1] = np.nan
    p = _write_npz(tmp_path / "nan.npz", t=t, q=z, tau=z, qd=bad)
    with pytest.raises(ValueError, match=r"nan\.npz: key 'qd' has a non-finite value nan at row 2, column 1 \(qd2\)"):
        sj.Dataset.from_npz(p)
    p = _write_npz(tmp_path / "time.npz", t=np.array([0.0, 1.0, 0.5, 2.0]), q=z, tau=z)
    with pytest.raises(ValueError, match=r"time\.npz: key 't' must be strictly increasing.*at row 2"):
        sj.Dataset.from_npz(p)
    p = _write_npz(tmp_path / "text.npz", t=t, q=np.full((4, 2), "a"), tau=z)
    with pytest.raises(ValueError, match=r"text\.npz: key 'q' must hold real numbers"):
        sj.Dataset.from_npz(p)
    p = tmp_path / "garbage.npz"
    p.write_text("t,q1\n")
    with pytest.raises(ValueError, match=r"garbage\.npz: not a readable \.npz archive"):
        sj.Dataset.from_npz(p)
    p = tmp_path / "single.npy"
    np.save(p, t)
    with pytest.raises(ValueError, match=r"single\.npy: holds a single array"):
        sj.Dataset.from_npz(p)
    # extra keys are ignored, integer arrays become floats
    d = sj.Dataset.from_npz(_write_npz(tmp_path / "extra.npz", t=np.arange(4), q=z, tau=z, comment=np.arange(3)))
    assert jnp.issubdtype(d.t.dtype, jnp.floating)


def test_npz_bad_torque_hold(tmp_path):
    t, z = np.arange(4.0), np.zeros((4, 2))
    p = _write_npz(tmp_path / "value.npz", t=t, q=z, tau=z, torque_hold=np.array("held"))
    with pytest.raises(ValueError, match=r"value\.npz: key 'torque_hold' must be 'zoh' or 'sample'; got 'held'"):
        sj.Dataset.from_npz(p)
    p = _write_npz(tmp_path / "vector.npz", t=t, q=z, tau=z, torque_hold=np.array(["zoh"]))
    with pytest.raises(ValueError, match=r"vector\.npz: key 'torque_hold' must be a 0-d string array.*shape \(1,\)"):
        sj.Dataset.from_npz(p)
    p = _write_npz(tmp_path / "number.npz", t=t, q=z, tau=z, torque_hold=np.array(1.0))
    with pytest.raises(ValueError, match=r"number\.npz: key 'torque_hold' must be a 0-d string array.*float64"):
        sj.Dataset.from_npz(p)
    p = _write_npz(tmp_path / "object.npz", t=t, q=z, tau=z, torque_hold=np.array("zoh", dtype=object))
    with pytest.raises(ValueError, match=r"object\.npz: key 'torque_hold' cannot be read"):
        sj.Dataset.from_npz(p)
    p = _write_npz(tmp_path / "good.npz", t=t, q=z, tau=z, torque_hold=np.array("sample"))
    assert sj.Dataset.from_npz(p).torque_hold == "sample"


def test_npz_refuses_absurd_values(tmp_path):
    t, z = np.arange(6) * 1e-3, np.zeros((6, 2))
    tau = z.copy()
    tau[3, 1] = 1e300
    p = _write_npz(tmp_path / "absurd.npz", t=t, q=z, tau=tau)
    with pytest.raises(ValueError) as err:
        sj.Dataset.from_npz(p)
    msg = str(err.value)
    assert f"{p}: key 'tau' has the value 1e+300 at row 3, column 1 (tau2), beyond the limit" in msg, msg
    assert "|tau| <= 1e8 N m" in msg
    q = z.copy()
    q[5, 0] = -1e7
    p = _write_npz(tmp_path / "angle.npz", t=t, q=q, tau=z)
    with pytest.raises(ValueError, match=r"angle\.npz: key 'q' has the value -10000000\.0 at row 5, column 0 \(q1\)"):
        sj.Dataset.from_npz(p)


# --------------------------------------------------------------------------------------------
# Savitzky-Golay


@pytest.mark.parametrize(
    "window, order, deriv, dt",
    [(5, 2, 0, 1.0), (11, 3, 1, 0.01), (21, 2, 2, 1e-3), (31, 4, 1, 1e-3), (7, 6, 3, 0.5), (1, 0, 0, 1.0)],
)
def test_savgol_matches_scipy(window, order, deriv, dt):
    rng = np.random.default_rng(window + order)
    x = rng.normal(size=(120, 2, 3)).cumsum(0)
    want = scipy_signal.savgol_filter(x, window, order, deriv=deriv, delta=dt, axis=0, mode="interp")
    got = np.asarray(sj.savgol_filter(x, window, order, deriv=deriv, dt=dt))
    assert got.shape == x.shape
    assert np.max(np.abs(got - want)) <= 1e-12 * np.max(np.abs(want))
    c_want = scipy_signal.savgol_coeffs(window, order, deriv, delta=dt, use="dot")
    np.testing.assert_allclose(
        savgol_coefficients(window, order, deriv, dt), c_want, rtol=0, atol=1e-12 * max(abs(c_want))
    )


def _exact_coefficients(window, order, deriv):
    """Centre weights in exact rational arithmetic (normal equations solved by Gauss-Jordan)."""
    h, n = window // 2, order + 1
    z = range(-h, h + 1)
    M = [[sum(Fraction(zz) ** (i + k) for zz in z) for k in range(n)] + [Fraction(int(i == deriv))] for i in range(n)]
    for c in range(n):
        for r in range(n):
            if r != c:
                f = M[r][c] / M[c][c]
                M[r] = [a - f * b for a, b in zip(M[r], M[c], strict=True)]
    v = [M[i][n] / M[i][i] for i in range(n)]
    return np.array([float(math.factorial(deriv) * sum(Fraction(zz) ** k * v[k] for k in range(n))) for zz in z])


@pytest.mark.parametrize("window, order, deriv", [(51, 4, 2), (201, 5, 1), (401, 3, 2)])
def test_savgol_coefficients_exact_for_wide_windows(window, order, deriv):
    """Wide windows: against exact rational weights (the scaled Vandermonde keeps ~1e-14,
    tighter than SciPy's unscaled least squares here)."""
    want = _exact_coefficients(window, order, deriv)
    got = np.asarray(savgol_coefficients(window, order, deriv))
    assert np.max(np.abs(got - want)) <= 1e-13 * np.max(np.abs(want))


def test_savgol_jit_and_gradients():
    x = jnp.asarray(np.random.default_rng(3).normal(size=(40, 2)))
    f = jax.jit(lambda x, dt: sj.savgol_filter(x, 9, 3, deriv=1, dt=dt))
    y = f(x, 0.01)
    np.testing.assert_allclose(y, sj.savgol_filter(x, 9, 3, deriv=1, dt=0.01), rtol=1e-14)
    # linear in x: the Jacobian applied to x gives the output back
    _, jvp = jax.jvp(lambda x: f(x, 0.01), (x,), (x,))
    np.testing.assert_allclose(jvp, y, rtol=1e-12)
    # the first derivative scales like 1/dt
    dy_ddt = jax.jacfwd(lambda dt: f(x, dt))(0.01)
    np.testing.assert_allclose(dy_ddt, -y / 0.01, rtol=1e-10)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(window=4, order=2), "window must be a positive odd integer"),
        (dict(window=5, order=5), "order must satisfy 0 <= order < window"),
        (dict(window=5, order=2, deriv=3), "deriv must satisfy 0 <= deriv <= order"),
        (dict(window=5.0, order=2), "window must be a Python int"),
        (dict(window=5, order=2, dt=-1.0), "dt must be a positive"),
        (dict(window=41, order=2), "fewer than window=41"),
    ],
)
def test_savgol_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sj.savgol_filter(np.zeros((30, 2)), **kwargs)


# --------------------------------------------------------------------------------------------
# Differentiation


def _signal(t):
    w = 2 * np.pi
    q = np.stack([np.sin(w * t), 0.5 * np.cos(2 * w * t)], 1)
    qd = np.stack([w * np.cos(w * t), -w * np.sin(2 * w * t)], 1)
    qdd = np.stack([-(w**2) * np.sin(w * t), -2 * w**2 * np.cos(2 * w * t)], 1)
    return q, qd, qdd


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))


def test_differentiate_sine_at_1khz():
    """1 and 2 Hz sines, 2 s at 1 kHz, window 51, order 4 (errors over the whole log, edges
    included, relative to the signal's peak): exact samples: qd 1e-3, qdd 2e-2 (measured
    2.6e-4, 7.0e-3); 2^16-count quantized: qd 5e-3, qdd 1e-1 (measured 2.0e-3, 4.5e-2)."""
    t = np.arange(2001) * 1e-3
    q, qd, qdd = _signal(t)
    qs, qd_hat, qdd_hat = sj.differentiate(t, q, window=51, order=4)
    assert _rel(qs, q) < 1e-5 and _rel(qd_hat, qd) < 1e-3 and _rel(qdd_hat, qdd) < 2e-2
    qq = np.round(q / RES16) * RES16
    qs, qd_hat, qdd_hat = sj.differentiate(t, qq, window=51, order=4)
    assert _rel(qs, q) < 1e-4 and _rel(qd_hat, qd) < 5e-3 and _rel(qdd_hat, qdd) < 1e-1


def test_differentiate_checks_uniform_sampling():
    t = np.arange(100) * 1e-3
    t[40] += 1e-5
    with pytest.raises(ValueError, match=r"not uniformly sampled: t\[40\] - t\[39\].*at row 39"):
        sj.differentiate(t, np.zeros((100, 2)), window=11, order=3)
    with pytest.raises(ValueError, match="order must be an int >= 2"):
        sj.differentiate(np.arange(100.0), np.zeros((100, 2)), window=11, order=1)
    sj.differentiate(t, np.zeros((100, 2)), window=11, order=3, uniform_rtol=0.1)  # tolerance is adjustable


STEP = 1e-3  # 1 kHz


def _uniform_cases():
    k = np.arange(10001)
    return {
        "float32_10s": (k * STEP).astype(np.float32),
        "float32_product": np.float32(STEP) * k.astype(np.float32),
        "epoch_float64": 1.7e9 + k * STEP,
        "float64": k * STEP,
    }


@pytest.mark.parametrize("case", list(_uniform_cases()))
def test_uniform_spacing_accepts_rounded_stamps_and_refuses_gaps(case):
    """float32 stamps of 10 s and float64 Unix-epoch stamps at 1 kHz are uniform up to their
    rounding; a missing sample or a 10 % jitter is not."""
    t = _uniform_cases()[case]
    h = sj_filtering.uniform_spacing(t)
    assert h.dtype == (jnp.float32 if t.dtype == np.float32 else jnp.float64)
    np.testing.assert_allclose(float(h), STEP, rtol=1e-6)
    gap = np.delete(t, 5000)
    with pytest.raises(
        ValueError, match=r"uniform_spacing: t is not uniformly sampled: t\[5000\] - t\[4999\].*row 4999"
    ):
        sj_filtering.uniform_spacing(gap)
    jitter = t.copy()
    jitter[7000] += t.dtype.type(0.1 * STEP)
    with pytest.raises(ValueError, match=r"not uniformly sampled: t\[7000\] - t\[6999\].*at row 6999"):
        sj_filtering.uniform_spacing(jitter, func="check")


def test_uniform_spacing_default_tolerance_and_precision():
    """The default tolerance is 1e-3 of the step; the check runs in the stored precision."""
    # 3 kHz stamped to 0.1 us (7 decimals): steps vary by up to 3e-4 of the step
    t = np.round(np.arange(3000) / 3000.0, 7)
    assert np.max(np.abs(np.diff(t) * 3000 - 1)) > 1e-4
    np.testing.assert_allclose(float(sj_filtering.uniform_spacing(t)), 1 / 3000, rtol=1e-6)
    with pytest.raises(ValueError, match="not uniformly sampled"):
        sj_filtering.uniform_spacing(t, rtol=1e-5)
    assert sj_filtering.UNIFORM_RTOL == 1e-3
    # the same rule and default for Dataset.dt and Dataset.with_derivatives
    d = sj.Dataset(t, np.zeros((3000, 2)), np.zeros((3000, 2)))
    assert float(d.dt) == float(sj_filtering.uniform_spacing(t))
    assert d.with_derivatives(window=11).qd.shape == (3000, 2)
    with pytest.raises(ValueError, match="not uniformly sampled"):
        d.with_derivatives(window=11, uniform_rtol=1e-5)
    # a non-finite stamp inside the log is refused, naming its row
    bad = np.arange(10) * STEP
    bad[4] = np.nan
    with pytest.raises(ValueError, match=r"f: t has a non-finite value nan at row 4"):
        sj_filtering.uniform_spacing(bad, func="f")
    with pytest.raises(ValueError, match=r"rtol must be a number in \[0, 1\)"):
        sj_filtering.uniform_spacing(bad, rtol=-1.0)
    # JAX in float32: float64 epoch stamps are checked as stored, the step comes back in float32
    epoch = 1.7e9 + np.arange(10001) * STEP
    with jax.enable_x64(False):
        h = sj_filtering.uniform_spacing(epoch)
        assert h.dtype == jnp.float32
        np.testing.assert_allclose(float(h), STEP, rtol=1e-6)
        with pytest.raises(ValueError, match="row 4999"):
            sj_filtering.uniform_spacing(np.delete(epoch, 5000))
    # traced: the mean step, unchecked
    np.testing.assert_allclose(jax.jit(sj_filtering.uniform_spacing)(np.delete(epoch, 5000)), 10 / 9999, rtol=1e-9)


def test_dataset_dt_is_the_uniform_step():
    """`Dataset.dt` is `uniform_spacing`'s step: the mean step of a uniform log, refusing gaps."""
    n = 1001
    t = 1.7e9 + np.arange(n) * STEP
    z = np.zeros((n, 2))
    d = sj.Dataset(t, z, z)
    assert float(d.dt) == float(sj_filtering.uniform_spacing(t))
    gap = np.delete(t, 500)
    d_gap = sj.Dataset(gap, z[1:], z[1:])
    with pytest.raises(ValueError, match=r"Dataset\.dt: t is not uniformly sampled: t\[500\] - t\[499\].*row 499"):
        _ = d_gap.dt
    # traced: the mean step (no check), as for a batch under jit
    np.testing.assert_allclose(jax.jit(lambda d: d.dt)(d_gap), (gap[-1] - gap[0]) / (n - 2), rtol=1e-12)
    batch = jax.vmap(lambda tau: sj.Dataset(gap, z[1:], tau))(jnp.zeros((2, n - 1, 2)))
    with pytest.raises(ValueError, match=r"Dataset\.dt \(log 0\): t is not uniformly sampled"):
        _ = batch.dt
    z32 = np.zeros((10001, 2), np.float32)
    f32 = sj.Dataset(np.arange(10001, dtype=np.float32) * np.float32(STEP), z32, z32)  # 10 s at 1 kHz
    assert f32.dt.dtype == jnp.float32 and abs(float(f32.dt) - STEP) < 1e-9


def test_with_derivatives(run):
    traj, qdd = run
    d = sj.measure(traj, jax.random.key(0))
    dd = d.with_derivatives(window=101, order=3)
    np.testing.assert_array_equal(dd.q, d.q)
    np.testing.assert_array_equal(dd.tau, d.tau)
    np.testing.assert_array_equal(dd.t, d.t)
    # measured on this log: qd 1.7e-3 rad/s, qdd 8.7e-2 rad/s^2 (peaks 1.5 rad/s, 3.5 rad/s^2)
    assert np.max(np.abs(dd.qd - traj.qd)) < 5e-3
    assert np.max(np.abs(dd.qdd - qdd)) < 0.2
    smooth = d.with_derivatives(window=101, order=3, smooth=True)
    assert np.max(np.abs(smooth.q - traj.q)) < RES16  # smoother than the encoder step
    np.testing.assert_array_equal(smooth.qd, dd.qd)


# --------------------------------------------------------------------------------------------
# Butterworth


@pytest.mark.parametrize("order, cutoff", [(1, 50.0), (2, 20.0), (2, 5.0), (3, 100.0)])
def test_butter_filtfilt_matches_scipy(order, cutoff):
    x = np.random.default_rng(order).normal(size=(500, 2)).cumsum(0)
    b, a = scipy_signal.butter(order, cutoff, fs=1000.0)
    bj, aj = butter_coefficients(cutoff, 1000.0, order)
    np.testing.assert_allclose(bj, b, rtol=1e-12, atol=0)
    np.testing.assert_allclose(aj, a, rtol=1e-12, atol=1e-15)
    want = scipy_signal.filtfilt(b, a, x, axis=0)
    got = np.asarray(jax.jit(sj.butter_filtfilt, static_argnums=3)(x, cutoff, 1000.0, order))
    assert np.max(np.abs(got - want)) <= 1e-10 * np.max(np.abs(want))


def test_butter_filtfilt_gradient_and_errors():
    x = np.random.default_rng(0).normal(size=(200,))
    f = jax.jit(lambda fc: sj.butter_filtfilt(x, fc, 1000.0).sum())
    g = jax.jacfwd(f)(20.0)
    eps = 1e-4
    fd = (f(20.0 + eps) - f(20.0 - eps)) / (2 * eps)
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    with pytest.raises(ValueError, match=r"cutoff_hz must be a scalar in \(0, fs/2\)"):
        sj.butter_filtfilt(x, 600.0, 1000.0)
    with pytest.raises(ValueError, match="more than padlen=9 samples"):
        sj.butter_filtfilt(x[:9], 20.0, 1000.0)


# --------------------------------------------------------------------------------------------
# measure()


def test_measure_reproducible_and_quantized(run):
    traj, _ = run
    d1 = sj.measure(traj, jax.random.key(1))
    d2 = sj.measure(traj, jax.random.key(1))
    d3 = sj.measure(traj, jax.random.key(2))
    _assert_same(d1, d2)
    assert not np.array_equal(d1.tau, d3.tau)
    assert d1.qd is None and d1.qdd is None
    np.testing.assert_array_equal(d1.t, traj.t)
    counts = np.asarray(d1.q) / RES16
    np.testing.assert_allclose(counts, np.round(counts), rtol=0, atol=1e-6)  # on the encoder grid
    assert np.max(np.abs(d1.q - traj.q)) <= RES16 / 2 * (1 + 1e-9)
    np.testing.assert_array_equal(sj.measure(traj, jax.random.key(1), counts_per_rev=None).q, traj.q)
    # quantization has no randomness; angle noise before it does
    np.testing.assert_array_equal(d1.q, d3.q)
    noisy = sj.measure(traj, jax.random.key(1), angle_noise=1e-3)
    assert np.std(np.asarray(noisy.q - traj.q)) == pytest.approx(1e-3, rel=0.05)


def test_measure_noise_level(run):
    traj, _ = run
    rms = np.sqrt(np.mean(np.asarray(traj.tau) ** 2, axis=0))
    d = sj.measure(traj, jax.random.key(3), torque_noise=0.05)
    err = np.asarray(d.tau - traj.tau)
    np.testing.assert_allclose(np.std(err, axis=0), 0.05 * rms, rtol=0.05)  # 10001 samples: ~0.7 % sd
    d = sj.measure(traj, jax.random.key(4), torque_noise=0.0, torque_noise_abs=[0.1, 0.2])
    np.testing.assert_allclose(np.std(np.asarray(d.tau - traj.tau), axis=0), [0.1, 0.2], rtol=0.05)
    d = sj.measure(traj, jax.random.key(5), torque_noise=0.0)
    np.testing.assert_array_equal(d.tau, traj.tau)
    with pytest.raises(ValueError, match=r"torque_noise must be finite and >= 0; got torque_noise=-0.1"):
        sj.measure(traj, jax.random.key(0), torque_noise=-0.1)


def test_measure_rate(run):
    traj, _ = run
    d = sj.measure(traj, jax.random.key(0), rate=250.0)
    np.testing.assert_array_equal(d.t, traj.t[::4])
    assert d.n == 2501
    np.testing.assert_allclose(d.dt, 4e-3, rtol=1e-9)
    with pytest.raises(ValueError, match=r"rate=300.0 Hz must divide the trajectory's save rate 1000 Hz"):
        sj.measure(traj, jax.random.key(0), rate=300.0)
    with pytest.raises(ValueError, match="rate=2000.0 Hz must divide"):
        sj.measure(traj, jax.random.key(0), rate=2000.0)


@pytest.mark.slow  # long: kept in the slow set
def test_measure_vmapped_over_100_keys(run):
    traj, _ = run
    keys = jax.random.split(jax.random.key(7), 100)
    batch = jax.jit(jax.vmap(lambda k: sj.measure(traj, k, torque_noise=0.02)))(keys)
    assert batch.q.shape == (100, 10001, 2) and batch.tau.shape == (100, 10001, 2)
    assert batch.n == 10001
    single = sj.measure(traj, keys[17], torque_noise=0.02)
    np.testing.assert_allclose(batch.tau[17], single.tau, rtol=1e-14, atol=1e-14)
    np.testing.assert_array_equal(batch.q[17], single.q)
    # pooled over 1e6 draws the noise level is pinned to ~0.1 %
    rms = np.sqrt(np.mean(np.asarray(traj.tau) ** 2, axis=0))
    std = np.std(np.asarray(batch.tau - traj.tau[None]), axis=(0, 1))
    np.testing.assert_allclose(std, 0.02 * rms, rtol=0.01)
    # the batch methods filter log by log
    part = jax.tree.map(lambda x: x[15:18], batch).slice(0, 300).with_derivatives(window=21, order=3)
    assert part.qd.shape == (3, 300, 2) and part.dt.shape == (3,)
    np.testing.assert_allclose(part.qd[2], single.slice(0, 300).with_derivatives(window=21, order=3).qd, atol=1e-9)
    # seeds are independent: per-seed noise is uncorrelated across seeds
    e = np.asarray(batch.tau[:, :, 0] - traj.tau[None, :, 0])
    c = np.corrcoef(e)
    assert np.max(np.abs(c - np.eye(100))) < 0.06


def test_measure_rejects_batches_and_divergence(run):
    traj, _ = run
    batched = jax.tree.map(lambda x: jnp.stack([x, x]), traj)
    with pytest.raises(ValueError, match="holds a batch of runs"):
        sj.measure(batched, jax.random.key(0))
    with pytest.raises(ValueError, match="diverged"):
        sj.measure(eqx.tree_at(lambda tr: tr.diverged, traj, jnp.asarray(True)), jax.random.key(0))


# --------------------------------------------------------------------------------------------
# Malformed files: a clear ValueError naming the file, never another exception


def test_csv_cell_with_underscore_is_not_a_number(tmp_path):
    p = tmp_path / "u.csv"
    p.write_text("t,q1,q2,tau1,tau2\n0,0,0,0,0\n1_0,0,0,0,0\n")
    with pytest.raises(ValueError, match=r"u\.csv: line 3, column 't' \(column 1\): not a number: '1_0'"):
        sj.Dataset.from_csv(p)


def test_csv_not_utf8_names_the_file_and_line(tmp_path):
    p = tmp_path / "latin1.csv"
    p.write_bytes("# café\nt,q1,q2,tau1,tau2\n0,0,0,0,0\n1,0,0,0,0\n".encode("latin-1"))
    with pytest.raises(ValueError, match=r"latin1\.csv: not UTF-8 text: byte 0xe9 at line 1"):
        sj.Dataset.from_csv(p)


def test_npz_corrupt_member_is_a_value_error(tmp_path):
    p = tmp_path / "log.npz"
    _random_dataset().to_npz(p)
    data = bytearray(p.read_bytes())
    data[120:128] = b"\xff" * 8  # inside the first member's data: a CRC error when read
    p.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"log\.npz: "):
        sj.Dataset.from_npz(p)


_CELL = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", " ", "1_0", "abc", "1e400", "١", "0x1", "-0.0", "1e8", "1e9"]),
    st.text(alphabet='0123456789.,e-+_ "#', max_size=6),
)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    header=st.sampled_from(["t,q1,q2,tau1,tau2", "t,q1,q2,tau1", "q1,t,tau2,q2,tau1,x", "t,q1,q2,tau1,tau2,qd1"]),
    rows=st.lists(st.lists(_CELL, min_size=4, max_size=7), max_size=5),
    comment=st.sampled_from(["", "# torque_hold: zoh\n", "# torque_hold: bad\n", "#x\n"]),
    bom=st.booleans(),
)
def test_csv_parser_property(tmp_path, header, rows, comment, bom):
    """Any CSV: a valid Dataset, or a ValueError naming the file; never another exception."""
    p = tmp_path / "f.csv"
    text = comment + header + "\n" + "".join(",".join(r) + "\n" for r in rows)
    p.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode())
    try:
        d = sj.Dataset.from_csv(p)
    except ValueError as err:
        assert str(err).startswith(str(p)), err
    else:
        assert d.n >= 2 and bool(np.all(np.diff(np.asarray(d.t)) > 0))
        assert np.all(np.isfinite(np.asarray(d.q))) and np.all(np.isfinite(np.asarray(d.tau)))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    n=st.integers(0, 4),
    keys=st.sets(st.sampled_from(["t", "q", "tau", "qd", "torque_hold", "x"])),
    fill=st.sampled_from([0.0, np.nan, 1e300, -1.0]),
    dtype=st.sampled_from(["f8", "f4", "i4", "U3", "c16"]),
    corrupt=st.one_of(st.none(), st.integers(0, 2000)),
)
def test_npz_parser_property(tmp_path, n, keys, fill, dtype, corrupt):
    """Any NPZ (wrong keys, shapes, dtypes, values, corrupt bytes): a Dataset or a ValueError."""
    p = tmp_path / "f.npz"
    arrays = {}
    for k in keys:
        if k == "torque_hold":
            arrays[k] = np.array("zoh")
        else:
            a = np.cumsum(np.ones(n)) if k == "t" else np.full((n, 2), fill)
            with np.errstate(invalid="ignore", over="ignore"):  # values out of the dtype's range are the point
                arrays[k] = a.astype(dtype) if k != "t" else a
    with open(p, "wb") as f:
        np.savez(f, **arrays)
    if corrupt is not None:
        data = bytearray(p.read_bytes())
        if corrupt < len(data):
            data[corrupt : corrupt + 4] = b"\xa5" * 4
        p.write_bytes(bytes(data))
    try:
        d = sj.Dataset.from_npz(p)
    except ValueError as err:
        assert str(p) in str(err), err
    else:
        assert d.n >= 2


def test_npz_with_an_unknown_zip_version_is_a_clear_error(tmp_path):
    """Found by the property test: a damaged central directory that claims zip version 16.5
    made zipfile raise NotImplementedError, which escaped as a traceback."""
    import struct

    path = tmp_path / "log.npz"
    np.savez(path, t=np.arange(3.0), q=np.zeros((3, 2)), tau=np.zeros((3, 2)))
    data = bytearray(path.read_bytes())
    at = data.find(b"PK\x01\x02")  # the first central-directory entry
    data[at + 6 : at + 8] = struct.pack("<H", 165)  # "version needed to extract"
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"log\.npz: .*(not a readable|cannot be read).*version"):
        sj.Dataset.from_npz(path)
