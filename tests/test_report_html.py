"""The HTML reports (``report.html``, ``index.html``) and ``index.csv``: the same tables as the
Markdown, every figure embedded as a PNG data URI, nothing loaded from elsewhere; in a real
headless browser (slow, where Chromium is installed) every image loads."""

from __future__ import annotations

import base64
import contextlib
import csv
import io
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

from po4ncpa_cli.commands import evaluate as ev
from po4ncpa_cli.commands import report as rp
from po4ncpa_cli.config import compose
from po4ncpa_cli.errors import UserError
from po4ncpa_cli.report import markdown as md
from po4ncpa_cli.report.document import (Code, Figure, Heading, Link, Paragraph, Strong, Table, table_markdown,
                                         to_markdown)
from po4ncpa_cli.report.html import PNG_SIGNATURE, png_data_uri, to_html
from po4ncpa_cli.report.paper import PAPER
from tests.test_evaluate import QUICK, make_dummy_run

#: No phase diversity (the slowest controller): the pages, not the controllers, are under test.
FAST = [*QUICK, "evaluate.report=false", "evaluate.controllers=[agent,open_loop,fitting]"]


@pytest.fixture(scope="module")
def reported(tmp_path_factory):
    """SVC and VVC static evaluations of dummy runs (agent fitting + delay; the SVC run with a
    training CSV) under one root, reported by ``po4ncpa report run=<root>``; its printed lines."""
    root = tmp_path_factory.mktemp("html")
    svc = make_dummy_run(root / "svc_static", agent="fitting_delay")
    (svc / "train_log.csv").write_text("episode,frames,mean_reward,mean_strehl,dynamics_loss,wall_time_s\n"
                                       "0,20,-3.0,0.9,1.0,30\n1,40,-2.0,0.95,0.5,60\n")
    vvc = make_dummy_run(root / "vvc_static", "coronagraph=vvc", agent="fitting_delay")
    evals = {name: ev.evaluate_run(run, FAST, log=lambda *a: None) for name, run in (("svc", svc), ("vvc", vvc))}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rp.run(compose("report", [f"run={root}"]))
    return root, evals, out.getvalue().splitlines()


class _Page(HTMLParser):
    """The tables (rows of cell texts, header first), <img> sources, links and tags of a page."""

    def __init__(self, text: str):
        super().__init__(convert_charrefs=True)
        self.tables: list[list[list[str]]] = []
        self.images: list[str] = []
        self.captions: list[str] = []
        self.hrefs: list[str] = []
        self.tags: set[str] = set()
        self.paper_headers = 0
        self._cell = self._caption = None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.add(tag)
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []
            self.paper_headers += tag == "th" and "paper" in (a.get("class") or "").split()
        elif tag == "img":
            self.images.append(a["src"])
        elif tag == "figcaption":
            self._caption = []
        elif tag == "a":
            self.hrefs.append(a["href"])

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self.tables[-1][-1].append("".join(self._cell))
            self._cell = None
        elif tag == "figcaption":
            self.captions.append("".join(self._caption))
            self._caption = None

    def handle_data(self, data):
        for part in (self._cell, self._caption):
            if part is not None:
                part.append(data)


def _md_figures(text: str) -> list[str]:
    return re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)


def test_report_html_has_the_tables_of_report_md(reported):
    root, evals, printed = reported
    eval_dir, summary = evals["svc"]
    page = _Page((eval_dir / "report.html").read_text())
    (table,) = page.tables
    rows = md.comparison_rows(summary)
    assert table[0] == md.COMPARISON_HEADER and table[1:] == rows
    assert [r[0] for r in rows] == ["fitting + delay", "open loop", "fitting"]
    assert table[3][2] == "99.74" and table[2][2] == "98.85"  # the paper's SVC static fitting and open loop
    assert page.paper_headers == 3
    # The same rows in report.md, rendered from the same data.
    assert table_markdown(Table(md.COMPARISON_HEADER, rows)) in (eval_dir / "report.md").read_text()
    assert f"po4ncpa report: {eval_dir / 'report.html'}" in printed


