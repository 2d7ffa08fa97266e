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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from mbb_suite.paths import TASKS

__all__ = ["Task", "TaskError", "Region", "Box", "Collision", "Model", "RobotSpec", "ROBOTS", "load", "loads",
           "available", "wrap_angle", "parse_override", "apply_overrides"]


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
    options: tuple[tuple[str, Any], ...] = ()   # optional [robot] keys of the full system and their defaults
    model_parameters: tuple[str, ...] = ()      # parameters of the reduced model ([model], default [robot])

    @property
    def state_dim(self) -> int:
        return len(self.state_names)


ROBOTS: dict[str, RobotSpec] = {
    # base: "velocity" (the commanded (v, omega) reached with time constant response_time, as the
    # reference set the kobuki's velocity) or "wheels" (two wheel velocity servos, the v0 car).
    "car": RobotSpec("car", ("x", "y", "theta"), (0, 1), 2, ("radius", "wheel_radius", "track_width"), "xy",
                     options=(("base", "wheels"), ("response_time", 0.01))),
    "quadrotor": RobotSpec(
        "quadrotor",
        ("x", "vx", "z", "vz", "phi", "omega"),
        (0, 2),
        4,
        ("radius", "mass", "inertia", "arm_length", "drag_linear", "drag_angular", "gravity"),
        "xz",
        # radius: the half-span the reduced model's collision labels use (MPC data, free starts)
        model_parameters=("mass", "inertia", "arm_length", "drag_linear", "drag_angular", "gravity", "radius"),
    ),
}

CAR_BASES = ("velocity", "wheels")
COLLISION_MODES = ("contact", "inflated-centre")
EVENT_RESOLUTIONS = ("exclusive", "assignment")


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
class Collision:
    """How the full system detects a collision (``[collision]``).

    ``contact``: a MuJoCo contact between the robot and a hazard at any physics substep.
    ``inflated-centre`` (the reference quadrotor env's rule): the robot's centre point within
    ``obstacle_margin`` of an obstacle box, or within ``arena_margin`` = (low u, high u, low v, high v)
    of the arena's walls (quadrotor: left wall, right wall, ground, ceiling), at the end of a control
    step; a MuJoCo contact during the step counts too.
    """

    mode: str = "contact"
    obstacle_margin: float = 0.0
    arena_margin: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Model:
    """The reduced model that VI and MPC solve (``[model]``): its parameters, its action set, and the
    goal and obstacle sets it plans against (by default the task's own)."""

    params: dict[str, float]
    action_low: np.ndarray
    action_high: np.ndarray
    goal: Region
    obstacles: tuple[Box, ...]


@dataclass(frozen=True)
class Task:
    """A validated task file. Arrays are read-only float64.

    ``hash`` identifies the whole MDP (the full system); ``model_hash`` only what a VI grid or MPC
    label depends on (reduced model, its goal/trap/obstacle sets, arena, rewards, tilt, dt); ``value_hash``
    adds what an observation-based V^M depends on (the scene's obstacles and the sensor layout). So
    changing the full system's mass keeps every V^M valid, while changing a goal invalidates them.
    ``source`` is the resolved TOML (``extends`` and overrides applied): :func:`loads` rebuilds the task.
    """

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
    options: dict[str, Any] = field(default_factory=dict)  # the robot's optional full-system keys (car: base)
    action_init_std: np.ndarray | None = None              # initial policy std per action, physical units
    collision: Collision = Collision()
    event_resolution: str = "exclusive"
    model: Model | None = None
    model_hash: str = ""
    value_hash: str = ""
    source: str = ""
    overrides: tuple[str, ...] = ()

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

    @property
    def label(self) -> str:
        """The file (and overrides) this task came from, for messages."""
        return f"{self.path}" + (f" with --set {' '.join(self.overrides)}" if self.overrides else "")

    def reduced(self, matched: bool = False) -> "Task":
        """The task as VI and MPC see it: the reduced model's parameters, action set, goal and
        obstacles in place of the full system's. ``matched=True`` keeps the full system's parameters,
        action range, goal and obstacles (the reduced model's equations are then fed the robot it
        drives, in the world it drives in: a matched MPC expert)."""
        if matched:
            return self
        m = self.model
        return replace(self, params={**self.params, **m.params}, action_low=m.action_low,
                       action_high=m.action_high, goal=m.goal, obstacles=m.obstacles)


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
    """Parse a TOML file; a missing file or bad syntax raises :class:`TaskError` naming the file."""
    if not path.is_file():
        raise TaskError(f"{path}: {kind} file not found")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise TaskError(f"{path}: not valid TOML: {exc}") from exc


