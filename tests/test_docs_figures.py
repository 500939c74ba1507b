"""The experiment pages of the documentation show the experiments' figures: every figure a script
writes is committed under `docs/figures/<script>/` with a caption, embedded in the script's
page (`docs/hooks/pages.py`), and every image a page embeds exists."""

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
MAX_FIGURE_BYTES = 300_000  # committed figures stay small (docs/hooks/figures.py re-encodes them)


def _load(name):
    spec = importlib.util.spec_from_file_location(name, DOCS / "hooks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


PAGES = _load("pages")
SCRIPTS = PAGES.experiment_scripts()
_PAGE_TEXT: dict[str, str] = {}


def page_of(script: str) -> str:
    """The generated page of `script` (made once per test session: each reads every module)."""
    if script not in _PAGE_TEXT:
        _PAGE_TEXT[script] = PAGES.experiment_page(script, DOCS)
    return _PAGE_TEXT[script]


def written_figures(script: str) -> set[str]:
    """The PNG files a script writes: each `"<name>.png"` literal in its source."""
    source = (ROOT / "experiments" / f"{script}.py").read_text(encoding="utf-8")
    return set(re.findall(r"""["']([A-Za-z0-9_.-]+\.png)["']""", source))


def embedded(page: str) -> list[str]:
    """The image paths a Markdown page embeds, `![alt](path)`."""
    return re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", page)


def test_some_experiments_draw_figures():
    """The scan of the scripts finds the figures (the tests below are not vacuous), and a figure
    left off a page is one its script draws."""
    assert {"workspace.png", "detJ_map.png", "ik_branches.png"} <= written_figures("kinematics")
    assert sum(len(written_figures(s)) for s in SCRIPTS) >= 20
    for script, unshown in PAGES.UNSHOWN_FIGURES.items():
        assert set(unshown) <= written_figures(script), script


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_figure_of_an_experiment_is_on_its_page(script):
    page = page_of(script)
    images = embedded(page)
    # each embedded image exists, relative to the page (docs/experiments/<script>.md)
    for image in images:
        assert (DOCS / "experiments" / image).resolve().is_file(), f"{script}: the page embeds a missing {image}"
    names = {Path(image).name for image in images}
    # every figure the script writes, and every figure committed for it, is shown, or the page
    # says why not (pages.UNSHOWN_FIGURES)
    unshown = PAGES.UNSHOWN_FIGURES.get(script, {})
    for name in unshown:
        assert f"- `{name}`: " in page and name not in names, f"{script}: {name}"
    missing = written_figures(script) - names - set(unshown)
    assert not missing, f"{script}: writes {sorted(missing)}, not on its page (python docs/hooks/figures.py {script})"
    committed = {p.name for p in (DOCS / "figures" / script).glob("*.png")}
    assert committed <= names
    # and the figures of a local run (experiments/out/, not committed) have a page entry too
    local = {p.name for p in (ROOT / "experiments" / "out" / script).glob("*.png")}
    extra = local - names - set(unshown)
    assert not extra, f"{script}: experiments/out/{script} has {sorted(extra)}, not on its page"


@pytest.mark.parametrize("script", [s for s in SCRIPTS if (DOCS / "figures" / s).is_dir()])
def test_each_figure_has_a_caption_naming_its_run(script):
    figures = PAGES.experiment_figures(script, DOCS)
    page = page_of(script)
    for fig, caption in figures.items():
        assert fig.stat().st_size < MAX_FIGURE_BYTES, f"{fig}: {fig.stat().st_size} bytes"
        assert fig.read_bytes().startswith(b"\x89PNG"), fig
        assert f"python experiments/{script}.py" in caption, f"{fig}: the caption does not name the run that drew it"
        assert len(caption.split()) >= 20, f"{fig}: a caption says what to look at; got {caption!r}"
        # the caption follows its image on the page
        at = page.index(f"(../figures/{script}/{fig.name})")
        assert page.index(caption) > at, fig


def test_a_figure_without_a_caption_fails_the_build(tmp_path):
    (tmp_path / "figures" / "kinematics").mkdir(parents=True)
    fig = tmp_path / "figures" / "kinematics" / "new.png"
    fig.write_bytes(b"\x89PNG\r\n\x1a\n")
    with pytest.raises(ValueError, match=rf"{re.escape(str(fig))}: a figure without a caption"):
        PAGES.experiment_page("kinematics", tmp_path)
    fig.with_suffix(".txt").write_text("  \n")
    with pytest.raises(ValueError, match="a figure without a caption"):
        PAGES.experiment_page("kinematics", tmp_path)
    fig.with_suffix(".txt").write_text("What to look at.\n")
    page = PAGES.experiment_page("kinematics", tmp_path)
    assert "![new](../figures/kinematics/new.png)\n\nWhat to look at." in page


def test_a_figure_left_off_a_page_is_named_with_its_reason(monkeypatch):
    monkeypatch.setitem(PAGES.UNSHOWN_FIGURES, "kinematics", {"workspace.png": "a reason"})
    page = PAGES.experiment_page("kinematics", DOCS)
    assert "The script can also draw, not shown here:\n\n- `workspace.png`: a reason." in page
