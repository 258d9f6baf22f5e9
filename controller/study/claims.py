"""The paper's claims (C1-C8) checked on the results of `nctf experiment`
(results[experiment][condition][input][controller][metric] = values by rep), with the
accessors and names the report's tables share. Numbers only: no files but the paper's
committed values (controller/data/paper-results.toml)."""

from __future__ import annotations

import math
from importlib.resources import files
from pathlib import Path

import numpy as np

from controller.study.experiments import FF_CONTROLLERS, PAPER_CONTROLLERS
from sim_backend.params import CONDITIONS as STAGE_CONDITIONS

CONTROLLERS = PAPER_CONTROLLERS   # the paper's four (the claims are about these)
ALL_CONTROLLERS = CONTROLLERS + FF_CONTROLLERS   # + beyond the paper: with the feedforward
LABEL = {"ar-cm": "AR-CM", "cm": "CM", "pddo-a": "PDDO-A", "pddo-b": "PDDO-B",
         "ar-cm+ff": "AR-CM+FF*", "pddo-b+ff": "PDDO-B+FF*"}
CONDITIONS = tuple(STAGE_CONDITIONS)      # section 4's conditions, sim_backend.params
COND_LABEL = {"default": "default", "mass_x2": "mass x2", "friction_x4": "friction x4"}
STEPS = ("step_1mm", "step_5mm")
SINES = ("sine_1mm_0p5hz", "sine_50um_1hz")
INPUT_LABEL = {"step_1mm": "1 mm step", "step_5mm": "5 mm step", "step_0p1mm": "0.1 mm step",
               "sine_1mm_0p5hz": "sine 1 mm, 0.5 Hz", "sine_50um_1hz": "sine 50 um, 1 Hz",
               "sine_1mm_1hz": "sine 1 mm, 1 Hz"}
LAMBDA_STEP, LAMBDA_SINE = "step_0p1mm", "sine_1mm_1hz"
REPRODUCED, NOT_REPRODUCED, PARTLY, NOT_EVALUATED = "reproduced", "not reproduced", "partly", "not evaluated"
DEFAULT_RECORD_S = 1.8      # the paper's 1.8 s positioning record (ts = 1.799 s: never settled)
BAND_M = 100e-9             # the paper's "error < 100 nm" positioning band

PAPER_TOML = "paper-results.toml"


def find_paper_toml() -> Path | None:
    """The paper's published values, package data of `controller` (controller/data/)."""
    p = Path(str(files("controller") / "data" / PAPER_TOML))
    return p if p.is_file() else None


def paper_tables() -> tuple[dict, dict]:
    """The paper's Table 1 (model) and Table 2 (controllers, its own units), from the
    committed paper-results.toml."""
    import tomllib
    doc = tomllib.loads(find_paper_toml().read_text())
    return doc["table1"], doc["table2"]


# -- numbers ---------------------------------------------------------------------------
def fmt(v: float | None) -> str:
    """3 significant figures; '-' for missing."""
    if v is None:
        return "-"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return f"{v:.3g}"


def values(results: dict, exp: str, cond: str, inp: str, ctrl: str, metric: str) -> list[float] | None:
    try:
        vs = results[exp][cond][inp][ctrl][metric]
    except KeyError:
        return None
    return [float("nan") if v is None else float(v) for v in vs] or None


def mean(results: dict, exp: str, cond: str, inp: str, ctrl: str, metric: str) -> float | None:
    vs = values(results, exp, cond, inp, ctrl, metric)
    return None if vs is None else float(np.mean(vs))


def sd(results: dict, exp: str, cond: str, inp: str, ctrl: str, metric: str) -> float | None:
    """Sample standard deviation over the repetitions (ddof = 1); None for one rep."""
    vs = values(results, exp, cond, inp, ctrl, metric)
    return None if vs is None or len(vs) < 2 else float(np.std(vs, ddof=1))


def paper_value(paper: dict | None, exp: str, cond: str, inp: str, ctrl: str, key: str | None) -> float | None:
    if paper is None or key is None:
        return None
    try:
        return float(paper[exp][cond][inp][ctrl.replace("-", "_")][key])
    except (KeyError, TypeError):
        return None


def ordered(keys, known) -> list[str]:
    keys = list(keys)
    return [k for k in known if k in keys] + sorted(k for k in keys if k not in known)


# -- claims of the paper: each returns (verdict, explanation) ----------------------------
def _verdict(oks: list[bool]) -> str:
    """All cases hold: reproduced; none: not reproduced; some: partly."""
    if not oks:
        return NOT_EVALUATED
    return REPRODUCED if all(oks) else (NOT_REPRODUCED if not any(oks) else PARTLY)


def _cases(results: dict, exp: str, inputs, conditions=CONDITIONS) -> list[tuple[str, str]]:
    r = results.get(exp, {})
    return [(c, i) for c in ordered(r, conditions) if c in conditions
            for i in ordered(r[c], inputs) if i in inputs]


def present(results: dict, exp: str, conditions, inputs) -> list[tuple[str, str]]:
    """Every (condition, input) of an experiment, known ones first in the paper's order."""
    r = results.get(exp, {})
    return [(c, i) for c in ordered(r, conditions) for i in ordered(r[c], inputs)]