def _finish(path: Path, raw: dict, overrides: tuple[str, ...]) -> Task:
    import tomli_w

    if overrides:
        raw = apply_overrides(raw, overrides, path)
    source = tomli_w.dumps(raw)
    label = Path(f"{path} (with --set {' '.join(overrides)})") if overrides else path
    task = _parse(label, json.loads(json.dumps(raw)))
    return replace(task, path=path.resolve() if path.exists() else path, source=source, overrides=overrides)


def _digest(content) -> str:
    return hashlib.sha256(json.dumps(content, sort_keys=True, default=_jsonable).encode()).hexdigest()


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (Box, Region)):
        return {k: _jsonable(v) if isinstance(v, np.ndarray) else v for k, v in vars(value).items()}
    raise TypeError(f"cannot hash {type(value).__name__}")


def _parse(path: Path, raw: dict) -> Task:
    # The hash identifies the MDP: the solver tables ([vi], [mpc]) are recorded by their own artifacts,
    # so tuning a solver does not invalidate artifacts of the other one.
    mdp = {key: value for key, value in raw.items() if key not in SOLVER_SECTIONS}
    digest = _digest(mdp)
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

    obstacles = list(_read_obstacles(top, "obstacles", arena_low, arena_high, ()))

    params = _robot_params(robot, spec.parameters)
    options = {}
    for key, default in spec.options:
        options[key] = robot.string(key, default) if isinstance(default, str) else robot.number(key, default, positive=True)
    if spec.name == "car" and options["base"] not in CAR_BASES:
        raise robot.error("base", f"expected one of {list(CAR_BASES)}, got {options['base']!r}")
    robot.done()

    action = top.sub("action")
    action_names = action.strings("names", 2)
    action_low, action_high = _action_range(action)
    half_range = 0.5 * (action_high - action_low)
    init_std = action.vector("init_std", 2, None)
    if init_std is None:
        init_std = _frozen(0.25 * half_range)   # D8: 0.25 in Box(-1, 1) units
    elif np.any(init_std <= 0):
        raise action.error("init_std", f"must be > 0 (physical units), got {init_std.tolist()}")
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
        if np.any(ref < arena_low) or np.any(ref > arena_high):
            raise TaskError(f"{path}: field '{label}': its centre {ref.tolist()} lies outside the arena "
                            f"{arena_low.tolist()}..{arena_high.tolist()}")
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

    collision = Collision()
    table = top.sub("collision", required=False)
    if table is not None:
        mode = table.string("mode", "contact")
        if mode not in COLLISION_MODES:
            raise table.error("mode", f"expected one of {list(COLLISION_MODES)}, got {mode!r}")
        margin = table.number("obstacle_margin", 0.0, nonnegative=True)
        arena_margin = table.vector("arena_margin", 4, [0.0, 0.0, 0.0, 0.0])
        if np.any(arena_margin < 0):
            raise table.error("arena_margin", f"must be >= 0, got {arena_margin.tolist()}")
        if mode == "contact" and (margin or np.any(arena_margin)):
            raise table.error("mode", "margins apply to mode 'inflated-centre' only")
        collision = Collision(mode, margin, tuple(float(v) for v in arena_margin))
        table.done()

    event_resolution = "exclusive"
    table = top.sub("events", required=False)
    if table is not None:
        event_resolution = table.string("resolution", "exclusive")
        if event_resolution not in EVENT_RESOLUTIONS:
            raise table.error("resolution", f"expected one of {list(EVENT_RESOLUTIONS)}, got {event_resolution!r}")
        table.done()

    model = _read_model(top, spec, params, action_low, action_high, goal, tuple(obstacles), arena_low, arena_high)

    extra = {key: top._raw(key) for key in SOLVER_SECTIONS if key in top.table}
    top.done()

    # What a V^M depends on: the reduced model with its sets, the arena, rewards and tilt, dt (model_hash),
    # plus the scene the rays see (value_hash). The full system's body, actions, collision rule, event
    # order and episode limit are not in it.
    model_content = {"robot": spec.name, "model": vars(model), "trap": trap,
                     "arena": [arena_low, arena_high], "rewards": rewards, "tilt": tilt_angle, "dt": dt}
    value_content = {**model_content, "radius": params["radius"], "obstacles": obstacles, "sensor": [angles, max_range],
                     "arena_scene": [wall_thickness, height]}
    return Task(
        name=name, robot=spec, description=description, path=path, hash=digest, dt=dt,
        physics_timestep=physics_timestep, frame_skip=frame_skip, max_steps=max_steps,
        arena_low=arena_low, arena_high=arena_high, wall_thickness=wall_thickness, height=height,
        obstacles=tuple(obstacles), params=params, action_names=action_names, action_low=action_low,
        action_high=action_high, start_low=start_low, start_high=start_high, goal=goal, trap=trap,
        rewards=rewards, tilt_angle=tilt_angle, ray_angles=_frozen(np.deg2rad(angles)),
        max_range=max_range, noise_std=noise_std, extra=extra, options=options, action_init_std=init_std,
        collision=collision, event_resolution=event_resolution, model=model,
        model_hash=_digest(model_content), value_hash=_digest(value_content),
    )


