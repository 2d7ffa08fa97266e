"""Task files: load and validate ``tasks/*.toml`` into typed, immutable objects.

A task file is the single source of truth for a task: arena, obstacles, robot parameters, action
ranges, start region, goal and trap sets, rewards, episode limit, timing and sensors. Scene, env, VI
and MPC all read the :class:`Task` returned by :func:`load`; no number of a task lives in code.

Every problem in a file raises :class:`TaskError` naming the file, the field and the bad value.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mbb_suite.paths import TASKS

__all__ = ["Task", "TaskError", "Region", "Box", "RobotSpec", "ROBOTS", "load", "available", "wrap_angle"]


SOLVER_SECTIONS = ("vi", "mpc")   # tables owned (and validated) by mbb_suite.vi and mbb_suite.mpc


class TaskError(ValueError):
    """An invalid task file; the message names the file, the field and the value."""


def wrap_angle(angle):
    """Wrap angles into (-pi, pi] (numpy arrays or scalars)."""
    wrapped = np.remainder(np.asarray(angle, dtype=float) + np.pi, 2 * np.pi) - np.pi
    return np.where(wrapped == -np.pi, np.pi, wrapped)


@dataclass(frozen=True)
class RobotSpec:
    """Layout of a robot's low-dimensional state and the parameters its task must give."""

    name: str
    state_names: tuple[str, ...]
    position_index: tuple[int, int]   # indices of the plane coordinates in the state
    angle_index: int                  # index of the heading / pitch angle
    parameters: tuple[str, ...]
    plane: str                        # world axes of the plane of motion: "xy" or "xz"

    @property
    def state_dim(self) -> int:
        return len(self.state_names)


ROBOTS: dict[str, RobotSpec] = {
    "car": RobotSpec("car", ("x", "y", "theta"), (0, 1), 2, ("radius", "wheel_radius", "track_width"), "xy"),
    "quadrotor": RobotSpec(
        "quadrotor",
        ("x", "vx", "z", "vz", "phi", "omega"),
        (0, 2),
        4,
        ("radius", "mass", "inertia", "arm_length", "drag_linear", "drag_angular", "gravity"),
        "xz",
    ),
}


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in the plane of motion."""

    name: str
    low: np.ndarray
    high: np.ndarray

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points ``(..., 2)`` lie in the box grown by ``margin`` (closed set)."""
        p = np.asarray(points, dtype=float)
        return np.all((p >= self.low - margin) & (p <= self.high + margin), axis=-1)

    def intersects(self, low: np.ndarray, high: np.ndarray, margin: float = 0.0) -> bool:
        return bool(np.all(low <= self.high + margin) and np.all(high >= self.low - margin))


@dataclass(frozen=True)
class Region:
    """A goal or trap set: a disc (``center``/``radius``) or a box (``low``/``high``) in the plane,
    optionally with an angle window ``|wrap(angle - angle_center)| <= angle_tolerance``."""

    low: np.ndarray | None = None
    high: np.ndarray | None = None
    center: np.ndarray | None = None
    radius: float | None = None
    angle_center: float | None = None
    angle_tolerance: float | None = None

    @property
    def is_disc(self) -> bool:
        return self.center is not None

    @property
    def reference(self) -> np.ndarray:
        """A representative point: the disc centre or the box centre."""
        return self.center if self.is_disc else 0.5 * (self.low + self.high)

    def contains(self, position: np.ndarray, angle=None) -> np.ndarray:
        """Vectorised membership test on positions ``(..., 2)`` and angles ``(...)``."""
        p = np.asarray(position, dtype=float)
        if self.is_disc:
            inside = np.sum((p - self.center) ** 2, axis=-1) <= self.radius**2
        else:
            inside = np.all((p >= self.low) & (p <= self.high), axis=-1)
        if self.angle_center is not None:
            if angle is None:
                raise ValueError("this region has an angle window: pass the angle too")
            inside = inside & (np.abs(wrap_angle(np.asarray(angle) - self.angle_center)) <= self.angle_tolerance)
        return inside


