"""Installed, it works (issue 13): the wheel of this checkout, installed into a fresh
virtual environment, runs `nctf demo`, `nctf serve --config sim` and `nctf report` from
an empty directory, with the bundled configs and the paper's values found through the
package, and nothing imported from the checkout.

No download: the wheel is built without build isolation and installed with --no-deps;
the dependencies come from this project's .venv through a .pth line (a plain sys.path
entry: the .pth files in that directory, among them the editable install's finder, are
not processed, so the checkout stays out of sys.path)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: what the wheel is built from: the design card's top level, without tests/ and docs/
SOURCES = ("pyproject.toml", "README.md", "config", "controller", "hal", "drivers", "sim_backend", "tools")

pytestmark = pytest.mark.slow


def _check(cmd: list[str], r: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} -> {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


def _run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: float,
         check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    return _check(cmd, r) if check else r


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path, dict[str, str]]:
    """(venv, empty working directory, environment) with the wheel installed."""
    tmp = tmp_path_factory.mktemp("installed")
    src = tmp / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for name in SOURCES:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=ignore)
        elif p.is_file():
            shutil.copy2(p, src / name)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env["MPLBACKEND"] = "Agg"
    _run([sys.executable, "-m", "pip", "wheel", ".", "--no-deps", "--no-build-isolation", "--no-index",
          "-q", "-w", str(tmp / "dist")], src, env, 180)
    wheel, = (tmp / "dist").glob("nctf_stage-*.whl")
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp, env, 120)
    py = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", "-q", str(wheel)],
         tmp, env, 180)
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     tmp, env, 60).stdout.strip())
    # the locked dependencies, from this project's environment (after the install, so that
    # pip does not see the editable nctf-stage there)
    (site / "zz_nctf_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    work = tmp / "empty"
    work.mkdir()
    return venv, work, env


def test_imports_come_from_the_venv(installed) -> None:
    venv, work, env = installed
    code = ("import json, config, controller, tools.cli, sim_backend.emulator as e, controller.laws.pddo as p, "
            "tools.report as r; print(json.dumps([config.__file__, controller.__file__, tools.cli.__file__, "
            "str(config.directory()), str(e.DEFAULT_EDS), str(p.DEFAULT_CONTROLLERS_TOML), str(r.find_paper_toml())]))")
    paths = json.loads(_run([str(venv / "bin" / "python"), "-c", code], work, env, 60).stdout)
    for p in paths:
        assert Path(p).resolve().is_relative_to(venv.resolve()), p
        assert not Path(p).resolve().is_relative_to(ROOT), p
        assert Path(p).exists(), p


def test_config_names_bundled_files(installed) -> None:
    venv, work, env = installed
    nctf = str(venv / "bin" / "nctf")
    listed = _run([nctf, "config", "list"], work, env, 60).stdout.split()
    for name in ("sim.toml", "emulated.toml", "stage-pc.toml", "emulator.toml", "controllers.toml",
                 "design/sim-default.toml", "eds/nctf-emu-vcm.eds"):
        assert name in listed
    path = Path(_run([nctf, "config", "path", "sim"], work, env, 60).stdout.strip())
    assert path.is_file() and path.resolve().is_relative_to(venv.resolve())


def test_serve_with_the_bundled_config(installed) -> None:
    venv, work, env = installed
    r = _run([str(venv / "bin" / "nctf"), "serve", "--config", "sim", "--seconds", "2", "--no-rt",
              "--command", "tcp://127.0.0.1:*", "--telemetry", "tcp://127.0.0.1:*",
              "--log-file", str(work / "serve.log")], work, env, 90)
    events = [json.loads(ln) for ln in (work / "serve.log").read_text().splitlines() if ln.startswith("{")]
    assert any(ev.get("event") == "listening" for ev in events), r.stderr[-2000:]
    # the core loaded the bundled design file (no fallback to the paper's design)
    assert any(ev.get("event") == "design" and ev.get("source") == "file" for ev in events), events[:5]


#: faults of the machine, not of the code: the loop woke more than max_stall_s late, or
#: overran more than overrun_fault_count times in a window (the service's right answer
#: on a starved machine; the demo says which, tools/service_demo.py)
MACHINE_FAULTS = ("the service faulted: stall", "the service faulted: overrun")


def test_demo(installed) -> None:
    """The main job, installed. A CI run on a busy VM ended it with a fault after the
    step ("'move' needs state active, state is fault", 2026-12-18, which fault it did
    not say then); the demo now names it, and a fault of the machine (MACHINE_FAULTS)
    gets one more run, as a user would give it. Any other fault fails at once."""
    venv, work, env = installed
    cmd = [str(venv / "bin" / "nctf"), "demo", "--out", "demo"]
    r = _run(cmd, work, env, 240, check=False)
    if r.returncode != 0 and any(m in r.stderr for m in MACHINE_FAULTS):
        print(f"\nnctf demo, first run: {r.stderr.strip()[-500:]}; running it again")
        r = _run(cmd, work, env, 240, check=False)
    _check(cmd, r)
    assert "1 mm step:" in r.stdout and "1 mm sine:" in r.stdout
    assert (work / "demo" / "step.png").is_file()


def test_report(installed) -> None:
    """Installed, with no checkout to read: `nctf report` runs the experiment (one rep here)
    and the analysis itself, and draws Fig. 3a from a new open-loop run."""
    venv, work, env = installed
    _run([str(venv / "bin" / "nctf"), "report", "--out", "report", "--reps", "1", "--jobs", "2"], work, env, 600)
    md = (work / "report" / "report.md").read_text()
    assert "paper values: `controller/data/paper-results.toml`" in md
    assert "experiment results: `" in md and "1 reps" in md
    assert (work / "report" / "results" / "results.json").is_file()
    assert (work / "report" / "analysis" / "poles.json").is_file()
    assert (work / "report" / "figures" / "design-nct.png").is_file() and "figure not available" not in md
    assert "<table>" in (work / "report" / "report.html").read_text()


def test_report_from_given_results(installed) -> None:
    venv, work, env = installed
    _run([str(venv / "bin" / "nctf"), "report", "--out", "report2", "--results", str(ROOT / "docs" / "results"),
          "--analysis", str(ROOT / "docs" / "analysis")], work, env, 180)
    md = (work / "report2" / "report.md").read_text()
    assert "paper values: `controller/data/paper-results.toml`" in md
    assert "<table>" in (work / "report2" / "report.html").read_text()
