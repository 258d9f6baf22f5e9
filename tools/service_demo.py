"""The main job (`nctf demo`): start `nctf serve --config sim` (config/sim.toml) as a
subprocess (the service on the in-process emulated stage), and as a client: enable,
run the paper's 1 mm step, a 2 mm / 10 mm/s / 0.5 m/s^2 move (with the deployment's
feedforward setting, [loop] feedforward) and a 1 mm / 0.5 Hz sine, record the telemetry, print the
section-4 metrics of both (controller.study.metrics) and the loop timing figures, write the
traces (.npz) and plots (.png), and stop the service cleanly (SIGTERM, exit 0, final
state disabled with zero current)."""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="out/demo", help="directory for traces and plots")
    parser.add_argument("--config", default="sim", help="deployment TOML file or bundled config name (default: sim)")


def _start(config: str, log: Path) -> tuple[subprocess.Popen, dict[str, Any]]:
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "serve", "--config", config,
                             "--command", "tcp://127.0.0.1:*", "--telemetry", "tcp://127.0.0.1:*",
                             "--log-file", str(log.resolve())])
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if log.exists():
            for line in log.read_text().splitlines():
                ev = json.loads(line)
                if ev.get("event") == "listening":
                    return proc, ev
        if proc.poll() is not None:
            raise RuntimeError(f"nctf serve exited with {proc.returncode} (see {log})")
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError("nctf serve did not start")


def _timing(tr: dict[str, np.ndarray]) -> dict[str, float]:
    late, comp = tr["late"] * 1e6, tr["compute"] * 1e6
    return {"late_median_us": float(np.median(late)), "late_p99_us": float(np.percentile(late, 99)),
            "late_max_us": float(late.max()), "compute_median_us": float(np.median(comp)),
            "compute_p99_us": float(np.percentile(comp, 99)), "compute_max_us": float(comp.max())}


def _experiments(c: Any, out: Path, results: dict[str, Any]) -> None:
    """Step, move, sine on a connected client; their metrics into `results`."""
    from controller.study.metrics import sine_metrics, step_metrics
    from tools.plot import plot
    from tools.record import save

    if not c.wait_subscribed(10.0):
        raise RuntimeError("no telemetry from the service")
    c.enable()
    st = c.status()
    x0 = st["x"]
    print(f"enabled: controller {st['controller']}, x = {x0 * 1e9:.1f} nm")
    # -- 1 mm step (the paper's positioning experiment) ------------------------------
    target = x0 + 1e-3
    rep = c.step(target)
    # the records are cut on the loop's own clock (t0 of the reply): on a loaded
    # machine the telemetry arrives late, never short
    tr, gaps = c.trace(rep["t0"] - 0.01, rep["t0"] + 2.2)
    t_step = rep["t0"]
    sm = step_metrics(tr["t"], tr["xr"], tr["x"], t_step, x0, target)
    save(out / "step.npz", tr, gaps, 0, 400e-6, kind="step", t_step=t_step, target=target)
    plot(out / "step.npz", title="1 mm step, AR-CM (nctf serve, sim backend)")
    results["step"] = {**sm, "gaps": gaps, "timing": _timing(tr)}
    # -- 2 mm move, 10 mm/s, 0.5 m/s^2 (issue 14), the deployment's feedforward setting ---
    back = c.move_to(x0, 5e-3, 0.05)
    c.trace(back["t0"], back["t0"] + 1.0)
    rep = c.move_to(x0 + 2e-3, 10e-3, 0.5)
    tr, gaps = c.trace(rep["t0"] - 0.01, rep["t0"] + 1.2)
    mm = step_metrics(tr["t"], tr["xr"], tr["x"], rep["t0"], x0, x0 + 2e-3)
    after = tr["t"] >= rep["t0"]
    ff_on = bool(c.status()["feedforward"])
    save(out / "move.npz", tr, gaps, 0, 400e-6, kind="step", t_step=rep["t0"], target=x0 + 2e-3)
    plot(out / "move.npz", title=f"2 mm move, 10 mm/s, AR-CM {'+ feedforward' if ff_on else ''} (nctf serve)")
    results["move"] = {**mm, "max_err_m": float(np.max(np.abs(tr["e"][after]))), "feedforward": ff_on,
                       "gaps": gaps, "timing": _timing(tr)}
    # -- 1 mm / 0.5 Hz sine (the tracking experiment) --------------------------------
    back = c.move_to(x0, 5e-3, 0.05)
    c.trace(back["t0"], back["t0"] + 1.0)
    rep = c.sine(1e-3, 0.5, cycles=3, offset_m=x0)
    tr, gaps = c.trace(rep["t0"] - 0.01, rep["t0"] + 6.2)
    qm = sine_metrics(tr["t"], tr["xr"], tr["x"], 0.5, rep["t0"])
    save(out / "sine.npz", tr, gaps, 0, 400e-6, kind="sine", t0=rep["t0"], amplitude=1e-3, frequency=0.5)
    plot(out / "sine.npz", title="1 mm / 0.5 Hz sine, AR-CM (nctf serve, sim backend)")
    results["sine"] = {**qm, "gaps": gaps, "timing": _timing(tr)}
    st = c.status()
    results["status"] = {k: st[k] for k in ("state", "overruns", "skipped_ticks", "late_max_s",
                                            "compute_max_s", "batches_sent", "batches_dropped", "rt")}
    c.disable()


