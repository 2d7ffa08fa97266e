"""Arena families (docs/design.md D12): a base task plus a seeded generator of obstacle layouts.

A family file (``tasks/families/<name>.toml``) is a task file that ``extends`` its base task (any
table it sets overrides the base's, e.g. ``[vi.actions]``) plus one ``[generator]`` table::

    name = "car_arenas"
    description = "..."
    extends = "car"
    [generator]
    version = 1                  # bump it when the generator's meaning changes: every arena changes
    boxes = [5, 9]               # number of boxes, inclusive range
    size = [0.5, 1.1]            # side lengths (m), inclusive range, drawn per side
    region.low = [-4.4, -4.4]    # every box lies inside this box of the plane of motion
    region.high = [4.4, 4.4]
    clearance_start = 0.6        # min gap (m) between a box and the start region's positions (>= robot radius)
    clearance_goal = 0.6         # min gap between a box and the goal region (a disc: from its rim)
    clearance_boxes = 0.6        # min gap between two boxes (along x or along y)
    clearance_walls = 0.0        # optional: a box nearer a side of the arena than this is grown to touch it
    max_tries = 200              # draws per box before the layout is given up (a "placement" rejection)

Arena ``i`` (:func:`arena`) is a pure function of the family file's content, the generator's
``version`` and ``i``: its random stream is ``numpy.random.default_rng([version, i, crc32(name)])``
(never global state), so the same id gives the same arena in every process and on every machine. Box
``k`` of arena ``i`` is named ``box<k>``; corners are rounded to the millimetre. The arena's task
is the base task with ``[[obstacles]]`` replaced by the boxes (and, where the base task's reduced
model has its own ``[[model.obstacles]]``, those too), named ``<family>-<i>``: it has its own
``hash``, ``model_hash`` and ``value_hash``.

Ids and splits: ``train`` is ids ``0 .. 2**20 - 1``, ``test`` ids from ``2**20`` (:data:`SPLITS`):
disjoint by construction. A split's arenas are its ids in order, less the rejected ones: a layout
whose boxes cannot be placed with the clearances (``placement``, decided here) or whose start is not
connected to the goal under the reduced model (``no path``, decided by the VI:
:mod:`mbb_suite.vi.arenas`). This module is pure (task layer): no VI, no MuJoCo.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from mbb_suite.paths import TASKS
from mbb_suite.task.loading import _extend, _finish, read_toml
from mbb_suite.task.schema import Box, Task, TaskError
from mbb_suite.task.validate import _Reader

FAMILIES = TASKS / "families"
TEST_START = 2**20
SPLITS = {"train": (0, TEST_START), "test": (TEST_START, 2**62)}   # [first, end) of each split's ids

__all__ = ["Family", "Layout", "load_family", "available_families", "arena", "layout", "split_of", "SPLITS",
           "TEST_START", "FAMILIES"]


@dataclass(frozen=True)
class Generator:
    """The ``[generator]`` table, validated."""

    version: int
    boxes: tuple[int, int]
    size: tuple[float, float]
    region_low: np.ndarray
    region_high: np.ndarray
    clearance_start: float
    clearance_goal: float
    clearance_boxes: float
    max_tries: int
    clearance_walls: float = 0.0


@dataclass(frozen=True)
class Layout:
    """What the generator drew for one id: the boxes, or ``None`` (a placement rejection)."""

    id: int
    boxes: tuple[Box, ...] | None

    @property
    def placed(self) -> bool:
        return self.boxes is not None


@dataclass(frozen=True)
class Family:
    """A loaded family file. ``hash`` is the sha256 of its resolved content (base task, overrides and
    ``[generator]``): it names the family's caches (acceptance verdicts, V^M grids)."""

    name: str
    path: Path
    description: str
    base: dict            # the resolved base task table (extends and the family's overrides applied)
    generator: Generator
    hash: str
    base_task: Task

    @property
    def robot(self) -> str:
        return self.base_task.robot.name


