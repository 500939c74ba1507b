"""README.md as a user meets it: its Python blocks run as written, in order, in one namespace
and in an empty working directory (a file a block reads was written by an earlier block); every
`scarajax ...` command it shows parses with the command line's own parser; its table of flags
is the one the parser gives; and the documentation site builds with `mkdocs build --strict`.

The default run executes the first block of the tour; the whole README in order is slow
(`python -m pytest -q -n 0 -m slow tests/test_readme.py -k blocks_run_in_order`: 236 s and 595 s
in two runs on the shared 2-core CPU, the second under a heavy load; most of it compiles each
block's simulations, tuning and Monte Carlo).
"""

import importlib.util
import json
import os
import re
import shlex
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from scarajax.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
HOOK = ROOT / "docs" / "hooks" / "cli_flags.py"
BLOCK_TIMEOUT_S = 1800  # a generous bound for the whole README in one process; a hang fails, not waits


def _text() -> str:
    return README.read_text(encoding="utf-8")


def python_blocks(text: str) -> list[str]:
    """The fenced ```python blocks of a Markdown text, in order."""
    return re.findall(r"^```python\n(.*?)^```", text, re.S | re.M)


def bash_blocks(text: str) -> list[str]:
    return re.findall(r"^```(?:bash|sh|console)\n(.*?)^```", text, re.S | re.M)


def scarajax_commands(text: str) -> list[str]:
    """Every `scarajax ...` command the text shows: in shell blocks (each segment of a line
    split at `&&`, `;` and `|`, comments dropped) and in inline code spans."""
    found = []
    for block in bash_blocks(text):
        for line in block.splitlines():
            line = line.split("#", 1)[0]
            for seg in re.split(r"&&|;|\|", line):
                seg = seg.strip()
                if seg.startswith("time "):
                    seg = seg.removeprefix("time ").strip()
                if seg.startswith("scarajax ") or seg == "scarajax":
                    found.append(seg)
    for span in re.findall(r"`(scarajax [^`]*)`", text):
        found.append(span)
    return found


def _argv(command: str) -> list[str]:
    """The arguments of a shown command; a synopsis's optional brackets and `...` are dropped
    (`scarajax demo [--quick] [--out DIR]` -> `demo --quick --out DIR`)."""
    words = shlex.split(command.replace("[", " ").replace("]", " "))
    return [w for w in words[1:] if w != "..."]


def _load_hook():
    spec = importlib.util.spec_from_file_location("cli_flags", HOOK)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# --------------------------------------------------------------------------------------------
# The command lines and the flag table


def test_readme_shows_commands_and_blocks():
    # the checks below would pass vacuously on a README they cannot read
    text = _text()
    assert len(python_blocks(text)) >= 4
    assert len(scarajax_commands(text)) >= 10


def _refusal(command: str) -> str | None:
    """Why the parser refuses a shown command, or None if it parses."""
    argv = _argv(command)
    try:
        args, extra = build_parser().parse_known_args(argv)
    except (Exception, SystemExit) as err:  # the parser raises its usage error; plain argparse exits
        return str(err)
    if extra:
        return f"unrecognized arguments {extra}"
    if args.command != next(w for w in argv if not w.startswith("-")):  # flags of `scarajax` come first
        return f"parsed as {args.command!r}"
    return None


def _pages_text() -> str:
    """README and the site's own pages."""
    return "\n".join([_text()] + [p.read_text("utf-8") for p in sorted((ROOT / "docs").rglob("*.md"))])


@pytest.mark.parametrize("command", sorted(set(scarajax_commands(_pages_text()))))
def test_every_shown_command_parses(command):
    why = _refusal(command)
    assert why is None, f"README or docs/ shows `{command}`, which the parser refuses: {why}"


def test_parse_check_catches_a_wrong_flag():
    # the check above can fail: a flag or a value the parser does not take is refused
    assert "--quick" in _refusal("scarajax info --quick")
    assert _refusal("scarajax montecarlo --n 1e5") is not None  # --n takes an integer
    assert _refusal("scarajax simulate --controller pid") is not None
    assert _argv("scarajax info [--json] [--mjcf FILE]") == ["info", "--json", "--mjcf", "FILE"]
    assert scarajax_commands("```bash\nA=1 && scarajax demo --quick  # x\n```\n") == ["scarajax demo --quick"]


