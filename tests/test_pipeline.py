"""The demo pipeline (`scarajax demo --quick`): it runs, writes its files (the report as markdown
and as self-contained HTML, the figures, the animation), and the report's numbers are those of
results.json, formatted one way everywhere; the report's helpers on their own."""

import base64
import io
import json
import re
from pathlib import Path

import pytest
from PIL import Image

from scarajax.cli import main
from scarajax.pipeline import markdown_html, percent, rate

slow = pytest.mark.slow  # the quick demo (a minute or two): in the slow set


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--quick", "--out", str(out), "--quiet"]) == 0
    return out, json.loads((out / "results.json").read_text()), (out / "report.md").read_text()


@slow
def test_files_exist(demo):
    out, results, report = demo
    for f in ("report.md", "report.html", "results.json", "excitation_log.csv", *results["figures"]):
        assert (out / f).stat().st_size > 0, f
    assert results["figures"] == ["excitation.png", "identification.png", "tuning.png", "monte_carlo.png", "arm.gif"]
    with Image.open(out / "arm.gif") as im:
        assert im.n_frames == 21  # 1 s at 20 frames per second, both ends
    assert (out / "arm.gif").stat().st_size < 400_000
    for f in results["figures"]:  # every figure is shown, with a caption under it
        i = report.index(f"]({f})")
        assert report[i:].split("\n", 3)[2].startswith("*Figure: "), f


@slow
def test_html_is_self_contained(demo):
    out, results, _ = demo
    page = (out / "report.html").read_text()
    srcs = re.findall(r'src="([^"]*)"', page)
    assert len(srcs) == len(results["figures"]) and all(s.startswith("data:image/") for s in srcs)
    assert "href=" not in page and "<script" not in page
    embedded = sorted(base64.b64decode(s.split(",", 1)[1]) for s in srcs)  # the bytes are the files'
    assert embedded == sorted((out / f).read_bytes() for f in results["figures"])


@slow
def test_pipeline_does_its_job(demo):
    _, r, _ = demo
    ident = r["identification"]
    assert ident["least_squares"]["max_rel_error"] < 0.02 and ident["output_error"]["max_rel_error"] < 0.02
    assert ident["least_squares"]["trusted"] and ident["output_error"]["trusted"], ident
    tu = r["tuning"]
    assert tu["final_loss_models"] < 0.5 * tu["initial_loss_models"]
    assert all(x > 0 for v in tu["tuned_gains"].values() for x in v)
    # the terms evaluated on the models reproduce the loss tuning minimized
    ev = tu["loss_terms"]
    assert ev["untuned"]["models_mean"]["total"] == pytest.approx(tu["initial_loss_models"], rel=1e-6)
    assert ev["tuned"]["models_mean"]["total"] == pytest.approx(tu["final_loss_models"], rel=1e-6)
    mc = r["monte_carlo"]
    for name in ("untuned", "tuned"):
        assert mc[name]["n"] == mc["n"] == 256
    # the tuned gains are more robust on the perturbed true arms than the slow untuned ones
    assert mc["tuned"]["metrics"]["rms_error"]["q50"] < mc["untuned"]["metrics"]["rms_error"]["q50"]
    p = r["provenance"]
    assert p["seed"] == 0 and p["command"][:2] == ["scarajax", "demo"] and p["used"]["gains"] == tu["tuned_gains"]


@slow
def test_timings_add_up(demo):
    _, r, report = demo
    tm = r["timing"]
    rows = tm["stages"]
    assert sum(x["seconds"] for x in rows) == pytest.approx(tm["total_s"], rel=1e-9)
    assert sum(x["compile_s"] for x in rows) == pytest.approx(tm["compile_s"], rel=1e-9)
    assert rows[0]["stage"].startswith("start-up") and rows[-1]["stage"].startswith("other")
    for x in rows[1:-1]:
        assert 0 <= x["compile_s"] <= x["seconds"], x
    assert next(x for x in rows if x["stage"] == "tuning")["compile_s"] > 0
    assert f"| **total** | **{tm['total_s']:.1f}** |" in report