def available_families() -> list[str]:
    """Names of the family files shipped with the suite (``tasks/families/*.toml``)."""
    return sorted(p.stem for p in FAMILIES.glob("*.toml")) if FAMILIES.is_dir() else []


def _locate(family: "str | Path") -> Path:
    path = Path(family)
    if path.suffix == ".toml":
        return path
    if str(family) not in available_families():
        raise TaskError(f"unknown arena family {str(family)!r}: expected one of {available_families()} or a path "
                        f"to a family .toml file")
    return FAMILIES / f"{family}.toml"


def load_family(family: "str | Path | Family") -> Family:
    """Load a family by name (``"car_arenas"``) or path; ``TaskError`` naming the field for a bad file."""
    if isinstance(family, Family):
        return family
    path = _locate(family)
    return _load_family(path.resolve() if path.exists() else path, path.read_text() if path.is_file() else None)


@lru_cache(maxsize=16)
def _load_family(path: Path, text: "str | None") -> Family:
    raw = read_toml(path, "arena family")
    if "extends" not in raw:
        raise TaskError(f"{path}: field 'extends': a family names its base task (e.g. extends = \"car\")")
    if "generator" not in raw:
        raise TaskError(f"{path}: field 'generator': a family needs a [generator] table")
    gen_raw = raw.pop("generator")
    resolved = _extend(path, raw, ())
    base_task = _finish(path, json.loads(json.dumps(resolved)), ())
    g = _Reader(path, gen_raw, "generator.")
    version = g.integer("version", positive=True)
    boxes = tuple(int(v) for v in g.vector("boxes", 2))
    size = tuple(float(v) for v in g.vector("size", 2))
    region = g.sub("region")
    region_low, region_high = region.vector("low", 2), region.vector("high", 2)
    region.done()
    clear = {k: g.number(k, nonnegative=True) for k in ("clearance_start", "clearance_goal", "clearance_boxes")}
    max_tries = g.integer("max_tries", 200, positive=True)
    clearance_walls = g.number("clearance_walls", 0.0, nonnegative=True)
    g.done()
    if not 0 <= boxes[0] <= boxes[1] or boxes != tuple(gen_raw["boxes"]):
        raise g.error("boxes", f"expected an integer range [low, high] with 0 <= low <= high, got {list(gen_raw['boxes'])}")
    if not 0 < size[0] <= size[1]:
        raise g.error("size", f"expected a range [low, high] with 0 < low <= high, got {list(size)}")
    if np.any(region_high - region_low < size[0]):
        raise g.error("region", f"region {region_low.tolist()}..{region_high.tolist()} is smaller than a box")
    if np.any(region_low < base_task.arena_low) or np.any(region_high > base_task.arena_high):
        raise g.error("region", f"region {region_low.tolist()}..{region_high.tolist()} leaves the arena "
                                f"{base_task.arena_low.tolist()}..{base_task.arena_high.tolist()}")
    radius, collision = base_task.params["radius"], base_task.collision
    if clear["clearance_start"] < radius:
        raise g.error("clearance_start", f"must be >= the robot's radius {radius} (a start must be free), "
                                         f"got {clear['clearance_start']}")
    if collision.mode == "inflated-centre" and clear["clearance_start"] <= collision.obstacle_margin:
        raise g.error("clearance_start", f"must be > the collision margin {collision.obstacle_margin} of the robot's "
                                         f"centre (a start must be free), got {clear['clearance_start']}")
    generator = Generator(version, boxes, size, region_low, region_high, clear["clearance_start"],
                          clear["clearance_goal"], clear["clearance_boxes"], max_tries, clearance_walls)
    name = raw.get("name", path.stem)
    content = {"name": name, "base": resolved, "generator": gen_raw}
    digest = hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()
    return Family(name, path, str(raw.get("description", "")), resolved, generator, digest, base_task)


def split_of(i: int) -> str:
    """``"train"`` or ``"test"``: the split an id belongs to (``ValueError`` for a negative id)."""
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or i < 0:
        raise ValueError(f"an arena id is an integer >= 0, got {i!r}")
    return "train" if i < TEST_START else "test"


