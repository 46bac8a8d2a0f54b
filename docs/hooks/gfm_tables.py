"""MkDocs hook: a pipe inside code in a table cell is written `\\|` for GitHub (README.md's tables);
Python-Markdown keeps the backslash there. After rendering, `\\|` inside <code> in a table cell
becomes `|`, so the README's tables read the same on GitHub and in the site."""

from __future__ import annotations

import re

_CELL = re.compile(r"<td\b[^>]*>.*?</td>", re.S)
_CODE = re.compile(r"<code\b[^>]*>.*?</code>", re.S)


def unescape_cell_pipes(html: str) -> str:
    return _CELL.sub(lambda c: _CODE.sub(lambda m: m.group(0).replace("\\|", "|"), c.group(0)), html)


def on_page_content(html, **kwargs):
    return unescape_cell_pipes(html)
