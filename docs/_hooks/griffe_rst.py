"""A griffe extension for the API reference: the docstrings' reST markup as Markdown.

The code's docstrings are written for Sphinx-style readers (``literal``, :class:`~pkg.Name`,
``.. math::``); mkdocstrings renders Markdown. This turns the roles into code spans (the last
component where the target starts with ``~``), double backticks into single ones, and math into
MathML (latex2mathml), as the site's hook renders the pages' maths.
"""

from __future__ import annotations

import re
import textwrap
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(\w+):`(~?)([^`<]+?)(?:\s*<([^>]+)>)?`")
MATH_BLOCK = re.compile(r"^(?P<indent>[ \t]*)\.\. math::[ \t]*(?P<first>.*)\n"
                        r"(?P<body>(?:(?P=indent)[ \t]+.*\n|[ \t]*\n)*)", re.MULTILINE)


def rst_to_markdown(text: str) -> str:
    from latex2mathml.converter import convert

    def block(m: re.Match[str]) -> str:
        body = " ".join(ln.strip() for ln in (m.group("first") + "\n" + textwrap.dedent(m.group("body"))).splitlines()
                        if ln.strip())
        return f'\n<div class="math">{convert(body, display="block")}</div>\n\n'

    text = MATH_BLOCK.sub(block, text + "\n").rstrip("\n")

    def role(m: re.Match[str]) -> str:
        kind, tilde, target = m.group(1), m.group(2), m.group(3).strip()
        if kind == "math":
            return f'<span class="math">{convert(target)}</span>'
        shown = target.split(".")[-1] if tilde else target
        return f"`{shown}`"

    text = ROLE.sub(role, text)
    return text.replace("``", "`")


class RstRoles(griffe.Extension):
    """Rewrite every loaded object's docstring from reST markup to Markdown."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = rst_to_markdown(obj.docstring.value)
