"""Self-contained HTML pages of the reports (``report.html`` beside ``report.md``, ``index.html``
beside ``index.md``): the same blocks (:mod:`.document`) as the Markdown, the figures embedded as
base64 PNG data URIs and the style inline, so that one file can be mailed or archived alone.
Columns headed ``paper`` (the paper's figures, :mod:`.paper`) are shaded beside ours.
"""

from __future__ import annotations

import base64
from pathlib import Path
from typing import Sequence

from ..errors import UserError
from ..io.provenance import software_version
from ..io.files import write_text_atomic
from .document import (Block, Bullets, Code, Figure, Heading, Link, Paragraph, Strong, Table, Text, html_attr,
                       html_text, link_target, pieces, plain, title_of)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 75em; margin: 1.5em auto;
       padding: 0 1em; color: #1b1b1b; line-height: 1.45; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 1.8em; border-bottom: 1px solid #ddd; }
code { background: #f3f3f3; padding: 0 0.25em; border-radius: 3px; font-size: 0.92em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.93em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #eee; text-align: center; } td.text { text-align: left; }
th.paper, td.paper { background: #fff4dc; color: #5a4000; }
figure { margin: 1em 0; } figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.9em; }
footer { margin-top: 3em; color: #777; font-size: 0.85em; }
""".strip()


def _inline(text: Text) -> str:
    """``text`` as HTML: values escaped (:func:`~.document.html_text`); a link only to a relative
    path below the page (:func:`~.document.link_target`), else its text alone."""
    out = []
    for p in pieces(text):
        if isinstance(p, str):
            out.append(html_text(p))
        elif isinstance(p, Code):
            out.append(f"<code>{html_text(p.text)}</code>")
        elif isinstance(p, Strong):
            out.append(f"<strong>{html_text(p.text)}</strong>")
        elif isinstance(p, Link):
            href = link_target(p.html_target if p.html_target is not None else p.target)
            out.append(html_text(p.text) if href is None else f'<a href="{html_attr(href)}">{html_text(p.text)}</a>')
        else:
            raise TypeError(f"not an inline piece: {p!r}")
    return "".join(out)


def png_data_uri(path: Path) -> str:
    """``data:image/png;base64,...`` of a PNG file; a missing or non-PNG file is a UserError."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such figure to embed in the HTML report")
    data = path.read_bytes()
    if not data.startswith(PNG_SIGNATURE):
        raise UserError(f"{path}: not a PNG file, cannot embed it in the HTML report")
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def table_html(table: Table) -> str:
    """A table; columns headed ``paper`` get class ``paper`` (shaded), cells of words class ``text``
    (left-aligned; numbers stay right-aligned)."""
    paper = [h == "paper" for h in table.header]

    def th(h: str, k: int) -> str:
        if paper[k]:
            return f'<th class="paper" title="Taskin et al. 2026, Sec. 3">{html_text(h)}</th>'
        return f"<th>{html_text(h)}</th>"

    def td(c: Text, k: int) -> str:
        classes = (["paper"] if paper[k] else []) + (["text"] if plain(c)[:1].isalpha() else [])
        attr = f' class="{" ".join(classes)}"' if classes else ""
        return f"<td{attr}>{_inline(c)}</td>"

    head = "".join(th(h, k) for k, h in enumerate(table.header))
    body = "\n".join("<tr>" + "".join(td(c, k) for k, c in enumerate(row)) + "</tr>" for row in table.rows)
    return f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody>\n</table>"


def block_html(block: Block, base_dir: Path) -> str:
    if isinstance(block, Heading):
        return f"<h{block.level}>{_inline(block.text)}</h{block.level}>"
    if isinstance(block, Paragraph):
        return f"<p>{_inline(block.text)}</p>"
    if isinstance(block, Bullets):
        return "<ul>\n" + "\n".join(f"<li>{_inline(item)}</li>" for item in block.items) + "\n</ul>"
    if isinstance(block, Table):
        return table_html(block)
    if isinstance(block, Figure):
        if link_target(block.file) is None:  # not a file below the page: its title alone, as in the Markdown
            return f"<p>{html_text(block.title)}</p>"
        return (f'<figure><img src="{png_data_uri(Path(base_dir) / block.file)}" alt="{html_attr(block.title)}">'
                f"<figcaption>{html_text(block.file)}</figcaption></figure>")
    raise TypeError(f"not a report block: {block!r}")


def to_html(blocks: Sequence[Block], base_dir: Path, markdown_twin: str) -> str:
    """One self-contained page of ``blocks``; figures are read from ``base_dir``;
    ``markdown_twin``: the name of the Markdown file with the same content (linked in the footer)."""
    body = "\n".join(block_html(b, base_dir) for b in blocks)
    version = software_version()
    return "\n".join([
        "<!DOCTYPE html>",
        '<html lang="en">',
        "<head>",
        '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f'<meta name="generator" content="po4ncpa {html_attr(version)}">',
        f"<title>{html_text(title_of(blocks))}</title>",
        f"<style>\n{STYLE}\n</style>",
        "</head>",
        "<body>",
        body,
        f'<footer>Written by po4ncpa {html_text(version)}; the same report as Markdown: '
        f'<a href="{html_attr(markdown_twin)}">{html_text(markdown_twin)}</a>.</footer>',
        "</body>",
        "</html>",
        "",
    ])


def write_html(path: Path, blocks: Sequence[Block], markdown_twin: str) -> Path:
    """Write ``to_html(blocks)`` atomically at ``path`` (figures read from its directory)."""
    path = Path(path)
    return write_text_atomic(path, to_html(blocks, path.parent, markdown_twin))