def test_every_image_is_an_embedded_png_and_nothing_is_loaded_from_elsewhere(reported):
    root, evals, _ = reported
    pages = [(d / "report.html", d / "report.md") for d, _ in evals.values()]
    pages.append((root / "index.html", root / "index.md"))
    for html_path, md_path in pages:
        text = html_path.read_text()
        page = _Page(text)
        figures = _md_figures(md_path.read_text())
        assert figures and page.captions == figures, html_path  # one <img> per figure of the Markdown
        for src, name in zip(page.images, page.captions):
            assert src.startswith("data:image/png;base64,"), (html_path, src[:40])
            data = base64.b64decode(src.split(",", 1)[1], validate=True)
            assert data.startswith(PNG_SIGNATURE) and data == (html_path.parent / name).read_bytes(), name
        assert not page.tags & {"script", "link", "iframe", "object", "embed"}, html_path
        assert not re.search(r"(?:src|href)=\"(?:https?:|file:|//)", text), html_path
        assert "url(" not in text


def test_index_html_links_each_report_html_and_index_csv_has_the_numbers(reported):
    root, evals, printed = reported
    page = _Page((root / "index.html").read_text())
    table = page.tables[0]
    assert table[0] == ["experiment", *md.COMPARISON_HEADER]
    assert [r[0] for r in table[1:]] == ["SVC static"] * 3 + ["VVC static"] * 3  # the paper's order
    reports = [h for h in page.hrefs if h.endswith("report.html")]
    assert reports and all((root / h).is_file() for h in reports)
    assert {(root / h).parent.resolve() for h in reports} == {d.resolve() for d, _ in evals.values()}
    assert f"po4ncpa report: {root / 'index.html'}" in printed and f"po4ncpa report: {root / 'index.csv'}" in printed

    with open(root / "index.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert reader.fieldnames == [
        "experiment", "coronagraph", "ncpa_mode", "eval_dir", "controller", "label",
        "strehl_percent", "paper_strehl_percent", "strehl_median_percent", "median_rmse_nm", "rmse_std_nm",
        "paper_median_rmse_nm", "paper_rmse_std_nm", "rmse_min_nm", "rmse_max_nm", "paper_rmse_min_nm",
        "paper_rmse_max_nm"]
    assert len(rows) == 6
    for row in rows:
        eval_dir, summary = evals[row["coronagraph"]]
        assert (root / row["eval_dir"]).resolve() == eval_dir.resolve() and row["ncpa_mode"] == "static"
        ours = summary["controllers"][row["controller"]]
        for key in ("strehl_percent", "strehl_median_percent", "median_rmse_nm", "rmse_std_nm"):
            assert float(row[key]) == ours[key], (row["controller"], key)  # full precision
        paper = PAPER[(row["coronagraph"], "static")][row["controller"]]
        assert row["paper_strehl_percent"] == (str(paper["strehl_percent"]) if "strehl_percent" in paper else "")
        assert row["paper_rmse_min_nm"] == ""  # the paper gives no min / max for static NCPA
    fitting = next(r for r in rows if r["coronagraph"] == "vvc" and r["controller"] == "fitting")
    assert fitting["paper_strehl_percent"] == "99.81" and fitting["label"] == "fitting"


