"""V^M per arena and the acceptance of an arena by the VI (docs/design.md D12).

* :func:`solve_arena` -- the grid VI of an arena's reduced model (the family's ``[vi]``), solved on
  first use and cached by its *model hash* (with the ``[vi]`` settings and γ: :func:`cache_key`), in
  memory (the last :data:`MEMORY_SOLUTIONS`, at most :data:`MEMORY_BYTES` of grids: a quadrotor grid is
  a few MB) and as ``<data>/arenas/vi_<key>.npz`` (``<data>`` =
  ``$MBB_DATA`` or ``./data``, :func:`mbb_suite.paths.user_data_dir`), written atomically and loaded
  with the usual model-hash / γ / checksum checks (a damaged file is solved again).
* :func:`verdict` -- is arena ``i`` accepted? A layout the generator cannot place is rejected
  (``placement``); otherwise the VI at γ = :data:`~mbb_suite.vi.DEFAULT_GAMMA` (whatever γ a learner
  uses, so a split's ids do not depend on the algorithm) decides: the arena is accepted iff
  V^M at the centre of the start region is above :data:`ACCEPT_ABOVE` = 0. The VI models no timeout,
  so a start that cannot reach the goal can still avoid every event forever: its value is at most 0
  (it is not at or below the collision value: a goal walled off by two boxes measured -29.5 at the
  start against the collision's -400), while any path to the goal gives γ^k · 1000 > 0 (only the goal
  pays a positive reward). Verdicts are cached per family hash in ``<data>/arenas/<family>-<hash>.json``.
* :class:`Catalogue` -- a split's accepted arenas in id order (what ``n_arenas`` counts) and the
  rejections met on the way (:meth:`Catalogue.rejections`); the env of :mod:`mbb_suite.envs.arenas`
  reads it.
* :func:`arena_env` -- the Gymnasium entry point of ``MBB/CarArena-v1`` and ``MBB/QuadrotorArena-v1``.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mbb_suite import paths
from mbb_suite.envs.arenas import ARENA_CLASSES
from mbb_suite.io.atomic import write_text
from mbb_suite.task import Task, families
from mbb_suite.vi.artifact import VIResult, load, save
from mbb_suite.vi.settings import DEFAULT_GAMMA, read_settings
from mbb_suite.vi.solver import solve

ACCEPT_ABOVE = 0.0
MEMORY_SOLUTIONS = 256        # VI grids kept in memory (about 50 kB each for the car's 25 x 25 x 9) ...
MEMORY_BYTES = 1 << 30        # ... and at most this many bytes of them (a quadrotor family's grid: ~4 MB)
MEMORY_TASKS = 1024           # arena tasks kept in memory (building one parses and hashes a task: ~10 ms)

__all__ = ["ACCEPT_ABOVE", "Verdict", "Catalogue", "arena_env", "arena_task", "cache_dir", "cache_key",
           "solve_arena", "start_centre", "verdict"]

_SOLUTIONS: "OrderedDict[str, VIResult]" = OrderedDict()
_TASKS: "OrderedDict[tuple[str, int], Task]" = OrderedDict()
_VERDICTS: dict[tuple[str, str], dict[int, "Verdict"]] = {}
_ACCEPTED: dict[tuple[str, str, str], dict] = {}


def cache_dir() -> Path:
    """``<data>/arenas``: the cached V^M grids and verdicts (not created here)."""
    return paths.user_data_dir() / "arenas"


def _remember(cache: OrderedDict, key, value, limit: int, size=None, max_bytes: int | None = None):
    """Put ``value`` in the LRU ``cache``: at most ``limit`` entries and, with ``size`` (bytes of an
    entry), at most ``max_bytes`` in all (the newest entry is always kept)."""
    cache[key] = value
    cache.move_to_end(key)
    while len(cache) > limit or (size is not None and len(cache) > 1
                                 and sum(size(v) for v in cache.values()) > max_bytes):
        cache.popitem(last=False)
    return value


def _grid_bytes(result: VIResult) -> int:
    return int(result.values.nbytes + result.events.nbytes)


def arena_task(family, i: int) -> Task:
    """:func:`mbb_suite.task.families.arena`, memoised (``ValueError`` for a placement rejection)."""
    fam = families.load_family(family)
    key = (fam.hash, int(i))
    if key in _TASKS:
        _TASKS.move_to_end(key)
        return _TASKS[key]
    return _remember(_TASKS, key, families.arena(fam, int(i)), MEMORY_TASKS)


def start_centre(task: Task) -> np.ndarray:
    """The centre of the start region (the state the acceptance test reads V^M at)."""
    return 0.5 * (task.start_low + task.start_high)


def cache_key(task: Task, gamma: float = DEFAULT_GAMMA) -> str:
    """What a grid V^M depends on: the task's model hash, its ``[vi]`` settings and γ."""
    content = {"model_hash": task.model_hash, "settings": read_settings(task).to_dict(), "gamma": float(gamma)}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:24]


