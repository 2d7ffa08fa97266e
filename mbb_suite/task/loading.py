"""Loading: find a task (by name, path or recorded TOML text), read the TOML, resolve ``extends``,
apply ``--set key=value`` overrides, then validate (:mod:`mbb_suite.task.validate`)."""

from __future__ import annotations

import json
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

from mbb_suite.paths import TASKS
from mbb_suite.task.schema import Task, TaskError
from mbb_suite.task.validate import _parse


def available() -> list[str]:
    """Names of the task files shipped with the suite."""
    return sorted(p.stem for p in TASKS.glob("*.toml"))


def load(task: "str | Path | Task", overrides: "tuple[str, ...] | list[str]" = ()) -> Task:
    """Load a task by name (``"car"``, ``"quadrotor_v0"``, ...), by path to a TOML file, or from the
    resolved TOML text an artifact or run recorded (a string with a newline); ``overrides`` are
    ``"key=value"`` settings (``robot.mass=1.25``, ``action.low=[5,5]``, ``obstacles[1].low=[0,8]``)
    applied after ``extends``, validated like the file itself."""
    overrides = tuple(overrides)
    if isinstance(task, Task):
        if not overrides:
            return task
        return loads(task.source, task.path, overrides=task.overrides + overrides)
    if isinstance(task, str) and "\n" in task:
        return loads(task, Path("<resolved task>"), overrides=overrides)
    path = _locate(str(task))
    return _finish(path, _resolve(path, ()), overrides)


def loads(text: str, origin: "str | Path" = "<text>", overrides: "tuple[str, ...]" = ()) -> Task:
    """A task from TOML text (a recorded ``Task.source``); ``extends`` is resolved from ``origin``'s folder."""
    origin = Path(origin)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TaskError(f"{origin}: not valid TOML: {exc}") from exc
    return _finish(origin, _extend(origin, raw, ()), tuple(overrides))


def _locate(task: str, folder: Path | None = None) -> Path:
    path = Path(task)
    if path.suffix == ".toml":
        return path if folder is None or path.is_absolute() else folder / path
    if task not in available():
        raise TaskError(f"unknown task {task!r}: expected one of {available()} or a path to a .toml file")
    return TASKS / f"{task}.toml"


def _resolve(path: Path, chain: tuple[Path, ...]) -> dict:
    return _extend(path, read_toml(path, "task"), chain)


def _extend(path: Path, raw: dict, chain: tuple[Path, ...]) -> dict:
    """``raw`` on top of the task it ``extends``: tables merge key by key; arrays (including arrays of
    tables such as ``[[obstacles]]``) and region tables (``[goal]``, ``[trap]``, ``[model.goal]``)
    replace the base's whole."""
    if "extends" not in raw:
        return raw
    base_ref = raw.pop("extends")
    if not isinstance(base_ref, str):
        raise TaskError(f"{path}: field 'extends': expected a task name or a path, got {base_ref!r}")
    base_path = _locate(base_ref, path.parent)
    if base_path.resolve() in chain or base_path.resolve() == path.resolve():
        raise TaskError(f"{path}: field 'extends': {base_ref!r} extends itself (chain "
                        f"{' -> '.join(str(p) for p in (*chain, path, base_path))})")
    return _merge(_resolve(base_path, (*chain, path.resolve())), raw)


REGION_TABLES = ("goal", "trap")   # a region is one shape (disc or box): an extending file replaces it whole


def _merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for key, value in top.items():
        merge = isinstance(value, dict) and isinstance(out.get(key), dict) and key not in REGION_TABLES
        out[key] = _merge(out[key], value) if merge else value
    return out


def parse_override(text: str) -> tuple[list, Any]:
    """``"a.b[2].c=value"`` -> (``["a", "b", 2, "c"]``, value); the value is TOML (``1.25``, ``[5, 5]``,
    ``"wheels"``), a bare word is taken as a string."""
    if "=" not in text:
        raise TaskError(f"--set {text!r}: expected key=value (e.g. robot.mass=1.25)")
    key, value_text = (part.strip() for part in text.split("=", 1))
    keys: list = []
    for part in key.split("."):
        name, _, rest = part.partition("[")
        if not name or any(not c.isalnum() and c not in "_-" for c in name):
            raise TaskError(f"--set {text!r}: bad key {key!r}")
        keys.append(name)
        while rest:
            index, _, rest = rest.partition("]")
            if not index.isdigit() or (rest and not rest.startswith("[")):
                raise TaskError(f"--set {text!r}: bad index in {key!r}")
            keys.append(int(index))
            rest = rest[1:]
    try:
        value = tomllib.loads(f"v = {value_text}")["v"]
    except tomllib.TOMLDecodeError:
        if not value_text or any(c in value_text for c in "[]{}\"',= "):
            raise TaskError(f"--set {text!r}: the value {value_text!r} is not a TOML value") from None
        value = value_text
    return keys, value


def apply_overrides(raw: dict, overrides: "tuple[str, ...]", origin: Path) -> dict:
    """A copy of ``raw`` with ``key=value`` overrides set (tables are created as needed)."""
    raw = json.loads(json.dumps(raw))
    for text in overrides:
        keys, value = parse_override(text)
        node = raw
        for depth, key in enumerate(keys[:-1]):
            nxt = keys[depth + 1]
            if isinstance(key, int):
                if not isinstance(node, list) or key >= len(node):
                    raise TaskError(f"{origin}: --set {text!r}: index {key} is out of range")
                node = node[key]
                continue
            if not isinstance(node, dict):
                raise TaskError(f"{origin}: --set {text!r}: {'.'.join(map(str, keys[:depth]))} is not a table")
            node = node.setdefault(key, [] if isinstance(nxt, int) else {})
        last = keys[-1]
        if isinstance(last, int):
            if not isinstance(node, list) or last >= len(node):
                raise TaskError(f"{origin}: --set {text!r}: index {last} is out of range")
        elif not isinstance(node, dict):
            raise TaskError(f"{origin}: --set {text!r}: the parent of {last!r} is not a table")
        node[last] = value
    return raw


def read_toml(path: Path, kind: str) -> dict:
    """Parse a TOML file; a missing file or bad syntax raises :class:`TaskError` naming the file. A file is
    parsed once per content stamp (:func:`mbb_suite.io.stamped.parsed`); each call gets its own copy."""
    from mbb_suite.io.stamped import parsed

    if not path.is_file():
        raise TaskError(f"{path}: {kind} file not found")
    try:
        return parsed(path, _parse_toml)
    except tomllib.TOMLDecodeError as exc:
        raise TaskError(f"{path}: not valid TOML: {exc}") from exc


def _parse_toml(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def _finish(path: Path, raw: dict, overrides: tuple[str, ...]) -> Task:
    import tomli_w

    if overrides:
        raw = apply_overrides(raw, overrides, path)
    source = tomli_w.dumps(raw)
    label = Path(f"{path} (with --set {' '.join(overrides)})") if overrides else path
    task = _parse(label, json.loads(json.dumps(raw)))
    return replace(task, path=path.resolve() if path.exists() else path, source=source, overrides=overrides)