def test_readme_flag_table_is_the_parsers():
    hook = _load_hook()
    text = _text()
    assert text.count(hook.START) == 1 and text.count(hook.END) == 1, "README needs one table between the markers"
    shown = text.split(hook.START, 1)[1].split(hook.END, 1)[0].strip()
    expected = hook.flag_table()
    assert shown == expected, (
        "README's table of flags differs from the parser's; replace the text between "
        f"{hook.START} and {hook.END} with the output of `python docs/hooks/cli_flags.py`"
    )


def test_flag_table_reports_a_missing_flag():
    hook = _load_hook()
    table = hook.flag_table()
    info = next(line for line in table.splitlines() if line.startswith("| `info` |"))
    # `info` has no --quick: its cell in the --quick column is "-"
    head = table.splitlines()[0].split("|")
    assert info.split("|")[head.index(" `--quick` ")].strip() == "-"
    demo = next(line for line in table.splitlines() if line.startswith("| `demo` |"))
    assert demo.split("|")[head.index(" `--quick` ")].strip() == "yes"


def test_docs_pages_render_the_table_anew():
    hook = _load_hook()
    page = f"intro\n{hook.START}\n| stale | table |\n{hook.END}\nafter\n"
    out = hook.on_page_markdown(page)
    assert "stale" not in out and hook.flag_table() in out and out.endswith("after\n")
    assert hook.flag_table() in hook.on_page_markdown(f"intro\n{hook.START}\n")
    assert hook.on_page_markdown("no marker") == "no marker"


def test_no_prose_claims_every_subcommand_has_a_flag():
    assert not re.search(r"[Ee]very subcommand has", _text())


# --------------------------------------------------------------------------------------------
# The Python blocks


