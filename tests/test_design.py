"""The design procedure of section 3.2 on the emulated stage: the identified gain, the
NCT against the analytic stopping curve, the delta-block, the derived gains, and the
refusal of an experiment that would leave the travel range."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from controller.design import procedure as dp
from controller.laws.design_data import load_design
from hal.errors import DesignError
from sim_backend.params import StageParams
from tools import design as design_tool

P = StageParams()


def run_tool(*argv: str):
    p = argparse.ArgumentParser()
    design_tool.add_arguments(p)
    return p.parse_args(list(argv))


@pytest.fixture(scope="module")
def designed(tmp_path_factory):
    args = run_tool("--out", str(tmp_path_factory.mktemp("d") / "d.toml"), "--figure", "")
    design, info, plan, record = design_tool.run_design(args)
    return design, info, plan, record


def stopping_distance(v):
    m, cn, fc = P.m_eff_kg, P.cn_eff_n_s_per_m, P.fc_eff_n
    return (m / cn) * (v - (fc / cn) * math.log1p(cn * v / fc))


def test_identified_plant_matches_table1(designed):
    _, info, _, _ = designed
    ident = info["identified"]
    assert ident.gain_m_per_s2_per_a == pytest.approx(P.force_constant_n_per_a / P.mass_kg, rel=0.01)
    assert ident.alpha_1_per_s == pytest.approx(P.viscous_n_s_per_m / P.mass_kg, rel=0.05)
    assert ident.friction_m_per_s2 == pytest.approx(P.coulomb_n / P.mass_kg, rel=0.1)


def test_nct_follows_the_measured_deceleration(designed):
    design, info, _, _ = designed
    e, h = np.array(design.nct_e_m), np.array(design.nct_de_m_per_s)
    assert e[0] == 0 and h[0] == 0 and np.all(np.diff(e) > 0) and np.all(np.diff(h) >= 0)
    # the line of slope beta near the origin, up to e_L
    assert h[1] / e[1] == pytest.approx(design.beta_1_per_s, rel=1e-9)
    assert 3e-6 < info["e_l_m"] < 15e-6
    # beyond e_L the table is the open-loop stopping curve s(v) of eq. 1 with Coulomb friction
    for v in (5e-3, 10e-3, 20e-3):   # (below ~2 mm/s the Stribeck rise of friction shows)
        s = stopping_distance(v)
        assert np.interp(s, e, h) == pytest.approx(v, rel=0.03)


def test_delta_block_and_gains(designed):
    design, _, _, _ = designed
    dv, da = np.array(design.delta_de_m_per_s), np.array(design.delta_dde_m_per_s2)
    assert da[1] / dv[1] == pytest.approx(design.beta_1_per_s)        # delta = beta near the origin
    # beyond: the open-loop deceleration (cn v + Fc)/M along the NCT
    for v, a in zip(dv[2:], da[2:]):
        assert a == pytest.approx((P.viscous_n_s_per_m * v + P.coulomb_n) / P.mass_kg, rel=0.1)
    k = design.gain_m_per_s2_per_a
    assert design.td_s == pytest.approx(1 / (2 * design.beta_1_per_s))
    assert design.lambda_s == pytest.approx(1 / (3 * design.beta_1_per_s))
    assert design.kp_a_s_per_m == pytest.approx(2 * design.zeta * design.wn_rad_per_s / k)
    assert design.ki_a_per_m == pytest.approx(design.wn_rad_per_s**2 / k)
    # Table 2 in SI (docs/control-laws.md "Table 2 in SI"): Kp ~ 88.7 A s/m, Ki ~ 3590 A/m
    assert design.kp_a_s_per_m == pytest.approx(88.7, rel=0.02)
    assert design.ki_a_per_m == pytest.approx(3590, rel=0.02)


def test_experiment_stays_in_range(designed):
    _, _, plan, (t, x, i) = designed
    assert np.max(np.abs(x)) < 20e-3
    assert abs(x[-1] - plan.predicted_travel_m) < 0.05 * abs(plan.predicted_travel_m)
    assert i[-1] == 0.0


def test_refuses_experiment_beyond_travel():
    with pytest.raises(DesignError, match="leaves the travel range"):
        dp.plan_pulse(mass_kg=10.5, force_constant_n_per_a=6.12, viscous_n_s_per_m=9.3, coulomb_n=0.35,
                      peak_speed_m_per_s=0.06, current_a=2.0)


def test_tool_refuses_with_message(tmp_path, capsys):
    out = tmp_path / "d.toml"
    rc = design_tool.run(run_tool("--out", str(out), "--figure", "", "--peak-speed", "0.06"))
    assert rc == 2
    assert "refused" in capsys.readouterr().err
    assert not out.exists()


def test_committed_design_is_reproducible(designed):
    """config/design/sim-default.toml is what `nctf design` gives on the default stage.
    rel=1e-9: the experiment is a seeded simulation (IEEE arithmetic, the same on every
    machine up to the last bits of scipy's Savitzky-Golay convolution), and K, alpha, f
    come from a 3-column least squares with cond(A) ~ 130 (1498 rows), so a last-bit
    difference in the smoothed derivatives moves the fit by ~1e-13 relative; a real
    change (0.1 % of mass or force constant) moves K by 1e-3, six orders more."""
    committed = load_design("config/design/sim-default.toml")
    fresh, _, _, _ = designed
    for name in ("kp_a_s_per_m", "ki_a_per_m", "gain_m_per_s2_per_a", "lambda_s", "td_s"):
        assert getattr(committed, name) == pytest.approx(getattr(fresh, name), rel=1e-9), name
    assert np.allclose(committed.nct_de_m_per_s, fresh.nct_de_m_per_s, rtol=1e-9)


def test_design_file_round_trips_any_source_string(tmp_path):
    from controller.laws.design_data import save_design
    import dataclasses
    d = dataclasses.replace(load_design("config/design/sim-default.toml"),
                            source="nctf design --figure '' --out 'a b/c.toml' \\ \"q\" \u00b5m")
    save_design(d, tmp_path / "d.toml", header="line one\nline 'two'")
    assert load_design(tmp_path / "d.toml") == d


def test_a_device_stall_in_the_record_is_bridged(designed):
    """A driver that tolerated silent ticks returns held positions, then a jump: the
    design from such a record equals the clean one; too many of them refuse it."""
    clean, _, _, (t, x, i) = designed
    x_bad = x.copy()
    for start in (300, 900, 1600):               # 25-tick stalls: at speed, slowing, near the stop
        x_bad[start:start + 25] = x_bad[start - 1]
    d, info = dp.design_from_record(t, x_bad, i)
    assert info["bridged_samples"] >= 3 * 25
    assert d.gain_m_per_s2_per_a == pytest.approx(clean.gain_m_per_s2_per_a, rel=0.01)
    for e in (1e-3, 5e-3):
        assert np.interp(e, d.nct_e_m, d.nct_de_m_per_s) == pytest.approx(
            np.interp(e, clean.nct_e_m, clean.nct_de_m_per_s), rel=0.01)
    x_worse = x.copy()
    for start in range(200, 2000, 100):          # 18 stalls of 25 ticks: 16 % of the record
        x_worse[start:start + 25] = x_worse[start - 1]
    with pytest.raises(DesignError, match="no motion can produce"):
        dp.design_from_record(t, x_worse, i)


def test_clean_record_needs_no_bridging(designed):
    _, info, _, _ = designed
    assert info["bridged_samples"] == 0


def test_redesign_from_a_saved_record_without_moving_the_stage(tmp_path):
    rec = tmp_path / "rec.npz"
    out1, out2 = tmp_path / "d1.toml", tmp_path / "d2.toml"
    assert design_tool.run(run_tool("--out", str(out1), "--figure", "", "--record", str(rec))) == 0
    # the same record, another beta: the identified plant is the same, the NCT line is not
    assert design_tool.run(run_tool("--out", str(out2), "--figure", "", "--from-record", str(rec),
                                    "--beta", "80")) == 0
    d1, d2 = load_design(out1), load_design(out2)
    assert d2.gain_m_per_s2_per_a == d1.gain_m_per_s2_per_a
    assert d2.beta_1_per_s == 80 and d2.nct_de_m_per_s[1] / d2.nct_e_m[1] == pytest.approx(80)
    assert d2.td_s == pytest.approx(1 / 160) and d2.nct_e_m[1] > d1.nct_e_m[1]   # a flatter line meets the curve later
    assert "saved record" in out2.read_text()
    assert "0 samples filled in" in out1.read_text() and "0 samples filled in" in out2.read_text()
    with np.load(rec) as z:                     # a record saved before it had `measured`
        old = {k: z[k] for k in z.files if k != "measured"}
        assert z["measured"].all() and z["measured"].size == z["x_m"].size
    np.savez(tmp_path / "old.npz", **old)
    out3 = tmp_path / "d3.toml"
    assert design_tool.run(run_tool("--out", str(out3), "--figure", "", "--from-record", str(tmp_path / "old.npz"))) == 0
    assert "does not say which samples were measured" in out3.read_text()
    assert load_design(out3).gain_m_per_s2_per_a == d1.gain_m_per_s2_per_a


def test_a_refused_design_still_saves_the_run_it_made(tmp_path, capsys):
    """The experiment ran (the stage moved) and steps II-IV refused it: --record keeps
    the run for inspection, and nothing else is written."""
    rec, out = tmp_path / "rec.npz", tmp_path / "d.toml"
    assert design_tool.run(run_tool("--out", str(out), "--figure", "", "--record", str(rec), "--beta", "0.001")) == 2
    err = capsys.readouterr().err
    assert "never meets the measured NCT" in err and "wrote the refused run's open-loop record" in err
    assert not out.exists()
    with np.load(rec) as z:
        assert z["x_m"].size == z["measured"].size > 2000 and z["x_m"][-1] > 5e-3   # the pulse moved the table


def test_from_record_rejects_a_file_that_is_not_a_record(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, a=np.zeros(3))
    assert design_tool.run(run_tool("--out", str(tmp_path / "d.toml"), "--figure", "", "--from-record", str(bad))) == 2
    assert "not an open-loop record" in capsys.readouterr().err
