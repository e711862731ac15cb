"""Help text for people: the subcommands' reST docstrings as plain text, with the defaults shown.

The docstrings are written for Sphinx-style readers (````dad-hil run````, ``:func:`~a.b.f```,
``Example::`` before an indented block); ``--help`` shows them as plain text: the markup goes,
each paragraph is wrapped to the terminal, an indented block (an example command) stays on lines
of its own, and every option's default is shown -- its value when argparse has one, and for an
option whose default is a config key ("the config's control.duration_s") that key's value in the
shipped default config too. Standard library only, like :mod:`dad_hil.commands` (``dad-hil
--help`` must stay cheap); the YAML is read only when a help text names a config key.
"""

from __future__ import annotations

import argparse
import re
import textwrap
from functools import cache
from pathlib import Path
from typing import Any

__all__ = ["PlainHelpFormatter", "plain"]

_ROLE = re.compile(r":[a-z]+(?::[a-z]+)?:`(~?)([^`<]*?)(?:\s*<([^>]*)>)?`")
_LITERAL = re.compile(r"``(.+?)``", re.S)
_BOLD = re.compile(r"\*\*(.+?)\*\*")
_CONFIG_KEY = re.compile(r"the config's ((?:[a-z_]+\.)+[a-z_]+)")


def _role(m: re.Match[str]) -> str:
    tilde, text, target = m.group(1), m.group(2).strip(), m.group(3)
    if target is not None and text:  # :ref:`Title <target>`
        return text
    name = text or (target or "")
    return name.rsplit(".", 1)[-1] if tilde else name


def plain(text: str) -> str:
    """reST inline markup removed: roles (``:mod:`a.b``` → a.b, ``:func:`~a.b.f``` → f),
    literals (````x```` → x), ``**bold**``; a paragraph's closing ``::`` becomes ``:``."""
    text = _ROLE.sub(_role, text)
    text = _LITERAL.sub(r"\1", text)
    text = _BOLD.sub(r"\1", text)
    lines = []
    for line in text.splitlines():
        if line.strip() == "::":
            continue
        lines.append(re.sub(r"(\S)::$", r"\1:", line.rstrip()))
    return "\n".join(lines)


@cache
def _shipped_default() -> dict[str, Any]:
    """The shipped default config as plain YAML data (for the defaults the help names)."""
    import yaml  # only when a help text names a config key

    here = Path(__file__).resolve().parent.parent
    for candidate in (here / "data" / "default.yaml", here.parent / "config" / "default.yaml"):
        if candidate.is_file():
            data = yaml.safe_load(candidate.read_text(encoding="utf-8"))
            return data if isinstance(data, dict) else {}
    return {}


def _with_shipped_value(m: re.Match[str]) -> str:
    node: Any = _shipped_default()
    for part in m.group(1).split("."):
        if not isinstance(node, dict) or part not in node:
            return m.group(0)
        node = node[part]
    return f"{m.group(0)}, {node} in the shipped config"


class PlainHelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, with plain-text descriptions (paragraphs wrapped, indented blocks
    and list items kept on their own lines) and every option's default shown."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        out: list[str] = []
        for block in re.split(r"\n\s*\n", plain(textwrap.dedent(text)).strip("\n")):
            lines = block.splitlines()
            if all(line.startswith((" ", "\t")) for line in lines):  # an example: verbatim
                out += [indent + "  " + line.rstrip() for line in textwrap.dedent(block).splitlines()]
            else:
                out += _wrap_items(lines, width, indent)
            out.append("")
        return "\n".join(out).rstrip("\n")

    def _split_lines(self, text: str, width: int) -> list[str]:
        return super()._split_lines(plain(text), width)

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        text = _CONFIG_KEY.sub(_with_shipped_value, text)
        default = action.default
        shown = (
            "default" not in text
            and default not in (None, False, argparse.SUPPRESS, [])
            and action.option_strings
            and not isinstance(action, argparse._VersionAction | argparse._HelpAction)
        )
        if shown:
            text += " (default: %(default)s)"
        return text


def _wrap_items(lines: list[str], width: int, indent: str) -> list[str]:
    """A paragraph wrapped, but each ``- `` list item (and indented continuation) apart."""
    items: list[list[str]] = []
    for line in lines:
        if line.lstrip().startswith("- ") or not items:
            items.append([line.strip()])
        else:
            items[-1].append(line.strip())
    out: list[str] = []
    for item in items:
        text = " ".join(item)
        bullet = text.startswith("- ")
        out += textwrap.wrap(
            text, width, initial_indent=indent, subsequent_indent=indent + ("  " if bullet else "")
        ) or [indent]
    return out
