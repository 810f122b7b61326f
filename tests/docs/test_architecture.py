"""docs/architecture.md's layout and its import table are the code's.

The table "Who imports whom" lists, for each part (a sub-package of ``service``, a top-level
module of ``service``, a module of ``simulator_bridge`` or of ``gateway``), the other parts it imports, anywhere in
its files (function-level imports included). The test reads every import of the packages with
``ast`` and compares: a new import between parts needs its row changed in the same commit. It also
checks that the import graph of modules has no cycle and that every path the layout names exists.
"""

from __future__ import annotations

import ast
import re
from collections import defaultdict
from pathlib import Path

from service.procs import REPO

DOC = REPO / "docs" / "architecture.md"
PACKAGES = ("service", "simulator_bridge", "gateway")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in (REPO / pkg).rglob("*.py"):
            parts = f.relative_to(REPO).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """The project modules ``name`` imports (``from pkg import submodule`` counts as the submodule)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name in mods)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                target = ".".join([*base, *([node.module] if node.module else [])])
            else:
                target = node.module or ""
            subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in mods]
            found.update(subs)
            if len(subs) < len(node.names) and target in mods:
                found.add(target)
    found.discard(name)
    return found


def _part(module: str) -> str:
    """``service.<sub-package>`` for a module inside one, else the module itself."""
    parts = module.split(".")
    if parts[0] == "service" and len(parts) >= 2 and (REPO / "service" / parts[1]).is_dir():
        return ".".join(parts[:2])
    return module


def _module_graph() -> dict[str, set[str]]:
    mods = _modules()
    return {name: _imports(name, path, mods) for name, path in mods.items()}


def _documented() -> dict[str, set[str]]:
    text = DOC.read_text(encoding="utf-8")
    section = text.split("## Who imports whom", 1)[1].split("\n## ", 1)[0]
    table: dict[str, set[str]] = {}
    for part, targets in re.findall(r"^\| `([a-z_.]+)` \| (.*?) \|$", section, flags=re.M):
        table[part] = set(re.findall(r"`([a-z_.]+)`", targets))
    assert table, "docs/architecture.md has no 'Who imports whom' table"
    return table


def test_the_import_table_is_the_codes() -> None:
    actual: dict[str, set[str]] = defaultdict(set)
    for module, targets in _module_graph().items():
        actual[_part(module)]  # every part has a row, even one that imports nothing
        for target in targets:
            if _part(target) != _part(module):
                actual[_part(module)].add(_part(target))
    documented = _documented()
    assert set(documented) == set(actual), (
        f"parts missing from the table: {sorted(set(actual) - set(documented))}; "
        f"parts that do not exist: {sorted(set(documented) - set(actual))}")
    wrong = {p: (sorted(actual[p] - documented[p]), sorted(documented[p] - actual[p]))
             for p in actual if actual[p] != documented[p]}
    assert not wrong, f"part: (imports the table lacks, imports the code lacks): {wrong}"


def test_no_import_cycle() -> None:
    graph = _module_graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(u: str) -> None:
        state[u] = 1
        stack.append(u)
        for v in sorted(graph[u]):
            assert state.get(v) != 1, f"import cycle: {' -> '.join(stack[stack.index(v):] + [v])}"
            if v not in state:
                visit(v)
        stack.pop()
        state[u] = 2

    for u in sorted(graph):
        if u not in state:
            visit(u)


def test_the_bridge_never_imports_the_service() -> None:
    for module, targets in _module_graph().items():
        if module.startswith("simulator_bridge"):
            assert not [t for t in targets if t.startswith("service")], module


def test_the_gateway_never_imports_the_service() -> None:
    for module, targets in _module_graph().items():
        if module.startswith("gateway"):
            assert not [t for t in targets if t.startswith("service")], module  # HTTP only, like the bridge


def test_the_gateway_never_imports_the_bridge() -> None:
    for module, targets in _module_graph().items():
        if module.startswith("gateway"):  # the bridge uses the gateway's client, never the reverse
            assert not [t for t in targets if t.startswith("simulator_bridge")], module


def test_every_path_of_the_layout_exists() -> None:
    text = DOC.read_text(encoding="utf-8")
    layout = text.split("## Layout", 1)[1].split("```", 2)[1]
    stack: list[tuple[int, str]] = []
    checked = 0
    for line in layout.splitlines()[1:]:
        m = re.match(r"^( *)(\S+)", line)
        if not m:
            continue
        indent, name = len(m.group(1)), m.group(2)
        while stack and stack[-1][0] >= indent:
            stack.pop()
        path = "/".join([*(s for _, s in stack), name.rstrip("/")])
        assert (REPO / path).exists(), f"docs/architecture.md's layout names {path}, which does not exist"
        checked += 1
        if name.endswith("/"):
            stack.append((indent, name.rstrip("/")))
    assert checked > 20
