"""Every command's tables, printed one way: figures and names are never cut.

`show(console, title, columns, rows)` measures the cells and prints the first layout that fits
the console's width:

1. a boxed table (rich's usual look);
2. a compact one: no box, two spaces between columns, a rule under the headings (`batch` and
   `sweep` start here);
3. a tight one: one space between columns;
4. stacked: the title, then one block per row - the row's name, then a `heading: value` line
   per other column.

A column is a `name` (left-aligned), a figure (right-aligned; a plain heading) or `prose`
(left-aligned). A figure or name column is as wide as its widest cell and is never wrapped, so a
figure or a name is never cut to `…`; headings, titles, captions and prose columns wrap at spaces
(a prose column narrows down to its longest word).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

from rich import box
from rich.cells import cell_len
from rich.console import Console
from rich.measure import Measurement
from rich.padding import Padding
from rich.table import Table
from rich.text import Text

Cell = str | Text


@dataclass(frozen=True)
class Col:
    """A column: its heading, its kind and, if the stacked layout (a line per cell, room enough)
    is to say more than the table's heading, its heading there."""
    head: str
    kind: Literal["name", "figure", "prose"] = "figure"
    full: str | None = None

    @property
    def stacked_head(self) -> str:
        return self.full or self.head


def name(head: str, full: str | None = None) -> Col:
    """A column of names (structures, sources, cases): left-aligned, never wrapped."""
    return Col(head, "name", full)


def figure(head: str, full: str | None = None) -> Col:
    """A column of figures: right-aligned, never wrapped (a plain heading is one too)."""
    return Col(head, "figure", full)


def prose(head: str, full: str | None = None) -> Col:
    """A column of words that may wrap (a description)."""
    return Col(head, "prose", full)


def verdict(ok: bool, yes: str = "yes", no: str = "NO") -> Text:
    """`yes` in green or `NO` in bold red."""
    return Text(yes, style="green") if ok else Text(no, style="bold red")


def marked(cell: str) -> Cell:
    """A cell of the library's tables (margins.outputs.tables): its `NO` in bold red."""
    return verdict(False) if cell == "NO" else cell


# The table layouts, widest first: boxed; compact (two spaces between columns, a rule under the
# headings); tight (one space). `show(compact=True)` starts at the second.
STYLES: tuple[dict[str, Any], ...] = (
    {}, {"box": box.SIMPLE_HEAD, "show_edge": False, "pad_edge": False, "collapse_padding": True},
    {"box": box.SIMPLE_HEAD, "show_edge": False, "padding": 0})


def _text(cell: Cell) -> Text:
    return cell.copy() if isinstance(cell, Text) else Text(cell)


def _longest_word(text: str) -> int:
    return max((cell_len(w) for w in text.split()), default=0)


def _longest_line(text: str) -> int:
    return max((cell_len(line) for line in text.splitlines()), default=0)


def _table(title: Text, caption: Text | None, columns: Sequence[Col], rows: list[list[Text]], widths: list[int],
           style: dict) -> Table:
    t = Table(title=title, caption=caption, **style)
    for col, w in zip(columns, widths, strict=True):
        t.add_column(Text(col.head, no_wrap=False), justify="right" if col.kind == "figure" else "left",
                     width=w, no_wrap=col.kind != "prose", overflow="fold")
    for r in rows:
        t.add_row(*r)
    return t


def _fitted(console: Console, columns: Sequence[Col], rows: list[list[Text]], style: dict) -> list[int] | None:
    """The column widths of the table in `style` at the console's width, or None when it does not
    fit even with every heading wrapped and the prose columns narrowed to their longest words.
    Room to spare goes to the prose columns first, then to the headings (the shortest first), up to
    one line each."""
    lo, text, head = [], [], []
    for i, col in enumerate(columns):
        cells = [r[i].plain for r in rows]
        words = max([_longest_word(col.head), *(_longest_word(c) for c in cells)], default=1)
        whole = max([_longest_line(c) for c in cells], default=0)
        lo.append(max(1, words if col.kind == "prose" else max(words, whole)))
        text.append(max(lo[-1], whole))
        head.append(max(text[-1], cell_len(col.head)))
    probe = _table(Text(""), None, columns, [], lo, style)
    overhead = Measurement.get(console, console.options.update_width(10 ** 6), probe).maximum - sum(lo)
    spare = console.width - overhead - sum(lo)
    if spare < 0:
        return None
    widths = list(lo)
    while spare > 0:                 # the prose columns towards their longest lines
        short = [i for i in range(len(widths)) if widths[i] < text[i]]
        if not short:
            break
        i = max(short, key=lambda k: text[k] - widths[k])
        widths[i] += 1
        spare -= 1
    for i in sorted(range(len(widths)), key=lambda k: head[k] - widths[k]):    # headings on one line
        if 0 < head[i] - widths[i] <= spare:
            spare -= head[i] - widths[i]
            widths[i] = head[i]
    return widths


def show(console: Console, title: str, columns: Sequence[Col | str], rows: Sequence[Sequence[Cell]], *,
         caption: str | None = None, compact: bool = False) -> None:
    """Print the table (plain-text title, caption and headings; cells plain text or rich Text) in
    the first layout of STYLES that fits the console, else stacked. `columns`: a plain heading is
    a figure column."""
    cols = [c if isinstance(c, Col) else Col(c) for c in columns]
    cells = [[_text(c) for c in r] for r in rows]
    for style in STYLES[1 if compact else 0:]:
        widths = _fitted(console, cols, cells, style)
        if widths is not None:
            console.print(_table(Text(title), None if caption is None else Text(caption), cols, cells, widths,
                                 style))
            return
    stacked(console, title, cols, cells, caption)


def stacked(console: Console, title: str, columns: Sequence[Col], rows: list[list[Text]],
            caption: str | None = None) -> None:
    """The title, then per row its first cell (after its heading when that is a figure: `rank 1`)
    and a `heading: value` line per other column, indented under it; a value that does not fit
    beside its heading goes on the next line."""
    console.print(Text(title, style="bold"))
    for r in rows:
        first = columns[0]
        head = Text(f"{first.stacked_head} ") + r[0] if first.kind == "figure" else r[0].copy()
        head.stylize("bold")
        head.overflow = "fold"
        console.print(head)
        indent = len(head.plain) - len(head.plain.lstrip(" ")) + 2
        for col, value in zip(columns[1:], r[1:], strict=True):
            line = Text.assemble(" " * indent + f"{col.stacked_head}: ", value)
            if cell_len(line.plain) <= console.width:
                console.print(line)
            else:
                console.print(Padding(Text(f"{col.stacked_head}:"), (0, 0, 0, indent)))
                value.overflow = "fold"
                console.print(Padding(value, (0, 0, 0, indent + 2)))
    if caption:
        console.print(Text(caption))
