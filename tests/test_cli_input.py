"""Bad values on the command line of the design and study tools (helper review): each is
one line naming the flag and what is wrong, exit 2, before anything runs or is written;
the design's figure never lands on the committed one unless asked; a negative target in
the docs' notation (-1e-3) is a value, not an option."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def nctf(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


def with_out(args: list[str], tmp_path: Path) -> list[str]:
    """The case's "OUT" placeholder as a directory under tmp_path (which must stay unmade)."""
    return [str(tmp_path / "o") if a == "OUT" else a for a in args]


@pytest.mark.parametrize("args, words", [
    (["design", "--zeta", "-1"], "argument --zeta: -1: must be a finite number > 0"),
    (["design", "--wn", "0"], "argument --wn: 0: must be a finite number > 0"),
    (["design", "--wn", "inf"], "argument --wn: inf: must be a finite number > 0"),
    (["design", "--n", "0"], "argument --n: 0: must be at least 1"),
    (["design", "--current", "nan"], "argument --current: nan: must be a finite number > 0"),
    (["design", "--beta", "-5"], "argument --beta: -5: must be a finite number > 0"),
    (["design", "--peak-speed", "-0.03"], "argument --peak-speed: -0.03: must be a finite number > 0"),
    (["design", "--delay-periods", "-1"], "argument --delay-periods: -1: must be at least 0"),
    (["design", "--max-overrun-fraction", "2"], "argument --max-overrun-fraction: 2: must be a number from 0 to 1"),
    (["analyze", "--out", "OUT", "--grid", "0"], "argument --grid: 0: must be at least 2"),
    (["analyze", "--out", "OUT", "--beta-t", "nan"], "argument --beta-t: nan: must be a finite number > 0"),
    (["experiment", "--out", "OUT", "--reps", "0"], "argument --reps: 0: must be at least 1"),
    (["experiment", "--out", "OUT", "--jobs", "-1"], "argument --jobs: -1: must be at least 1"),
])
def test_a_bad_number_is_refused_naming_the_flag(tmp_path, args, words):
    args = with_out(args, tmp_path)
    out = tmp_path / "d.toml"
    r = nctf(*args, *(["--out", str(out)] if args[0] == "design" else []))
    assert r.returncode == 2 and words in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not out.exists() and not (tmp_path / "o").exists()


@pytest.mark.parametrize("args, words", [
    (["analyze", "--out", "OUT", "--design", "/nonexistent.toml"], "/nonexistent.toml: no such config file"),
    (["analyze", "--out", "OUT", "--controllers", "/nonexistent.toml"], "/nonexistent.toml: no such config file"),
    (["experiment", "--out", "OUT", "--design", "/nonexistent.toml"], "--design /nonexistent.toml: no such file"),
    (["experiment", "--out", "OUT", "--stage", "/nonexistent.toml"], "/nonexistent.toml: no such config file"),
])
def test_a_missing_file_is_one_line_and_never_replaced_by_another(tmp_path, args, words):
    r = nctf(*with_out(args, tmp_path))
    assert r.returncode == 2 and words in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and "using the analytic paper design" not in r.stderr


def test_the_design_figure_goes_beside_the_design_written(tmp_path):
    """`nctf design --out /tmp/x.toml` once rewrote the committed docs/figures/design-nct.png."""
    committed = ROOT / "docs" / "figures" / "design-nct.png"
    before = committed.stat().st_mtime_ns
    out = tmp_path / "mine.toml"
    r = nctf("design", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert out.is_file() and (tmp_path / "mine-nct.png").is_file()
    assert committed.stat().st_mtime_ns == before
    assert f"wrote {out} and {tmp_path / 'mine-nct.png'}" in r.stdout


def test_a_negative_target_in_scientific_notation_is_a_value():
    """argparse took `-1e-3` for an option: `nctf client step -1e-3` said the target was
    missing. With no service running the command now gets as far as the connection."""
    r = nctf("client", "--command-endpoint", "tcp://127.0.0.1:1", "--timeout", "0.5", "step", "-1e-3")
    assert "the following arguments are required" not in r.stderr, r.stderr
    assert r.returncode == 3 and "no reply from tcp://127.0.0.1:1" in r.stderr, r.stderr


def test_plot_says_what_a_file_is_not(tmp_path):
    import numpy as np
    rec = tmp_path / "open-loop.npz"
    np.savez(rec, t_s=np.zeros(3), x_m=np.zeros(3), i_applied_a=np.zeros(3))
    text = tmp_path / "notes.npz"
    text.write_text("not numpy at all\n")
    r = nctf("plot", str(rec))
    assert r.returncode == 2 and "not a telemetry record: no t, xr, x, e, i" in r.stderr and "design" in r.stderr
    r = nctf("plot", str(text))
    assert r.returncode == 2 and "not an .npz file" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = nctf("plot", str(tmp_path / "missing.npz"))
    assert r.returncode == 2 and "missing.npz" in r.stderr and "Traceback" not in r.stderr
    assert not list(tmp_path.glob("*.png"))


def test_the_demo_says_which_fault_stopped_it():
    """`nctf demo` refused by a faulted service names the fault and its detail (the words
    tests/test_installed.py MACHINE_FAULTS look for); nothing when not in fault, or when
    the status cannot be had."""
    from tools.service_demo import _fault_said

    class Svc:
        def __init__(self, st):
            self.st = st

        def status(self):
            if self.st is None:
                raise OSError("gone")
            return self.st

    said = _fault_said(Svc({"state": "fault", "fault": "stall", "fault_detail": "loop stalled 140.0 ms"}))
    assert said == "; the service faulted: stall (loop stalled 140.0 ms)"
    assert _fault_said(Svc({"state": "active", "fault": "none"})) == ""
    assert _fault_said(Svc(None)) == ""
