"""The package's layers run one way: task -> scene -> envs . models -> vi, mpc -> value -> rl ->
experiments -> viz (viz reads experiments' results) -> cli, bench. A module never imports a higher
layer, lazily or not (a plugin such as the training recorder is found by entry point instead)."""

import ast
from pathlib import Path

import mbb_suite

RANK = {"_io": 0, "paths": 0, "task": 1, "scene": 2, "envs": 3, "models": 3, "vi": 4, "mpc": 4, "value": 5,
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


def test_every_module_is_under_500_lines():
    long = [f"{p.relative_to(ROOT)}: {n}" for p in ROOT.rglob("*.py") if (n := len(p.read_text().splitlines())) > 500]
    assert long == []
