"""A report as data: headings, paragraphs, bullet lists, tables and figures, rendered to Markdown
here and to a self-contained HTML page by :mod:`.html` (the same blocks and table rows for both).

Text is a plain string or a sequence of inline pieces: plain strings, :class:`Code`,
:class:`Link` and :class:`Strong`. Nothing is parsed back from Markdown.

Every string of a block is a value, shown as it is and never read as markup: the escaping rules
at the end of this module, one per format (:func:`md_text`, :func:`md_code`, :func:`md_cell`,
:func:`link_target`, :func:`html_text`, :func:`html_attr`, :func:`csv_cell`, :func:`fits_value`),
are the only way values reach a page (``report.md``, ``report.html``, ``index.*``, the FITS
headers), whoever wrote them (summary.json, config.yaml, folder and controller names).
"""

from __future__ import annotations

import html
import math
import re
import unicodedata
from dataclasses import dataclass
from typing import Any, Optional, Sequence, Union
from urllib.parse import quote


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


def _inline_md(text: Text, cell: bool = False) -> str:
    """``text`` as Markdown, every value through its rule (:func:`md_text`, :func:`md_code`,
    :func:`link_target`); ``cell``: inside a table cell (:func:`md_cell`)."""
    out = []
    for p in pieces(text):
        if isinstance(p, str):
            out.append(md_text(p))
        elif isinstance(p, Code):
            # GFM cannot show ``\|`` inside code in a table cell: such a value is shown as text there.
            out.append(md_text(p.text) if cell and "\\|" in p.text else md_code(p.text))
        elif isinstance(p, Strong):
            out.append(f"**{md_text(p.text)}**")
        elif isinstance(p, Link):
            href = link_target(p.target)
            out.append(md_text(p.text) if href is None else f"[{md_text(p.text)}]({href})")
        else:
            raise TypeError(f"not an inline piece: {p!r}")
    return md_cell("".join(out)) if cell else "".join(out)


def table_markdown(table: Table) -> str:
    """A GitHub-flavoured Markdown table (no trailing newline): one row per row of ``table``, its
    cells as many as the header's, whatever the values (:func:`md_cell`)."""
    lines = ["| " + " | ".join(md_cell(md_text(h)) for h in table.header) + " |", "|" + "---|" * len(table.header)]
    lines += ["| " + " | ".join(_inline_md(c, cell=True) for c in row) + " |" for row in table.rows]
    return "\n".join(lines)


def block_markdown(block: Block) -> str:
    if isinstance(block, Heading):
        return "#" * block.level + " " + md_block_start(_inline_md(block.text))
    if isinstance(block, Paragraph):
        return md_block_start(_inline_md(block.text))
    if isinstance(block, Bullets):
        return "\n".join("* " + md_block_start(_inline_md(item)) for item in block.items)
    if isinstance(block, Table):
        return table_markdown(block)
    if isinstance(block, Figure):
        href = link_target(block.file)
        return md_text(block.title) if href is None else f"![{md_text(block.title)}]({href})"
    raise TypeError(f"not a report block: {block!r}")


def to_markdown(blocks: Sequence[Block]) -> str:
    """The page as Markdown: blocks separated by a blank line, a final newline."""
    return "\n\n".join(block_markdown(b) for b in blocks) + "\n"


def title_of(blocks: Sequence[Block]) -> str:
    """The plain text of the first level-1 heading ("" if none)."""
    return next((plain(b.text) for b in blocks if isinstance(b, Heading) and b.level == 1), "")


# ---- escaping: one rule per format; every page renders values through these ----------------------

#: Characters Markdown reads as inline markup (code, emphasis, strikethrough, links and images).
_MD_MARKUP = re.compile(r"([\\`*~\[\]])")
#: Underscores that may open or close emphasis: all but those inside a word (``train_log``).
_MD_UNDERSCORES = re.compile(r"(?<![A-Za-z0-9_])_+|_+(?![A-Za-z0-9_])")
#: ``<`` that would open raw HTML, an HTML comment or declaration, or an autolink (``<http:...>``).
_MD_HTML_OPEN = re.compile(r"<(?=[A-Za-z/!?])")
#: ``&`` that would start an entity or character reference (``&lt;``, ``&#60;``).
_MD_ENTITY = re.compile(r"&(?=#?[A-Za-z0-9]+;)")
#: A bare URL GitHub would make a link of (``https://``, ``www.``).
_MD_AUTOLINK = re.compile(r"(?<=[A-Za-z0-9])(?=://)|(?<=\bwww)(?=\.)", re.IGNORECASE)
#: What a block's first characters would make of it: a heading, a list, a quote, a thematic break.
_MD_BLOCK_START = re.compile(r"^(\s*)(#|>|[-+=]|\d+(?=[.)]))")


def one_line(text: str) -> str:
    """``text`` with every line break (``\\n``, ``\\r``, and the other ones ``str.splitlines``
    knows) made a space: a value never ends a paragraph, a list item or a table row."""
    return " ".join(str(text).splitlines()) if text else ""


