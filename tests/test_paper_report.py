"""`nctf report --out DIR`: one document with the paper's tables and figures beside ours,
from the committed experiment results and analysis; the committed analysis is what the
code computes today."""

from __future__ import annotations

import argparse
import json
import re
from html.parser import HTMLParser
from pathlib import Path

import pytest

from tools import analyze, paper_report

REPO = Path(__file__).resolve().parents[1]


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    paper_report.add_arguments(parser)
    return paper_report.run(parser.parse_args(argv))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert _run(["--out", str(out), "--analysis", str(REPO / "docs" / "analysis")]) == 0
    return out, (out / "report.md").read_text()


def test_every_section_of_the_paper_is_there(report):
    _, text = report
    for heading in ("## Summary", "## Table 1", "## Table 2", "## Fig. 3a", "## Figs. 3b/3c", "## Section 3.3",
                    "## The linear analysis against the nonlinear simulation", "## Figs. 4a/4b", "## Fig. 4c",
                    "## What the analysis says about the paper's choices", "## Tables 3, 4", "## Tables 5-7",
                    "## The paper's claims, checked"):
        assert heading in text, heading
    # every section about a paper table or figure states its difference
    sections = re.split(r"^## ", text, flags=re.M)[2:]
    for sec in sections:
        if sec.startswith(("Table", "Fig", "Section 3.3")):
            assert "Difference" in sec or "differences" in sec.lower(), sec.splitlines()[0]


def test_figures_exist_and_html_is_well_formed(report):
    out, text = report
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert len(links) >= 19          # Figs. 3a, 3b/3c, 4a-4c, 5-8 (12), chart, agreement, linear steps
    for rel in links:
        assert (out / rel).stat().st_size > 10_000, rel
    html = (out / "report.html").read_text()
    assert html.count("<img ") == len(links)
    assert html.count("<table") == text.count("\n|---")

    class Balanced(HTMLParser):
        void = {"img", "meta", "br", "hr", "link"}

        def __init__(self):
            super().__init__()
            self.stack = []

        def handle_starttag(self, tag, attrs):
            if tag not in self.void:
                self.stack.append(tag)

        def handle_endtag(self, tag):
            assert self.stack and self.stack.pop() == tag, tag

    p = Balanced()
    p.feed(html)
    assert p.stack == []


def test_paper_numbers_stand_beside_ours(report):
    _, text = report
    results = json.loads((REPO / "docs" / "results" / "results.json").read_text())["results"]
    ours = sum(results["positioning"]["mass_x2"]["step_1mm"]["cm"]["os_pct"]) / 5
    assert f"{ours:.3g} (42.7)" in text                 # Table 3: CM overshoot at mass x2, ours (paper)
    assert "| sine 50 um, 1 Hz | AR-CM |" in text and "| 1.13 |" in text   # Table 5: the paper's 1.132 um


def test_statements_on_the_papers_choices_follow_the_analysis(report):
    _, text = report
    stab = json.loads((REPO / "docs" / "analysis" / "stability.json").read_text())["data"]["boundary"]
    choices = text.split("## What the analysis says about the paper's choices")[1].split("\n## ")[0]
    assert f"{stab['beta_t x1, cm']['min_zeta_at_design_wn_t']:.3f}" in choices
    assert f"{stab['beta_t x1, ar-cm n=3']['min_zeta_at_design_wn_t']:.3f}" in choices
    assert "CM is unstable" in choices
    for topic in ("**beta = 110", "**zeta = 0.565, wn T = 0.0183**", "**n = 3**", "**PDDO gains**"):
        assert topic in choices


def test_missing_results_and_analysis_are_named(tmp_path, capsys):
    assert _run(["--out", str(tmp_path / "r"), "--results", str(tmp_path)]) == 2
    assert "results.json" in capsys.readouterr().err
    assert _run(["--out", str(tmp_path / "r"), "--analysis", str(tmp_path)]) == 2
    assert "poles.json" in capsys.readouterr().err


def test_committed_analysis_is_current():
    """docs/analysis/poles.json is what `nctf analyze --out docs/analysis` computes now."""
    committed = json.loads((REPO / "docs" / "analysis" / "poles.json").read_text())["data"]
    design, _ = analyze._design(None)
    from controller.laws.pddo import load_pddo_all
    now = analyze.pole_data(design, load_pddo_all())
    assert [(r["label"], r["condition"]) for r in now] == [(r["label"], r["condition"]) for r in committed]
    for a, b in zip(now, committed):
        assert a["max_abs_pole"] == pytest.approx(b["max_abs_pole"], abs=1e-9), a["label"]
        assert (a["bandwidth_rad_per_s"] or 0.0) == pytest.approx(b["bandwidth_rad_per_s"] or 0.0, rel=1e-6)


def test_without_analysis_dir_the_report_runs_the_analysis(tmp_path):
    out = tmp_path / "rep"
    assert _run(["--out", str(out)]) == 0
    assert (out / "analysis" / "poles.json").is_file() and (out / "analysis" / "agreement.png").is_file()
    text = (out / "report.md").read_text()
    assert "## What the analysis says about the paper's choices" in text
    assert "(figure not available)" not in text