def _fault_said(c: Any) -> str:
    """'; the service faulted: NAME (detail)' when it is in fault, else ''."""
    try:
        st = c.status()
    except Exception:  # noqa: BLE001 - the demo's own error is the one to report
        return ""
    if st.get("state") != "fault":
        return ""
    return f"; the service faulted: {st.get('fault')} ({st.get('fault_detail') or 'no detail'})"


def run(args: argparse.Namespace) -> int:
    from controller.service.client import Client, ServiceError
    from hal.errors import NctfError

    out = Path(getattr(args, "out", None) or "out/demo")
    config = getattr(args, "config", None) or "sim"
    out.mkdir(parents=True, exist_ok=True)
    log = out / "serve.log"
    log.write_text("")
    proc, ep = _start(config, log)
    print(f"service started (pid {proc.pid}): commands {ep['command']}, telemetry {ep['telemetry']}; log {log}")
    results: dict[str, Any] = {}
    try:
        with Client(ep["command"], ep["telemetry"], timeout_s=5.0) as c:
            try:
                _experiments(c, out, results)
            except ServiceError as exc:       # why the service refused: a fault names itself
                raise NctfError(f"{exc}{_fault_said(c)}; the service's log: {log}") from None
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        code = proc.wait(30)
    final = [json.loads(ln) for ln in log.read_text().splitlines() if '"final_state"' in ln]
    fin = final[-1] if final else {}
    s, q, mv = results["step"], results["sine"], results["move"]
    print("\n1 mm step:   tr = {:.1f} ms, os = {:.2f} %, ts(100 nm) = {:.1f} ms, accuracy = {:.1f} nm, lost batches {}"
          .format(s["tr_s"] * 1e3, s["os_pct"], s["ts_s"] * 1e3, s["accuracy_m"] * 1e9, s["gaps"]))
    print("2 mm move:   max |e| = {:.2f} um, os = {:.3f} %, ts(100 nm) = {:.1f} ms (10 mm/s, 0.5 m/s^2; feedforward {}), "
          "lost batches {}".format(mv["max_err_m"] * 1e6, mv["os_pct"], mv["ts_s"] * 1e3,
                                   "on" if mv["feedforward"] else "off", mv["gaps"]))
    print("1 mm sine:   max |e| = {:.3f} um, e_rms = {:.3f} um (0.5 Hz, periods 2-3), lost batches {}"
          .format(q["max_err_m"] * 1e6, q["e_rms_m"] * 1e6, q["gaps"]))
    for name in ("step", "move", "sine"):
        t = results[name]["timing"]
        print(f"loop timing ({name} record): lateness median {t['late_median_us']:.2f} us, p99 {t['late_p99_us']:.1f} us, "
              f"max {t['late_max_us']:.0f} us; compute median {t['compute_median_us']:.1f} us, "
              f"p99 {t['compute_p99_us']:.1f} us, max {t['compute_max_us']:.0f} us (period 400 us)")
    st = results["status"]
    print(f"service: overruns {st['overruns']} (skipped {st['skipped_ticks']} periods), batches sent "
          f"{st['batches_sent']}, dropped {st['batches_dropped']}, rt {st['rt']}")
    print(f"stopped with SIGTERM: exit {code}; final state: axis {fin.get('axis_state')}, "
          f"commanded {fin.get('commanded_current_a')} A, coil {fin.get('applied_current_a')} A")
    print(f"traces and plots: {out}/step.npz, step.png, move.npz, move.png, sine.npz, sine.png")
    (out / "demo.json").write_text(json.dumps({**results, "exit_code": code, "final_state": fin}, indent=2))
    ok = code == 0 and fin.get("applied_current_a") == 0.0 and fin.get("axis_state") in ("inactive", "fault")
    return 0 if ok else 1