def md_text(text: str) -> str:
    """Plain text for Markdown: renders (CommonMark / GitHub) as exactly ``text`` on one line.

    Guarantees: no raw HTML (a ``<`` that opens a tag, comment or autolink is ``&lt;``; a ``&``
    that starts an entity is ``&amp;``), no link, image, code span, emphasis or strikethrough (``\\``,
    backtick, ``*``, ``~``, ``[``, ``]`` and a ``_`` not inside a word are backslash-escaped; inside
    a word, as in ``train_log``, CommonMark never reads it as emphasis), no bare-URL autolink
    (``\\://``, ``www\\.``), line breaks made spaces. Ordinary words, numbers, ``<``/``&`` between
    spaces, ``(``, ``|`` and ``:`` stay as they are (``|`` is the table cell's: :func:`md_cell`).
    """
    out = _MD_MARKUP.sub(r"\\\1", one_line(text))
    out = _MD_UNDERSCORES.sub(lambda m: "\\_" * len(m.group()), out)
    out = _MD_HTML_OPEN.sub("&lt;", _MD_ENTITY.sub("&amp;", out))
    return _MD_AUTOLINK.sub("\\\\", out)


def md_block_start(markdown: str) -> str:
    """``markdown`` (a rendered paragraph, heading text or list item) with a first ``#``, ``>``,
    ``-``, ``+``, ``=`` or ``1.`` backslash-escaped, so that a value at the start of a block stays
    text (not a heading, quote, list or break)."""
    m = _MD_BLOCK_START.match(markdown)
    if m is None:
        return markdown
    return markdown[:m.start(2)] + ("\\" + m.group(2) if not m.group(2).isdigit() else
                                    m.group(2) + "\\") + markdown[m.end(2):]


def md_code(text: str) -> str:
    """An inline code span showing exactly ``text`` (on one line): fenced by one backtick more
    than its longest run of backticks, padded with a space where it starts or ends with a backtick
    (CommonMark strips one such space each side). Inside it nothing is markup, so ``<``, ``*``
    or ``[`` are shown as typed."""
    body = one_line(text)
    runs = [len(r) for r in re.findall(r"`+", body)]
    fence = "`" * (max(runs, default=0) + 1)
    if not body:
        body = " "
    elif body[0] == "`" or body[-1] == "`" or (body[0] == " " and body[-1] == " " and body.strip()):
        body = f" {body} "
    return f"{fence}{body}{fence}"


def md_cell(markdown: str) -> str:
    """A rendered cell of a GitHub Markdown table: every ``|`` (GFM splits cells on ``|`` even
    inside code spans) written ``\\|``, which GFM shows as ``|``; the row keeps its cells."""
    return markdown.replace("|", "\\|")


def link_target(target: str) -> Optional[str]:
    """The href of a link to ``target``, a relative POSIX path below the page's directory, as
    written in a page (Markdown or HTML), or None when ``target`` is not such a path (absolute,
    ``..``, a ``\\``, a scheme such as ``javascript:``, empty): the caller shows the text alone.
    Percent-encoded (:func:`urllib.parse.quote`, ``/`` kept), so a ``:`` cannot make a scheme and
    no character of it is markup."""
    parts = target.split("/") if isinstance(target, str) else []
    if not target or target.startswith("/") or "\\" in target or any(p in ("", "..") for p in parts[:-1]):
        return None
    if parts[-1] in ("", ".."):
        return None
    return quote(target, safe="/")


def html_text(text: str) -> str:
    """Text for HTML element content (:func:`html.escape`: ``&``, ``<``, ``>``)."""
    return html.escape(str(text), quote=False)


def html_attr(text: str) -> str:
    """Text for a double-quoted HTML attribute value (:func:`html.escape`, quotes included)."""
    return html.escape(str(text), quote=True)


#: The CSV cells spreadsheets run as formulas (OWASP "CSV injection"): text starting with these.
CSV_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def csv_cell(value: Any) -> Any:
    """A cell for :mod:`csv`: numbers (int, float; not bool) stay numbers; None is empty; text
    starting with ``=``, ``+``, ``-``, ``@``, tab or carriage return gets a leading ``'`` (OWASP's
    rule), which spreadsheets show as text instead of running it as a formula. Quoting of commas,
    quotes and line breaks is the :mod:`csv` writer's."""
    if value is None:
        return ""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return value
    text = str(value)
    return "'" + text if text.startswith(CSV_FORMULA_START) else text


def fits_text(text: str) -> str:
    """Text for a FITS header value or comment, which holds printable ASCII only (FITS 4.0,
    Sec. 4.2.1): transliterated by :func:`unicodedata.normalize` ``NFKD`` (``é`` -> ``e``, ``ﬁ``
    -> ``fi``, ``²`` -> ``2``), then every character still outside ASCII dropped (``Ω``, CJK,
    emoji) and every control character (newline, tab) made a space. A quote is astropy's to
    double, a long value its to continue (``CONTINUE`` cards)."""
    ascii_only = unicodedata.normalize("NFKD", str(text)).encode("ascii", "ignore").decode("ascii")
    return "".join(c if " " <= c <= "~" else " " for c in ascii_only)


def fits_value(value: Any) -> Any:
    """A FITS header value: text through :func:`fits_text`; a NaN or infinite number undefined
    (astropy's ``fits.card.UNDEFINED``: a card with an empty value, the FITS convention of an
    undefined value); bools, ints and finite floats as they are."""
    if isinstance(value, str):
        return fits_text(value)
    if isinstance(value, float) and not math.isfinite(value):
        from astropy.io import fits

        return fits.card.UNDEFINED
    return value
