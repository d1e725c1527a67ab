"""A report as data: headings, paragraphs, bullet lists, tables and figures, rendered to Markdown
here and to a self-contained HTML page by :mod:`.html` (the same blocks and table rows for both).

Text is a plain string or a sequence of inline pieces: plain strings, :class:`Code`,
:class:`Link` and :class:`Strong`. Nothing is parsed back from Markdown.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Union


@dataclass(frozen=True)
class Code:
    """Inline code: a path, a key, a command."""
    text: str


@dataclass(frozen=True)
class Strong:
    """Bold text (a warning)."""
    text: str


@dataclass(frozen=True)
class Link:
    """A relative link; ``html_target`` is where the HTML page links instead (``report.html`` for
    ``report.md``), None for the same target."""
    text: str
    target: str
    html_target: Optional[str] = None


Inline = Union[str, Code, Strong, Link]
#: A plain string, or inline pieces in order.
Text = Union[str, Sequence[Inline]]


@dataclass(frozen=True)
class Heading:
    level: int  # 1: the page's title, 2: a section
    text: Text


@dataclass(frozen=True)
class Paragraph:
    text: Text


@dataclass(frozen=True)
class Bullets:
    items: Sequence[Text]


@dataclass(frozen=True)
class Table:
    """``header``: column titles; ``rows``: one list of cells per row, as many as the header."""
    header: Sequence[str]
    rows: Sequence[Sequence[Text]]


@dataclass(frozen=True)
class Figure:
    """A figure file beside the page (``file``: its name relative to the page's directory)."""
    title: str
    file: str


Block = Union[Heading, Paragraph, Bullets, Table, Figure]


def pieces(text: Text) -> tuple[Inline, ...]:
    """``text`` as a tuple of inline pieces (a plain string is one piece)."""
    return (text,) if isinstance(text, str) else tuple(text)


def plain(text: Text) -> str:
    """``text`` without markup (a link's text, not its target)."""
    return "".join(p if isinstance(p, str) else p.text for p in pieces(text))


def _inline_md(text: Text) -> str:
    out = []
    for p in pieces(text):
        if isinstance(p, str):
            out.append(p)
        elif isinstance(p, Code):
            out.append(f"`{p.text}`")
        elif isinstance(p, Strong):
            out.append(f"**{p.text}**")
        elif isinstance(p, Link):
            out.append(f"[{p.text}]({p.target})")
        else:
            raise TypeError(f"not an inline piece: {p!r}")
    return "".join(out)


def table_markdown(table: Table) -> str:
    """A GitHub-flavoured Markdown table (no trailing newline)."""
    lines = ["| " + " | ".join(table.header) + " |", "|" + "---|" * len(table.header)]
    lines += ["| " + " | ".join(_inline_md(c) for c in row) + " |" for row in table.rows]
    return "\n".join(lines)


def block_markdown(block: Block) -> str:
    if isinstance(block, Heading):
        return "#" * block.level + " " + _inline_md(block.text)
    if isinstance(block, Paragraph):
        return _inline_md(block.text)
    if isinstance(block, Bullets):
        return "\n".join("* " + _inline_md(item) for item in block.items)
    if isinstance(block, Table):
        return table_markdown(block)
    if isinstance(block, Figure):
        return f"![{block.title}]({block.file})"
    raise TypeError(f"not a report block: {block!r}")


def to_markdown(blocks: Sequence[Block]) -> str:
    """The page as Markdown: blocks separated by a blank line, a final newline."""
    return "\n\n".join(block_markdown(b) for b in blocks) + "\n"


def title_of(blocks: Sequence[Block]) -> str:
    """The plain text of the first level-1 heading ("" if none)."""
    return next((plain(b.text) for b in blocks if isinstance(b, Heading) and b.level == 1), "")