def _gap_to_region(task: Task, low: np.ndarray, high: np.ndarray, region) -> float:
    """Gap (m) between the box ``[low, high]`` and a disc or box region (0 if they overlap)."""
    if region.is_disc:
        nearest = np.clip(region.center, low, high)
        return max(0.0, float(np.linalg.norm(region.center - nearest)) - float(region.radius))
    return _box_gap(low, high, region.low, region.high)


def _box_gap(low_a, high_a, low_b, high_b) -> float:
    """The larger per-axis separation of two boxes (0 if they overlap): the gap a path can use."""
    sep = np.maximum(np.asarray(low_b) - np.asarray(high_a), np.asarray(low_a) - np.asarray(high_b))
    return max(0.0, float(sep.max()))


def layout(family: "str | Path | Family", i: int) -> Layout:
    """The boxes of arena ``i`` (pure: the family's content, its generator version and ``i``).

    The stream ``default_rng([version, i, crc32(name)])`` draws the number of boxes, then per box its
    two side lengths and its lower corner (uniform in the placement region), grown to touch each side
    of the arena it comes nearer than ``clearance_walls`` to (where that is set: no corridor along a
    wall, the ground or the ceiling narrower than it), and redrawn up to ``max_tries`` times until it
    keeps the clearances to the start region, the goal region (the reduced model's too, where it has
    its own) and the boxes placed before it; a box that never fits makes the layout a placement
    rejection (``boxes=None``)."""
    fam = load_family(family)
    split_of(i)
    g, task = fam.generator, fam.base_task
    rng = np.random.default_rng([g.version, int(i), zlib.crc32(fam.name.encode())])
    pos = list(task.robot.position_index)
    start_low, start_high = task.start_low[pos], task.start_high[pos]
    goals = [task.goal] + ([task.model.goal] if task.model is not None and task.model.goal is not task.goal else [])
    count = int(rng.integers(g.boxes[0], g.boxes[1] + 1))
    boxes: list[Box] = []
    for k in range(count):
        for _ in range(g.max_tries):
            size = rng.uniform(g.size[0], g.size[1], 2)
            low = np.round(rng.uniform(g.region_low, g.region_high - size), 3)
            high = np.round(low + size, 3)
            if g.clearance_walls > 0:
                low = np.where(low - task.arena_low < g.clearance_walls, task.arena_low, low)
                high = np.where(task.arena_high - high < g.clearance_walls, task.arena_high, high)
            if _box_gap(low, high, start_low, start_high) < g.clearance_start:
                continue
            if any(_gap_to_region(task, low, high, goal) < g.clearance_goal for goal in goals):
                continue
            if any(_box_gap(low, high, b.low, b.high) < g.clearance_boxes for b in boxes):
                continue
            boxes.append(Box(f"box{k}", low, high))
            break
        else:
            return Layout(int(i), None)
    return Layout(int(i), tuple(boxes))


def arena(family: "str | Path | Family", i: int) -> Task:
    """The task of arena ``i``: the base task with its obstacles replaced by the layout's boxes
    (``ValueError`` for a placement rejection). The acceptance by the VI is :mod:`mbb_suite.vi.arenas`'s."""
    fam = load_family(family)
    drawn = layout(fam, i)
    if not drawn.placed:
        raise ValueError(f"arena {i} of family {fam.name!r} was rejected: its boxes cannot be placed with the "
                         f"generator's clearances (placement)")
    return _arena_task(fam, drawn.boxes, int(i))


def _arena_task(fam: Family, boxes: tuple[Box, ...], i: int) -> Task:
    raw = json.loads(json.dumps(fam.base))
    table = [{"name": b.name, "low": b.low.tolist(), "high": b.high.tolist()} for b in boxes]
    raw["name"] = f"{fam.name}-{i}"
    raw["description"] = f"arena {i} of family {fam.name} (generator v{fam.generator.version}): {len(boxes)} boxes"
    raw["obstacles"] = table
    if "obstacles" in raw.get("model", {}):
        raw["model"]["obstacles"] = json.loads(json.dumps(table))
    return _finish(fam.path, raw, ())
