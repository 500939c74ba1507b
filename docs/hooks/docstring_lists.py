"""Griffe extension (loaded by mkdocstrings, see mkdocs.yml): a list that follows its heading
line directly in a docstring becomes a list on the site.

The docstrings write, as GitHub's Markdown reads it,

    **Arguments:**
    - `traj`: one run of ...

Python-Markdown needs a blank line between the heading line and the list, or it renders the
items as one paragraph. A general "lists without a blank line" Markdown extension also splits
wrapped formulas whose next line starts with `+` or `-`, so this one is narrow: it inserts the
blank line only after a line ending with a colon (`Arguments:`, `**Fields:**`) or before an
item that starts with a code span (`` - `name`: ``), and never inside a fenced code block or a
`$$` display.
"""

from __future__ import annotations

import re

import griffe

ITEM = re.compile(r"^\s*(?:[-*+]|\d+\.)\s+\S")
NAMED_ITEM = re.compile(r"^\s*[-*]\s+`")  # "- `name`: ...", the docstrings' argument lists
HEADING = re.compile(r":(?:\*\*)?\s*$")


def separate_lists(text: str) -> str:
    """`text` with a blank line before each list item that directly follows a line of text
    ending in a colon, or that starts with a code span (outside fenced code and `$$` displays)."""
    out: list[str] = []
    fenced = display = in_list = False
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("```"):
            fenced = not fenced
        elif not fenced and stripped.count("$$") % 2 == 1:
            display = not display
        elif not (fenced or display) and ITEM.match(line):
            if not in_list and out and out[-1].strip() and (HEADING.search(out[-1]) or NAMED_ITEM.match(line)):
                out.append("")
            in_list = True
        elif not stripped or not line[0].isspace():
            in_list = False  # a blank line or unindented text ends the list; indented text continues an item
        out.append(line)
    return "\n".join(out)


class DocstringLists(griffe.Extension):
    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = separate_lists(obj.docstring.value)
