"""Every experiment script runs end to end with quick=True (a smoke test of main(quick))."""

import importlib.util
import sys
from pathlib import Path

import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
SCRIPTS = sorted(p.stem for p in EXPERIMENTS.glob("*.py") if not p.stem.startswith("_"))
# long cases, run with -m slow (the quick identification run takes about a minute; its methods
# are covered by tests/test_identification.py)
SLOW = {
    "bench_throughput",
    "bench_montecarlo",
    "gain_tuning",
    "identification",
    "identification_cases",
    "identification_coverage",
}


def _load(name):
    sys.path.insert(0, str(EXPERIMENTS))
    spec = importlib.util.spec_from_file_location(f"experiments_{name}", EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in SCRIPTS])
def test_experiment_quick(name, tmp_path):
    mod = _load(name)
    result = mod.main(quick=True, out=str(tmp_path))
    assert isinstance(result, dict)
    assert any(tmp_path.iterdir()), "the experiment wrote nothing"


def test_crosscheck_agrees_to_rounding(tmp_path):
    result = _load("dynamics_crosscheck").main(quick=True, out=str(tmp_path))
    assert result["worst"] < 1e-10


def test_kinematics_figures(tmp_path):
    result = _load("kinematics").main(quick=True, out=str(tmp_path))
    for f in ("workspace.png", "detJ_map.png", "ik_branches.png"):
        assert (tmp_path / f).stat().st_size > 10_000
    assert result["max_ik_tip_error_m"] < 1e-12
