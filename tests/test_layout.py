"""The layout's one-way rules: the floors of the house, no import circle, drivers without the core.

Every module of ``fleetd`` and ``drivers`` has a floor (:data:`FLOORS`); a module imports only
modules of the floors its own floor may import (:data:`MAY_IMPORT`), lazy imports inside
functions included, so data flows one way and so do imports: the command line is the top floor
(nothing imports it), the pure core imports no I/O, the view's parts import neither the daemon
nor the records, the drivers never load the control core.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT

PACKAGES = ("fleetd", "drivers")

FLOORS: dict[str, tuple[str, ...]] = {
    # the leaves every floor may use: errors, config, geometry, the shared encoders and options
    "leaf": (
        "fleetd", "fleetd.errors", "fleetd.config", "fleetd.kinematics", "fleetd.geometry",
        "fleetd.graph", "fleetd.gridmap", "fleetd.gridmap_kernels", "fleetd.geometry_kernels",
        "fleetd.team", "fleetd.encoding", "fleetd.args", "fleetd.jit",
    ),
    # the pure core: no I/O, no clocks, no Zenoh
    "safety": ("fleetd.safety.*",),
    "control": ("fleetd.control.*", "fleetd.baseline"),
    # the runtime's wire: keys and payloads, sessions, the timer, the state file, systemd
    "wire": (
        "fleetd.runtime", "fleetd.runtime.keys", "fleetd.runtime.channels",
        "fleetd.runtime.session", "fleetd.runtime.signals", "fleetd.runtime.rate",
        "fleetd.runtime.notify", "fleetd.runtime.state", "fleetd.runtime.plan_worker",
    ),
    # the view's parts: the sinks and servers the runtime and the simulator write to
    "view": ("fleetd.view.*",),
    # the daemon and its parts, the records
    "runtime": ("fleetd.runtime.*",),
    # the drivers, on the leaves, the wire and the safety latch
    "drivers": ("drivers.*",),
    # the programs: the simulator, the plots, the browser view
    "apps": ("fleetd.sim", "fleetd.plot", "fleetd.view.page"),
    # the command lines and the demo (which starts processes): nothing imports them
    "top": ("fleetd.cli", "fleetd.__main__", "fleetd.demo", "drivers.cli"),
}
"""Module name or ``package.*`` -> floor (the most specific entry wins)."""

MAY_IMPORT: dict[str, set[str]] = {
    "leaf": {"leaf"},
    "safety": {"leaf", "safety"},
    "control": {"leaf", "control"},
    "wire": {"leaf", "wire"},
    "view": {"leaf", "wire", "view"},
    "runtime": {"leaf", "safety", "control", "wire", "view", "runtime"},
    "drivers": {"leaf", "safety", "wire", "drivers"},
    "apps": {"leaf", "safety", "control", "wire", "view", "runtime", "apps"},
    "top": {"leaf", "safety", "control", "wire", "view", "runtime", "drivers", "apps", "top"},
}
"""Floor -> the floors its modules may import."""

KNOWN_CIRCLES: set[frozenset[str]] = {
    # issue 21's map planner: each module imports the other inside functions (GridPlanner uses
    # planner.goal_refusal / waypoints_along; TeamPlanner.from_config builds a GridPlanner).
    # Left to the map module's owner: move the two helpers to a module both import.
    frozenset({"fleetd.control.planner", "fleetd.control.gridplan"}),
}
"""Import circles known and waiting for their fix (each must still exist: see the test)."""


def modules() -> dict[str, Path]:
    """Every module of :data:`PACKAGES`, by dotted name (a package by its ``__init__``)."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def _nodes(tree: ast.AST, typing: bool) -> list[ast.AST]:
    """Every node of ``tree``; without ``typing``, not those under ``if TYPE_CHECKING:``."""
    out: list[ast.AST] = []
    stack = [tree]
    while stack:
        node = stack.pop()
        out.append(node)
        if not typing and isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            stack.extend(node.orelse)
            continue
        stack.extend(ast.iter_child_nodes(node))
    return out


