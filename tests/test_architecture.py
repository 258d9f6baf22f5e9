"""The layout's rules (docs/architecture.md, "What may import what"): every import in the
tree, at module level or inside a function, goes where the table of that page allows;
the service's processes stay apart; no module imports itself back through others."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOP = ("hal", "config", "drivers", "sim_backend", "controller", "tools")


def _modules() -> dict[str, Path]:
    out = {}
    for top in TOP:
        for p in sorted((ROOT / top).rglob("*.py")):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


MODULES = _modules()


def _imports(path: Path) -> set[str]:
    """Project modules imported anywhere in the file (`from pkg import mod` counts as pkg.mod)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] in TOP}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                and node.module.split(".")[0] in TOP:
            for a in node.names:
                full = f"{node.module}.{a.name}"
                found.add(full if full in MODULES else node.module)
    return found


def package(module: str) -> str:
    """The row of the table a module belongs to: controller.X or the top-level directory."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "controller" and len(parts) > 1 else parts[0]


def allowed_table() -> dict[str, set[str]]:
    text = (ROOT / "docs/architecture.md").read_text()
    table = text[text.index("| package | may import |"):]
    rows = {}
    for line in table.splitlines()[2:]:
        if not line.startswith("| `"):
            break
        pkg, may = (c.strip() for c in line.strip("|").split("|"))
        rows[pkg.strip("`")] = set(re.findall(r"`([\w.]+)`", may))
    return rows


def test_the_table_names_every_package():
    rows = allowed_table()
    present = {package(m) for m in MODULES if m != "controller"}
    assert present == set(rows), f"docs/architecture.md table vs the tree: {present ^ set(rows)}"


def test_every_import_goes_where_the_table_allows():
    rows = allowed_table()
    bad = []
    for mod, path in MODULES.items():
        if mod == "controller":
            continue
        own = package(mod)
        for target in _imports(path):
            if target == "controller":
                continue
            dep = package(target)
            if dep != own and dep not in rows[own]:
                bad.append(f"{mod} imports {target} ({own} may import: {', '.join(sorted(rows[own])) or 'nothing'})")
    assert not bad, "\n".join(bad)


def test_nothing_outside_tools_imports_tools():
    assert not [m for m, p in MODULES.items() if not m.startswith("tools")
                and any(t.startswith("tools") for t in _imports(p))]


def test_the_service_processes_stay_apart():
    imp = {m: _imports(MODULES[m]) for m in MODULES if m.startswith("controller.service.")}
    core, front = imp["controller.service.core"], imp["controller.service.frontend"]
    assert not core & {"controller.service.frontend", "controller.service.launcher", "controller.service.client"}
    assert "controller.service.core" not in front
    # the client is what a researcher's script imports: the protocol and the key loader only
    client = {t for t in imp["controller.service.client"] if t.startswith("controller")}
    assert client <= {"controller.service.protocol", "controller.service.auth"}, client


def test_no_import_cycles():
    graph = {m: {t for t in _imports(p) if t in MODULES and t not in (m, "controller")} for m, p in MODULES.items()}
    state: dict[str, int] = {}          # 1: on the path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                return path[path.index(t):] + [t]
            if t not in state and (cycle := visit(t)):
                return cycle
        state[m] = 2
        path.pop()
        return None

    for m in sorted(graph):
        if m not in state:
            cycle = visit(m)
            assert cycle is None, " -> ".join(cycle)


def test_the_rule_checker_sees_a_violation(tmp_path):
    """The checker itself: a function-level import of the front-end from the core is found."""
    src = tmp_path / "core.py"
    src.write_text("def f():\n    from controller.service import frontend\n    import tools.cli\n")
    assert _imports(src) == {"controller.service.frontend", "tools.cli"}
