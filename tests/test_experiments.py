"""Every experiment script runs once with quick=True, and its test asserts the claim the
experiment makes (the numbers it reports), so the test fails when the claim is false.

The default run keeps the cheap experiments (together about a minute on the 2-core CPU);
the long ones are marked slow (`pytest -m slow`). `bench_throughput` is run by
tests/test_bench.py (with MJX).
"""

import importlib.util
import sys
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
SCRIPTS = sorted(p.stem for p in EXPERIMENTS.glob("*.py") if not p.stem.startswith("_"))
ELSEWHERE = {"bench_throughput": "tests/test_bench.py", "bench_limits": "tests/test_bench.py"}
FIGURE_MIN_BYTES = 10_000  # a figure with its axes, lines and labels; an empty canvas is a few kB

sys.path.insert(0, str(EXPERIMENTS))
import _common  # noqa: E402  (float64 and the file-only matplotlib backend, as in the scripts)

import scarajax as sj  # noqa: E402


def _run(name, tmp_path, **kw) -> dict:
    spec = importlib.util.spec_from_file_location(f"experiments_{name}", EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main(quick=True, out=str(tmp_path), **kw)


def _figures_written(result, tmp_path, n):
    figures = result["figures"]
    assert len(figures) == n
    for f in figures:
        assert Path(f).parent == tmp_path
        assert Path(f).stat().st_size > FIGURE_MIN_BYTES, f


def _runs_by(result, *keys) -> dict:
    return {tuple(r[k] for k in keys) if len(keys) > 1 else r[keys[0]]: r for r in result["runs"]}


def test_every_experiment_has_a_test():
    tested = {n.removeprefix("test_") for n in globals() if n.startswith("test_")}
    missing = [s for s in SCRIPTS if s not in tested and s not in ELSEWHERE]
    assert not missing, f"experiments without a test: {missing}"


# --------------------------------------------------------------------------------------------
# The shared helpers


def test_cli_passes_the_options_to_main():
    def main(quick=False, out=None, seeds=None, mjx=None):
        return dict(quick=quick, out=out, seeds=seeds, mjx=mjx)

    got = _common.cli(
        main,
        _common.option("--seeds", type=int, default=None),
        _common.option("--mjx", action="store_true"),
        argv=["--quick", "--seeds", "7", "--out", "x"],
    )
    assert got == dict(quick=True, out="x", seeds=7, mjx=False)
    assert _common.cli(main, argv=[]) == dict(quick=False, out=None, seeds=None, mjx=None)


def _joint_reference(q0):
    return sj.FourierSeries(q0=jnp.asarray(q0), a=jnp.array([[0.1], [0.2]]), b=jnp.zeros((2, 1)), omega=2.0)


@eqx.filter_jit
def _evaluate(c, t, q, qd, z):
    tau, dz = c(t, q, qd, z)
    return tau, dz, c.target(t).q, c.diagnostics(t, q, qd, z)["e"]


def test_bundle_switches_between_members():
    a = sj.base_parameters(sj.default_arm())
    Kp, Kd = sj.ComputedTorque.critically_damped(10.0)
    ct = sj.ComputedTorque(_joint_reference([0.3, 0.8]), a, Kp=Kp, Kd=Kd)
    ad = sj.Adaptive(_joint_reference([-0.2, 0.5]), 0.5 * a, Lambda=10.0, K_D=5.0, Gamma=0.1)
    t, q, qd = 0.4, jnp.array([0.1, 0.2]), jnp.array([0.3, -0.1])
    for i, c in enumerate((ct, ad)):
        bundle = _common.Bundle((ct, ad), i)
        z = bundle.init_state(q, qd)
        tau, dz, target, e = _evaluate(bundle, t, q, qd, z)
        tau_c, dz_c, target_c, e_c = _evaluate(c, t, q, qd, z[i])
        np.testing.assert_allclose(tau, tau_c, rtol=1e-12)  # the same law, compiled in another graph
        np.testing.assert_allclose(dz[i], dz_c, rtol=1e-12)
        np.testing.assert_array_equal(dz[1 - i], jnp.zeros_like(z[1 - i]))  # the inactive state is frozen
        np.testing.assert_allclose(target, target_c, rtol=1e-12)
        np.testing.assert_allclose(e, e_c, rtol=1e-12)


def test_bundle_refuses_members_with_different_targets():
    p = sj.default_arm()
    a = sj.base_parameters(p)
    Kp, Kd = sj.ComputedTorque.critically_damped(10.0)
    joint = sj.ComputedTorque(_joint_reference([0.3, 0.8]), a, Kp=Kp, Kd=Kd)
    tip = sj.ResolvedAcceleration(
        sj.TaskCircle(center=np.array([0.3, 0.25]), radius=0.1, omega=1.0), p, a, Kp=100.0, Kd=20.0
    )
    with pytest.raises(ValueError, match="same Target structure"):
        _common.Bundle((joint, tip), 0)


# --------------------------------------------------------------------------------------------
# The experiments, cheap ones first


def test_dynamics_crosscheck(tmp_path):
    result = _run("dynamics_crosscheck", tmp_path)
    assert result["n_samples"] == 20
    # four derivations, Pinocchio and MuJoCo: every pair is compared for tau, M and the bias
    assert len(result["tau"]) == len(result["bias"]) == 15
    assert result["worst"] < 1e-10  # float64 rounding over the sampled states


def test_kinematics(tmp_path):
    result = _run("kinematics", tmp_path)
    _figures_written(result, tmp_path, 3)
    assert result["max_ik_tip_error_m"] < 1e-12
    p = sj.default_arm()
    np.testing.assert_allclose(result["reach"], [abs(float(p.l1 - p.l2)), float(p.l1 + p.l2)])


def test_control_pd(tmp_path):
    result = _run("control_pd", tmp_path)
    _figures_written(result, tmp_path, 3)
    runs = _runs_by(result, "case")
    exact = runs["exact gravity compensation"]
    assert max(exact["final_error_rad"]) < 1e-4  # 2 s after the start: ~3e-6 rad
    assert np.isfinite(exact["settling_2pct_s"])
    assert exact["V_max_increase"] <= 1e-12  # V never grows under exact compensation
    assert exact["Vdot_closed_vs_numerical_rel"] < 1e-3  # the closed form matches dV/dt (~2e-4)
    weak, stiff = runs["no gravity compensation"], runs["no gravity compensation, 4 Kp"]
    for r in (weak, stiff):
        assert r["settling_2pct_s"] == float("inf")  # a steady-state error remains
        assert r["final_vs_predicted_rad"] < 1e-4  # where Kp (q_d - q) = g(q) predicts
    assert max(stiff["final_error_rad"]) < max(weak["final_error_rad"]) / 3  # shrinks like 1/Kp
    assert not any(r["diverged"] for r in runs.values())


@pytest.mark.slow  # long: kept in the slow set
def test_sliding_phase_plane(tmp_path):
    result = _run("sliding_phase_plane", tmp_path)
    _figures_written(result, tmp_path, 3)
    assert result["sliding_condition"] and result["alpha"] < result["max_alpha_for_sliding"]
    for r in result["runs"]:
        assert r["reach_time_s"] < result["settings"]["t1"] / 2
        assert r["decay_rate_on_line"] == pytest.approx(result["alpha"], rel=0.05)  # x1' = -alpha x1
    assert result["worst_final_norm"] < 1e-2
    assert result["boundary_layer"]["stays_in_layer_after_entry"]
    steep = result["steep_line"]
    assert not steep["sliding_condition"] and steep["max_growth_final_over_initial"] > 1
    assert all(g > 1 for g in result["fixed_gain_growth_over_3s"].values())  # unswitched: unstable


@pytest.mark.slow  # long: kept in the slow set
def test_control_task_space(tmp_path):
    result = _run("control_task_space", tmp_path)
    _figures_written(result, tmp_path, 3)
    runs = _runs_by(result, "case")
    for name in ("interior circle", "interior line", "tangent circle"):
        assert not runs[name]["diverged"], name
        assert runs[name]["max_tip_error_after_1s_m"] < 1e-4, name  # exact model: the error decays
        assert runs[name]["final_tip_error_m"] < 1e-9, name
    assert runs["tangent circle"]["dls_active_fraction"] > 0
    # outside the workspace the plain inverse diverges; damped least squares stays near the boundary
    assert runs["circle 2 cm outside, DLS off"]["diverged"]
    assert runs["line to 5 cm outside, DLS off"]["diverged"]
    for name in ("circle 2 cm outside, DLS 0.05", "circle 2 cm outside, DLS 0.2"):
        assert not runs[name]["diverged"], name
        assert runs[name]["max_tip_error_after_1s_m"] < 0.03, name
    line = runs["line to 5 cm outside, DLS 0.05"]
    assert not line["diverged"] and line["final_tip_error_m"] == pytest.approx(0.05, abs=2e-3)


@pytest.mark.slow  # long: kept in the slow set
def test_state_feedback(tmp_path):
    result = _run("state_feedback", tmp_path)
    _figures_written(result, tmp_path, 2)
    assert result["lqr_riccati_residual_rel"] < 1e-10
    poles = np.array(result["closed_loop_poles"]["pole placement A - B F (-6, x4)"])
    np.testing.assert_allclose(poles[:, 0], -6.0, atol=1e-4)  # a repeated pole: ~sqrt(eps) spread
    assert len(result["runs"]) == 4
    for r in result["runs"]:
        assert not r["diverged"]
        assert r["final_error_rad"] < 1e-3, r
        assert np.isfinite(r["settling_2pct_s"]), r
        assert r["max_dev_from_linear_rad"] < 0.02, r  # a 0.2 rad step: the linear model predicts it


@pytest.mark.slow  # long: kept in the slow set
def test_control_inverse_dynamics(tmp_path):
    result = _run("control_inverse_dynamics", tmp_path)
    _figures_written(result, tmp_path, 4)
    runs = _runs_by(result, "model", "controller")
    ode = result["ct_vs_linear_ode"]
    # with the exact model computed torque's error is the linear ODE's solution (RK4 at 1 ms)
    assert ode["exact model"]["max_dev_rad"] < 1e-9
    assert ode["20% model error (0.8 a)"]["max_dev_rad"] > 1e-2  # and with a wrong model it is not
    assert runs[("exact model", "CT")]["final_error_rad"] < 1e-9
    for name in ("FF+PD", "FB+PD"):
        assert runs[("exact model", name)]["max_error_late_rad"] < 1e-3, name
    # open loop: FF keeps the reference from its own initial state, and never corrects an error
    assert runs[("exact model", "FF, e0 = 0")]["rms_error_rad"] < 1e-6
    assert runs[("exact model", "FF")]["final_error_rad"] > np.linalg.norm(result["settings"]["e0"])
    assert not any(r["diverged"] for r in runs.values())


# --------------------------------------------------------------------------------------------
# Slow


@pytest.mark.slow
def test_control_robust_adaptive(tmp_path):
    result = _run("control_robust_adaptive", tmp_path)
    _figures_written(result, tmp_path, 3)
    runs = result["runs"]
    assert not any(r["diverged"] for r in runs.values())
    ad = runs["Slotine-Li adaptive"]
    assert ad["V_max_increase"] <= 1e-9 * ad["V0"]  # V never grows
    assert ad["Vdot_closed_vs_numerical_rel"] < 2e-2  # Vdot = -s^T K_D s along the run (~8e-3)
    assert ad["V_final"] < ad["V0"]
    sgn, layer = runs["sliding mode, sgn"], runs["sliding mode, boundary layer 0.05"]
    # the boundary layer removes the chattering at the price of a small error
    assert sum(layer["tau_total_variation_per_s"]) < sum(sgn["tau_total_variation_per_s"]) / 5
    assert layer["max_error_late_rad"] < 0.01
    # adaptation beats the fixed wrong model it starts from
    fixed = runs["computed torque, fixed 0.5 a"]
    for name in ("Slotine-Li adaptive", "self-tuning (RLS + CT)"):
        assert runs[name]["max_error_late_rad"] < fixed["max_error_late_rad"] / 2, name


@pytest.mark.slow  # three controllers on random arms, one compile: about 80 s
def test_mrac_comparison(tmp_path):
    result = _run("mrac_comparison", tmp_path)
    _figures_written(result, tmp_path, 2)
    s = result["summary"]
    mrac, sl, st = s["MRAC"], s["Slotine-Li adaptive"], s["self-tuning (RLS + CT)"]
    assert all(r["n_diverged"] == 0 for r in s.values())
    assert mrac["V_max_rise_rel"]["max"] <= 1e-6  # V never grows (to RK4's error)
    assert mrac["q_m_vs_q_des_late_rad"]["max"] < 1e-6  # the model settles on the others' reference
    # the model starts where the arm starts: no start-up error to its own reference, and a
    # smaller excursion of the estimate and of the torque than Slotine-Li's on the same arms
    for other in (sl, st):
        assert mrac["rms_error_own_rad"]["median"] < other["rms_error_own_rad"]["median"] / 3
    assert mrac["param_rel_error_max"]["max"] < sl["param_rel_error_max"]["median"]
    assert mrac["peak_torque_start_Nm"]["max"] < sl["peak_torque_start_Nm"]["max"]


@pytest.mark.slow
def test_gain_tuning(tmp_path):
    result = _run("gain_tuning", tmp_path)
    ct = result["computed_torque"]
    assert ct["gradient"]["final_loss"] < ct["initial_loss"]
    assert ct["random_search"]["final_loss"] <= ct["initial_loss"]
    assert ct["held_out_loss"]["gradient"] < ct["held_out_loss"]["initial"]  # on plants it was not tuned on
    assert np.all(np.isfinite(result["gradient_norm_vs_horizon"]["full"]["grad_norm"]))
    assert (tmp_path / "gain_tuning.png").stat().st_size > FIGURE_MIN_BYTES


@pytest.mark.slow  # compiles a gradient, a line-search and a population step per problem
def test_tuning_study(tmp_path):
    result = _run("tuning_study", tmp_path)
    budget = result["config"]["budget_rollouts"]
    assert set(result["problems"]) == {"ct_diag", "feedforward"}
    for name, r in result["problems"].items():
        for m, s in r["summary"].items():
            assert not s["any_diverged"], (name, m)
            # every method improves on where it started, judged on arms it was not tuned on
            assert s["held_out_final_mean"] < r["initial_held_out"], (name, m)
        for m in ("adam", "random_search", "cma_es"):  # equal budgets (L-BFGS may end past it)
            assert r["summary"][m]["rollouts_used_max"] <= budget, (name, m)
        for entries in r["methods"].values():  # held out at the budget, never past it
            assert all(e["held_out_rollouts"][-1] <= budget for e in entries), name
    _figures_written(result, tmp_path, 1)


@pytest.mark.slow  # two command-line runs in subprocesses (~20 s)
def test_bench_demo(tmp_path):
    """The quick run: one pair of command-line runs on a fresh HOME; the first fills the
    compilation cache, the second loads every program from it (adds no entry)."""
    result = _run("bench_demo", tmp_path)
    (pair,) = result["pairs"]
    assert pair["first"]["cache_entries"] > 5 and pair["second_added_entries"] == 0, pair
    assert pair["first"]["wall_s"] > 0 and pair["second"]["cpu_s"] > 0
    assert (tmp_path / "bench_demo.json").is_file()


@pytest.mark.slow  # compiles the tuning step once (about a minute on the 2-core CPU)
def test_bench_tuning(tmp_path):
    result = _run("bench_tuning", tmp_path)
    # (the first call may find its trace in JAX's own cache: gain_tuning's quick run has the
    # same structure) a second call with new plants, gains and optimizer object compiles and traces nothing
    assert result["second_call"]["compile_s"] == 0.0 and result["second_call"]["traces"] == {}
    assert result["repeat_identical"]
    assert result["forward_vs_reverse_loss_max_rel"] < 1e-9  # forward mode: the same gradient
    for name, r in result["eager_simulate"].items():  # an eager run of the same program compiles nothing
        assert r["same_structure"]["xla_compile_s"] == 0.0, name
        assert r["first_call"]["xla_compile_s"] > 0 and r["same_structure_compiled_anew"]["xla_compile_s"] > 0, name


@pytest.mark.slow
def test_identification(tmp_path):
    result = _run("identification", tmp_path)
    assert result["noise_free_max_rel_err"] < 1e-8  # exact qd, qdd: float64 recovers a to rounding
    assert result["targets"]["noise_free_below_1e_8"]
    # 2 s logs, 2^16 counts, 1 % torque noise: least squares and output error within 2 % (median)
    assert result["targets"]["ls_median_below_2pct"] and result["targets"]["oe_median_below_2pct"]
    assert Path(result["figure"]).stat().st_size > FIGURE_MIN_BYTES


@pytest.mark.slow
def test_identification_cases(tmp_path):
    result = _run("identification_cases", tmp_path)
    cases = result["cases"]
    assert set(cases) == {"c_mujoco_transient", "e_at_rest", "f_absurd_cell"}
    # a MuJoCo log with a start-up transient: least squares' error bars cover the truth, and an
    # estimate further than 4 of its standard errors from the truth does not claim to be trusted
    methods = cases["c_mujoco_transient"]["methods"]
    assert [r["method"] for r in methods] == ["least_squares", "output_error"]
    ls = methods[0]
    assert "exception" not in ls
    assert max(abs(v) for v in ls["error_in_std"].values()) < 4
    assert max(abs(ls["rel_error"][k]) for k in ("g1", "g2")) < 0.02  # gravity: well excited
    for r in methods:
        if "exception" not in r and max(abs(v) for v in r["error_in_std"].values()) >= 4:
            assert not r["trusted"], r["method"]
    # an arm at rest excites nothing: identify refuses
    for r in cases["e_at_rest"]["methods"]:
        assert "do not excite" in r.get("exception", ""), r["method"]
    # a cell of 1e300 N m is refused by the reader, naming where it is
    assert "tau1" in cases["f_absurd_cell"].get("error", "")


@pytest.mark.slow
def test_identification_coverage(tmp_path):
    result = _run("identification_coverage", tmp_path)
    assert set(result["cells"]) == {"steady", "point_to_point"} and result["seeds"] == 3
    for method in ("least_squares", "output_error"):
        steady = result["cells"]["steady"][method]
        # a 3 s log: the error bars (2 standard errors) cover the truth on at least 2 of 3 seeds
        assert min(steady["coverage_2std_all"].values()) >= 2 / 3, method
        # one quintic move does not excite every parameter: every seed is refused
        p2p = result["cells"]["point_to_point"][method]
        assert p2p["warned_fraction"] == 1.0, method
        assert any("do not excite" in w for w in p2p["warnings_seen"]), method


@pytest.mark.slow
def test_bench_montecarlo(tmp_path):
    result = _run("bench_montecarlo", tmp_path)
    assert result["repeat_calls_identical"]  # the cached call gives the first call's samples
    assert result["summary"]["n_diverged"] == 0 and result["summary"]["n"] == 512
    assert result["memory"]["n"] == 2048 and result["memory"]["n_diverged"] == 0
    for name in ("scarajax.monte_carlo", "mujoco.rollout"):
        assert result["rates"][name]["sample_steps_per_s"] > 0, name
    assert result["million_is_estimate"] and result["million"]["seconds"] > 0
    assert result["memory_scaling"] is None


@pytest.mark.slow
def test_bench_montecarlo_memory_scaling(tmp_path):
    """Memory against n, each n in its own process: the peak does not grow with n beyond the
    per-sample results (chunks of fixed size), and the figure is written."""
    result = _run("bench_montecarlo", tmp_path, memory_scaling=True)
    runs = result["memory_scaling"]
    assert [r["n"] for r in runs] == [256, 1024] and all(r["n_diverged"] == 0 for r in runs)
    peak = [r["peak_rss_mib"] or r["ru_maxrss_mib"] for r in runs]
    grow = (runs[1]["n"] - runs[0]["n"]) * runs[1]["per_sample_host_bytes"] / runs[1]["n"] / 2**20
    assert peak[1] <= peak[0] * 1.1 + grow + 50  # chunk buffers do not grow with n
    assert (tmp_path / "memory_scaling.png").stat().st_size > FIGURE_MIN_BYTES