def mean_nan(results, exp, cond, inp, ctrl, metric) -> float:
    """mean(), NaN where missing (for comparisons)."""
    v = mean(results, exp, cond, inp, ctrl, metric)
    return float("nan") if v is None else v


def _pair(results, exp, cond, inp, metric, a, b) -> tuple[float, float]:
    return mean_nan(results, exp, cond, inp, a, metric), mean_nan(results, exp, cond, inp, b, metric)


def tag(cond: str, inp: str) -> str:
    return f"{COND_LABEL.get(cond, cond)} {INPUT_LABEL.get(inp, inp)}"


def claim_c1(results: dict, record_s: dict[str, float] | None = None) -> tuple[str, str]:
    """AR-CM settles 1 and 5 mm steps into +-100 nm (ts < record end), OS < 1 %, accuracy <= 15 nm."""
    record_s = record_s or {}
    per_cond: dict[str, bool] = {}
    parts = []
    for cond, inp in _cases(results, "positioning", STEPS):
        os_, ts, acc = (mean_nan(results, "positioning", cond, inp, "ar-cm", k) for k in ("os_pct", "ts_s", "accuracy_m"))
        end = record_s.get(inp, DEFAULT_RECORD_S)
        bad = [name for name, good in (("never settles", ts < end * (1 - 1e-6)), ("OS >= 1 %", os_ < 1.0),
                                       ("accuracy > 15 nm", acc <= 15e-9)) if not good]
        per_cond[cond] = per_cond.get(cond, True) and not bad
        parts.append(f"{tag(cond, inp)}: OS {fmt(os_)} %, ts {fmt(ts)} s (record {fmt(end)} s), "
                     f"accuracy {fmt(acc * 1e9)} nm " + (f"FAILS ({', '.join(bad)})" if bad else "ok"))
    holds = [c for c, ok in per_cond.items() if ok]
    return _verdict(list(per_cond.values())), "; ".join(parts) + f". Holds in: {', '.join(holds) or 'none'}."


def claim_c2(results: dict) -> tuple[str, str]:
    """AR-CM overshoots less and settles sooner than CM (mean OS and mean ts), per condition x step."""
    oks, parts = [], []
    for cond, inp in _cases(results, "positioning", STEPS):
        a_os, c_os = _pair(results, "positioning", cond, inp, "os_pct", "ar-cm", "cm")
        a_ts, c_ts = _pair(results, "positioning", cond, inp, "ts_s", "ar-cm", "cm")
        ok = a_os < c_os and a_ts < c_ts
        oks.append(ok)
        parts.append(f"{tag(cond, inp)}: OS {fmt(a_os)} vs {fmt(c_os)} %, ts {fmt(a_ts)} vs {fmt(c_ts)} s "
                     f"{'ok' if ok else 'FAILS'}")
    return _verdict(oks), "AR-CM vs CM: " + "; ".join(parts) + "."


def claim_c3(results: dict) -> tuple[str, str]:
    """mass x2: CM overshoots strongly (OS > 10 %) while AR-CM stays below 1 %."""
    oks, parts = [], []
    for cond, inp in _cases(results, "positioning", STEPS, ("mass_x2",)):
        a_os, c_os = _pair(results, "positioning", cond, inp, "os_pct", "ar-cm", "cm")
        ok = c_os > 10.0 and a_os < 1.0
        oks.append(ok)
        parts.append(f"{tag(cond, inp)}: CM OS {fmt(c_os)} % (needs > 10), AR-CM OS {fmt(a_os)} % (needs < 1) "
                     f"{'ok' if ok else 'FAILS'}")
    return _verdict(oks), "; ".join(parts) + "." if parts else "no mass x2 positioning runs."


def claim_c4(results: dict) -> tuple[str, str]:
    """PDDO-B overshoots strongly (OS > 30 %) in every condition and step."""
    oks, parts = [], []
    for cond, inp in _cases(results, "positioning", STEPS):
        os_ = mean_nan(results, "positioning", cond, inp, "pddo-b", "os_pct")
        oks.append(os_ > 30.0)
        parts.append(f"{tag(cond, inp)}: {fmt(os_)} %" + ("" if os_ > 30.0 else " (<= 30)"))
    return _verdict(oks), "PDDO-B OS: " + "; ".join(parts) + "."


def claim_c5(results: dict) -> tuple[str, str]:
    """PDDO-A never overshoots (OS < 1 %), and under friction x4 has the longest ts of the four."""
    oks, parts = [], []
    os_parts = []
    for cond, inp in _cases(results, "positioning", STEPS):
        os_ = mean_nan(results, "positioning", cond, inp, "pddo-a", "os_pct")
        oks.append(os_ < 1.0)
        os_parts.append(f"{tag(cond, inp)} {fmt(os_)} %" + ("" if os_ < 1.0 else " (>= 1)"))
    parts.append("PDDO-A OS: " + ", ".join(os_parts))
    for cond, inp in _cases(results, "positioning", STEPS, ("friction_x4",)):
        ts = {c: mean_nan(results, "positioning", cond, inp, c, "ts_s") for c in CONTROLLERS}
        others = max(v for c, v in ts.items() if c != "pddo-a")
        ok = ts["pddo-a"] >= others - 1e-9          # a tie at the record end counts as longest
        oks.append(ok)
        parts.append(f"{tag(cond, inp)} ts: " + ", ".join(f"{LABEL[c]} {fmt(v)}" for c, v in ts.items()) + " s "
                     + ("(PDDO-A longest)" if ok else "(PDDO-A not longest)"))
    return _verdict(oks), "; ".join(parts) + "."


