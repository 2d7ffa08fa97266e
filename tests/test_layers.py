"""The package's layers run one way: task -> scene -> envs . models -> vi, mpc -> value -> rl ->
experiments -> viz (viz reads experiments' results) -> cli, bench. A module never imports a higher
layer, lazily or not (a plugin such as the training recorder is found by entry point instead), and no
module imports, lazily or not, a module that imports it back (directly or through others)."""

import ast
from pathlib import Path

import mbb_suite

RANK = {"io": 0, "paths": 0, "task": 1, "scene": 2, "envs": 3, "suite": 3, "models": 3, "vi": 4, "mpc": 4, "value": 5,
        "rl": 6, "experiments": 7, "viz": 8, "cli": 9, "bench": 9}
ROOT = Path(mbb_suite.__file__).parent


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "mbb_suite" else None


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "mbb_suite":
                yield from (f"mbb_suite.{alias.name}" for alias in node.names)
            else:
                yield node.module


def test_no_module_imports_a_higher_layer():
    problems = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        own = rel.parts[0].removesuffix(".py")
        if own == "__init__" or own not in RANK:
            continue
        for name in _imports(path):
            layer = _layer(name)
            if layer in RANK and RANK[layer] > RANK[own]:
                problems.append(f"{rel}: imports {name} ({layer} is above {own})")
    assert problems == []


def _module_name(path: Path, root: Path = ROOT) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported_modules(path: Path, modules: set[str], root: Path = ROOT):
    """The package modules ``path`` imports anywhere (top level or inside a function), relative imports
    resolved; ``from P import name`` is the module ``P.name`` where that is a module, else ``P``."""
    own = _module_name(path, root)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                base = ".".join(parts + ([base] if base else []))
            for alias in node.names:
                yield f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base


def _import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v):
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
            while not component or component[-1] != v:
                component.append(stack.pop())
                on_stack.discard(component[-1])
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_no_import_cycles():
    paths = {_module_name(p): p for p in ROOT.rglob("*.py")}
    graph = {name: {m for m in _imported_modules(path, set(paths)) if m in paths and m != name}
             for name, path in paths.items()}
    problems = [" <-> ".join(cycle) + ": " + "; ".join(f"{m} imports {', '.join(sorted(graph[m] & set(cycle)))}"
                                                       for m in cycle)
                for cycle in _import_cycles(graph)]
    assert problems == []


def test_the_cycle_check_sees_lazy_and_relative_imports(tmp_path):
    (tmp_path / "mbb_suite" / "viz").mkdir(parents=True)
    a, b = tmp_path / "mbb_suite" / "viz" / "a.py", tmp_path / "mbb_suite" / "viz" / "b.py"
    a.write_text("def f():\n    from mbb_suite.viz import b\n")
    b.write_text("from . import a\n")
    modules, root = {"mbb_suite.viz.a", "mbb_suite.viz.b"}, tmp_path / "mbb_suite"
    graph = {_module_name(p, root): set(_imported_modules(p, modules, root)) & modules for p in (a, b)}
    assert graph == {"mbb_suite.viz.a": {"mbb_suite.viz.b"}, "mbb_suite.viz.b": {"mbb_suite.viz.a"}}
    assert _import_cycles(graph) == [["mbb_suite.viz.a", "mbb_suite.viz.b"]]
    assert _import_cycles({"x": {"y"}, "y": set()}) == []


def test_every_module_is_under_500_lines():
    long = [f"{p.relative_to(ROOT)}: {n}" for p in ROOT.rglob("*.py") if (n := len(p.read_text().splitlines())) > 500]
    assert long == []