@dataclass(frozen=True)
class Task:
    """A validated task file. Arrays are read-only float64."""

    name: str
    robot: RobotSpec
    description: str
    path: Path
    hash: str                       # sha256 of the parsed MDP content (no comments, layout or solver tables)
    dt: float
    physics_timestep: float
    frame_skip: int
    max_steps: int
    arena_low: np.ndarray
    arena_high: np.ndarray
    wall_thickness: float
    height: float
    obstacles: tuple[Box, ...]
    params: dict[str, float]
    action_names: tuple[str, ...]
    action_low: np.ndarray
    action_high: np.ndarray
    start_low: np.ndarray
    start_high: np.ndarray
    goal: Region
    trap: Region | None
    rewards: dict[str, float]
    tilt_angle: float | None
    ray_angles: np.ndarray          # radians, relative to the heading (car) or body +z (quadrotor)
    max_range: float
    noise_std: float
    extra: dict[str, Any] = field(default_factory=dict)   # sections owned by later stages ([vi], [mpc])

    @property
    def state_dim(self) -> int:
        return self.robot.state_dim

    @property
    def obs_dim(self) -> int:
        return self.robot.state_dim + len(self.ray_angles)

    def position(self, state: np.ndarray) -> np.ndarray:
        """Plane coordinates ``(..., 2)`` of states ``(..., state_dim)``."""
        s = np.asarray(state)
        return s[..., list(self.robot.position_index)]

    def angle(self, state: np.ndarray) -> np.ndarray:
        return np.asarray(state)[..., self.robot.angle_index]

    def in_obstacle(self, position: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether positions ``(..., 2)`` lie in any obstacle grown by ``margin``."""
        p = np.asarray(position, dtype=float)
        hit = np.zeros(p.shape[:-1], dtype=bool)
        for box in self.obstacles:
            hit |= box.contains(p, margin)
        return hit

    def outside_arena(self, position: np.ndarray, margin: float = 0.0) -> np.ndarray:
        p = np.asarray(position, dtype=float)
        return np.any((p < self.arena_low + margin) | (p > self.arena_high - margin), axis=-1)


class _Reader:
    """Reads one table of a task file, remembering the field path for error messages."""

    def __init__(self, file: Path, table: dict, prefix: str):
        self.file, self.table, self.prefix = file, dict(table), prefix

    def error(self, key: str, message: str) -> TaskError:
        return TaskError(f"{self.file}: field '{self.prefix}{key}': {message}")

    def _raw(self, key: str, default: Any = ...) -> Any:
        if key not in self.table:
            if default is ...:
                raise self.error(key, "is required but missing")
            return default
        return self.table.pop(key)

    def string(self, key: str, default: Any = ...) -> str:
        value = self._raw(key, default)
        if not isinstance(value, str):
            raise self.error(key, f"expected a string, got {value!r}")
        return value

    def number(self, key: str, default: Any = ..., positive: bool = False, nonnegative: bool = False) -> float:
        value = self._raw(key, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.error(key, f"expected a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.error(key, f"must be > 0, got {value!r}")
        if nonnegative and value < 0:
            raise self.error(key, f"must be >= 0, got {value!r}")
        return float(value)

    def integer(self, key: str, default: Any = ..., positive: bool = False) -> int:
        value = self._raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"expected an integer, got {value!r}")
        if positive and value <= 0:
            raise self.error(key, f"must be > 0, got {value!r}")
        return value

    def vector(self, key: str, length: int | None = None, default: Any = ...) -> np.ndarray | None:
        value = self._raw(key, default)
        if value is None:
            return None
        if not isinstance(value, list) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value
        ):
            raise self.error(key, f"expected a list of finite numbers, got {value!r}")
        if length is not None and len(value) != length:
            raise self.error(key, f"expected {length} numbers, got {len(value)}: {value!r}")
        return _frozen(value)

    def strings(self, key: str, length: int) -> tuple[str, ...]:
        value = self._raw(key)
        if not isinstance(value, list) or len(value) != length or not all(isinstance(v, str) for v in value):
            raise self.error(key, f"expected a list of {length} strings, got {value!r}")
        return tuple(value)

    def sub(self, key: str, required: bool = True) -> "_Reader | None":
        value = self._raw(key, ... if required else None)
        if value is None:
            return None
        if not isinstance(value, dict):
            raise self.error(key, f"expected a table, got {value!r}")
        return _Reader(self.file, value, f"{self.prefix}{key}.")

    def done(self) -> None:
        if self.table:
            key = sorted(self.table)[0]
            raise self.error(key, f"unknown key (value {self.table[key]!r})")


def solver_table(task: "Task", key: str, purpose: str) -> _Reader:
    """A reader over the task's ``[key]`` solver table (``vi``, ``mpc``) for its owning stage."""
    if key not in task.extra:
        raise TaskError(f"{task.path}: field '{key}': the task has no [{key}] table ({purpose})")
    raw = task.extra[key]
    if not isinstance(raw, dict):
        raise TaskError(f"{task.path}: field '{key}': expected a table, got {raw!r}")
    return _Reader(task.path, raw, f"{key}.")


def _frozen(values) -> np.ndarray:
    array = np.array(values, dtype=float)
    array.flags.writeable = False
    return array


def _read_region(reader: _Reader, key: str, required: bool) -> Region | None:
    table = reader.sub(key, required)
    if table is None:
        return None
    if "center" in table.table:
        center = table.vector("center", 2)
        radius = table.number("radius", positive=True)
        low = high = None
    else:
        low, high = table.vector("low", 2), table.vector("high", 2)
        if np.any(low >= high):
            raise table.error("high", f"must exceed low {low.tolist()} in every coordinate, got {high.tolist()}")
        center = radius = None
    angle_center = table.number("angle_center", None)
    angle_tolerance = table.number("angle_tolerance", None, positive=True)
    if (angle_center is None) != (angle_tolerance is None):
        raise table.error("angle_tolerance", "angle_center and angle_tolerance go together")
    table.done()
    return Region(low, high, center, radius, angle_center, angle_tolerance)


def available() -> list[str]:
    """Names of the task files shipped with the suite."""
    return sorted(p.stem for p in TASKS.glob("*.toml"))


def load(task: "str | Path | Task") -> Task:
    """Load a task by name (``"car"``, ``"quadrotor"``, ``"trap_goal"``) or by path to a TOML file."""
    if isinstance(task, Task):
        return task
    path = Path(task)
    if path.suffix != ".toml":
        if str(task) not in available():
            raise TaskError(f"unknown task {str(task)!r}: expected one of {available()} or a path to a .toml file")
        path = TASKS / f"{task}.toml"
    return _parse(path, read_toml(path, "task"))


def read_toml(path: Path, kind: str) -> dict:
    """Parse a TOML file; a missing file or bad syntax raises :class:`TaskError` naming the file."""
    if not path.is_file():
        raise TaskError(f"{path}: {kind} file not found")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise TaskError(f"{path}: not valid TOML: {exc}") from exc


def _parse(path: Path, raw: dict) -> Task:
    # The hash identifies the MDP: the solver tables ([vi], [mpc]) are recorded by their own artifacts,
    # so tuning a solver does not invalidate artifacts of the other one.
    mdp = {key: value for key, value in raw.items() if key not in SOLVER_SECTIONS}
    digest = hashlib.sha256(json.dumps(mdp, sort_keys=True).encode()).hexdigest()
    top = _Reader(path, raw, "")
    name = top.string("name")
    robot = top.sub("robot")
    robot_name = robot.string("kind")
    if robot_name not in ROBOTS:
        raise robot.error("kind", f"unknown robot {robot_name!r}, expected one of {sorted(ROBOTS)}")
    spec = ROBOTS[robot_name]
    description = top.string("description", "")

    timing = top.sub("timing")
    dt = timing.number("dt", positive=True)
    physics_timestep = timing.number("physics_timestep", positive=True)
    max_steps = timing.integer("max_steps", positive=True)
    frame_skip = round(dt / physics_timestep)
    if frame_skip < 1 or abs(frame_skip * physics_timestep - dt) > 1e-9:
        raise timing.error("physics_timestep", f"dt={dt} must be a whole multiple of it, got {physics_timestep}")
    timing.done()

    arena = top.sub("arena")
    arena_low, arena_high = arena.vector("low", 2), arena.vector("high", 2)
    if np.any(arena_low >= arena_high):
        raise arena.error("high", f"must exceed low {arena_low.tolist()}, got {arena_high.tolist()}")
    wall_thickness = arena.number("wall_thickness", positive=True)
    height = arena.number("height", positive=True)
    arena.done()

    obstacles_raw = top._raw("obstacles", [])
    if not isinstance(obstacles_raw, list):
        raise top.error("obstacles", f"expected an array of tables [[obstacles]], got {obstacles_raw!r}")
    obstacles = []
    for i, entry in enumerate(obstacles_raw):
        if not isinstance(entry, dict):
            raise top.error(f"obstacles[{i}]", f"expected a table, got {entry!r}")
        reader = _Reader(path, entry, f"obstacles[{i}].")
        box = Box(reader.string("name", f"obstacle{i}"), reader.vector("low", 2), reader.vector("high", 2))
        reader.done()
        if np.any(box.low >= box.high):
            raise reader.error("high", f"must exceed low {box.low.tolist()}, got {box.high.tolist()}")
        if not box.intersects(arena_low, arena_high):
            raise reader.error("low", f"obstacle {box.name!r} [{box.low.tolist()}, {box.high.tolist()}] lies "
                                      f"outside the arena [{arena_low.tolist()}, {arena_high.tolist()}]")
        obstacles.append(box)

    params = {key: robot.number(key, positive=key != "drag_linear" and key != "drag_angular",
                                nonnegative=True) for key in spec.parameters}
    robot.done()

    action = top.sub("action")
    action_names = action.strings("names", 2)
    action_low, action_high = action.vector("low", 2), action.vector("high", 2)
    if np.any(action_low >= action_high):
        raise action.error("high", f"must exceed low {action_low.tolist()}, got {action_high.tolist()}")
    action.done()

    start = top.sub("start")
    start_low, start_high = start.vector("low", spec.state_dim), start.vector("high", spec.state_dim)
    if np.any(start_low > start_high):
        raise start.error("high", f"must be >= low {start_low.tolist()}, got {start_high.tolist()}")
    pos = list(spec.position_index)
    radius = params["radius"]
    for box in obstacles:
        if box.intersects(start_low[pos], start_high[pos], margin=radius):
            raise start.error("low", f"start region {start_low[pos].tolist()}..{start_high[pos].tolist()} "
                                     f"overlaps obstacle {box.name!r} (robot radius {radius})")
    if np.any(start_low[pos] < arena_low + radius) or np.any(start_high[pos] > arena_high - radius):
        raise start.error("low", f"start region {start_low[pos].tolist()}..{start_high[pos].tolist()} "
                                 f"leaves the arena {arena_low.tolist()}..{arena_high.tolist()}")
    start.done()

    goal = _read_region(top, "goal", required=True)
    trap = _read_region(top, "trap", required=False)
    for label, region in (("goal", goal), ("trap", trap)):
        if region is None:
            continue
        ref = region.reference
        for box in obstacles:
            if box.contains(ref):
                raise TaskError(f"{path}: field '{label}': its centre {ref.tolist()} lies inside obstacle {box.name!r}")

    rewards_reader = top.sub("rewards")
    rewards = {key: rewards_reader.number(key) for key in ("goal", "collision", "timeout")}
    rewards["tilt"] = rewards_reader.number("tilt", 0.0)
    rewards["trap"] = rewards_reader.number("trap", ... if trap is not None else 0.0)
    rewards_reader.done()

    limits = top.sub("limits", required=False)
    tilt_angle = None
    if limits is not None:
        tilt_angle = limits.number("tilt_angle", None, positive=True)
        limits.done()

    sensor = top.sub("sensor")
    angles = sensor.vector("angles_deg", 8)
    max_range = sensor.number("max_range", positive=True)
    noise_std = sensor.number("noise_std", 0.0, nonnegative=True)
    sensor.done()

    extra = {key: top._raw(key) for key in SOLVER_SECTIONS if key in top.table}
    top.done()
    return Task(
        name=name, robot=spec, description=description, path=path.resolve(), hash=digest, dt=dt,
        physics_timestep=physics_timestep, frame_skip=frame_skip, max_steps=max_steps,
        arena_low=arena_low, arena_high=arena_high, wall_thickness=wall_thickness, height=height,
        obstacles=tuple(obstacles), params=params, action_names=action_names, action_low=action_low,
        action_high=action_high, start_low=start_low, start_high=start_high, goal=goal, trap=trap,
        rewards=rewards, tilt_angle=tilt_angle, ray_angles=_frozen(np.deg2rad(angles)),
        max_range=max_range, noise_std=noise_std, extra=extra,
    )
