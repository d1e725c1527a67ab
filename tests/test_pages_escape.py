"""Every page shows values, never runs them (issue 34, item 4): ``report.md``, ``report.html``,
``index.md``, ``index.html``, ``index.csv`` and the FITS headers of evaluations whose
``summary.json`` and folder names carry HTML, Markdown, formulas, non-ASCII text and NaN; and a
folder tree too deep to walk is one line. Each runs the real console script in-process."""

from __future__ import annotations

import csv
import html
import json
import os
import re
import shutil
import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote

import pytest

from tests.conftest import evaluated_template

from po4ncpa_cli.report.document import (Code, Link, Paragraph, Table, csv_cell, fits_value, link_target, md_code,
                                         md_text, table_markdown, to_markdown)
from po4ncpa_cli.report.walk import MAX_DEPTH

TINY = ["telescope=tiny", "dm.n_modes=5", "camera.noise=false"]
#: Raw HTML, an event handler, a remote image, a javascript: link and a bare URL, in one value.
HOSTILE = ("<script>alert(1)</script><img src=x onerror=alert(2)> ![p](https://evil.example/p.png) "
           "[l](javascript:alert(3)) <https://evil.example> https://evil.example/x &lt;b&gt;")
#: A controller name that tries to end its table cell, its code span and the row.
BREAKER = "fit | ` <img src=x onerror=alert(4)> ``"


def evaluated_run(where: Path, edit=None) -> Path:
    """A copy of the template run at ``where`` (its parents made); ``edit(summary)`` changes its
    summary.json in place. The eval directory."""
    where.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(evaluated_template("[open_loop,fitting]"), where)
    (eval_dir,) = (where / "eval").iterdir()
    if edit is not None:
        path = eval_dir / "summary.json"
        summary = json.loads(path.read_text())
        edit(summary)
        path.write_text(json.dumps(summary))
    return eval_dir


def rename_controller(summary: dict, old: str, new: str) -> None:
    summary["controllers"][new] = summary["controllers"].pop(old)
    summary["files"][new] = summary["files"].pop(old)
    summary["controller_order"] = [new if n == old else n for n in summary["controller_order"]]


def hostile(summary: dict) -> None:
    """HTML, Markdown and link values wherever the report shows a text of summary.json."""
    summary["run"] = f"{summary['run']}/``{HOSTILE}"
    summary["checkpoint"] = f"ck`pt | {HOSTILE}"
    summary["config"]["telescope"]["name"] = f"# {HOSTILE} | x"
    summary["config"]["sim"]["engine"] = "hcipy`</code><script>alert(5)</script>"


def hostile_analysis(eval_dir: Path) -> None:
    """An ``analysis.json`` (read by the report as it is) whose controller name is :data:`BREAKER`."""
    row = {"step_gain_median": 1.0, "step_gain_min": 0.9, "step_gain_max": 1.1, "step_sign_right": 5, "step_cases": 5,
           "step_settle_median": 2, "step_never_settled": 0, "fixed_offset_noll": [4], "crossing_hz": None}
    (eval_dir / "analysis.json").write_text(json.dumps({"controllers": {BREAKER: row, "open_loop": row},
                                                        "noll_indices": [4], "mean_error_nm": [-3.0]}))


def report(target: Path, capfd) -> tuple[int, str]:
    """``po4ncpa report run=<target>`` in-process: its exit code and stderr."""
    from po4ncpa_cli.cli import main

    argv = sys.argv[:]
    capfd.readouterr()
    try:
        main(["report", f"run={target}"])
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = argv
    return code, capfd.readouterr().err


class _Html(HTMLParser):
    """Tags (with attributes) and table rows (cell counts) of an HTML page."""

    def __init__(self, text: str):
        super().__init__(convert_charrefs=True)
        self.tags: list[tuple[str, dict]] = []
        self.rows: list[int] = []
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        if tag == "tr":
            self.rows.append(0)
        elif tag in ("td", "th"):
            self.rows[-1] += 1


def _md_html(markdown: str) -> str:
    """``markdown`` rendered as CommonMark with GFM tables (raw HTML on, as GitHub passes some)."""
    markdown_it = pytest.importorskip("markdown_it")
    return markdown_it.MarkdownIt("commonmark").enable("table").render(markdown)


def assert_inert(page: str, where: str) -> None:
    """No script, no event handler, no image but a local file or an embedded PNG, no link to a
    scheme or outside the page's folder."""
    for tag, attrs in _Html(page).tags:
        assert tag not in ("script", "iframe", "object", "embed", "link"), (where, tag)
        assert not any(k.startswith("on") for k in attrs), (where, tag, attrs)
        for key in ("src", "href"):
            value = attrs.get(key)
            if value is None:
                continue
            assert value.startswith("data:image/png;base64,") or link_target(value) is not None, (where, value)
            assert not re.match(r"[A-Za-z][A-Za-z0-9+.-]*:", value) or value.startswith("data:image/png"), where


