"""ROS 2 bags (`Dataset.from_rosbag`, `scarajax identify --data run.mcap`): bags written here
with rosbags' own writer and serializer, in both storage formats, read back, validated and
identified from."""

import contextlib
import io
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

import scarajax as sj
from scarajax.cli import main
from scarajax.files import read_log

TS = get_typestore(Stores.ROS2_HUMBLE)
JOINT_STATE = TS.types["sensor_msgs/msg/JointState"]
HEADER = TS.types["std_msgs/msg/Header"]
TIME = TS.types["builtin_interfaces/msg/Time"]
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
SUFFIX = {"mcap": ".mcap", "sqlite3": ".db3"}
T0_NS = 1_765_000_000 * 10**9  # a Unix-epoch start (December 2025), in nanoseconds

# The bag stores each time as integer nanoseconds: the times read back are the CSV's to about
# an ulp, and the estimates from the same samples agree to rounding, far inside this.
_RTOL_ESTIMATE = 1e-12


def joint_state(stamp_ns: int, names, position, velocity=(), effort=()):
    sec, nanosec = divmod(int(stamp_ns), 10**9)
    return JOINT_STATE(
        header=HEADER(stamp=TIME(sec=sec, nanosec=nanosec), frame_id=""),
        name=list(names),
        position=np.asarray(position, dtype=np.float64),
        velocity=np.asarray(velocity, dtype=np.float64),
        effort=np.asarray(effort, dtype=np.float64),
    )


def write_bag(path, messages, *, storage="mcap", topic="/joint_states", others=()):
    """A ROS 2 bag directory at `path` with `messages`, a list of `(receive time in ns,
    JointState)` on `topic`; `others`, `(topic, msgtype, message)` written once each."""
    with Writer(path, version=9, storage_plugin=STORAGES[storage]) as w:
        conn = w.add_connection(topic, JOINT_STATE.__msgtype__, typestore=TS)
        for received, msg in messages:
            w.write(conn, int(received), TS.serialize_cdr(msg, JOINT_STATE.__msgtype__))
        for other_topic, msgtype, msg in others:
            c = w.add_connection(other_topic, msgtype, typestore=TS)
            w.write(c, T0_NS, TS.serialize_cdr(msg, msgtype))
    return path


def log_messages(ds: sj.Dataset, names=("joint1", "joint2"), *, velocity=True):
    """The messages of a Dataset: stamps `T0_NS + t` in ns, received 1 ms after."""
    stamps = T0_NS + np.round(np.asarray(ds.t) * 1e9).astype(np.int64)
    q, tau = np.asarray(ds.q), np.asarray(ds.tau)
    qd = np.asarray(ds.qd) if velocity and ds.qd is not None else None
    return [(s + 10**6, joint_state(s, names, q[k], () if qd is None else qd[k], tau[k])) for k, s in enumerate(stamps)]


def simple(n=5, names=("joint1", "joint2"), **kw):
    """`n` messages at 100 Hz with distinct values."""
    return [
        (T0_NS + k * 10**7 + 5, joint_state(T0_NS + k * 10**7, names, [0.1 * k, -0.2 * k], [1.0, 2.0], [3.0, k], **kw))
        for k in range(n)
    ]


@pytest.fixture(scope="module")
def measured():
    """3 s at 1 kHz of the default arm tracking a Fourier excitation under computed torque,
    measured through an encoder and a noisy torque sensor (no velocities)."""
    arm = sj.default_arm()
    ref = sj.FourierSeries(
        q0=[0.3, 0.8],
        a=[[0.5, 0.2, 0.1], [0.4, -0.2, 0.1]],
        b=[[0.0, 0.1, -0.05], [0.2, 0.0, 0.1]],
        omega=2 * jnp.pi * 0.4,
    )
    ctrl = sj.ComputedTorque(ref, sj.base_parameters(arm), Kp=100.0, Kd=20.0)
    r0 = ref(0.0)
    traj = eqx.filter_jit(lambda c: sj.simulate(arm, c, r0.q, r0.qd, t1=3.0, dt=1e-3))(ctrl)
    return sj.measure(traj, jax.random.key(3), counts_per_rev=2**16, torque_noise=0.02).replace(torque_hold="zoh")