def solve_arena(task: Task, gamma: float = DEFAULT_GAMMA) -> VIResult:
    """The VI of an arena's task: from memory, else from ``<data>/arenas/vi_<key>.npz``, else solved
    (``metadata["seconds"]``: the solve's time) and saved there."""
    key = cache_key(task, gamma)
    if key in _SOLUTIONS:
        _SOLUTIONS.move_to_end(key)
        return _SOLUTIONS[key]
    path = cache_dir() / f"vi_{key}.npz"
    result = None
    if path.is_file():
        try:
            result = load(path, task, gamma)
        except ValueError:          # truncated or damaged: solve again, replace it
            result = None
    if result is None:
        result = solve(task, gamma=gamma, progress=False)
        save(result, path)
    return _remember(_SOLUTIONS, key, result, MEMORY_SOLUTIONS, _grid_bytes, MEMORY_BYTES)


@dataclass(frozen=True)
class Verdict:
    """Whether arena ``id`` is accepted: ``reason`` is ``"ok"``, ``"placement"`` or ``"no path"``;
    ``start_value`` V^M at the start region's centre, ``vi_seconds`` the solve's time (None for a
    placement rejection), ``hash`` / ``model_hash`` the arena task's."""

    id: int
    accepted: bool
    reason: str
    boxes: int | None = None
    start_value: float | None = None
    vi_seconds: float | None = None
    hash: str | None = None
    model_hash: str | None = None


def _verdict_file(fam: families.Family) -> Path:
    return cache_dir() / f"{fam.name}-{fam.hash[:16]}.json"


def _store(fam: families.Family) -> dict[int, Verdict]:
    key = (fam.hash, str(cache_dir()))
    if key not in _VERDICTS:
        store: dict[int, Verdict] = {}
        path = _verdict_file(fam)
        if path.is_file():
            try:
                store = {int(k): Verdict(**v) for k, v in json.loads(path.read_text())["verdicts"].items()}
            except (ValueError, KeyError, TypeError):
                store = {}          # unreadable: decided again
        _VERDICTS[key] = store
    return _VERDICTS[key]


def _save_store(fam: families.Family, store: dict[int, Verdict]) -> None:
    path = _verdict_file(fam)
    if path.is_file():              # another process may have decided others meanwhile: keep them
        try:
            for k, v in json.loads(path.read_text())["verdicts"].items():
                store.setdefault(int(k), Verdict(**v))
        except (ValueError, KeyError, TypeError):
            pass
    payload = {"family": fam.name, "family_hash": fam.hash, "accept_above": ACCEPT_ABOVE, "gamma": DEFAULT_GAMMA,
               "verdicts": {str(k): asdict(v) for k, v in sorted(store.items())}}
    write_text(path, json.dumps(payload, indent=1) + "\n")


