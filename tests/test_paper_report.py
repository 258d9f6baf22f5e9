"""`nctf report --out DIR`: one document with the paper's tables and figures beside ours,
from the committed experiment results and analysis; the committed analysis is what the
code computes today."""

from __future__ import annotations

import argparse
import json
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from controller.study import analysis_data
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


# -- the committed analysis against what the code computes now ------------------------------------
# The poles come from np.roots of a 6th-order characteristic polynomial whose roots
# cluster near z = 1 (integrators, the DOB pair with damping 1.001, derivative-filter
# poles). A root of multiplicity m moves by about (coefficient error)^(1/m), so a few
# ulps of difference in the coefficients (LAPACK/BLAS order, numpy version) move
# max abs(z) by up to ~1e-7: comparing poles at abs=1e-9 fails on a new machine (issue
# 9: pddo-a mass x2 differed by 1.0e-8) and says nothing. Two checks instead:
#
# - the polynomial: np.roots (companion-matrix eigenvalues) is backward stable, so the
#   committed poles are the exact roots of a polynomial within O(n eps) ~ 1e-15
#   (relative to the largest coefficient) of the one that produced them. np.poly of the
#   committed poles must agree with today's monic polynomial to COEFF_REL_TOL = 1e-12:
#   three orders above that bound (seen: 5e-15), four below what a 0.1 % change of one
#   gain gives (3e-8, test below);
# - max abs(z), with a tolerance measured for each row: ten times the largest change of
#   max abs(z) when the coefficients are perturbed by 4 ulps (never below 1e-10).
# The bandwidth (a -3 dB crossing on a smooth magnitude curve) agrees to rel 1e-6.
COEFF_REL_TOL = 1e-12
ULP_PERTURBATION = 4 * float(np.finfo(float).eps)


def root_tolerance(char_poly: np.ndarray, draws: int = 16) -> float:
    rng = np.random.default_rng(1)
    c = np.asarray(char_poly, dtype=float)
    m0 = float(np.max(np.abs(np.roots(c))))
    spread = max(abs(float(np.max(np.abs(np.roots(c * (1.0 + ULP_PERTURBATION * rng.standard_normal(c.size)))))) - m0)
                 for _ in range(draws))
    return max(10.0 * spread, 1e-10)


def coefficient_error(char_poly: np.ndarray, committed_row: dict) -> float:
    """max |np.poly(committed poles) - monic(char_poly)| / max |coefficient|."""
    c = np.asarray(char_poly, dtype=float)
    c = c / c[0]
    roots = np.array([p["re"] + 1j * p["im"] for p in committed_row["poles"]])
    return float(np.max(np.abs(np.poly(roots).real - c)) / np.max(np.abs(c)))


def analysis_mismatches(design, pddo, committed: list[dict]) -> list[str]:
    """Rows that differ from the committed ones beyond the tolerances above (empty: the
    committed analysis is current)."""
    now = analysis_data.pole_data(design, pddo)
    assert [(r["label"], r["condition"]) for r in now] == [(r["label"], r["condition"]) for r in committed]
    bad = []
    for a, b in zip(now, committed):
        where = f"{a['label']} {a['condition']}"
        lp = analysis_data.make_loop(design, pddo, a["law"], a["n"], a["condition"])
        err = coefficient_error(lp.char_poly, b)
        if err > COEFF_REL_TOL:
            bad.append(f"{where}: characteristic polynomial differs by {err:.1e} (tolerance {COEFF_REL_TOL:.0e})")
        tol = root_tolerance(lp.char_poly)
        if abs(a["max_abs_pole"] - b["max_abs_pole"]) > tol:
            bad.append(f"{where}: max abs(z) {a['max_abs_pole']!r} vs committed {b['max_abs_pole']!r} "
                       f"(tolerance {tol:.1e})")
        if (a["bandwidth_rad_per_s"] or 0.0) != pytest.approx(b["bandwidth_rad_per_s"] or 0.0, rel=1e-6):
            bad.append(f"{where}: bandwidth {a['bandwidth_rad_per_s']} vs committed {b['bandwidth_rad_per_s']}")
    return bad


@pytest.fixture(scope="module")
def committed_poles() -> list[dict]:
    return json.loads((REPO / "docs" / "analysis" / "poles.json").read_text())["data"]


def test_committed_analysis_is_current(committed_poles):
    """docs/analysis/poles.json is what `nctf analyze --out docs/analysis` computes now."""
    from controller.laws.pddo import load_pddo_all
    design, _ = analyze._design(None)
    assert analysis_mismatches(design, load_pddo_all(), committed_poles) == []


def test_the_tolerances_catch_a_real_change(committed_poles):
    """A PDDO-A gain 0.1 % higher, or the NCTF natural frequency 0.1 % higher, is a
    mismatch in the polynomial of every row of that law and of no other."""
    import dataclasses

    from controller.laws.pddo import load_pddo_all
    design, _ = analyze._design(None)
    pddo = load_pddo_all()
    for gain in ("kp_a_per_m", "kd_a_s_per_m"):
        p_a = dataclasses.replace(pddo["pddo-a"], **{gain: getattr(pddo["pddo-a"], gain) * 1.001})
        bad = [b for b in analysis_mismatches(design, dict(pddo, **{"pddo-a": p_a}), committed_poles)
               if "polynomial" in b]
        assert sorted(b.split(":")[0] for b in bad) == ["pddo-a default", "pddo-a friction_x4", "pddo-a mass_x2"], bad
    bad = [b for b in analysis_mismatches(design.with_wn(design.wn_rad_per_s * 1.001), pddo, committed_poles)
           if "polynomial" in b]
    assert {b.split(":")[0].rsplit(" ", 1)[0] for b in bad} == {"cm", "ar-cm n=1", "ar-cm n=2", "ar-cm n=3"}, bad
    assert len(bad) == 12, bad


def test_without_analysis_dir_the_report_runs_the_analysis(tmp_path):
    out = tmp_path / "rep"
    assert _run(["--out", str(out)]) == 0
    assert (out / "analysis" / "poles.json").is_file() and (out / "analysis" / "agreement.png").is_file()
    text = (out / "report.md").read_text()
    assert "## What the analysis says about the paper's choices" in text
    assert "(figure not available)" not in text
