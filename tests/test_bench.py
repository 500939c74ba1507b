"""The throughput benchmark runs end to end (quick) and writes its JSON; no timing assertions
(the machine is shared: rates are for the benchmark's report, not for a test)."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"

PASSIVE = (
    "scarajax.simulate_batch",
    "jax.vmap(scarajax.simulate)",
    "hand_rk4_vmap_scan",
    "hand_rk4_soa_sincos",
    "mujoco.rollout",
    "mjx",
)
RATIOS = (
    "ours_over_mujoco_rollout",
    "ours_over_mjx",
    "computed_torque_over_passive",
    "adaptive_over_passive",
    "gradient_over_forward",
)


@pytest.mark.slow
def test_bench_throughput_quick(tmp_path):
    sys.path.insert(0, str(EXPERIMENTS))
    spec = importlib.util.spec_from_file_location("experiments_bench_throughput", EXPERIMENTS / "bench_throughput.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    result = mod.main(quick=True, out=str(tmp_path), mjx=True)  # quick leaves MJX out by default

    data = json.loads((tmp_path / "bench_throughput.json").read_text())
    assert set(data) >= {"config", "passive", "closed_loop", "gradient", "agreement", "ratios", "goals", "memory"}
    assert data["config"]["quick"] is True and data["config"]["batch"] == 256
    for name in PASSIVE:
        assert data["passive"][name]["sample_steps_per_s"] > 0, name
    for name in ("computed_torque", "adaptive"):
        assert data["closed_loop"][name]["sample_steps_per_s"] > 0, name
        assert data["closed_loop"][name]["diverged"] == 0, name
    for name in ("forward", "forward_backward"):
        assert data["gradient"][name]["sample_steps_per_s"] > 0, name
    assert data["gradient"]["forward_backward"]["grad_finite"]
    for name in RATIOS:
        assert data["ratios"][name] > 0, name
    assert data["memory"]["peak_rss_mib"] > 0
    # the engines simulate the same arms: RK4 in float64 agrees to rounding
    assert data["agreement"]["max_abs_dq_ours_vs_mujoco"] < 1e-9
    assert data["agreement"]["max_abs_dq_mjx_vs_mujoco"] < 1e-9
    assert result["ratios"] == data["ratios"]