def verdict(family, i: int) -> Verdict:
    """Decide (or read back) whether arena ``i`` is accepted (module docstring)."""
    fam = families.load_family(family)
    store = _store(fam)
    i = int(i)
    if i in store:
        return store[i]
    drawn = families.layout(fam, i)
    if not drawn.placed:
        decided = Verdict(i, False, "placement")
    else:
        task = arena_task(fam, i)
        result = solve_arena(task)
        value = float(result.value(start_centre(task)[None])[0])
        ok = value > ACCEPT_ABOVE
        decided = Verdict(i, ok, "ok" if ok else "no path", len(drawn.boxes), value,
                          float(result.metadata["seconds"]), task.hash, task.model_hash)
    store[i] = decided
    _save_store(fam, store)
    return decided


class Catalogue:
    """The accepted arenas of one split of a family, in id order: ``id(k)`` is the k-th (from 0),
    decided lazily (the first call for a slot may solve the VIs of the ids before it);
    ``task(i)`` the task of an accepted arena (``ValueError`` naming the reason for a rejected one).
    Pickles as (family path, split) -- the caches are the module's."""

    def __init__(self, family, split: str):
        if split not in families.SPLITS:
            raise ValueError(f"split must be one of {list(families.SPLITS)}, got {split!r}")
        self.family, self.split = families.load_family(family), split

    def __getstate__(self):
        return {"family": str(self.family.path), "split": self.split}

    def __setstate__(self, state):
        self.__init__(state["family"], state["split"])

    def _prefix(self) -> dict:
        key = (self.family.hash, self.split, str(cache_dir()))
        return _ACCEPTED.setdefault(key, {"accepted": [], "next": families.SPLITS[self.split][0]})

    def id(self, slot: int) -> int:
        prefix = self._prefix()
        end = families.SPLITS[self.split][1]
        while len(prefix["accepted"]) <= slot:
            if prefix["next"] >= end:
                raise ValueError(f"the {self.split!r} split of {self.family.name!r} has fewer than {slot + 1} "
                                 f"accepted arenas")
            if verdict(self.family, prefix["next"]).accepted:
                prefix["accepted"].append(prefix["next"])
            prefix["next"] += 1
        return prefix["accepted"][slot]

    def ids(self, n: int) -> list[int]:
        """The first ``n`` accepted ids of the split."""
        if n > 0:
            self.id(n - 1)
        return list(self._prefix()["accepted"][:n])

    def rejections(self, n: int) -> dict[str, int]:
        """The rejections met before the ``n``-th accepted id: ``{"placement": a, "no path": b}``."""
        ids = self.ids(n)
        first = families.SPLITS[self.split][0]
        counts = {"placement": 0, "no path": 0}
        for i in range(first, (ids[-1] + 1) if ids else first):
            v = verdict(self.family, i)
            if not v.accepted:
                counts[v.reason] += 1
        return counts

    def task(self, i: int) -> Task:
        v = verdict(self.family, i)
        if not v.accepted:
            why = ("its boxes cannot be placed with the generator's clearances" if v.reason == "placement" else
                   f"its start is not connected to the goal (V^M at the start {v.start_value:.1f} <= {ACCEPT_ABOVE})")
            raise ValueError(f"arena {i} of family {self.family.name!r} was rejected ({v.reason}): {why}")
        return arena_task(self.family, i)


def arena_env(family: str = "car_arenas", split: str = "train", n_arenas: int = 100, render_mode=None,
              width: int = 480, height: int = 480, robot: str | None = None):
    """The env of a family's split (the entry point of ``MBB/CarArena-v1`` and ``MBB/QuadrotorArena-v1``):
    the robot's arena env (:mod:`mbb_suite.envs.arenas`) with this module's :class:`Catalogue`.
    ``robot`` (what a registered id passes): the robot the family must be of (``ValueError`` otherwise)."""
    fam = families.load_family(family)
    if robot is not None and fam.robot != robot:
        raise ValueError(f"family: {fam.name!r} is a {fam.robot} family; this id takes {robot} families "
                         f"(gym.make('{_ARENA_ID_OF_ROBOT.get(fam.robot, '?')}', ...) for it)")
    return ARENA_CLASSES[fam.robot](fam, split, n_arenas, Catalogue(fam, split), render_mode, width, height)


_ARENA_ID_OF_ROBOT = {"car": "MBB/CarArena-v1", "quadrotor": "MBB/QuadrotorArena-v1"}
