"""One source of truth (issue 13): where a fact must be repeated (a Literal type for the
strict config loader, the tables of the docs), these tests fail when the copies and the
one definition disagree."""

from __future__ import annotations

import re
import typing
from pathlib import Path

from controller.laws.base import LAW_NAMES
from controller.laws import registry
from controller.loop.recorder import CHANNELS, FLAG_ACTIVE, FLAG_CODE_SHIFT, FLAG_FAULT, FLAG_OVERRUN, FLAG_STALE
from controller.service.core import Service
from controller.service import protocol
from controller.study import analysis
from controller import deploy_config
from sim_backend.params import CONDITIONS

ROOT = Path(__file__).resolve().parents[1]


def test_law_names_one_list() -> None:
    hint = typing.get_type_hints(deploy_config.LoopSection)["controller"]
    assert typing.get_args(hint) == LAW_NAMES
    assert registry.LAW_NAMES is LAW_NAMES and protocol.LAW_NAMES is LAW_NAMES
    # docs/protocol.md's `controller` command lists the same names
    row = next(ln for ln in (ROOT / "docs" / "protocol.md").read_text().splitlines() if ln.startswith("| `controller` |"))
    named = re.findall(r"`([a-z]+(?:-[a-z]+)?)`", row.split("|")[2].split(";")[0])
    assert tuple(named[1:]) == LAW_NAMES, named   # named[0] is the argument `name`


def test_every_command_has_one_handler() -> None:
    """The core's dispatch table and the protocol's command table name the same commands."""
    handled = set(Service._QUERIES) | set(Service._COMMANDS)
    assert handled == set(protocol.COMMANDS)
    assert not set(Service._QUERIES) & set(Service._COMMANDS)


def test_telemetry_channels_one_list() -> None:
    assert protocol.TLM_DTYPES == {n: dt for n, (dt, _) in CHANNELS.items()}
    assert list(protocol.TLM_DTYPES) == list(CHANNELS)
    from tools.record import UNITS
    assert list(UNITS) == list(CHANNELS)
    # docs/protocol.md's tlm table: the same channels, in order, with the same dtypes
    rows = [ln for ln in (ROOT / "docs" / "protocol.md").read_text().splitlines()
            if re.match(r"^\| `[a-z_0-9]+`(, `[a-z_0-9]+`)* \| `<[a-z0-9]+`", ln)]
    documented = []
    for ln in rows:
        names, dtype = ln.split("|")[1], ln.split("|")[2].strip().strip("`")
        documented += [(n, dtype) for n in re.findall(r"`([a-z_0-9]+)`", names)]
    assert documented == [(n, dt) for n, (dt, _) in CHANNELS.items()]
    flags_row = next(ln for ln in rows if ln.startswith("| `flags` |"))
    assert (FLAG_ACTIVE, FLAG_FAULT, FLAG_OVERRUN, FLAG_STALE, FLAG_CODE_SHIFT) == (1 << 0, 1 << 1, 1 << 2, 1 << 3, 8)
    for text in ("bit 0 active", "bit 1 fault", "bit 2 overrun", "bit 3 stale", "bits 8-15 fault code"):
        assert text in flags_row and text in CHANNELS["flags"][1]


def test_conditions_one_list() -> None:
    assert list(analysis.CONDITION_PLANTS) == list(CONDITIONS)
    nominal = analysis.NOMINAL
    for name, scales in CONDITIONS.items():
        pl = analysis.CONDITION_PLANTS[name]
        assert pl.mass_kg == nominal.mass_kg * scales.get("mass_scale", 1.0)
        assert pl.viscous_n_s_per_m == nominal.viscous_n_s_per_m * scales.get("viscous_scale", 1.0)
    from controller.study import analysis_data, claims
    from tools import report
    assert analysis_data.CONDITIONS == claims.CONDITIONS == report.CONDITIONS == tuple(CONDITIONS)


def test_table1_copies_agree_with_the_papers_values() -> None:
    """The paper's Table 1 lives in controller/data/paper-results.toml; the dataclass
    defaults that must repeat it (the emulated stage, the linear plant, paper_design)
    agree with it."""
    import inspect

    from controller.study.claims import paper_tables
    from sim_backend.params import StageParams
    t1, t2 = paper_tables()
    st, lin = StageParams(), analysis.PlantModel()
    for key in ("mass_kg", "force_constant_n_per_a", "viscous_n_s_per_m", "coulomb_n"):
        assert getattr(st, key) == t1[key], key
        assert inspect.signature(registry.paper_design).parameters[key].default == t1[key], key
    for key in ("mass_kg", "force_constant_n_per_a", "viscous_n_s_per_m"):
        assert getattr(lin, key) == t1[key], key
    d = registry.paper_design()
    assert d.beta_1_per_s == t2["ar_cm"]["beta"] == t2["cm"]["beta"]


def test_stopping_distance_one_definition() -> None:
    from controller.laws import design_data
    from controller.design import procedure as design_procedure
    assert registry._stopping_distance_m is design_data.stopping_distance_m
    assert design_procedure.stopping_distance_m is design_data.stopping_distance_m


def test_comments_name_files_that_exist() -> None:
    """Every docs/*.md that the code, configs and tests name exists; the starting design's
    file names (outside the checkout) are not cited as if they were the project's."""
    missing, stale = [], []
    for top in ("controller", "hal", "drivers", "sim_backend", "tools", "config", "tests"):
        for path in (ROOT / top).rglob("*"):
            if path.suffix not in (".py", ".toml") or path.name == "test_single_source.py":
                continue
            text = path.read_text()
            missing += [f"{path.relative_to(ROOT)}: {m}" for m in re.findall(r"docs/[\w-]+\.md", text)
                        if not (ROOT / m).is_file()]
            stale += [f"{path.relative_to(ROOT)}: {m}" for m in re.findall(r"(?<![\w/-])(?:architecture|control-law)\.md|shared protocol\.md", text)]
    assert not missing and not stale, missing + stale
    for hw in (ROOT / "config").glob("hw-*.toml"):
        assert "merges" not in hw.read_text(), hw.name
