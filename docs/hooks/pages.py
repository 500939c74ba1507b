"""MkDocs hook: the API reference and the experiment pages, generated at build time, so that a
new public name, module or experiment script appears on the site without editing it.

- API reference: one page per public module (no leading underscore), rendered by mkdocstrings
  (`::: scarajax.module`): first the modules that define the names re-exported by
  `scarajax/__init__.py` and `scarajax/control/__init__.py` (read from the source: each
  `from .x import name as name`, followed through sub-packages), then the others; and an index
  page linking every public name to its entry (a name with no entry fails the strict build),
  whose rows are also the targets of the facade paths (`[name][scarajax.name]`).
- Experiments: one page per script `experiments/<name>.py` (not `_*.py`), from the script's
  module docstring, with how to run it and every figure committed under
  `docs/figures/<name>/`, each with the caption in the `.txt` file of its name (what to look
  at, and the run that drew it); a figure without a caption fails the build. The build runs no
  experiment: the figures are those a run wrote to `experiments/out/<name>/`, copied by
  `python docs/hooks/figures.py <name>`.

A page of the same path committed under `docs/` takes the place of the generated one.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "scarajax"
EXPERIMENTS = ROOT / "experiments"
FACADES = ("scarajax", "scarajax.control")


def _source(module: str) -> Path:
    path = ROOT.joinpath(*module.split("."))
    return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")


def _reexports(module: str) -> list[tuple[str, str]]:
    """(public name, module that defines it) for each `from .x import name as name` of a
    package's `__init__`, following a re-export from a sub-package to where it is defined."""
    out = []
    tree = ast.parse(_source(module).read_text(encoding="utf-8"))
    for node in tree.body:
        if not (isinstance(node, ast.ImportFrom) and node.level == 1 and node.module):
            continue
        origin = f"{module}.{node.module}"
        inner = dict(_reexports(origin)) if _source(origin).name == "__init__.py" else {}
        for alias in node.names:
            name = alias.asname or alias.name
            if not name.startswith("_"):
                out.append((name, inner.get(alias.name, origin)))
    return out


def public_names() -> dict[str, list[tuple[str, str]]]:
    """Facade -> its public names with their defining modules, in the facade's order."""
    return {facade: _reexports(facade) for facade in FACADES}


def _all_modules() -> list[str]:
    """Every module of the package whose name has no leading underscore."""
    mods = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if not any(part.startswith("_") for part in parts):
            mods.append(".".join(parts))
    return mods


def api_modules() -> list[str]:
    """Every public module: first those that define a public name, in the order the facades
    first name them, then the others (the applications, the internals that docstrings cite)."""
    mods = [m for names in public_names().values() for _, m in names]
    rest = [m for m in _all_modules() if m not in FACADES]
    return list(dict.fromkeys(mods + rest))


def _definitions() -> dict[str, str]:
    """Bare name -> `module.name` for each top-level function, class and assignment of the
    public modules (for the bare `[name][]` references of the experiment pages)."""
    out: dict[str, str] = {}
    for module in api_modules():
        for node in ast.parse(_source(module).read_text(encoding="utf-8")).body:
            if isinstance(node, ast.FunctionDef | ast.ClassDef):
                names = [node.name]
            elif isinstance(node, ast.Assign):
                names = [t.id for t in node.targets if isinstance(t, ast.Name)]
            else:
                names = []
            for name in names:
                if not name.startswith("_"):
                    out.setdefault(name, f"{module}.{name}")
    return out


def _resolve_bare(text: str, definitions: dict[str, str]) -> str:
    """`[name][]` and ``[`name`][]`` with a known name -> a reference to its full path."""

    def sub(m: re.Match) -> str:
        label, name = m.group(1), m.group(1).strip("`")
        return f"[{label}][{definitions[name]}]" if name in definitions else m.group(0)

    return re.sub(r"\[(`?[A-Za-z_][A-Za-z0-9_.]*`?)\]\[\]", sub, text)


def experiment_scripts() -> list[str]:
    return sorted(p.stem for p in EXPERIMENTS.glob("*.py") if not p.stem.startswith("_"))


def _api_page(module: str) -> str:
    # the module's own heading is the page title (level 1), its members are level 2
    return f"::: {module}\n    options:\n      show_root_heading: true\n      heading_level: 1\n"