def imports(name: str, path: Path, known: dict[str, Path], typing: bool = True) -> set[str]:
    """The modules of ``known`` that ``name`` imports, anywhere in its code.

    ``from package import submodule`` counts as importing the submodule; importing one of the
    module's own packages (``from fleetd.control import linalg`` in ``fleetd.control.hqp``) is
    not counted: a package is always loaded before its modules. With ``typing`` False the
    imports for type checkers only (``if TYPE_CHECKING:``), which never run, are left out.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    for node in _nodes(tree, typing):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                mod = ".".join([*base, *([node.module] if node.module else [])])
            else:
                mod = node.module or ""
            subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in known]
            found.update(subs)
            if len(subs) < len(node.names):
                found.add(mod)
    out: set[str] = set()
    for mod in found:
        while mod and mod not in known:
            mod = mod.rpartition(".")[0]
        if mod and mod != name and not name.startswith(mod + "."):
            out.add(mod)
    return out


def floor_of(name: str) -> str | None:
    """The floor of module ``name`` (:data:`FLOORS`), or None when it has none."""
    best: tuple[int, str] | None = None
    for floor, patterns in FLOORS.items():
        for pat in patterns:
            if pat == name:
                return floor
            if pat.endswith(".*") and (name == pat[:-2] or name.startswith(pat[:-1])):
                depth = pat.count(".")
                if best is None or depth > best[0]:
                    best = (depth, floor)
    return None if best is None else best[1]


def graph(typing: bool = True) -> dict[str, set[str]]:
    """Module -> the modules it imports (of :data:`PACKAGES`; ``typing``: see :func:`imports`)."""
    known = modules()
    return {name: imports(name, path, known, typing) for name, path in known.items()}


def test_every_module_has_a_floor() -> None:
    """A new module is placed on a floor of the table before it may land."""
    missing = sorted(m for m in modules() if floor_of(m) is None)
    assert not missing, f"modules without a floor in tests/test_layout.py FLOORS: {missing}"


def test_imports_go_down_the_floors() -> None:
    """Every import, lazy ones included, goes to a floor the importer's floor may use."""
    bad = []
    for name, deps in sorted(graph().items()):
        mine = floor_of(name)
        for dep in sorted(deps):
            theirs = floor_of(dep)
            if mine is not None and theirs is not None and theirs not in MAY_IMPORT[mine]:
                bad.append(f"{name} ({mine}) imports {dep} ({theirs})")
    assert not bad, "imports up the floors:\n" + "\n".join(bad)


def test_nothing_imports_the_command_line() -> None:
    """``fleetd.cli`` is the top floor: no module imports it (it imports the others)."""
    users = sorted(
        n for n, deps in graph().items() if "fleetd.cli" in deps and n != "fleetd.__main__"
    )
    assert users == [], users


def test_there_is_no_import_circle() -> None:
    """The import graph has no cycle (a module never imports, even indirectly, itself).

    Imports for type checkers only are left out: they never run.
    """
    g = graph(typing=False)
    state: dict[str, int] = {}  # 1: on the path, 2: done
    path: list[str] = []
    cycles: list[list[str]] = []

    def visit(node: str) -> None:
        state[node] = 1
        path.append(node)
        for dep in sorted(g[node]):
            if state.get(dep) == 1:
                cycles.append([*path[path.index(dep):], dep])
            elif dep not in state:
                visit(dep)
        path.pop()
        state[node] = 2

    for node in sorted(g):
        if node not in state:
            visit(node)
    found = {frozenset(c) for c in cycles}
    new = [c for c in cycles if frozenset(c) not in KNOWN_CIRCLES]
    assert not new, "import circles: " + "; ".join(" -> ".join(c) for c in new)
    assert KNOWN_CIRCLES <= found, f"fixed, remove from KNOWN_CIRCLES: {KNOWN_CIRCLES - found}"


def test_the_checks_see_an_upward_import(tmp_path: Path) -> None:
    """The parser finds lazy, relative and package imports (so the floors' test can fail)."""
    src = tmp_path / "m.py"
    src.write_text(
        "from fleetd.control import linalg\n"
        "def f():\n    from fleetd.cli import main\n    import fleetd.runtime.daemon\n"
        "from . import keys\n"
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from fleetd.demo import Demo\n"
    )
    known = {n: Path() for n in ("fleetd.cli", "fleetd.control", "fleetd.control.linalg",
                                 "fleetd.runtime", "fleetd.runtime.daemon",
                                 "fleetd.runtime.keys", "fleetd.demo")}
    got = imports("fleetd.runtime.m", src, known, typing=False)
    assert got == {"fleetd.control.linalg", "fleetd.cli", "fleetd.runtime.daemon",
                   "fleetd.runtime.keys"}
    assert imports("fleetd.runtime.m", src, known) == got | {"fleetd.demo"}
    assert floor_of("fleetd.runtime.keys") == "wire" and floor_of("fleetd.runtime.m") == "runtime"
    assert "top" not in MAY_IMPORT[floor_of("fleetd.runtime.m") or ""]


def test_drivers_do_not_import_the_control_core() -> None:
    """Importing every driver module loads no ``fleetd.control`` module and no proxsuite."""
    code = (
        "import sys, drivers.cli, drivers.driver, drivers.localization, drivers.backends.fake,"
        " drivers.backends.ros2, drivers.ros2_wire;"
        "bad = sorted(m for m in sys.modules if m.startswith('fleetd.control') or "
        "m == 'proxsuite'); print(','.join(bad))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == "", f"drivers import the control core: {out.stdout.strip()}"
