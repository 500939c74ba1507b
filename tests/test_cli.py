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