def _api_index() -> str:
    lines = [
        "# API reference",
        "",
        "The public API is what `scarajax/__init__.py` re-exports (and, for the controllers, "
        "`scarajax.control`); everything else is internal. Each name below links to its entry on "
        "the page of the module that defines it.",
    ]
    for facade, names in public_names().items():
        lines += ["", f"## `{facade}`", "", "| name | defined in |", "| --- | --- |"]
        for name, module in names:
            page = Path(_api_path(module)).name  # a sibling of the index
            # the anchor `facade.name` (autorefs' `[](){#id}`): a docstring may cite a public name
            # by its facade path, `[forward_dynamics][scarajax.forward_dynamics]`
            lines.append(f"| [](){{#{facade}.{name}}}[`{name}`][{module}.{name}] | [`{module}`]({page}) |")
    return "\n".join(lines) + "\n"


def _api_path(module: str) -> str:
    return f"api/{module.removeprefix('scarajax.')}.md"


def _doc(script: str) -> str:
    tree = ast.parse((EXPERIMENTS / f"{script}.py").read_text(encoding="utf-8"))
    return ast.get_docstring(tree) or ""


# Figures a script can draw that its page does not show, each with the reason the page gives.
UNSHOWN_FIGURES: dict[str, dict[str, str]] = {}  # script -> {figure file: why it is not shown}


def experiment_page(script: str, docs_dir: Path) -> str:
    doc = _doc(script)
    summary, _, rest = doc.partition("\n\n")
    lines = [f"# `experiments/{script}.py`", "", " ".join(summary.split()), ""]
    lines += [
        "**Run it** from the repository root (it writes JSON and figures under `experiments/out/"
        f"{script}/`, or `--out DIR`; `--quick` is the short run the tests make):",
        "",
        "```bash",
        f"python experiments/{script}.py",
        f"python experiments/{script}.py --quick",
        "```",
        "",
        "What the experiments measured, where the README reports it, is on the [results](../results.md) page.",
        "",
    ]
    if rest.strip():
        lines += ["## What it does", "", _resolve_bare(rest.strip("\n").rstrip(), _definitions()), ""]
    figures = experiment_figures(script, docs_dir)
    if figures:
        lines += [
            "## Figures",
            "",
            f"From a run of the script (each caption names its settings); a new run writes them to "
            f"`experiments/out/{script}/`.",
            "",
        ]
        for fig, caption in figures.items():
            lines += [f"![{fig.stem}](../figures/{script}/{fig.name})", "", caption, ""]
    unshown = UNSHOWN_FIGURES.get(script, {})
    if unshown:
        lines += ["The script can also draw, not shown here:", ""]
        lines += [f"- `{name}`: {why}." for name, why in sorted(unshown.items())] + [""]
    return "\n".join(lines)


def experiment_figures(script: str, docs_dir: Path) -> dict[Path, str]:
    """Each PNG committed under `docs/figures/<script>/` -> its caption (the text of the `.txt`
    file of its name); `ValueError` naming a figure without a caption."""
    out = {}
    for fig in sorted((docs_dir / "figures" / script).glob("*.png")):
        caption_file = fig.with_suffix(".txt")
        caption = caption_file.read_text(encoding="utf-8").strip() if caption_file.is_file() else ""
        if not caption:
            raise ValueError(f"{fig}: a figure without a caption; write what to look at in {caption_file}")
        out[fig] = caption
    return out


def _experiment_path(script: str) -> str:
    return f"experiments/{script}.md"


def on_config(config, **kwargs):
    """Append the generated pages to the navigation."""
    nav = config["nav"] or []
    api = [{"Overview": "api/index.md"}] + [{m: _api_path(m)} for m in api_modules()]
    experiments = [{"Results": "results.md"}] + [{s: _experiment_path(s)} for s in experiment_scripts()]
    nav += [{"API reference": api}, {"Experiments": experiments}]
    config["nav"] = nav
    return config


def on_files(files, config, **kwargs):
    """Add each generated page unless a committed page has its path."""
    from mkdocs.structure.files import File

    docs_dir = Path(config["docs_dir"])
    pages = {"api/index.md": _api_index()}
    pages |= {_api_path(m): _api_page(m) for m in api_modules()}
    pages |= {_experiment_path(s): experiment_page(s, docs_dir) for s in experiment_scripts()}
    for path, content in pages.items():
        if files.get_file_from_path(path) is None:
            files.append(File.generated(config, path, content=content))
    return files