def claim_c6(results: dict) -> tuple[str, str]:
    """AR-CM's tracking RMS error is below PDDO-B's for every condition and sine input."""
    oks, parts = [], []
    for cond, inp in _cases(results, "tracking", SINES):
        a, b = _pair(results, "tracking", cond, inp, "e_rms_m", "ar-cm", "pddo-b")
        oks.append(a < b)
        parts.append(f"{tag(cond, inp)}: {fmt(a * 1e6)} vs {fmt(b * 1e6)} um {'ok' if a < b else 'FAILS'}")
    return _verdict(oks), "e_rms AR-CM vs PDDO-B: " + "; ".join(parts) + "."


def claim_c7(results: dict) -> tuple[str, str]:
    """lambda: n = 3 gives the smallest 0.1 mm step accuracy and the smallest 1 mm / 1 Hz max error."""
    lam = results.get("lambda", {}).get("default", {})
    oks, parts = [], []
    for inp, metric, scale, unit in ((LAMBDA_STEP, "accuracy_m", 1e9, "nm"), (LAMBDA_SINE, "max_err_m", 1e6, "um")):
        vals = {c: mean_nan(results, "lambda", "default", inp, c, metric) for c in sorted(lam.get(inp, {}))}
        if "ar-cm_n3" not in vals:
            continue
        ok = all(vals["ar-cm_n3"] <= v for v in vals.values())
        oks.append(ok)
        parts.append(f"{INPUT_LABEL[inp]} {metric.split('_')[0]}: " + ", ".join(
            f"{c.split('_')[-1].replace('n', 'n=')} {fmt(v * scale)} {unit}" for c, v in vals.items())
            + (" (n=3 smallest)" if ok else " (n=3 not smallest)"))
    return _verdict(oks), "; ".join(parts) + "." if parts else "no lambda runs with n = 3."


def claim_c8(results: dict) -> tuple[str, str]:
    """AR-CM reduces the max tracking error vs CM at 50 um / 1 Hz (default condition). The paper
    says 37 %; its own Table 5 gives (1.274 - 1.132) / 1.274 = 11 %. Reproduced if our
    reduction is >= 10 % (the tabulated size), partly if 0-10 %, not reproduced if <= 0."""
    inp = "sine_50um_1hz"
    red = {}
    for cond, _ in _cases(results, "tracking", (inp,)):
        a, c = _pair(results, "tracking", cond, inp, "max_err_m", "ar-cm", "cm")
        red[cond] = ((c - a) / c * 100.0, a, c)
    if "default" not in red:
        return NOT_EVALUATED, "no default-condition 50 um / 1 Hz tracking runs."
    r = red["default"][0]
    verdict = REPRODUCED if r >= 10.0 else (PARTLY if r > 0.0 else NOT_REPRODUCED)
    txt = "; ".join(f"{COND_LABEL.get(k, k)}: AR-CM {fmt(a * 1e6)} um vs CM {fmt(c * 1e6)} um, reduction {fmt(p)} %"
                    for k, (p, a, c) in red.items())
    return verdict, txt + " (paper: 37 % in the text, 11 % from Table 5; decided on the default condition)."


CLAIMS = (
    ("C1", "AR-CM settles 1 and 5 mm steps to within 100 nm without overshoot (OS < 1 %) and holds ~10 nm "
           "accuracy (<= 15 nm)", claim_c1),
    ("C2", "AR-CM overshoots less and settles sooner than CM", claim_c2),
    ("C3", "mass x2: CM overshoots strongly (> 10 %), AR-CM stays below 1 %", claim_c3),
    ("C4", "PDDO-B overshoots strongly (> 30 %) in every condition", claim_c4),
    ("C5", "PDDO-A does not overshoot (< 1 %), but needs the longest positioning time under friction x4", claim_c5),
    ("C6", "AR-CM's tracking RMS error is below PDDO-B's", claim_c6),
    ("C7", "lambda: n = 3 gives the smallest residual error (0.1 mm step) and tracking error (1 mm, 1 Hz)", claim_c7),
    ("C8", "AR-CM reduces the max tracking error vs CM at 50 um / 1 Hz (paper: 37 %)", claim_c8),
)


def evaluate_claims(results: dict, record_s: dict[str, float] | None = None) -> list[tuple[str, str, str, str]]:
    """[(id, statement, verdict, explanation)] for C1..C8."""
    out = []
    for cid, text, fn in CLAIMS:
        verdict, why = fn(results, record_s) if fn is claim_c1 else fn(results)
        out.append((cid, text, verdict, why))
    return out
