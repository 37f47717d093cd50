"""The import graph runs one way: services may import fsd_common, never the reverse, and no two
modules import each other (directly or around a loop).

Read from the source with `ast`, so an import inside a function counts (a cycle hidden in a function
is still a cycle; it only fails later, at run time). `if TYPE_CHECKING:` imports do not count: they
never run. `importlib.import_module("...")` with a literal name counts like an import.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("fsd_common", "services")

# Cycles known and left for now, each as the set of its modules; the test fails when one is gone
# too, so the entry is removed with the fix.
KNOWN_CYCLES: list[set[str]] = []


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if "deploy" in path.relative_to(ROOT).parts:  # services/launcher/deploy: data, a symlink
                continue
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imported_names(module: str, path: Path) -> list[tuple[str, int]]:
    """(imported module or module.name, line) for every import that runs."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    found: list[tuple[str, int]] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.extend((a.name, node.lineno) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = module.split(".") if is_pkg else module.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            found.extend((f"{base}.{a.name}", node.lineno) for a in node.names)
            found.append((base, node.lineno))
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args):
            arg = node.args[0]
            if isinstance(arg, ast.JoinedStr) and arg.values:  # f"services.{name}.config": its literal head
                arg = arg.values[0]
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                found.append((arg.value.rstrip("."), node.lineno))
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def _graph() -> dict[str, dict[str, int]]:
    mods = _modules()
    graph: dict[str, dict[str, int]] = {m: {} for m in mods}
    for mod, path in mods.items():
        for name, line in _imported_names(mod, path):
            # `from a.b import c`: the module a.b.c if there is one, else a.b
            target = name if name in mods else name.rsplit(".", 1)[0] if "." in name else name
            if target in mods and target != mod:
                graph[mod].setdefault(target, line)
    return graph


def _cycles(graph: dict[str, dict[str, int]]) -> list[set[str]]:
    """Strongly connected components with more than one module (Tarjan, iteratively)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[set[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(graph[root]))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, it = work[-1]
            nxt = next(it, None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(graph[nxt])))
                elif nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = set()
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    comp.add(m)
                    if m == node:
                        break
                if len(comp) > 1:
                    out.append(comp)
    return out


def test_fsd_common_never_imports_services():
    mods = _modules()
    bad = [f"{mods[m].relative_to(ROOT)}:{line} imports {name}"
           for m in mods if m.split(".")[0] == "fsd_common"
           for name, line in _imported_names(m, mods[m]) if name.split(".")[0] == "services"]
    assert not bad, "fsd_common must not import services (pass what it needs in, e.g. a Registry):\n" + "\n".join(bad)


def test_there_are_no_import_cycles_beyond_the_known_ones():
    graph = _graph()
    cycles = _cycles(graph)
    unknown = [c for c in cycles if c not in KNOWN_CYCLES]

    def describe(comp: set[str]) -> str:
        edges = [f"  {a} -> {b} (line {graph[a][b]})" for a in sorted(comp) for b in sorted(graph[a]) if b in comp]
        return "\n".join(edges)

    assert not unknown, "import cycles:\n" + "\n\n".join(describe(c) for c in unknown)
    gone = [c for c in KNOWN_CYCLES if c not in cycles]
    assert not gone, f"fixed, so remove from KNOWN_CYCLES in {__file__}: {gone}"


def test_the_cycle_finder_finds_a_cycle_and_the_walker_sees_function_level_imports(tmp_path):
    """The two checks above pass trivially if the walk sees nothing: make sure it does."""
    assert _cycles({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}) == [{"a", "b", "c"}]
    src = tmp_path / "m.py"
    src.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import hidden\n"
                   "def f():\n    import services.x\n    from .y import z\n"
                   "    importlib.import_module(f'services.{x}.config')\n")
    names = {n for n, _ in _imported_names("pkg.m", src)}
    assert {"services.x", "pkg.y.z", "services"} <= names and "hidden" not in names
    graph = _graph()
    assert "fsd_common.config" in graph["services.recorder.config"]
