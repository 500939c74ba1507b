"""The demo pipeline (`scarajax demo --quick`): it runs, writes its files, and the report's
numbers are those of results.json."""

import json
import re

import pytest

from scarajax.cli import main

pytestmark = pytest.mark.slow  # the quick demo (about a minute): in the slow set


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--quick", "--out", str(out), "--quiet"]) == 0
    return out, json.loads((out / "results.json").read_text()), (out / "report.md").read_text()


def test_files_exist(demo):
    out, results, report = demo
    for f in ("report.md", "results.json", "excitation_log.csv", *results["figures"]):
        assert (out / f).stat().st_size > 0, f
    assert len(results["figures"]) == 4 and all(f.endswith(".png") for f in results["figures"])


def test_pipeline_does_its_job(demo):
    _, r, _ = demo
    ident = r["identification"]
    assert ident["least_squares"]["max_rel_error"] < 0.02 and ident["output_error"]["max_rel_error"] < 0.02
    tu = r["tuning"]
    assert tu["final_loss_models"] < 0.5 * tu["initial_loss_models"]
    assert all(x > 0 for v in tu["tuned_gains"].values() for x in v)
    mc = r["monte_carlo"]
    for name in ("untuned", "tuned"):
        assert mc[name]["n"] == mc["n"] == 256
    # the tuned gains are more robust on the perturbed true arms than the slow untuned ones
    assert mc["tuned"]["metrics"]["rms_error"]["q50"] < mc["untuned"]["metrics"]["rms_error"]["q50"]


def _row(report, first):
    line = next(x for x in report.splitlines() if x.startswith(f"| {first} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_report_numbers_match_results(demo):
    _, r, report = demo
    ident = r["identification"]
    for k in ("M12", "m11", "g1"):
        row = _row(report, k)
        assert float(row[1]) == pytest.approx(ident["truth"][k], rel=1e-5)
        assert float(row[2].split("+-")[0]) == pytest.approx(ident["least_squares"]["a"][k], rel=1e-5)
        assert float(row[3].rstrip("%")) == pytest.approx(100 * ident["least_squares"]["rel_error"][k], abs=0.006)
        assert float(row[4].split("+-")[0]) == pytest.approx(ident["output_error"]["a"][k], rel=1e-5)
    worst = re.search(r"least squares ([\d.]+)%, output error ([\d.]+)%", report)
    assert float(worst.group(1)) == pytest.approx(100 * ident["least_squares"]["max_rel_error"], abs=0.006)
    assert float(worst.group(2)) == pytest.approx(100 * ident["output_error"]["max_rel_error"], abs=0.006)
    tu = r["tuning"]
    row = _row(report, "tuned")
    assert float(row[3]) == pytest.approx(tu["final_loss_models"], rel=1e-3)
    assert float(row[4]) == pytest.approx(tu["loss_on_true_arm"]["tuned"], rel=1e-3)
    mc = r["monte_carlo"]
    for name in ("untuned", "tuned"):
        line = [x for x in report.splitlines() if x.startswith(f"| {name} |")][-1]
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert float(cells[1].rstrip("%")) == pytest.approx(100 * mc[name]["success_rate"], abs=0.06)
        assert int(cells[2]) == mc[name]["n_diverged"]
        assert float(cells[3].split()[0]) == pytest.approx(mc[name]["metrics"]["rms_error"]["q50"], rel=1e-3)
