"""The package layout keeps its layers (shared/DESIGN.md), read from the source with ``ast``.

Layers, each importing only from lower ones (and layer 3's groups never from one another):
  1. the core: coplan.types, geometry, config, errors, candidates, route
  2. coplan.data
  3. coplan.sim | predictors | planners
  4. coplan.api (the public face, with the demo and the closed-loop benchmark: the only place the three
     groups meet)
  5. the CLI (coplan.cli), bench/, examples/
Every import counts, at module level or inside a function (a lazy import is a dependency too);
only imports under ``if TYPE_CHECKING:`` are left out.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("coplan", "predictors", "planners")
CORE = {"coplan.types", "coplan.geometry", "coplan.config", "coplan.errors", "coplan.candidates", "coplan.route"}
FACE = ("coplan.api",)
COMMANDS = ("coplan.cli", "coplan.__main__")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def layer(name: str) -> tuple[int, str]:
    """(layer, group) of a module of the three packages."""
    if name == "coplan" or any(_under(name, p) for p in FACE):
        return 4, "face"
    if any(_under(name, p) for p in COMMANDS):
        return 5, "commands"
    if name in CORE:
        return 1, "core"
    if _under(name, "coplan.data") or _under(name, "coplan.resources") or name == "coplan.viz":
        return 2, "data"
    if _under(name, "coplan.sim"):
        return 3, "sim"
    if _under(name, "predictors"):
        return 3, "predictors"
    if _under(name, "planners"):
        return 3, "planners"
    raise AssertionError(f"module {name} has no layer: add it to tests/test_layers.py")


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    return skip


def imports(name: str, path: Path) -> list[tuple[str, list[str], int]]:
    """(imported module, imported names, line) of every import of one file, resolved to modules:
    ``from a.b import c`` is the module a.b.c when that is a module, else a.b."""
    tree = ast.parse(path.read_text(), filename=str(path))
    skip = _type_checking_nodes(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parent + ([base] if base else []))
            for a in node.names:
                full = f"{base}.{a.name}"
                out.append((full, [], node.lineno) if full in MODULES else (base, [a.name], node.lineno))
    return out


def _edges() -> dict[str, set[str]]:
    graph = {}
    for name, path in MODULES.items():
        targets = {mod for mod, _, _ in imports(name, path) if mod in MODULES}
        graph[name] = {t for t in targets if t != name and not _under(name, t)}  # its own package is no edge
    return graph


def test_every_module_has_a_layer():
    for name in MODULES:
        layer(name)


def test_no_import_from_a_lower_layer_to_a_higher_one_nor_across_layer_three():
    bad = []
    for name, path in MODULES.items():
        mine, group = layer(name)
        for mod, _, line in imports(name, path):
            if mod.split(".")[0] not in PACKAGES or mod not in MODULES:
                continue
            theirs, their_group = layer(mod)
            if theirs > mine or (theirs == mine == 3 and their_group != group):
                bad.append(f"{path.relative_to(ROOT)}:{line} ({mine} {group}) imports {mod} ({theirs} {their_group})")
    assert not bad, "\n".join(bad)


def test_the_import_graph_has_no_loop():
    graph = _edges()
    index, low, stack, on_stack, loops = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                loops.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not loops, f"import loops: {loops}"


@pytest.mark.parametrize("folder", PACKAGES + ("bench", "examples"))
def test_no_private_name_is_imported_from_another_module(folder):
    bad = []
    for path in (ROOT / folder).rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        for mod, names, line in imports(name, path):
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if mod.rpartition(".")[2].startswith("_") and mod.split(".")[0] in PACKAGES and not mod.endswith("__main__"):
                private.append(mod)
            if private and mod != name:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {private} from {mod}")
    assert not bad, "\n".join(bad)


def test_the_checks_catch_what_they_look_for(tmp_path):
    """The resolver sees a from-import of a submodule, a lazy import and a private name."""
    src = tmp_path / "probe.py"
    src.write_text("from coplan.data import tfd\n\ndef f():\n    from planners.refine_nlp import _x\n")
    found = imports("coplan.probe", src)
    assert ("coplan.data.tfd", [], 1) in found and any(names == ["_x"] for _, names, _ in found)
    assert layer("coplan.data.tfd") == (2, "data") and layer("planners.scoring") == (3, "planners")