def _base(ds):
    return np.asarray(sj.identify(ds, "least_squares", torque_hold="zoh", on_unidentifiable="warn").a)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_samples_round_trip_as_csv(tmp_path, storage):
    """A random log (noise, a 1 kHz float clock from an arbitrary start) written to a bag and
    read back, from the bag directory and from its storage file alone, holds the samples the
    same log holds read from CSV; times to an ulp, stamps taken from an epoch start."""
    rng = np.random.default_rng(11)
    n = 500
    t = 12.5 + np.arange(n) * 1e-3
    log = sj.Dataset(t=t, q=rng.normal(size=(n, 2)), tau=20 * rng.normal(size=(n, 2)), qd=rng.normal(size=(n, 2)))
    log.to_csv(tmp_path / "run.csv")
    from_csv = sj.Dataset.from_csv(tmp_path / "run.csv")
    bag = write_bag(tmp_path / "run", log_messages(log), storage=storage)
    for path in (bag, next(bag.glob(f"*{SUFFIX[storage]}"))):
        ds = sj.Dataset.from_rosbag(path, topic="/joint_states", joints=("joint1", "joint2"), torque_hold="sample")
        assert ds.n == n and ds.torque_hold == "sample"
        for field in ("q", "qd", "tau"):
            np.testing.assert_array_equal(getattr(ds, field), getattr(from_csv, field))
        np.testing.assert_allclose(ds.t, from_csv.t - from_csv.t[0], rtol=0, atol=4 * np.spacing(12.5))
        assert float(ds.t[0]) == 0.0 and float(ds.dt) == pytest.approx(1e-3, rel=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip_identifies_as_csv(tmp_path, measured, storage):
    """A noisy simulated log written to a bag, read back and identified gives the same base
    parameters as the same log read from CSV (slow: identification compiles for ~20-40 s)."""
    measured.to_csv(tmp_path / "run.csv")
    from_csv = sj.Dataset.from_csv(tmp_path / "run.csv")
    bag = write_bag(tmp_path / "run", log_messages(measured), storage=storage)
    ds = sj.Dataset.from_rosbag(bag, torque_hold="zoh")
    assert ds.qd is None
    np.testing.assert_array_equal(ds.q, from_csv.q)
    np.testing.assert_array_equal(ds.tau, from_csv.tau)
    a_csv, a_bag = _base(from_csv), _base(ds)
    assert np.all(np.abs(a_bag - a_csv) <= _RTOL_ESTIMATE * np.abs(a_csv)), (a_bag, a_csv)
    # and not trivially so: the estimate is near the arm's own (noise, 3 s)
    a_true = np.asarray(sj.base_parameters(sj.default_arm()))
    assert np.all(np.abs(a_bag - a_true) <= 0.05 * np.abs(a_true)), (a_bag, a_true)


def test_velocities_names_and_order(tmp_path):
    """Joints are found by name in each message (the order may change, other joints are
    ignored); velocities are read when every message has them; default joints: the first
    message's first two names; other topics are ignored."""
    rng = np.random.default_rng(0)
    n = 20
    q, qd, tau = rng.normal(size=(3, n, 2))
    messages = []
    for k in range(n):
        order = rng.permutation(3)
        names = np.array(["shoulder", "elbow", "gripper"])[order]
        values = {"shoulder": 0, "elbow": 1}
        pos = [q[k, values[x]] if x in values else 9.0 for x in names]
        vel = [qd[k, values[x]] if x in values else 9.0 for x in names]
        eff = [tau[k, values[x]] if x in values else 9.0 for x in names]
        messages.append((T0_NS + k * 10**6, joint_state(T0_NS + k * 10**6, names, pos, vel, eff)))
    log = TS.types["rcl_interfaces/msg/Log"]
    other = ("/rosout", log.__msgtype__, log(stamp=TIME(sec=1, nanosec=0), level=20, name="x", msg="hello",
                                             file="f", function="g", line=1))  # fmt: skip
    bag = write_bag(tmp_path / "bag", messages, others=[other])
    ds = sj.Dataset.from_rosbag(bag, joints=["shoulder", "elbow"])
    np.testing.assert_array_equal(ds.q, q)
    np.testing.assert_array_equal(ds.qd, qd)
    np.testing.assert_array_equal(ds.tau, tau)
    np.testing.assert_allclose(ds.t, np.arange(n) * 1e-3, rtol=1e-15)
    first = list(messages[0][1].name)[:2]
    ds2 = sj.Dataset.from_rosbag(bag, joints=None)
    cols = [{"shoulder": 0, "elbow": 1}.get(x) for x in first]
    assert ds2.q.shape == (n, 2)
    if None not in cols:
        np.testing.assert_array_equal(ds2.q, q[:, cols])
    ds3 = sj.Dataset.from_rosbag(bag, joints=("elbow", "shoulder"))
    np.testing.assert_array_equal(ds3.q, q[:, ::-1])


def test_zero_header_stamps_use_receive_time(tmp_path):
    messages = [(T0_NS + k * 2 * 10**6 + 7, m) for k, (_, m) in enumerate(simple(4))]
    for _, m in messages:
        m.header.stamp = TIME(sec=0, nanosec=0)
    ds = sj.Dataset.from_rosbag(write_bag(tmp_path / "bag", messages))
    np.testing.assert_allclose(ds.t, [0.0, 0.002, 0.004, 0.006], rtol=1e-15)


def test_topic_choice(tmp_path):
    bag = tmp_path / "bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for topic in ("/left/joint_states", "/right/joint_states"):
            c = w.add_connection(topic, JOINT_STATE.__msgtype__, typestore=TS)
            for recv, m in simple(3, names=(f"{topic[1]}1", f"{topic[1]}2")):
                w.write(c, recv, TS.serialize_cdr(m, JOINT_STATE.__msgtype__))
        c = w.add_connection("/clock", "builtin_interfaces/msg/Time", typestore=TS)
        w.write(c, T0_NS, TS.serialize_cdr(TIME(sec=1, nanosec=2), "builtin_interfaces/msg/Time"))
    with pytest.raises(ValueError, match=r"has 2 sensor_msgs/msg/JointState topics; name one with topic=") as e:
        sj.Dataset.from_rosbag(bag)
    assert "'/left/joint_states' (sensor_msgs/msg/JointState)" in str(e.value) and str(bag) in str(e.value)
    assert sj.Dataset.from_rosbag(bag, topic="/right/joint_states").n == 3
    with pytest.raises(ValueError, match=r"no topic '/joint_states' in the bag \(its topics: '/clock'"):
        sj.Dataset.from_rosbag(bag, topic="/joint_states")
    with pytest.raises(ValueError, match=r"topic '/clock' has messages of type builtin_interfaces/msg/Time, not sen"):
        sj.Dataset.from_rosbag(bag, topic="/clock")
    empty = tmp_path / "none"
    with Writer(empty, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/clock", "builtin_interfaces/msg/Time", typestore=TS)
        w.write(c, T0_NS, TS.serialize_cdr(TIME(sec=1, nanosec=2), "builtin_interfaces/msg/Time"))
    with pytest.raises(ValueError, match=r"has no sensor_msgs/msg/JointState topic \(its topics: '/clock'"):
        sj.Dataset.from_rosbag(empty)


def _msg(k, **changes):
    """Message k of `simple`, with fields changed."""
    recv, m = simple(6)[k]
    for field, value in changes.items():
        setattr(m, field, np.asarray(value, dtype=np.float64) if field != "name" else value)
    return recv, m


def _stamped(recv, m, stamp_ns):
    sec, nanosec = divmod(stamp_ns, 10**9)
    m.header.stamp = TIME(sec=sec, nanosec=nanosec)
    return recv, m


BAD_MESSAGES = {
    "empty effort": ([_msg(0), _msg(1), _msg(2, effort=[])], r"message 2: empty effort array; identification nee"),
    "empty position": ([_msg(0, position=[]), _msg(1)], r"message 0: empty position array"),
    "short effort": ([_msg(0), _msg(1, effort=[1.0])], r"message 1: the effort array has 1 value\(s\) for the 2 join"),
    "missing joint": (
        [_msg(0), _msg(1, name=["joint1", "wrist"])],
        r"message 1: no joint named 'joint2'; the message names the joints \['joint1', 'wrist'\]",
    ),
    "name twice": ([_msg(0, name=["joint1", "joint1"])], r"message 0: the joint name 'joint1' appears twice"),
    "one joint": ([_msg(0, name=["joint1"], position=[1.0], velocity=[1.0], effort=[1.0]), _msg(1)],
                  r"message 0: names 1 joint\(s\) \['joint1'\]; a log needs two \(give joints=\)"),
    "duplicate stamp": (
        [_msg(0), _msg(1), _stamped(*_msg(2), T0_NS + 10**7)],
        rf"message 2: header stamp {T0_NS // 10**9}.010000000 s is not after message 1's {T0_NS // 10**9}.010000000 s",
    ),
    "unsorted stamps": ([_msg(0), _stamped(*_msg(1), T0_NS - 1)], r"message 1: header stamp .* is not after message 0"),
    "zero stamp among others": (
        [_msg(0), _stamped(*_msg(1), 0)],
        r"message 1: header stamp 0.000000000 s is not after .* \(an unstamped message among stamped ones\?\)",
    ),
    "nan position": ([_msg(0), _msg(1, position=[0.5, np.nan])], r"message 1, joint 'joint2': non-finite position nan"),
    "inf effort": ([_msg(0, effort=[-np.inf, 0.0]), _msg(1)], r"message 0, joint 'joint1': non-finite effort -inf"),
    "huge effort": ([_msg(0), _msg(1, effort=[0.0, 1e300])],
                    r"message 1, joint 'joint2': the effort 1e\+300 is beyond the limit \|tau\| <= 1e8 N m"),
    "velocity in some": ([_msg(0, velocity=[]), _msg(1)], r"message 1: has velocity array while none of the messag"),
    "velocity in others": ([_msg(0), _msg(1, velocity=[])], r"message 1: has an empty velocity array while all the"),
    "one message": ([_msg(0)], r"a log needs at least 2 messages; the topic has 1"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD_MESSAGES))
def test_bad_messages_named(tmp_path, case):
    """Each defect names the file, the topic, the message index, the joint and the value."""
    messages, pattern = BAD_MESSAGES[case]
    bag = write_bag(tmp_path / "bag", messages)
    with pytest.raises(ValueError, match=pattern) as e:
        sj.Dataset.from_rosbag(bag)
    assert str(e.value).startswith(f"{bag}: topic '/joint_states'"), str(e.value)


def test_bad_paths_and_arguments(tmp_path):
    bag = write_bag(tmp_path / "bag", simple())
    with pytest.raises(FileNotFoundError):
        sj.Dataset.from_rosbag(tmp_path / "nothing.mcap")
    with pytest.raises(ValueError, match="a directory without metadata.yaml, not a ROS 2 bag"):
        sj.Dataset.from_rosbag(tmp_path)
    (tmp_path / "run.csv").write_text("t,q1,q2,tau1,tau2\n")
    with pytest.raises(ValueError, match=r"a ROS 2 bag \(a directory, an .mcap or a .db3 file\) or a ROS 1 .bag"):
        sj.Dataset.from_rosbag(tmp_path / "run.csv")
    storage = next(bag.glob("*.mcap"))
    damaged = [(tmp_path / "empty.mcap", b""), (tmp_path / "cut.mcap", storage.read_bytes()[:200]),
               (tmp_path / "junk.db3", b"SQLite format 3\x00" + b"\x01" * 200)]  # fmt: skip
    for path, data in damaged:
        path.write_bytes(data)
        with pytest.raises(ValueError, match=rf"^{path}: not a readable ROS 2 bag \("):
            sj.Dataset.from_rosbag(path)
    for joints in ("joint1", ("joint1",), ("a", "b", "c"), ("joint1", ""), (1, 2)):
        with pytest.raises(ValueError, match=r"joints must be the names of two joints"):
            sj.Dataset.from_rosbag(bag, joints=joints)
    with pytest.raises(ValueError, match=r"joints must name two different joints"):
        sj.Dataset.from_rosbag(bag, joints=("joint1", "joint1"))
    with pytest.raises(ValueError, match=r"topic must be a string or None; got 3"):
        sj.Dataset.from_rosbag(bag, topic=3)
    with pytest.raises(ValueError, match=r"torque_hold"):
        sj.Dataset.from_rosbag(bag, torque_hold="held")


def test_missing_rosbags_is_a_clear_error(tmp_path, monkeypatch):
    bag = write_bag(tmp_path / "bag", simple())
    monkeypatch.setitem(__import__("sys").modules, "rosbags.highlevel", None)  # import fails
    with pytest.raises(ImportError, match=r"needs the optional package rosbags: pip install 'scarajax\[ros\]'"):
        sj.Dataset.from_rosbag(bag)
    with pytest.raises(ValueError, match=r"^--data .*bag: Dataset.from_rosbag needs the optional package rosbags"):
        read_log(bag)


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(
    lengths=st.lists(st.tuples(*[st.integers(0, 3)] * 4), min_size=0, max_size=4),
    steps=st.lists(st.integers(-2, 3), min_size=4, max_size=4),
    value=st.sampled_from([0.0, 1.5, np.nan, -np.inf, 1e9, -1e300]),
)
def test_any_joint_state_topic_reads_or_names_the_file(tmp_path_factory, lengths, steps, value):
    """Random messages (names, arrays of any length, stamps in any order, bad values): a valid
    Dataset or a ValueError naming the file and the topic, never another exception."""
    path = tmp_path_factory.mktemp("prop") / "bag"
    messages, stamp = [], T0_NS
    for k, (n_names, n_pos, n_vel, n_eff) in enumerate(lengths):
        stamp += steps[k] * 10**6
        names = ["joint1", "joint2", "joint3"][:n_names]
        messages.append((T0_NS + k, joint_state(stamp, names, [value] * n_pos, [0.5] * n_vel, [1.0] * n_eff)))
    write_bag(path, messages)
    try:
        ds = sj.Dataset.from_rosbag(path)
    except ValueError as err:
        assert str(err).startswith(f"{path}: "), str(err)
        return
    assert ds.n == len(messages) >= 2 and np.all(np.diff(np.asarray(ds.t)) > 0)


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def test_cli_bag_arguments(tmp_path):
    """--topic/--joints are checked, and a non-uniform bag is refused naming the message,
    before anything is identified."""
    common = ["identify", "--torque-hold", "zoh"]
    mcap = write_bag(tmp_path / "mcap", simple(30, names=("a", "b")), topic="/arm/joint_states")
    (tmp_path / "run.csv").write_text("t,q1,q2,tau1,tau2\n0,0,0,0,0\n1,0,0,0,0\n")
    rc, _, err = _run([*common, "--data", str(mcap), "--joints", "b,a,c"])
    assert rc == 2 and "--joints must be two different comma-separated joint names" in err
    rc, _, err = _run([*common, "--data", str(mcap), "--joints", "a,x"])
    assert rc == 2 and "no joint named 'x'; the message names the joints ['a', 'b']" in err
    rc, _, err = _run([*common, "--data", str(mcap), "--topic", "/joint_states"])
    assert rc == 2 and "no topic '/joint_states' in the bag (its topics: '/arm/joint_states'" in err
    rc, _, err = _run([*common, "--data", str(tmp_path / "run.csv"), "--topic", "/x"])
    assert rc == 2 and "--topic and --joints apply only to a ROS bag" in err
    rc, _, err = _run([*common, "--topic", "/x"])
    assert rc == 2 and "give the bag with --data" in err
    rc, _, err = _run([*common, "--data", str(tmp_path)])
    assert rc == 2 and "is a directory, not a file (nor a ROS 2 bag: it has no metadata.yaml)" in err
    gap = simple(30)
    gap = gap[:12] + gap[13:]  # one message lost
    rc, _, err = _run([*common, "--data", str(write_bag(tmp_path / "gap", gap))])
    assert rc == 2 and "message 12: not uniformly sampled" in err, err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_cli_identify_from_bag(tmp_path, measured):
    """`scarajax identify --data` a bag directory, its .mcap or its .db3 prints what it prints
    for the same log as CSV (slow: identification compiles)."""
    measured.to_csv(tmp_path / "run.csv")
    common = ["identify", "--torque-hold", "zoh"]
    rc, csv_out, _ = _run([*common, "--data", str(tmp_path / "run.csv")])
    assert rc == 0
    mcap = write_bag(tmp_path / "mcap", log_messages(measured, names=("a", "b")), topic="/arm/joint_states")
    db3 = write_bag(tmp_path / "db3", log_messages(measured, names=("a", "b")), storage="sqlite3")
    for path, extra in [(mcap, []), (next(mcap.glob("*.mcap")), ["--topic", "/arm/joint_states"]),
                        (next(db3.glob("*.db3")), ["--joints", "a,b"])]:  # fmt: skip
        rc, out, err = _run([*common, "--data", str(path), *extra])
        assert rc == 0, err
        assert out == csv_out
    results = {}
    for kind, path in (("csv", tmp_path / "run.csv"), ("mcap", next(mcap.glob("*.mcap"))), ("dir", db3)):
        out = tmp_path / f"{kind}.json"
        joints = [] if kind == "csv" else ["--joints", "a,b"]
        rc, _, err = _run([*common, "--data", str(path), *joints, "--out", str(out)])
        assert rc == 0, err
        results[kind] = json.loads(out.read_text())
    for kind in ("mcap", "dir"):
        a, a_csv = (np.array(list(results[k]["a"].values())) for k in (kind, "csv"))
        assert np.all(np.abs(a - a_csv) <= _RTOL_ESTIMATE * np.abs(a_csv))
    # the provenance hashes the bag directory's files
    files = results["dir"]["provenance"]["inputs"]
    assert sorted(files) == sorted(f"--data {f.name}" for f in db3.iterdir()), files


@pytest.mark.parametrize("with_velocity", [True, False])
def test_to_rosbag_round_trip(tmp_path, with_velocity):
    """The writer's single .mcap file reads back to the same samples (times to the nanosecond
    rounding of the stamps); an existing file is replaced."""
    rng = np.random.default_rng(5)
    n = 200
    t = 3.0 + np.cumsum(rng.uniform(0.5e-3, 1.5e-3, n))  # any increasing times
    qd = rng.normal(size=(n, 2)) if with_velocity else None
    log = sj.Dataset(t=t, q=rng.normal(size=(n, 2)), tau=rng.normal(size=(n, 2)), qd=qd, torque_hold="zoh")
    path = tmp_path / "run.mcap"
    path.write_bytes(b"old")
    log.to_rosbag(path, topic="/arm/joint_states", joints=("shoulder", "elbow"))
    assert path.read_bytes().startswith(b"\x89MCAP") and [p.name for p in tmp_path.iterdir()] == ["run.mcap"]
    back = sj.Dataset.from_rosbag(path, joints=("shoulder", "elbow"))
    np.testing.assert_array_equal(back.q, log.q)
    np.testing.assert_array_equal(back.tau, log.tau)
    assert (back.qd is None) == (qd is None) and back.torque_hold is None
    if qd is not None:
        np.testing.assert_array_equal(back.qd, qd)
    np.testing.assert_allclose(back.t, t - t[0], rtol=0, atol=1e-9)


def test_to_rosbag_bad_arguments(tmp_path):
    log = sj.Dataset(t=[0.0, 1.0], q=np.zeros((2, 2)), tau=np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"run.bag: the file name must end in .mcap"):
        log.to_rosbag(tmp_path / "run.bag")
    with pytest.raises(ValueError, match=r"topic must be a string starting with '/'; got 'joint_states'"):
        log.to_rosbag(tmp_path / "run.mcap", topic="joint_states")
    with pytest.raises(ValueError, match=r"Dataset.to_rosbag: joints must name two different joints"):
        log.to_rosbag(tmp_path / "run.mcap", joints=("a", "a"))
    with pytest.raises(ValueError, match=r"the times must lie in \[0, 9.2e\+09\) s .* t runs from -1.0 to 0.0"):
        log.replace(t=[-1.0, 0.0]).to_rosbag(tmp_path / "run.mcap")
    batch = jax.vmap(lambda t: sj.Dataset(t=t, q=jnp.zeros((2, 2)), tau=jnp.zeros((2, 2))))(
        jnp.stack([jnp.array([0.0, 1.0])] * 3)
    )
    with pytest.raises(ValueError, match=r"Dataset.to_rosbag: this Dataset is a batch of logs"):
        batch.to_rosbag(tmp_path / "run.mcap")
    assert not list(tmp_path.iterdir())  # nothing written, no temporary left


@pytest.mark.slow
def test_cli_simulate_log_mcap(tmp_path):
    """`scarajax simulate --log run.mcap` writes the run as a JointState bag holding the samples
    of `--log run.csv` (a log that starts at t = 0); an existing file that is not an MCAP log is
    refused (slow: the simulation compiles for ~30 s)."""
    argv = ["simulate", "--quick", "--seed", "3"]
    assert _run([*argv, "--log", str(tmp_path / "run.csv")])[0] == 0
    rc, out, err = _run([*argv, "--log", str(tmp_path / "run.mcap")])
    assert rc == 0 and "log written to" in out, err
    csv = sj.Dataset.from_csv(tmp_path / "run.csv")
    bag = sj.Dataset.from_rosbag(tmp_path / "run.mcap")
    for field in ("q", "qd", "tau"):
        np.testing.assert_array_equal(getattr(bag, field), getattr(csv, field))
    np.testing.assert_allclose(bag.t, csv.t - csv.t[0], rtol=0, atol=1e-9)
    assert _run([*argv, "--log", str(tmp_path / "run.mcap")])[0] == 0  # an MCAP log over an MCAP log
    (tmp_path / "notes.mcap").write_text("notes")
    rc, _, err = _run([*argv, "--log", str(tmp_path / "notes.mcap")])
    assert rc == 2 and "exists and is not a CSV, NPZ or MCAP log" in err
    assert (tmp_path / "notes.mcap").read_text() == "notes"
    rc, _, err = _run([*argv, "--log", str(tmp_path / "run.db3")])
    assert rc == 2 and "must end in .csv, .npz or .mcap" in err
