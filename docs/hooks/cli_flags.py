"""The table of which flags each `scarajax` subcommand has, rendered from the command line's own
parser (`scarajax.cli.build_parser`), so that no page can claim a flag that does not exist.

    python docs/hooks/cli_flags.py        # print the table (Markdown)

README.md holds the printed table between the markers `<!-- cli-flags -->` and
`<!-- /cli-flags -->`, and tests/test_readme.py fails when it differs from what this prints.
As an MkDocs hook (`hooks:` in mkdocs.yml) it renders the table anew between the markers of a
documentation page (or after a lone start marker) at build time.
"""

from __future__ import annotations

import argparse
import re

START = "<!-- cli-flags -->"
END = "<!-- /cli-flags -->"
DEFAULT_GROUPS = ("options", "optional arguments", "positional arguments")


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    # argparse keeps the subparsers in a private attribute; it has no public accessor.
    (action,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _long(action: argparse.Action) -> str:
    """The flag's long spelling (`--help` rather than `-h`)."""
    return max(action.option_strings, key=len)


def flag_table(parser: argparse.ArgumentParser | None = None) -> str:
    """The Markdown table of the flags of every subcommand of `parser` (default: the
    `scarajax` parser). Columns: each flag that more than half of the subcommands have, each
    named group of flags (as argparse groups them, e.g. "motion and controller") and the
    subcommand's other flags; `yes` or `-` in each cell. Below it, the flags of the command
    itself (before the subcommand) and those of each group."""
    if parser is None:
        from scarajax.cli import build_parser

        parser = build_parser()
    subs = _subcommands(parser)
    own: dict[str, list[str]] = {}  # subcommand -> flags of its default group, in parser order
    groups: dict[str, dict[str, list[str]]] = {}  # group title -> subcommand -> flags
    for name, sub in subs.items():
        own[name] = []
        for g in sub._action_groups:
            flags = [_long(a) for a in g._group_actions if a.option_strings]
            if g.title in DEFAULT_GROUPS:
                own[name] += flags
            elif flags:
                groups.setdefault(g.title, {})[name] = flags
    counts: dict[str, int] = {}
    for flags in own.values():
        for f in flags:
            counts[f] = counts.get(f, 0) + 1
    first = [f for f in dict.fromkeys(f for flags in own.values() for f in flags)]
    common = [f for f in first if counts[f] > len(subs) / 2]

    head = ["command", *(f"`{f}`" for f in common), *groups, "its own flags"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for name in subs:
        cells = [f"`{name}`"]
        cells += ["yes" if f in own[name] else "-" for f in common]
        cells += ["yes" if name in members else "-" for members in groups.values()]
        rest = [f"`{f}`" for f in own[name] if f not in common]
        cells.append(", ".join(rest) if rest else "-")
        lines.append("| " + " | ".join(cells) + " |")
    top = [_long(a) for a in parser._actions if a.option_strings]
    lines += ["", f"Flags of `{parser.prog}` itself, before the subcommand: " + ", ".join(f"`{f}`" for f in top) + "."]
    for title, members in groups.items():
        variants = {tuple(flags) for flags in members.values()}
        for name, flags in members.items() if len(variants) > 1 else [(None, next(iter(members.values())))]:
            where = f" of `{name}`" if name else ""
            lines += ["", f"The {title} flags{where}: " + ", ".join(f"`{f}`" for f in flags) + "."]
    return "\n".join(lines)


def on_page_markdown(markdown: str, **kwargs) -> str:
    """MkDocs hook: a page's table between the markers (or after a lone `START` marker) is
    rendered anew from the parser."""
    if START not in markdown:
        return markdown
    pattern = re.escape(START) + "(?:.*?" + re.escape(END) + ")?"
    return re.sub(pattern, lambda _: f"{START}\n{flag_table()}\n{END}", markdown, flags=re.S)


if __name__ == "__main__":
    print(flag_table())