def _run_blocks(blocks: list[str], cwd: Path, checks: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """Execute the blocks in order in one namespace, in a fresh process working in `cwd`; then
    print `checks` (name -> expression in that namespace, a JSON-able value) as one JSON line."""
    runner = textwrap.dedent(
        """
        import json, sys
        blocks, checks = eval(sys.stdin.read())
        ns = {"__name__": "__main__"}
        for i, block in enumerate(blocks):
            exec(compile(block, f"README.md python block {i + 1}", "exec"), ns)
            print(f"block {i + 1} ran", flush=True)
        print("CHECKS " + json.dumps({k: eval(v, ns) for k, v in checks.items()}), flush=True)
        """
    )
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run(
        [sys.executable, "-c", runner],
        input=repr((blocks, checks or {})),
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=BLOCK_TIMEOUT_S,
    )


def _check(proc: subprocess.CompletedProcess, n: int) -> dict:
    assert proc.returncode == 0, f"a README block failed:\n{proc.stdout}\n{proc.stderr[-4000:]}"
    assert f"block {n} ran" in proc.stdout
    return json.loads(proc.stdout.split("CHECKS ", 1)[1])


def test_readme_first_block_runs(tmp_path):
    blocks = python_blocks(_text())
    _check(_run_blocks(blocks[:1], tmp_path), 1)


def test_docs_pages_python_blocks_run(tmp_path):
    # the site's own pages (the tour is README's, included, and runs above)
    blocks = [b for page in sorted((ROOT / "docs").glob("*.md")) for b in python_blocks(page.read_text("utf-8"))]
    assert blocks
    _check(_run_blocks(blocks, tmp_path), len(blocks))


def test_block_runner_reports_a_failing_block(tmp_path):
    proc = _run_blocks(["x = 1", "y = undefined_name"], tmp_path)
    assert proc.returncode != 0 and "block 1 ran" in proc.stdout and "README.md python block 2" in proc.stderr


def test_every_file_a_block_reads_an_earlier_block_writes():
    blocks = python_blocks(_text())
    written: set[str] = set()
    read_any = False
    for i, block in enumerate(blocks):
        for name in re.findall(r"\.from_(?:csv|npz)\(\s*[\"']([^\"']+)[\"']", block):
            read_any = True
            assert name in written, f"README python block {i + 1} reads {name}, which no earlier block writes"
        written |= set(re.findall(r"\.to_(?:csv|npz)\(\s*[\"']([^\"']+)[\"']", block))
    assert read_any


# What the whole tour must leave behind: the identification log is at the full rate (1 ms, not
# the 100 Hz of a run saved every 10 steps) and its estimate is trusted and close to the truth.
IDENTIFIED_REL_TOL = 0.05  # the inertia terms land well within 2 %; friction D1 is the least determined


@pytest.mark.slow
def test_readme_blocks_run_in_order(tmp_path):
    blocks = python_blocks(_text())
    checks = {
        "log_dt": "float(ds.dt)",
        "trusted": "bool(r.trusted)",
        "warnings": "list(map(str, r.warnings))",
        "rel_error": "[float(x) for x in jnp.abs(r.a / a - 1)]",
        "tour_diverged": "bool(tr.diverged)",
        "mc_samples": "int(mc['tuned'].samples['rms_error'].shape[0])",
    }
    got = _check(_run_blocks(blocks, tmp_path, checks), len(blocks))
    assert (tmp_path / "run.csv").exists()
    assert got["log_dt"] == pytest.approx(1e-3)
    assert got["trusted"], got["warnings"]
    assert max(got["rel_error"]) < IDENTIFIED_REL_TOL, got["rel_error"]
    assert not got["tour_diverged"]
    assert got["mc_samples"] >= 100


# --------------------------------------------------------------------------------------------
# The documentation site


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None, reason="needs the docs extra")
def test_docs_build_strict(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert (tmp_path / "site" / "index.html").exists()


def _load_pages():
    spec = importlib.util.spec_from_file_location("pages", ROOT / "docs" / "hooks" / "pages.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("facade", ["scarajax", "scarajax.control"])
def test_api_reference_covers_every_public_name(facade):
    import importlib
    import inspect

    pages = _load_pages()
    listed = dict(pages.public_names()[facade])
    package = importlib.import_module(facade)
    public = {n for n in vars(package) if not n.startswith("_") and not inspect.ismodule(getattr(package, n))}
    assert public == set(listed), f"names of {facade} the API reference misses or invents"
    modules = set(pages.api_modules())
    for name, module in listed.items():
        assert module in modules
        assert getattr(importlib.import_module(module), name) is getattr(package, name), (name, module)


def test_every_experiment_has_a_page_and_figures_are_small():
    pages = _load_pages()
    scripts = {p.stem for p in (ROOT / "experiments").glob("*.py") if not p.stem.startswith("_")}
    assert set(pages.experiment_scripts()) == scripts
    figures = list((ROOT / "docs" / "figures").rglob("*.png"))
    for fig in figures:
        assert fig.parent.name in scripts, f"{fig}: not under docs/figures/<experiment>/"
        assert fig.stat().st_size < 300_000, f"{fig}: committed figures stay under 300 KB"
        assert fig.with_suffix(".txt").read_text(encoding="utf-8").strip(), f"{fig}: no caption"
    page = pages.experiment_page("kinematics", ROOT / "docs")
    assert "python experiments/kinematics.py --quick" in page
    assert all(f"figures/kinematics/{f.name}" in page for f in figures if f.parent.name == "kinematics")


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("**Arguments:**\n- `a`: x\n  more\n- `b`: y", "**Arguments:**\n\n- `a`: x\n  more\n- `b`: y"),
        ("tracked by\n- `x`: y", "tracked by\n\n- `x`: y"),
        ("L\\,\\dot q\n- \\partial_q L + D\\dot q$", "L\\,\\dot q\n- \\partial_q L + D\\dot q$"),  # a wrapped formula
        ("$$a = b\nc:\n- d$$", "$$a = b\nc:\n- d$$"),
        ("```\nx:\n- y\n```", "```\nx:\n- y\n```"),
        ("Text.\n\n- `a`: x", "Text.\n\n- `a`: x"),
    ],
)
def test_docstring_lists_become_lists_and_formulas_stay(text, expected):
    pytest.importorskip("griffe", reason="the docs extra")
    spec = importlib.util.spec_from_file_location("docstring_lists", ROOT / "docs" / "hooks" / "docstring_lists.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.separate_lists(text) == expected