@pytest.fixture(scope="module")
def hostile_root(tmp_path_factory):
    """Two evaluated runs in folders named ``javascript:alert(1)`` and ``=1+2`` (its evaluation
    ``@SUM(A1)``), with hostile values; reported by ``po4ncpa report run=<root>``."""
    root = tmp_path_factory.mktemp("hostile")
    first = evaluated_run(root / "javascript:alert(1)" / "run", hostile)
    hostile_analysis(first)
    second = evaluated_run(root / "=1+2" / "run")
    second = second.rename(second.parent / "@SUM(A1)")
    return root, [first, second]


def test_report_and_index_show_hostile_values_as_text(hostile_root, capfd):
    root, evals = hostile_root
    code, err = report(root, capfd)
    assert code == 0 and "Traceback" not in err, err
    pages = [root / "index.md", root / "index.html"] + [e / n for e in evals for n in ("report.md", "report.html")]
    for path in pages:
        text = path.read_text()
        assert_inert(_md_html(text) if path.suffix == ".md" else text, str(path))
    for path in (root / "index.md", evals[0] / "report.md"):
        text = path.read_text()
        outside_code = re.sub(r"(?<!`)(`+)(?!`).*?(?<!`)\1(?!`)", "", text)  # code spans show < as typed: inert
        assert not re.search(r"<(script|img|https?:)", outside_code)
        assert not re.search(r"(?<!\\)\]\((javascript|https?):", outside_code)  # \](...) is text
        assert "https://evil" not in outside_code  # no bare URL GitHub would make a link of
    index_html = (root / "index.html").read_text()
    hrefs = [a["href"] for t, a in _Html(index_html).tags if t == "a" and a["href"].endswith("report.html")]
    assert len(hrefs) == 6 and all((root / unquote(h)).is_file() for h in hrefs), hrefs  # relative, and they resolve
    assert "javascript%3Aalert%281%29/run/eval/" in index_html and 'href="javascript:' not in index_html


def test_a_backtick_or_a_pipe_in_a_value_cannot_break_out(hostile_root, capfd):
    root, evals = hostile_root
    report(evals[0], capfd)
    text = (evals[0] / "report.md").read_text()
    rendered = _md_html(text)
    page = _Html(rendered)
    # The comparison (header + 2 controllers, 8 cells) and the analysis (header + 2, 7 cells): no row broken.
    assert page.rows == [8] * 3 + [7] * 3, page.rows
    # The controller's name comes back whole from its cell, the run's whole from its code span.
    cells = [html.unescape(re.sub(r"<[^>]+>", "", c)) for c in re.findall(r"<td[^>]*>(.*?)</td>", rendered)]
    assert BREAKER in cells
    codes = [html.unescape(c) for c in re.findall(r"<code>(.*?)</code>", rendered)]
    summary = json.loads((evals[0] / "summary.json").read_text())
    assert summary["run"] in codes and summary["checkpoint"] in codes and summary["config"]["sim"]["engine"] in codes


