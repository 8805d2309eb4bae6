"""The package's shape: no import cycle, the layers of docs/architecture.md, no private names
across case studies, and imports at module top (deferred only for heavy optional dependencies).

Everything here reads the source with ``ast``; nothing imports rovercore, so the checks are fast
and a cycle cannot hide behind whichever module happens to be imported first.
"""

from __future__ import annotations

import ast
import pathlib
from dataclasses import dataclass

import pytest

SRC = pathlib.Path(__file__).resolve().parents[1] / "src"
PACKAGE = "rovercore"

# Layers, lowest first (docs/architecture.md). A module may import modules of its own layer or
# lower ones; bounds (1a) sits below controllers (1b), so bounds never imports controllers.
CORE = {"_util", "grid", "interval", "perception", "state_error", "dynamics", "systems", "failure_sets", "value", "programs",
        "parallel", "replay"}
LAYER_RANK = {"core": 0, "bounds": 1, "controllers": 2, "verification": 3, "falsify": 4, "cases": 5,
              "cli": 6}
LAYER_OF_TOP = {"hj": "core", "bounds": "bounds", "controllers": "controllers", "closed_loop": "verification",
                "verification": "verification", "rollout": "verification", "sampled_data": "verification",
                "refinement": "verification",
                "falsify": "falsify",
                "cases": "cases", "cli": "cli", **{name: "core" for name in CORE}}

# Third-party packages that may be imported inside a function: heavy, optional, or both.
DEFERRABLE = {"torch", "onnx", "onnxruntime", "numba", "matplotlib", "immrax", "auto_LiRPA", "dask",
              "distributed", "hj_reachability"}


