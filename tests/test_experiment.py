"""`nctf experiment --out DIR` on a reduced set: the files it writes, and that the
metrics in results.json are the ones the traces give."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from controller.study.experiments import INPUTS, RunSpec, run_metrics
from tools import experiment

SMALL = """
[experiment]
reps = 2
conditions = ["default", "mass_x2"]
positioning_inputs = ["step_1mm"]
tracking_inputs = ["sine_50um_1hz"]
lambda_inputs = ["step_0p1mm"]
lambda_n = [1, 3]
"""


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    d = tmp_path_factory.mktemp("exp")
    cfg = d / "small.toml"
    cfg.write_text(SMALL)
    p = argparse.ArgumentParser()
    experiment.add_arguments(p)
    args = p.parse_args(["--out", str(d / "out"), "--config", str(cfg), "--jobs", "2"])
    assert experiment.run(args) == 0
    return d / "out"


def test_files_written(out):
    doc = json.loads((out / "results.json").read_text())
    # 2 conditions x 2 inputs x 6 controllers (the paper's 4, AR-CM+FF, PDDO-B+FF) x 2 reps
    # + lambda 1 input x 2 n x 2 reps
    assert len(doc["runs"]) == 2 * 2 * 6 * 2 + 2 * 2
    for r in doc["runs"]:
        assert (out / r["trace"]).exists()
    assert (out / "report.md").exists()
    res = doc["results"]
    assert set(res["positioning"]["mass_x2"]["step_1mm"]) == {"ar-cm", "cm", "pddo-a", "pddo-b", "ar-cm+ff",
                                                              "pddo-b+ff"}
    assert doc["meta"]["feedforward"]["gain_m_per_s2_per_a"] == pytest.approx(0.5827, rel=1e-3)
    assert len(res["positioning"]["default"]["step_1mm"]["ar-cm"]["ts_s"]) == 2
    assert set(res["lambda"]["default"]["step_0p1mm"]) == {"ar-cm_n1", "ar-cm_n3"}
    assert doc["meta"]["stage"]["mass_kg"] == 10.5 and doc["units"]["accuracy_m"] == "m"


def test_metrics_are_the_traces_metrics(out):
    doc = json.loads((out / "results.json").read_text())
    for r in doc["runs"]:
        with np.load(out / r["trace"]) as z:
            trace = {k: z[k] for k in z.files}
            assert {"t", "xr", "x", "i"} <= set(z.files)
        spec = RunSpec(r["experiment"], r["condition"], r["input"], r["controller"], r["rep"], r["n"])
        assert spec.run_id == r["run_id"]
        again = run_metrics(spec, trace)
        assert again == pytest.approx(r["metrics"], rel=1e-12)
        # each trace covers the input's record length
        assert trace["t"][-1] == pytest.approx(INPUTS[r["input"]].record_s, abs=1e-3)


def test_unknown_input_is_refused(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[experiment]\npositioning_inputs = ["step_2mm"]\n')
    p = argparse.ArgumentParser()
    experiment.add_arguments(p)
    assert experiment.run(p.parse_args(["--out", str(tmp_path / "o"), "--config", str(cfg)])) == 2
    assert "step_2mm" in capsys.readouterr().err


def test_unknown_config_key_names_file_and_key(tmp_path):
    from hal.errors import ConfigError
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[experiment]\nrepetitions = 3\n")
    p = argparse.ArgumentParser()
    experiment.add_arguments(p)
    with pytest.raises(ConfigError, match=r"bad.toml.*'repetitions'"):
        experiment.run(p.parse_args(["--out", str(tmp_path / "o"), "--config", str(cfg)]))


def test_feedforward_off_leaves_the_papers_numbers_unchanged(out):
    """The paper's four controllers give exactly the committed docs/results numbers
    (made before and after the feedforward existed: the laws add ff_a = 0.0), and a
    step's feedforward is exactly zero, so AR-CM+FF positions like AR-CM."""
    from pathlib import Path
    committed = {r["run_id"]: r["metrics"] for r in json.loads(
        (Path(__file__).resolve().parents[1] / "docs" / "results" / "results.json").read_text())["runs"]}
    doc = json.loads((out / "results.json").read_text())
    checked = 0
    for r in doc["runs"]:
        if r["controller"] in ("ar-cm", "cm", "pddo-a", "pddo-b") and r["run_id"] in committed:
            assert r["metrics"] == committed[r["run_id"]], r["run_id"]
            checked += 1
    assert checked >= 16
    res = doc["results"]["positioning"]["default"]["step_1mm"]
    assert res["ar-cm+ff"] == res["ar-cm"] and res["pddo-b+ff"] == res["pddo-b"]
    trk = doc["results"]["tracking"]["default"]["sine_50um_1hz"]
    assert max(trk["ar-cm+ff"]["e_rms_m"]) < 0.5 * min(trk["ar-cm"]["e_rms_m"])