def test_index_csv_quotes_cells_that_spreadsheets_run(hostile_root, capfd):
    root, evals = hostile_root
    report(root, capfd)
    with open(root / "index.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    for row in rows:
        for key, cell in row.items():
            assert not cell.startswith(("=", "+", "-", "@", "\t", "\r")), (key, cell)
    assert sum(r["eval_dir"] == "'=1+2/run/eval/@SUM(A1)" for r in rows) == 2
    assert all(float(r["strehl_percent"]) > 0 for r in rows)  # numbers stay numbers
    assert csv_cell(-1.5) == -1.5 and csv_cell("-1.5") == "'-1.5"


def _verified_fits(eval_dir: Path) -> list:
    from astropy.io import fits

    headers = []
    for path in sorted((eval_dir / "fits").glob("*.fits")):
        with fits.open(path) as hdul:
            hdul.verify("exception")
            headers.append(hdul[0].header.copy())
    assert len(headers) == 4
    return headers


def test_non_ascii_and_line_breaks_in_fits_headers_are_transliterated(tmp_path, capfd):
    name = "Télescope\nde l’ESO ﬁn"
    eval_dir = evaluated_run(tmp_path / "run", lambda s: s["config"]["telescope"].update(name=name))
    code, err = report(eval_dir, capfd)
    assert code == 0 and (eval_dir / "report.md").is_file(), err
    assert {h["TELCONF"] for h in _verified_fits(eval_dir)} == {"Telescope de lESO fin"}
    assert err.strip() == (f"po4ncpa: note: {eval_dir / 'fits'}: FITS headers hold printable ASCII and finite "
                           f"numbers only: TELCONF {name!r} as 'Telescope de lESO fin'")
    assert "Télescope de l’ESO ﬁn pupil" in (eval_dir / "report.md").read_text()  # the page shows it as it is


def test_nan_in_an_episode_file_is_an_undefined_fits_value(tmp_path, capfd):
    """Numbers of summary.json are finite (its reader refuses others); an episode file's attributes
    (LAMBDAD here) may still be NaN or infinite."""
    import h5py

    eval_dir = evaluated_run(tmp_path / "run")
    with h5py.File(eval_dir / "episodes_fitting.h5", "r+") as f:
        f.attrs["lambda_over_d_mas"] = float("nan")
    code, err = report(eval_dir, capfd)
    assert code == 0 and (eval_dir / "report.md").is_file(), err
    headers = {h["CONTROL"]: h for h in _verified_fits(eval_dir)}
    assert headers["fitting"]["LAMBDAD"] is None  # astropy reads an undefined value as None
    assert "LAMBDAD =  /" in headers["fitting"].tostring()
    assert headers["open_loop"]["LAMBDAD"] > 0
    assert err.strip() == (f"po4ncpa: note: {eval_dir / 'fits'}: FITS headers hold printable ASCII and finite "
                           "numbers only: LAMBDAD nan as undefined")


def test_a_folder_tree_too_deep_to_walk_is_one_line(tmp_path, capfd):
    evaluated_run(tmp_path / "runs" / "shallow" / "run")
    levels = [str(tmp_path / "runs" / "a")]
    for _ in range(1099):  # 1100 levels: Path.rglob met RecursionError at about 1000 (so would mkdir(parents=True))
        levels.append(levels[-1] + "/a")
    for level in levels:
        os.mkdir(level)
    code, err = report(tmp_path / "runs", capfd)
    for level in reversed(levels):  # shutil.rmtree recurses too
        os.rmdir(level)
    first = tmp_path / "runs" / Path(*["a"] * (MAX_DEPTH + 1))
    assert code == 2 and "Traceback" not in err
    assert err.strip() == (f"po4ncpa: error: run={tmp_path / 'runs'}: folders nest more than {MAX_DEPTH} levels "
                           f"below it (first: {first}); name a folder nearer the runs")
    assert report(tmp_path / "runs", capfd)[0] == 0 and (tmp_path / "runs" / "index.md").is_file()


# ---- the rules alone -------------------------------------------------------------------------------
def test_markdown_rules_keep_ordinary_text_and_escape_markup():
    assert md_text("fitting + delay: 3 episodes (60 frames), A < B, a & b") == \
        "fitting + delay: 3 episodes (60 frames), A < B, a & b"
    assert md_text("<b>&amp;[x](y) *z* a`b\nc") == "&lt;b>&amp;amp;\\[x\\](y) \\*z\\* a\\`b c"
    assert md_code("a`b``c") == "```a`b``c```" and md_code("`x") == "`` `x ``"
    md = to_markdown([Paragraph(["# ", Code("x"), " ", Link("t", "javascript:alert(1)")]),
                      Table(["a | b", "c"], [["1 | 2", [Code("p|q")]]])])
    assert md == "\\# `x` [t](javascript%3Aalert%281%29)\n\n| a \\| b | c |\n|---|---|\n| 1 \\| 2 | `p\\|q` |\n"
    assert table_markdown(Table(["x"], [["`\\|`"]])).count("\n") == 2


def test_link_csv_and_fits_rules():
    assert link_target("svc/run/eval/t/report.md") == "svc/run/eval/t/report.md"
    assert link_target("javascript:alert(1)/r.md") == "javascript%3Aalert%281%29/r.md"
    assert [link_target(t) for t in ("/etc/passwd", "../up.md", "a/../../b", "", "a\\b", "x/")] == [None] * 6
    assert [csv_cell(v) for v in ("=1", "+1", "-1", "@A", "\tx", "\rx", "ok", -1.5, 2, None)] == \
        ["'=1", "'+1", "'-1", "'@A", "'\tx", "'\rx", "ok", -1.5, 2, ""]
    from astropy.io import fits

    assert fits_value("Télescope\nΩ") == "Telescope " and fits_value(float("inf")) is fits.card.UNDEFINED
    assert fits_value(1.5) == 1.5 and fits_value(True) is True
