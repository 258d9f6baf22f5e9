"""The report's HTML (tools/report_html.py) is markdown-it-py's rendering: tables and
figures are there, every link of the table of contents has its heading, and the
committed docs/report/report.html is what the library makes of docs/report/report.md."""

from __future__ import annotations

import re
from pathlib import Path

from markdown_it import MarkdownIt
from mdit_py_plugins.anchors import anchors_plugin

from tools import report_html

ROOT = Path(__file__).resolve().parents[1]

MD = """# A report

Contents:

- [Table 1: the stage](#table-1-the-stage)

## Table 1: the stage

| parameter | paper | ours |
|---|---|---|
| mass, kg | 10.5 | 10.5 |

![step response (Fig. 5)](figures/step.png)

Text with `code`, **bold** and <b>no raw html</b>.
"""


def _library(md: str) -> str:
    """markdown-it-py's own rendering (tools/report_html adds a caption after each image)."""
    return MarkdownIt("commonmark", {"html": False, "xhtmlOut": False}).enable("table").use(anchors_plugin, max_level=6).render(md)


def test_tables_figures_and_anchors(tmp_path: Path) -> None:
    src = tmp_path / "r.md"
    src.write_text(MD)
    html = report_html.write_html(src).read_text()
    assert html.startswith("<!DOCTYPE html>") and "<title>A report</title>" in html
    img = '<img src="figures/step.png" alt="step response (Fig. 5)">'
    assert img in _library(MD)
    assert _library(MD).replace(img, img + '<br><span class="caption">step response (Fig. 5)</span>') in html
    assert "<table>" in html and "<td>10.5</td>" in html
    assert '<h2 id="table-1-the-stage">' in html and 'href="#table-1-the-stage"' in html
    assert "&lt;b&gt;" in html                      # raw HTML is escaped
    assert report_html.slug("Table 1: the stage") == "table-1-the-stage"


def test_committed_report_html_is_the_library_rendering() -> None:
    md = (ROOT / "docs" / "report" / "report.md").read_text()
    html = (ROOT / "docs" / "report" / "report.html").read_text()
    assert html == report_html.render(md, "AR-CM NCTF on the emulated stage, read beside the paper")
    assert html.count("<table>") >= 7 and "<img" in html
    ids = set(re.findall(r' id="([^"]+)"', html))
    links = re.findall(r'href="#([^"]+)"', html)
    assert links and all(link in ids for link in links)
