"""ROS 1 bags (`Dataset.from_rosbag(run.bag)`, `scarajax identify --data run.bag`): bags written
here with rosbags' ROS 1 writer and serializer read back to what the same messages give from a
ROS 2 bag, and every defect is reported in the same words."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosbags.rosbag1 import Writer as Writer1
from rosbags.typesys import Stores, get_typestore
from test_rosbag import BAD_MESSAGES, T0_NS, _run, joint_state, log_messages, measured, simple, write_bag  # noqa: F401

import scarajax as sj

TS1 = get_typestore(Stores.ROS1_NOETIC)
JOINT_STATE = "sensor_msgs/msg/JointState"


def to_ros1(msg, seq=0):
    """The ROS 1 JointState of a ROS 2 one (ROS 1's header has a sequence number besides)."""
    types = TS1.types
    stamp = types["builtin_interfaces/msg/Time"](sec=msg.header.stamp.sec, nanosec=msg.header.stamp.nanosec)
    return types[JOINT_STATE](
        header=types["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=msg.header.frame_id),
        name=list(msg.name),
        position=np.asarray(msg.position, dtype=np.float64),
        velocity=np.asarray(msg.velocity, dtype=np.float64),
        effort=np.asarray(msg.effort, dtype=np.float64),
    )


def write_bag1(path, messages, *, topic="/joint_states", others=()):
    """A ROS 1 bag file at `path` holding `messages` (`(receive time in ns, ROS 2 JointState)`,
    converted) on `topic`; `others`: `(topic, msgtype, ROS 1 message)` written once each."""
    with Writer1(path) as w:
        conn = w.add_connection(topic, JOINT_STATE, typestore=TS1)
        for k, (received, msg) in enumerate(messages):
            w.write(conn, int(received), TS1.serialize_ros1(to_ros1(msg, k), JOINT_STATE))
        for other_topic, msgtype, msg in others:
            c = w.add_connection(other_topic, msgtype, typestore=TS1)
            w.write(c, T0_NS, TS1.serialize_ros1(msg, msgtype))
    return path


def _outcome(path, **kw):
    """The Dataset read from `path`, or its error with the path taken out."""
    try:
        return sj.Dataset.from_rosbag(path, **kw)
    except ValueError as err:
        return str(err).replace(str(path), "<bag>")


def test_random_log_reads_as_from_a_ros2_bag(tmp_path):
    """A random log (noise, velocities, an epoch start) from a ROS 1 bag: the same samples and
    times as from a ROS 2 bag of the same messages."""
    rng = np.random.default_rng(7)
    n = 400
    t = 3.25 + np.arange(n) * 1e-3
    log = sj.Dataset(t=t, q=rng.normal(size=(n, 2)), tau=20 * rng.normal(size=(n, 2)), qd=rng.normal(size=(n, 2)))
    messages = log_messages(log, names=("shoulder", "elbow"))
    ros1 = sj.Dataset.from_rosbag(write_bag1(tmp_path / "run.bag", messages), torque_hold="zoh")
    ros2 = sj.Dataset.from_rosbag(write_bag(tmp_path / "run2", messages), torque_hold="zoh")
    for field in ("t", "q", "qd", "tau"):
        np.testing.assert_array_equal(getattr(ros1, field), getattr(ros2, field))
    np.testing.assert_array_equal(ros1.q, log.q)
    np.testing.assert_allclose(ros1.t, t - t[0], rtol=0, atol=1e-9)
    assert ros1.torque_hold == "zoh" and float(ros1.dt) == pytest.approx(1e-3, rel=1e-9)


@pytest.mark.parametrize("case", sorted(BAD_MESSAGES))
def test_bad_messages_named_as_for_ros2(tmp_path, case):
    """Each defect of the ROS 2 tests, written to a ROS 1 bag: the same message, word for word."""
    messages, pattern = BAD_MESSAGES[case]
    ros1 = _outcome(write_bag1(tmp_path / "run.bag", messages))
    ros2 = _outcome(write_bag(tmp_path / "bag", messages))
    assert isinstance(ros1, str), f"{case}: read without error"
    assert ros1 == ros2
    assert ros1.startswith("<bag>: topic '/joint_states'")


def test_topics_and_damaged_files(tmp_path):
    types = TS1.types
    clock = ("/clock", "std_msgs/msg/String", types["std_msgs/msg/String"](data="x"))
    bag = write_bag1(tmp_path / "run.bag", simple(3), topic="/arm/joint_states", others=[clock])
    assert sj.Dataset.from_rosbag(bag).n == 3
    with pytest.raises(ValueError, match=r"no topic '/joint_states' in the bag \(its topics: '/arm/joint_states'"):
        sj.Dataset.from_rosbag(bag, topic="/joint_states")
    with pytest.raises(ValueError, match=r"topic '/clock' has messages of type std_msgs/msg/String, not sensor_msgs"):
        sj.Dataset.from_rosbag(bag, topic="/clock")
    for name, data in (("empty.bag", b""), ("cut.bag", bag.read_bytes()[:300]), ("junk.bag", b"#ROSBAG V2.0\n" * 9)):
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(ValueError, match=rf"^{path}: not a readable ROS 1 bag \("):
            sj.Dataset.from_rosbag(path)


@settings(max_examples=15, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(
    lengths=st.lists(st.tuples(*[st.integers(0, 3)] * 4), min_size=0, max_size=4),
    steps=st.lists(st.integers(-2, 3), min_size=4, max_size=4),
    value=st.sampled_from([0.0, 1.5, np.nan, -np.inf, 1e9]),
)
def test_any_messages_give_what_a_ros2_bag_gives(tmp_path_factory, lengths, steps, value):
    """Random messages (names, arrays of any length, stamps in any order, bad values): the ROS 1
    bag gives the Dataset or the error the ROS 2 bag of the same messages gives."""
    d = tmp_path_factory.mktemp("prop")
    messages, stamp = [], T0_NS
    for k, (n_names, n_pos, n_vel, n_eff) in enumerate(lengths):
        stamp += steps[k] * 10**6
        names = ["joint1", "joint2", "joint3"][:n_names]
        messages.append((T0_NS + k, joint_state(stamp, names, [value] * n_pos, [0.5] * n_vel, [1.0] * n_eff)))
    ros1, ros2 = _outcome(write_bag1(d / "run.bag", messages)), _outcome(write_bag(d / "bag", messages))
    if isinstance(ros2, str):
        assert ros1 == ros2
        return
    for field in ("t", "q", "qd", "tau"):
        a, b = getattr(ros1, field), getattr(ros2, field)
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_array_equal(a, b)


def test_cli_reads_a_ros1_bag(tmp_path):
    """`identify --data run.bag` reads the bag (--topic, --joints) and checks its sampling
    before anything is identified, as for a ROS 2 bag."""
    common = ["identify", "--torque-hold", "zoh"]
    gap = simple(30, names=("a", "b"))
    gap = gap[:12] + gap[13:]  # one message lost
    bag = write_bag1(tmp_path / "gap.bag", gap, topic="/arm/joint_states")
    rc, _, err = _run([*common, "--data", str(bag), "--joints", "a,x"])
    assert rc == 2 and "no joint named 'x'; the message names the joints ['a', 'b']" in err, err
    rc, _, err = _run([*common, "--data", str(bag), "--topic", "/arm/joint_states", "--joints", "b,a"])
    assert rc == 2 and "topic '/arm/joint_states', message 12: not uniformly sampled" in err, err
    assert f"error: --data {bag}: topic" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_cli_identify_from_a_ros1_bag(tmp_path, measured):  # noqa: F811 (the fixture)
    """`scarajax identify --data run.bag` prints what it prints for the same log as CSV, and its
    JSON holds the same estimate (slow: identification compiles)."""
    measured.to_csv(tmp_path / "run.csv")
    bag = write_bag1(tmp_path / "run.bag", log_messages(measured, names=("a", "b")))
    common = ["identify", "--torque-hold", "zoh"]
    rc, csv_out, _ = _run([*common, "--data", str(tmp_path / "run.csv")])
    assert rc == 0
    rc, bag_out, err = _run([*common, "--data", str(bag)])
    assert rc == 0, err
    assert bag_out == csv_out


def test_upper_case_suffix_is_named_not_misread(tmp_path):
    """rosbags reads a ROS 1 bag only under a lower-case `.bag`; an upper-case one is refused
    with that reason, not reported as a damaged ROS 2 bag."""
    rng = np.random.default_rng(8)
    log = sj.Dataset(t=np.arange(50) * 1e-3, q=rng.normal(size=(50, 2)), tau=rng.normal(size=(50, 2)))
    path = write_bag1(tmp_path / "run.bag", log_messages(log, names=("j1", "j2")))
    upper = path.rename(tmp_path / "RUN.BAG")
    with pytest.raises(ValueError, match=r"RUN\.BAG: a ROS 1 bag must end in lower-case '\.bag'.*'\.BAG'"):
        sj.Dataset.from_rosbag(upper)
