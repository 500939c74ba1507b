"""A command never writes into what it reads: an output inside an input directory (a ROS 2 bag
is a directory) is refused before anything runs, for every subcommand with inputs, and the
input is left as it was."""

import contextlib
import io
import os

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from scarajax.cli import EXIT_USAGE, main
from scarajax.files import check_outputs

TS = get_typestore(Stores.ROS2_HUMBLE)
JOINT_STATE = "sensor_msgs/msg/JointState"


def _bag(path, n=5):
    """A small ROS 2 bag directory (MCAP storage) of JointState messages at 100 Hz."""
    types = TS.types
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/joint_states", JOINT_STATE, typestore=TS)
        for k in range(n):
            stamp = 10**9 + k * 10**7
            stamp_msg = types["builtin_interfaces/msg/Time"](sec=1, nanosec=k * 10**7)
            msg = types[JOINT_STATE](
                header=types["std_msgs/msg/Header"](stamp=stamp_msg, frame_id=""),
                name=["joint1", "joint2"],
                position=np.array([0.1 * k, 0.2]),
                velocity=np.zeros(0),
                effort=np.array([1.0, -1.0]),
            )
            w.write(conn, stamp, TS.serialize_cdr(msg, JOINT_STATE))
    return path


def _snapshot(directory):
    return {p.relative_to(directory): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


INSIDE = "is inside the input"


@pytest.mark.parametrize("where", ["x.json", "sub/x.json", "sub/deeper/x.json"])
def test_identify_refuses_an_output_inside_the_bag(tmp_path, where):
    bag = _bag(tmp_path / "bag")
    before = _snapshot(bag)
    out = bag / where
    rc, stdout, err = _run(["identify", "--data", str(bag), "--out", str(out)])
    assert rc == EXIT_USAGE, (rc, err)
    assert f"--out {out}: {INSIDE} --data {bag}" in err, err
    assert len(err.strip().splitlines()) == 1 and stdout == ""
    assert _snapshot(bag) == before and not (bag / "sub").exists()


def test_identify_refuses_an_output_reaching_the_bag_by_a_link(tmp_path):
    """Through a symbolic link to the bag directory, and as a hard link to one of its files."""
    bag = _bag(tmp_path / "bag")
    before = _snapshot(bag)
    link = tmp_path / "link"
    link.symlink_to(bag, target_is_directory=True)
    rc, _, err = _run(["identify", "--data", str(bag), "--out", str(link / "x.json")])
    assert rc == EXIT_USAGE and INSIDE in err, err
    rc, _, err = _run(["identify", "--data", str(link), "--out", str(bag / "x.json")])
    assert rc == EXIT_USAGE and INSIDE in err, err
    hard = tmp_path / "metadata.json"
    os.link(bag / "metadata.yaml", hard)
    rc, _, err = _run(["identify", "--data", str(bag), "--out", str(hard)])
    assert rc == EXIT_USAGE and f"--out {hard}: {INSIDE} --data {bag}" in err, err
    assert _snapshot(bag) == before


# each subcommand with inputs: its input flags, and what else it needs to reach the check
SUBCOMMANDS = [
    ("identify", "--data", []),
    ("simulate", "--model", []),
    ("simulate", "--gains", ["--controller", "computed_torque"]),
    ("tune", "--model", ["--controller", "computed_torque"]),
    ("montecarlo", "--model", ["--controller", "computed_torque"]),
    ("montecarlo", "--gains", ["--controller", "computed_torque"]),
    ("sweep", "--model", ["--controller", "computed_torque", "--param", "Kp=10:20:2"]),
]


@pytest.mark.parametrize(("command", "flag", "extra"), SUBCOMMANDS)
def test_every_subcommand_refuses_writing_into_an_input_directory(tmp_path, command, flag, extra):
    """The check comes before the input is read: a directory given as the input and an output
    inside it name both, whatever the subcommand; the directory is left untouched."""
    inp = tmp_path / "input"
    inp.mkdir()
    (inp / "kept.txt").write_text("kept\n")
    out = inp / ("results" if command == "sweep" else "results.json")
    rc, _, err = _run([command, flag, str(inp), *extra, "--out", str(out)])
    assert rc == EXIT_USAGE, (rc, err)
    assert f"--out {out}: {INSIDE} {flag} {inp}" in err, err
    assert sorted(p.name for p in inp.iterdir()) == ["kept.txt"]


def test_outputs_beside_an_input_directory_pass(tmp_path):
    """Not too broad: an output next to the bag, in a directory whose name starts like the
    bag's, or an output directory that holds the input, is allowed."""
    bag = _bag(tmp_path / "bag")
    (tmp_path / "bag2").mkdir()
    for out in (tmp_path / "x.json", tmp_path / "bag2" / "x.json", tmp_path / "bag.json"):
        check_outputs(inputs={"--data": bag}, outputs={"--out": (out, "json")})
    check_outputs(inputs={"--data": bag}, outputs={"--out": (tmp_path, "dir")})
    check_outputs(inputs={"--model": tmp_path / "bag2" / "m.json"}, outputs={"--out": (tmp_path / "bag2", "dir")})
    with pytest.raises(ValueError, match=rf"--out {bag / 'run'}: {INSIDE} --data {bag} \(a directory"):
        check_outputs(inputs={"--data": bag}, outputs={"--out": (bag / "run", "dir")})