def _row(report, first):
    line = next(x for x in report.splitlines() if x.startswith(f"| {first} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def _pct(cell):
    return float(cell.split("%")[0])


@slow
def test_report_numbers_match_results(demo):
    _, r, report = demo
    ident = r["identification"]
    for k in ("M12", "m11", "g1"):
        row = _row(report, k)
        assert float(row[1]) == pytest.approx(ident["truth"][k], rel=1e-5)
        assert float(row[2].split("+-")[0]) == pytest.approx(ident["least_squares"]["a"][k], rel=1e-5)
        assert row[3] == percent(ident["least_squares"]["rel_error"][k])
        assert _pct(row[3]) == pytest.approx(100 * ident["least_squares"]["rel_error"][k], rel=0.06)
        assert float(row[4].split("+-")[0]) == pytest.approx(ident["output_error"]["a"][k], rel=1e-5)
    worst = re.search(r"least squares ([\d.]+ %), output error ([\d.]+ %)", report)
    assert worst.group(1) == percent(ident["least_squares"]["max_rel_error"])
    assert worst.group(2) == percent(ident["output_error"]["max_rel_error"])
    tu = r["tuning"]
    row = _row(report, "tuned")
    assert float(row[3]) == pytest.approx(tu["final_loss_models"], rel=1e-3)
    assert float(row[4]) == pytest.approx(tu["loss_on_true_arm"]["tuned"], rel=1e-3)
    mc = r["monte_carlo"]
    for name in ("untuned", "tuned"):
        line = [x for x in report.splitlines() if x.startswith(f"| {name} |")][-1]
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1] == rate(mc[name])  # the same text as in the figure legend and on stdout
        assert _pct(cells[1]) == pytest.approx(100 * mc[name]["success_rate"], rel=0.01)
        assert int(cells[2]) == mc[name]["n_diverged"]
        assert float(cells[3].split()[0]) == pytest.approx(mc[name]["metrics"]["rms_error"]["q50"], rel=1e-3)
    assert "## 4. Monte Carlo robustness on perturbed arms" in report
    if tu["loss_on_true_arm"]["tuned"] > tu["loss_on_true_arm"]["untuned"]:  # then the report says why
        assert "rose slightly after tuning" in report


def test_percent_keeps_two_digits():
    assert percent(0.0006) == "0.06 %" and percent(6 / 10000) == "0.06 %"
    assert percent(1 / 256) == "0.39 %" and percent(0.0123) == "1.23 %" and percent(0.75) == "75.0 %"
    assert percent(0.0) == "0 %" and percent(None) == "n/a" and percent(float("nan")) == "n/a"
    assert percent(1.2e-5) == "0.0012 %" and percent(-0.02) == "-2.00 %"
    # a share short of 1 never reads 100 %, and two digits stay two across a decade
    assert percent(2559 / 2560) == "99.96 %" and percent(9999 / 10000) == "99.99 %" and percent(1.0) == "100.0 %"
    assert percent(0.000999) == "0.10 %" and percent(0.00995) == "1.00 %"
    assert rate(dict(success_rate=1 / 256, n_success=1, n=256)) == "0.39 % (1/256)"


def _png(color):
    buf = io.BytesIO()
    Image.new("RGB", (3, 2), color).save(buf, format="PNG")
    return buf.getvalue()


def test_markdown_html(tmp_path):
    (tmp_path / "a.png").write_bytes(_png("red"))
    text = "\n".join(
        [
            "# Title <b>",
            "",
            "Some *emphasis*, **strong** and `code_x`;",
            "a second line & more.",
            "",
            "- one",
            "  continued",
            "- two",
            "",
            "| a | b |",
            "|---|---|",
            "| 1 % | x < y |",
            "",
            "![the figure](a.png)",
            "",
            "*Figure: what to look at*",
        ]
    )
    page = markdown_html(text, tmp_path, title="t")
    assert "<h1>Title &lt;b&gt;</h1>" in page  # text is escaped, never read as HTML
    assert (
        "<p>Some <em>emphasis</em>, <strong>strong</strong> and <code>code_x</code>; a second line &amp; more.</p>"
        in page
    )
    assert "<ul><li>one continued</li><li>two</li></ul>" in page
    assert "<thead><tr><th>a</th><th>b</th></tr></thead><tbody><tr><td>1 %</td><td>x &lt; y</td></tr></tbody>" in page
    src = re.search(r'<img alt="the figure" src="data:image/png;base64,([^"]+)">', page).group(1)
    assert base64.b64decode(src) == _png("red")
    assert "<p><em>Figure: what to look at</em></p>" in page
    with pytest.raises(ValueError, match="not one of"):
        (tmp_path / "b.txt").write_text("x")
        markdown_html("![x](b.txt)", tmp_path)


def _heatmap_figure(monkeypatch, tmp_path, result, **kw):
    """The figure `plot_heatmap` draws (captured at `savefig`), to read its labels and ticks."""
    from matplotlib.figure import Figure

    from scarajax.sweep import plot_heatmap

    seen = []
    save = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", lambda self, *a, **k: (seen.append(self), save(self, *a, **k))[1])
    plot_heatmap(result, tmp_path / "h.png", **kw)
    assert (tmp_path / "h.png").stat().st_size > 0
    return seen[0]


@pytest.mark.parametrize("n", [5, 12, 30])
def test_heatmap_units_and_readable_log_ticks(monkeypatch, tmp_path, n):
    """The sweep heat map (scarajax.sweep.plot_heatmap): units on the axes and the colour bar,
    and the tick labels of a log axis do not overlap, whatever the number of grid values."""
    import numpy as np

    from scarajax.sweep import SweepResult

    rng = np.random.default_rng(n)
    m2, Kp = np.linspace(1, 6, 7), np.geomspace(rng.uniform(5, 30), rng.uniform(2e3, 5e4), n)
    z = rng.uniform(1e-4, 1e-2, (7, n))
    d = np.zeros_like(z, bool)
    metrics = {"rms_error": z, "diverged": d, "solver_ok": ~d}
    r = SweepResult({"m2": m2, "Kp": Kp}, "rms_error", z, metrics, (), {"controller": "ComputedTorque"})
    fig = _heatmap_figure(monkeypatch, tmp_path, r, log=True)
    ax, cbar = fig.axes
    assert ax.get_xlabel() == "Kp (1/s^2)" and ax.get_ylabel() == "m2 (kg)" and ax.get_xscale() == "log"
    assert cbar.get_ylabel() == "RMS tracking error (rad)"
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    labels = [t for t in ax.get_xticklabels() if t.get_text() and t.get_visible()]
    assert 2 <= len(labels) <= 6
    boxes = sorted((t.get_window_extent(renderer) for t in labels), key=lambda b: b.x0)
    assert all(a.x1 < b.x0 for a, b in zip(boxes, boxes[1:], strict=False)), [t.get_text() for t in labels]
    assert not any(t.get_text() for t in ax.get_xticklabels(minor=True))
    values = [float(t.get_text()) for t in labels]  # plain numbers at grid values
    assert all(np.min(np.abs(Kp - v) / v) < 5e-3 for v in values)


def test_stage_clock_counts_compile_time_once():
    """The demo's compile time: the union of JAX's nested compile events, inside the stage's wall
    time; synthetic overlapping intervals are merged, not summed."""
    import jax
    import jax.numpy as jnp

    from scarajax.pipeline import StageClock

    clock = StageClock()
    clock.intervals = [(0.0, 2.0), (1.0, 3.0), (5.0, 6.0), (5.2, 5.5)]
    assert clock.compile_s() == pytest.approx(4.0) and clock.compile_s(1.5, 5.5) == pytest.approx(2.0)

    clock = StageClock()
    inner = jax.jit(lambda x: jnp.sin(x) * x)
    outer = jax.jit(lambda x: jax.lax.fori_loop(0, 3, lambda i, y: inner(y) + i, x))
    with clock.listening(), clock.stage("compile"):
        outer(jnp.arange(5.0)).block_until_ready()
    with clock.listening(), clock.stage("cached"):
        outer(jnp.arange(5.0)).block_until_ready()
    (first, cached) = clock.rows
    assert 0 < clock.compile_s(*first["span"]) <= first["seconds"]
    assert clock.compile_s(*cached["span"]) == 0  # compiled once
    assert len(clock.intervals) >= 3  # nested events were reported, and counted once


# The results of a quick demo run (`scarajax demo --quick`, seed 0; histories cut to 3 entries):
# the report is a function of them, tested here without running the pipeline.
RECORDED = Path(__file__).parent / "data" / "demo_quick_results.json"


def test_report_from_recorded_results(tmp_path):
    from scarajax.pipeline import number, report

    r = json.loads(RECORDED.read_text())
    text = report(r)
    for f in r["figures"]:  # each figure shown, with its caption right under it
        i = text.index(f"]({f})")
        assert text[i:].split("\n", 3)[2].startswith("*Figure: "), f
    assert "## 4. Monte Carlo robustness on perturbed arms" in text
    for name in ("untuned", "tuned"):
        assert rate(r["monte_carlo"][name]) in text
    tm = r["timing"]
    for row in tm["stages"]:
        assert f"| {row['stage']} | {row['seconds']:.1f} | {row['compile_s']:.1f} |" in text
    assert f"| **total** | **{tm['total_s']:.1f}** |" in text
    assert "fell from" in text and "rose slightly" not in text  # this run: the true-arm loss fell

    # the same run with the tuned controller's effort on the true arm a little higher: explained
    ev = r["tuning"]["loss_terms"]["tuned"]["true_arm"]
    ev["effort"] += 3e-5
    ev["total"] += 3e-5
    r["tuning"]["loss_on_true_arm"]["tuned"] = ev["total"]
    text = report(r)
    assert "rose slightly after tuning" in text and "its effort term grew by" in text
    assert f"{number(r['tuning']['loss_on_true_arm']['untuned'])} -> {number(ev['total'])}" in text

    # the identification checks' verdict is shown, and a distrusted estimate says so and why
    for name in ("least_squares", "output_error"):
        r["identification"][name].update(trusted=True, warnings=[])
    assert "Verdict, least squares: no check found a problem." in report(r)
    r["identification"]["output_error"].update(trusted=False, warnings=["joint 2: residual 5.1x the noise floor"])
    assert "Verdict, output error: DO NOT TRUST AS IT IS: joint 2: residual 5.1x the noise floor" in report(r)

    for f in r["figures"]:  # stand-in images: the HTML twin embeds every one
        (tmp_path / f).write_bytes(_png("blue") if f.endswith(".png") else _gif())
    page = markdown_html(text, tmp_path)
    srcs = re.findall(r'src="([^"]*)"', page)
    assert len(srcs) == len(r["figures"]) and all(s.startswith("data:image/") for s in srcs)
    assert page.count("<table>") == text.count("\n|---|") and "](" not in page


def _gif():
    buf = io.BytesIO()
    Image.new("P", (2, 2)).save(buf, format="GIF")
    return buf.getvalue()


@pytest.mark.parametrize("oe_trusted, ls_trusted, used, trusted", [
    (True, True, "output_error", True),
    (False, True, "least_squares", True),
    (False, False, "output_error", False),
])  # fmt: skip
def test_the_demo_tunes_on_a_trusted_estimate(monkeypatch, oe_trusted, ls_trusted, used, trusted):
    """The model tuning stands on is one whose checks passed, when there is one; otherwise the
    report says no estimate was trusted, and a parameter not identified is named."""
    import types

    import numpy as np

    import scarajax as sj
    from scarajax import pipeline

    a = np.asarray(sj.base_parameters(sj.default_arm()))

    def identify(ds, method, **kw):
        ok = oe_trusted if method == "output_error" else ls_trusted
        ident = np.ones(7, bool) if ok else np.array([True] * 6 + [False])
        scale = 1.01 if method == "output_error" else 1.02
        return types.SimpleNamespace(
            a=scale * a, std=0.01 * a, consistent=True, condition_number=3.0, trusted=ok, warnings=(),
            identifiable=ident,
        )  # fmt: skip

    monkeypatch.setattr(pipeline, "identify", identify)
    ident, a_hat = pipeline._identification_stage(None, a, {"oe_steps": 2}, pipeline.StageClock(), True)
    assert ident["model_used"] == used and ident["model_trusted"] == trusted
    np.testing.assert_allclose(a_hat, (1.01 if used == "output_error" else 1.02) * a)
    if not oe_trusted:
        assert ident["output_error"]["warnings"] == ["g2 not identified by the log"]
