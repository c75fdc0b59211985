"""Help texts that wrap cleanly: each command's docstring reflowed into paragraphs.

typer's rich help keeps the single newlines of a hard-wrapped docstring (in every
paragraph but the first), so lines break mid-sentence.  :class:`ReflowingTyper`
registers each command with its docstring passed through :func:`paragraphs`: the
lines of a paragraph joined into one, which rich then wraps to the terminal.
"""

from __future__ import annotations

import inspect
import re
from collections.abc import Callable
from typing import Any

import typer

__all__ = ["ReflowingTyper", "paragraphs"]

#: A line that starts a list item: ``- ``, ``* ``, ``• ``, ``1. `` or ``1) ``.
_ITEM = re.compile(r"^(?:[-*•]|\d+[.)])\s")


def _reflow(paragraph: str) -> str:
    lines = paragraph.splitlines()
    if paragraph.startswith("\b") or lines[0][:1].isspace():
        return paragraph  # typer's "keep as is" marker, or an indented example
    if not any(_ITEM.match(line) for line in lines):
        return " ".join(paragraph.split())
    items: list[str] = []  # one line per item; a wrapped item's lines joined
    for line in lines:
        if _ITEM.match(line) or not items:
            items.append(" ".join(line.split()))
        else:
            items[-1] += " " + " ".join(line.split())
    return "\n".join(items)


def paragraphs(doc: str | None) -> str | None:
    """A docstring with the lines of each paragraph joined into one line.

    Paragraphs are separated by blank lines, which are kept.  In a paragraph of list
    items (lines starting with ``- ``, ``* ``, ``• ``, ``1. ``) each item becomes one
    line; an indented paragraph (an example) and one starting with ``\\b`` are kept as
    they are, and so is everything after a ``\\f`` line (which typer does not show).

    Parameters
    ----------
    doc : str or None

    Returns
    -------
    str or None
        None for None.
    """
    if doc is None:
        return None
    shown, cut, rest = inspect.cleandoc(doc).partition("\f")
    parts = [p for p in re.split(r"\n[ \t]*\n", shown.strip("\n")) if p.strip()]
    return "\n\n".join(_reflow(p) for p in parts) + ("\n" + cut + rest if cut else "")


class ReflowingTyper(typer.Typer):
    """A :class:`typer.Typer` whose commands' help is their docstring reflowed by
    :func:`paragraphs` (or the ``help=`` given, reflowed the same way)."""

    def command(self, name: str | None = None, *, help: str | None = None, **kwargs: Any):
        def register(f: Callable[..., Any]) -> Callable[..., Any]:
            text = paragraphs(help if help is not None else inspect.getdoc(f))
            return typer.Typer.command(self, name, help=text, **kwargs)(f)

        return register
