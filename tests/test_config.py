"""The deployment config loader (controller.deploy_config): the shipped files load; an
unknown section or key, a wrong type or an out-of-range value fails at start-up naming
the file and the key; the serve command refuses to start on such a file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from controller import deploy_config as dc
from hal.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SIM = (ROOT / "config" / "sim.toml").read_text()


@pytest.mark.parametrize("name", ["sim", "emulated", "stage-pc"])
def test_shipped_deployment_files_load(name):
    cfg = dc.load(ROOT / "config" / f"{name}.toml")
    assert cfg.loop.period_s == 400e-6 and cfg.zmq.batch_ticks == 25
    assert cfg.zmq.command.startswith("tcp://127.0.0.1:")      # loopback by default
    assert cfg.limits.soft_travel_m < cfg.stage.travel_limit_m == 22e-3
    if name == "sim":
        assert cfg.loop.backend == "sim" and cfg.hw_table == {}
    else:
        assert cfg.loop.backend == "hw" and "interferometer" in cfg.hw_table and cfg.hw_path.endswith(".toml")


def write(tmp_path, text, name="dep.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("old, new, key", [
    ("[zmq]", "[zmq]\nbatch_tics = 10", "batch_tics"),                       # unknown key
    ("fifo_priority = 80", 'fifo_priority = "high"', "fifo_priority"),       # wrong type
    ("fifo_priority = 80", "fifo_priority = 120", "fifo_priority"),          # out of range
    ("period_s = 400e-6", "period_s = -1.0", "period_s"),
    ("soft_travel_m = 20e-3", "soft_travel_m = 30e-3", "soft_travel_m"),     # outside +-22 mm
    ("gc_freeze = true", "gc_freeze = 1", "gc_freeze"),
    ("gc_freeze = true", "gc_freeze = true\ncpu_latency_us = -2", "cpu_latency_us"),
    ("[stage]", "[stage]\nmass = 3.0", "mass"),                              # unknown stage key
    ('backend = "sim"', 'backend = "sims"', "backend"),
    ('level = "info"', 'level = "loud"', "level"),
])
def test_bad_values_name_the_file_and_the_key(tmp_path, old, new, key):
    assert old in SIM
    p = write(tmp_path, SIM.replace(old, new, 1))
    with pytest.raises(ConfigError) as ei:
        dc.load(p)
    msg = str(ei.value)
    assert str(p) in msg and key in msg


def test_a_misspelt_key_names_the_one_meant(tmp_path):
    p = write(tmp_path, SIM.replace("[zmq]", "[zmq]\nbatch_tics = 10", 1))
    with pytest.raises(ConfigError, match=r"unknown key 'batch_tics' \(did you mean 'batch_ticks'\?\)"):
        dc.load(p)
    p = write(tmp_path, SIM.replace("[zmq]", "[zmq]\nfrobnicate = 10", 1))   # nothing close: no guess
    with pytest.raises(ConfigError) as ei:
        dc.load(p)
    assert "unknown key 'frobnicate'" in str(ei.value) and "did you mean" not in str(ei.value)


def test_unknown_section_and_missing_file(tmp_path):
    p = write(tmp_path, SIM + "\n[zmqq]\nx = 1\n")
    with pytest.raises(ConfigError, match=r"unknown section \[zmqq\] \(did you mean 'zmq'\?\)"):
        dc.load(p)
    with pytest.raises(ConfigError, match="no such config file"):
        dc.load(tmp_path / "nope.toml")


def test_cross_checks(tmp_path):
    p = write(tmp_path, SIM.replace("spin_s = 100e-6", "spin_s = 500e-6"))
    with pytest.raises(ConfigError, match="spin_s"):
        dc.load(p)
    p = write(tmp_path, SIM.replace('backend = "sim"', 'backend = "hw"'))
    with pytest.raises(ConfigError, match="hw_file"):
        dc.load(p)
    p = write(tmp_path, SIM + "\n[hw.interferometer]\nbaud = 3\n")
    with pytest.raises(ConfigError, match=r"\[hw\]"):   # [hw] without backend hw
        dc.load(p)


def test_hw_table_is_checked_strictly_at_load(tmp_path):
    hw = (ROOT / "config" / "hw-emulated.toml").read_text().replace("baudrate =", "baud_rate =", 1)
    write(tmp_path, hw, "hw-x.toml")
    text = (ROOT / "config" / "emulated.toml").read_text().replace("hw-emulated.toml", "hw-x.toml")
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        dc.load(p)
    assert "hw-x.toml" in str(ei.value) and "baud_rate" in str(ei.value)


def test_an_eds_path_is_relative_to_the_file_it_is_written_in_not_the_working_directory(tmp_path, monkeypatch):
    """[hw.amplifier] eds and [emulator] eds, as every path in a config file: a service
    started from / by systemd and a technician in their home directory read the same EDS."""
    from sim_backend.emulator import load_emulator_config
    d = tmp_path / "conf"
    (d / "eds").mkdir(parents=True)
    hw = (ROOT / "config" / "hw-emulated.toml").read_text()
    assert 'eds = ""' in hw
    write(d, hw.replace('eds = ""', 'eds = "eds/drive.eds"', 1), "hw-x.toml")
    p = write(d, (ROOT / "config" / "emulated.toml").read_text().replace("hw-emulated.toml", "hw-x.toml"))
    emu = write(d, (ROOT / "config" / "emulator.toml").read_text().replace('eds = ""', 'eds = "eds/drive.eds"', 1),
                "emu.toml")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert dc.load(p).hw_table["amplifier"]["eds"] == str(d / "eds" / "drive.eds")
    assert load_emulator_config(emu).emulator.eds == str(d / "eds" / "drive.eds")
    # an absolute path stays as it is
    write(d, hw.replace('eds = ""', f'eds = "{tmp_path}/x.eds"', 1), "hw-x.toml")
    assert dc.load(p).hw_table["amplifier"]["eds"] == f"{tmp_path}/x.eds"


def test_serve_refuses_to_start_on_a_bad_file(tmp_path):
    p = write(tmp_path, SIM.replace("[zmq]", "[zmq]\nhwm = 5", 1))
    out = subprocess.run([sys.executable, "-m", "tools.cli", "serve", "--config", str(p)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "hwm" in out.stderr and str(p) in out.stderr


def test_a_stall_limit_not_below_the_drives_watchdog_is_refused_before_any_device_is_touched():
    """[rt] max_stall_s must be below [hw.amplifier] watchdog_timeout_s: the service calls
    a stall a fault, with its reason, before the drive's own watchdog cuts the output."""
    import dataclasses

    from controller import deploy_config
    from controller.service.core import Service
    from hal.errors import ConfigError

    cfg = deploy_config.load(ROOT / "config" / "emulated.toml")
    bad = dataclasses.replace(cfg, rt=dataclasses.replace(cfg.rt, max_stall_s=60e-3))   # the watchdog: 50 ms
    with pytest.raises(ConfigError) as ei:
        Service(bad, realtime=False)          # no emulator runs: it must fail before opening anything
    assert "max_stall_s" in str(ei.value) and "watchdog_timeout_s" in str(ei.value)


def test_overrides_are_checked_as_the_file_and_keep_the_rest():
    """hal.config.with_overrides on a table with tuple-valued keys (what asdict gives)."""
    from drivers.config import hw_config
    from hal.config import with_overrides
    from hal.config import read_toml
    amp = hw_config(read_toml(ROOT / "config" / "hw-emulated.toml")["hw"]).amplifier
    out = with_overrides(amp, {"node_id": 5, "port": 29999}, prefix="amplifier.")
    assert (out.node_id, out.port) == (5, 29999)
    assert out.rpdo1_mapping == amp.rpdo1_mapping and out.watchdog_timeout_s == amp.watchdog_timeout_s
    with pytest.raises(ConfigError, match=r"amplifier\.node_id"):
        with_overrides(amp, {"node_id": 0}, prefix="amplifier.")
    with pytest.raises(ConfigError, match=r"unknown key 'amplifier\.nodeid'"):
        with_overrides(amp, {"nodeid": 5}, prefix="amplifier.")