def test_one_set_of_blocks_renders_to_markdown_and_to_escaped_html(tmp_path):
    (tmp_path / "f.png").write_bytes(_tiny_png())
    blocks = [Heading(1, "A < B"), Paragraph(["x ", Code("a&b"), " ", Link("page", "r.md", "r.html"), " ",
                                              Strong("careful")]),
              Table(["name", "paper"], [["one", "1.00"], [[Link("two", "t.md")], "—"]]), Figure("fig <1>", "f.png")]
    assert to_markdown(blocks) == ("# A < B\n\nx `a&b` [page](r.md) **careful**\n\n| name | paper |\n|---|---|\n"
                                   "| one | 1.00 |\n| [two](t.md) | — |\n\n![fig <1>](f.png)\n")
    page = to_html(blocks, tmp_path, "x.md")
    assert "<title>A &lt; B</title>" in page and "<h1>A &lt; B</h1>" in page
    assert '<p>x <code>a&amp;b</code> <a href="r.html">page</a> <strong>careful</strong></p>' in page
    assert '<td class="text"><a href="t.md">two</a></td><td class="paper">—</td>' in page
    assert 'alt="fig &lt;1&gt;"' in page and _Page(page).tables == [[["name", "paper"], ["one", "1.00"], ["two", "—"]]]


def _tiny_png() -> bytes:
    """A 2 x 2 PNG drawn by matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    plt.imsave(buf, [[0.0, 1.0], [1.0, 0.0]], format="png")
    return buf.getvalue()


def test_a_missing_or_broken_figure_is_one_line(tmp_path):
    with pytest.raises(UserError, match=r"gone\.png: no such figure to embed in the HTML report$"):
        png_data_uri(tmp_path / "gone.png")
    (tmp_path / "fake.png").write_text("not a png")
    with pytest.raises(UserError, match=r"fake\.png: not a PNG file, cannot embed it in the HTML report$"):
        png_data_uri(tmp_path / "fake.png")


# ---- in a real browser --------------------------------------------------------------------------

#: Set on <body> once the page has loaded: "<images with naturalWidth > 0>/<images>".
PROBE = ("<script>window.addEventListener('load', () => { const im = [...document.images]; "
         "document.body.setAttribute('data-images-loaded', im.filter(i => i.complete && i.naturalWidth > 0).length "
         "+ '/' + im.length); });</script>")


def _browser() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        if (found := shutil.which(name)) is not None:
            return found
    return None


def _chromium(browser: str, page: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                           "--hide-scrollbars", "--virtual-time-budget=10000", *args, page.as_uri()],
                          capture_output=True, text=True, timeout=120)


def _loaded(browser: str, page: Path) -> tuple[int, int]:
    run = _chromium(browser, page, "--dump-dom")
    m = re.search(r'data-images-loaded="(\d+)/(\d+)"', run.stdout)
    assert m, f"no probe result in the DOM (exit {run.returncode}): {run.stderr[-2000:]}"
    return int(m.group(1)), int(m.group(2))


@pytest.mark.slow
@pytest.mark.skipif(_browser() is None, reason="no headless browser installed (chromium, google-chrome); "
                                               "e.g. apt-get install chromium")
def test_report_html_in_a_headless_browser_loads_every_image(reported, tmp_path):
    import matplotlib.image

    browser = _browser()
    root, evals, _ = reported
    for source in [d / "report.html" for d, _ in evals.values()] + [root / "index.html"]:
        text = source.read_text()
        images = len(_Page(text).images)
        probed = tmp_path / f"{source.parent.name}_{source.name}"  # alone in another directory: self-contained
        probed.write_text(text.replace("</body>", PROBE + "</body>"))
        assert _loaded(browser, probed) == (images, images), source
        shot = tmp_path / f"{probed.stem}.png"
        run = _chromium(browser, probed, "--window-size=1280,2400", f"--screenshot={shot}")
        assert shot.is_file(), run.stderr[-2000:]
        pixels = matplotlib.image.imread(shot)
        assert pixels.shape[:2] == (2400, 1280) and pixels[..., :3].std() > 0.05, source  # a page, not a blank
    # The probe can fail: a page with one broken image reports it.
    broken = tmp_path / "broken.html"
    first = _Page(text).images[0]
    broken.write_text(text.replace(first, "data:image/png;base64,AAAA", 1).replace("</body>", PROBE + "</body>"))
    assert _loaded(browser, broken) == (images - 1, images)