def _robot_params(reader: _Reader, names) -> dict[str, float]:
    return {key: reader.number(key, positive=not key.startswith("drag"), nonnegative=True) for key in names}


def _action_range(reader: _Reader) -> tuple[np.ndarray, np.ndarray]:
    low, high = reader.vector("low", 2), reader.vector("high", 2)
    if np.any(low >= high):
        raise reader.error("high", f"must exceed low {low.tolist()}, got {high.tolist()}")
    return low, high


def _read_obstacles(reader: _Reader, key: str, arena_low, arena_high, default) -> tuple[Box, ...]:
    raw = reader._raw(key, default)
    if raw is default:
        return default
    if not isinstance(raw, list):
        raise reader.error(key, f"expected an array of tables [[{reader.prefix}{key}]], got {raw!r}")
    boxes, names = [], set()
    for i, entry in enumerate(raw):
        if not isinstance(entry, dict):
            raise reader.error(f"{key}[{i}]", f"expected a table, got {entry!r}")
        item = _Reader(reader.file, entry, f"{reader.prefix}{key}[{i}].")
        box = Box(item.string("name", f"obstacle{i}"), item.vector("low", 2), item.vector("high", 2))
        item.done()
        if np.any(box.low >= box.high):
            raise item.error("high", f"must exceed low {box.low.tolist()}, got {box.high.tolist()}")
        if not box.intersects(arena_low, arena_high):
            raise item.error("low", f"obstacle {box.name!r} [{box.low.tolist()}, {box.high.tolist()}] lies "
                                    f"outside the arena [{arena_low.tolist()}, {arena_high.tolist()}]")
        if box.name in names:
            raise item.error("name", f"duplicate obstacle name {box.name!r}")
        names.add(box.name)
        boxes.append(box)
    return tuple(boxes)


def _read_model(top: _Reader, spec: RobotSpec, params, action_low, action_high, goal, obstacles,
                arena_low, arena_high) -> Model:
    """``[model]``: the reduced model of VI and MPC. Every key defaults to the full system's value
    (``[robot]`` parameters, ``[action]`` range, ``[goal]``, ``[[obstacles]]``)."""
    table = top.sub("model", required=False)
    if table is None:
        return Model({k: params[k] for k in spec.model_parameters}, action_low, action_high, goal, obstacles)
    model_params = {key: (table.number(key, nonnegative=True, positive=not key.startswith("drag"))
                          if key in table.table else params[key]) for key in spec.model_parameters}
    low, high = action_low, action_high
    action = table.sub("action", required=False)
    if action is not None:
        low, high = _action_range(action)
        action.done()
    model_goal = _read_region(table, "goal", required=False) or goal
    model_obstacles = _read_obstacles(table, "obstacles", arena_low, arena_high, obstacles)
    table.done()
    return Model(model_params, low, high, model_goal, model_obstacles)
