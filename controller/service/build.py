"""What the core and the front-end both build from a deployment config before the loop
starts: the laws, the feedforward with the acceptance check on the same identified
plant, and the ranges that out_of_range is judged against (the axis:
controller.deploy_config.build_axis)."""

from __future__ import annotations

from typing import Any

from controller.deploy_config import DeployConfig
from controller.service import protocol as P
from hal.errors import HalError


def design_source(cfg: DeployConfig) -> dict[str, str]:
    """Which NCTF design the laws run (status `design`): the file, or the paper's
    numbers when the configured file does not exist."""
    path = cfg.resolve(cfg.loop.design)
    return {"path": str(path), "source": "file" if path.exists() else "paper_design (the file does not exist)"}


def build_laws(cfg: DeployConfig, log: Any) -> dict[str, Any]:
    """All laws of LAW_NAMES that the config makes available, built before the loop
    starts (a switch then only swaps a reference)."""
    from controller.laws.design_data import load_design
    from controller.laws.pddo import load_pddo_all
    from controller.laws.registry import LAW_NAMES, make_law, paper_design

    design_path = cfg.resolve(cfg.loop.design)
    if design_path.exists():
        design = load_design(design_path)
        log.info("design", source="file", path=str(design_path))
    else:
        design = paper_design()
        log.warning("design", source="paper_design", detail=f"{design_path} does not exist; using paper_design()")
        import sys
        print(f"nctf serve: warning: the design file {design_path} ([loop] design) does not exist: the NCTF laws "
              f"run the paper's design (paper_design()); status `design` says which", file=sys.stderr)
    pddo_path = cfg.resolve(cfg.loop.controllers)
    pddo = load_pddo_all(pddo_path) if pddo_path.exists() else {}
    if not pddo:
        log.warning("pddo_unavailable", detail=f"{pddo_path} does not exist")
    laws = {}
    for name in LAW_NAMES:
        if name.startswith("pddo") and name not in pddo:
            continue
        laws[name] = make_law(name, design=design, pddo=pddo, period_s=cfg.loop.period_s,
                              current_limit_a=cfg.limits.current_clamp_a)
    return laws


def build_feedforward(cfg: DeployConfig, log: Any):
    """The feedforward of the design file's [feedforward] table (None if it has none;
    an error if the deployment asks for it then) and the acceptance check built on the
    same identified plant (controller.loop.feasibility)."""
    from controller.laws.design_data import load_design
    from controller.laws.feedforward import Feedforward, load_feedforward
    from controller.loop.feasibility import Feasibility
    path = cfg.resolve(cfg.loop.design)
    ffd = load_feedforward(path) if path.exists() else None
    if ffd is None and cfg.loop.feedforward:
        if not path.exists():
            raise HalError(f"{cfg.path} [loop] feedforward = true, but the design file {path} ([loop] design) does "
                           "not exist (a typo? or run nctf design first)")
        raise HalError(f"{cfg.path} [loop] feedforward = true, but the design file {path} has no [feedforward] "
                       "table (re-run nctf design)")
    gain = ffd.gain_m_per_s2_per_a if ffd else (load_design(path).gain_m_per_s2_per_a if path.exists() else 6.12 / 10.5)
    feas = Feasibility.from_design(gain, ffd, cfg.limits.current_clamp_a, cfg.commands.current_fraction)
    ff = Feedforward(ffd, cfg.loop.period_s) if ffd is not None else None
    log.info("feedforward", available=ff is not None, enabled=bool(cfg.loop.feedforward), check=feas.source)
    return ff, feas


def ranges_of(cfg: DeployConfig) -> P.Ranges:
    """What out_of_range is judged against, from the deployment config."""
    lim, cl = cfg.limits, cfg.commands
    return P.Ranges(
        soft_travel_m=lim.soft_travel_m, period_s=cfg.loop.period_s, v_max_m_per_s=cl.v_max_m_per_s,
        a_max_m_per_s2=cl.a_max_m_per_s2, sine_amplitude_m=cl.sine_amplitude_m,
        sine_frequency_hz=cl.sine_frequency_hz, sine_cycles_max=cl.sine_cycles_max,
        trajectory_points_max=cl.trajectory_points_max, trajectory_dt_max_s=cl.trajectory_dt_max_s)