@dataclass(frozen=True)
class Import:
    importer: str  # module that imports
    target: str  # module (or package) whose code runs, resolved to an absolute name
    names: tuple  # names taken from it (``from target import a, b``), () for ``import target``
    line: int
    in_function: bool
    third_party: str | None  # top-level package name of a non-rovercore import
    has_comment: bool  # a comment on the import's line or the line above


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for path in sorted((SRC / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES.get(name, pathlib.Path()).name == "__init__.py"


def _resolve_relative(importer: str, level: int, module: str | None) -> str:
    base = importer.split(".") if _is_package(importer) else importer.split(".")[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def _function_ranges(tree) -> list[tuple[int, int]]:
    return [(node.lineno, node.end_lineno) for node in ast.walk(tree)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))]


def _imports_of(name: str, path: pathlib.Path) -> list[Import]:
    text = path.read_text()
    lines = text.splitlines()
    tree = ast.parse(text, filename=str(path))
    functions = _function_ranges(tree)

    def in_function(line):
        return any(lo < line <= hi for lo, hi in functions)

    def commented(line):
        # the import's own line, or the comment heading the group of imports it belongs to
        if "#" in lines[line - 1]:
            return True
        above = line - 2
        while above >= 0 and lines[above].strip().startswith(("import ", "from ")):
            above -= 1
        return above >= 0 and lines[above].strip().startswith("#")

    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                top = alias.name.split(".")[0]
                found.append(Import(name, alias.name, (), node.lineno, in_function(node.lineno),
                                    None if top == PACKAGE else top, commented(node.lineno)))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                target = _resolve_relative(name, node.level, node.module)
            else:
                target = node.module or ""
            top = target.split(".")[0]
            if top == "__future__":
                continue
            found.append(Import(name, target, tuple(a.name for a in node.names), node.lineno,
                                in_function(node.lineno), None if top == PACKAGE else top,
                                commented(node.lineno)))
    return found


IMPORTS = {name: _imports_of(name, path) for name, path in MODULES.items()}


def _ancestors(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def _edges(imp: Import) -> set[str]:
    """Modules whose code runs because of this import, that the importer has not already run:
    the target, its packages' ``__init__`` (except the importer's own, which run before it),
    and the submodules a ``from package import submodule`` names."""
    if imp.third_party is not None:
        return set()
    run = set()
    own = set(_ancestors(imp.importer))
    for module in _ancestors(imp.target) + [imp.target]:
        if module in MODULES and module not in own and module != imp.importer:
            run.add(module)
    for name in imp.names:
        sub = f"{imp.target}.{name}"
        if sub in MODULES and sub != imp.importer:
            run.add(sub)
    return run


def _graph() -> dict[str, set[str]]:
    return {name: set().union(*(_edges(i) for i in IMPORTS[name] if not i.in_function)) if IMPORTS[name] else set()
            for name in MODULES}


def _where(imp: Import) -> str:
    return f"{MODULES[imp.importer].relative_to(SRC.parent)}:{imp.line}"


def _statement(imp: Import) -> str:
    return f"from {imp.target} import {', '.join(imp.names)}" if imp.names else f"import {imp.target}"


def _layer(name: str) -> str | None:
    parts = name.split(".")
    if len(parts) == 1:
        return None  # the package's public surface re-exports every layer
    return LAYER_OF_TOP.get(parts[1])


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each as a cycle path."""
    index, low, stack, on_stack, components = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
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
            if len(component) > 1 or v in graph[v]:
                components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return components


def _cycle_path(graph, component) -> list[str]:
    """One cycle through the component's first module, for the error message."""
    members = set(component)
    start = component[0]
    path, seen = [start], {start}
    while True:
        nxt = sorted(w for w in graph[path[-1]] if w in members)
        back = [w for w in nxt if w == start]
        if back and len(path) > 1:
            return path + [start]
        fresh = [w for w in nxt if w not in seen]
        if not fresh:
            return path + [nxt[0]] if nxt else path
        path.append(fresh[0])
        seen.add(fresh[0])


def test_every_module_has_a_layer():
    missing = [name for name in MODULES if name != PACKAGE and _layer(name) is None]
    assert not missing, (f"modules without a layer: {missing}; add their top-level name to LAYER_OF_TOP "
                         "in tests/test_architecture.py and to docs/architecture.md")


def test_the_module_import_graph_has_no_cycle():
    graph = _graph()
    cycles = [" -> ".join(_cycle_path(graph, c)) for c in _cycles(graph)]
    assert not cycles, "import cycles (module level, package __init__ included):\n  " + "\n  ".join(cycles)


def test_lower_layers_never_import_higher_ones():
    bad = []
    for name, imports in IMPORTS.items():
        layer = _layer(name)
        if layer is None:
            continue
        for imp in imports:
            targets = _edges(imp)
            if PACKAGE in targets:
                bad.append(f"{_where(imp)}: {_statement(imp)} runs the package root (import the module "
                           "that defines the name instead)")
            higher = sorted({f"{_layer(t)}" for t in targets
                             if _layer(t) is not None and LAYER_RANK[_layer(t)] > LAYER_RANK[layer]})
            if higher:
                bad.append(f"{_where(imp)}: {name} ({layer}) {_statement(imp)} (layer {', '.join(higher)})")
    assert not bad, "layering violations (docs/architecture.md):\n  " + "\n  ".join(bad)


def _case_package(name: str) -> str | None:
    parts = name.split(".")
    return ".".join(parts[:3]) if len(parts) >= 3 and parts[1] == "cases" else None


def test_cases_use_only_public_names_of_other_modules():
    bad = []
    for name, imports in IMPORTS.items():
        if _layer(name) != "cases":
            continue
        own = _case_package(name) or name
        module_aliases = {}
        for imp in imports:
            if imp.third_party is not None:
                continue
            same_case = imp.target == own or imp.target.startswith(own + ".")
            if same_case or imp.target == f"{PACKAGE}._util":
                continue
            private_module = [p for p in imp.target.split(".")[1:] if p.startswith("_")]
            if private_module:
                bad.append(f"{_where(imp)}: {name} imports the private module {imp.target}")
            for n in imp.names:
                sub = f"{imp.target}.{n}"
                if n.startswith("_") and sub != f"{PACKAGE}._util":
                    bad.append(f"{_where(imp)}: {name} imports the private name {imp.target}.{n}")
        # private attributes read through an imported module: ``from ... import systems``; ``systems._f``
        tree = ast.parse(MODULES[name].read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                target = _resolve_relative(name, node.level, node.module) if node.level else (node.module or "")
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    if sub in MODULES:
                        module_aliases[alias.asname or alias.name] = sub
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name in MODULES and alias.asname:
                        module_aliases[alias.asname] = alias.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in module_aliases and node.attr.startswith("_")
                    and not node.attr.startswith("__")):
                target = module_aliases[node.value.id]
                if target.startswith(own + ".") or target == f"{PACKAGE}._util":
                    continue
                bad.append(f"{MODULES[name].relative_to(SRC.parent)}:{node.lineno}: {name} reads the private "
                           f"name {target}.{node.attr}")
    assert not bad, "cases must use the public API of other modules:\n  " + "\n  ".join(sorted(set(bad)))


def test_no_function_level_imports_except_heavy_optional_dependencies():
    bad = []
    for imports in IMPORTS.values():
        for imp in imports:
            if not imp.in_function:
                continue
            if imp.third_party is None:
                bad.append(f"{_where(imp)}: {_statement(imp)} inside a function (a rovercore module: "
                           "import it at module top; if that makes a cycle, fix the layering)")
            elif imp.third_party not in DEFERRABLE:
                bad.append(f"{_where(imp)}: {_statement(imp)} inside a function (not a heavy optional "
                           "dependency: import it at module top)")
    assert not bad, "imports belong at module top:\n  " + "\n  ".join(bad)


def test_deferred_imports_say_why():
    bad = [f"{_where(imp)}: {_statement(imp)} deferred without a comment saying which dependency and why"
           for imports in IMPORTS.values() for imp in imports
           if imp.in_function and imp.third_party in DEFERRABLE and not imp.has_comment]
    assert not bad, "\n  ".join(["deferred imports need a one-line reason:"] + bad)


@pytest.mark.parametrize("importer, source, expected", [
    ("rovercore.bounds.window", "from .. import grid", {"rovercore.grid"}),
    ("rovercore.bounds.window", "from . import table", {"rovercore.bounds.table"}),
    ("rovercore.controllers.mlp", "from ..bounds import nn", {"rovercore.bounds", "rovercore.bounds.nn"}),
    ("rovercore.cases.rover", "from .case import run", {"rovercore.cases.rover.case"}),
    ("rovercore.cases.rover.case", "from ...grid import Grid", {"rovercore.grid"}),
])
def test_relative_imports_resolve_as_python_does(importer, source, expected):
    # the checks above are only as good as this resolution (a package's own __init__ and its
    # ancestors have run before any of its modules, so they are no edges)
    node = ast.parse(source).body[0]
    target = _resolve_relative(importer, node.level, node.module)
    imp = Import(importer, target, tuple(a.name for a in node.names), 1, False, None, False)
    assert _edges(imp) == expected


def test_a_cycle_is_found():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycle_path(graph, ["a", "b", "c"]) == ["a", "b", "c", "a"]


def test_the_public_surface_is_explicit():
    # rovercore/__init__.py re-exports each name as ``from .x import Name as Name`` and lists
    # exactly those in __all__ (one explicit surface: nothing public by accident)
    tree = ast.parse(MODULES[PACKAGE].read_text())
    exported, implicit = set(), []
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            for alias in node.names:
                if alias.asname != alias.name:
                    implicit.append(f"line {node.lineno}: {alias.name} (write `{alias.name} as {alias.name}`)")
                else:
                    exported.add(alias.name)
    listed = set()
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
            listed = {elt.value for elt in node.value.elts}
    assert not implicit, "re-exports without `as`:\n  " + "\n  ".join(implicit)
    assert listed - {"__version__"} == exported, (
        f"__all__ and the re-exports differ: only in __all__ {sorted(listed - exported - {'__version__'})}, "
        f"only imported {sorted(exported - listed)}")
