"""Files parsed once per content stamp: a resolver that reads the same TOML, YAML or artifact hundreds
of times (a study's 460 cells) parses it once, and again whenever its modification time or size changes;
each caller gets its own deep copy."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Callable

_CACHE: dict = {}   # (parser, resolved path) -> ((mtime_ns, size), parsed)


def parsed(path: "str | Path", parse: Callable[[Path], Any]) -> Any:
    """``parse(path)``, from the cache while the file's (mtime_ns, size) is unchanged; a deep copy."""
    path = Path(path)
    st = path.stat()
    key, stamp = (parse, path.resolve()), (st.st_mtime_ns, st.st_size)
    cached = _CACHE.get(key)
    if cached is None or cached[0] != stamp:
        cached = _CACHE[key] = (stamp, parse(path))
    return copy.deepcopy(cached[1])
