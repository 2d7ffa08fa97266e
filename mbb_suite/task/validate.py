"""Validation: a parsed task table (``extends`` and overrides applied) checked field by field into a
:class:`~mbb_suite.task.schema.Task` (:func:`_parse`), with its hashes; :class:`_Reader`, the typed
field reader whose errors name the file and the field (also used by the solver tables, e.g.
:func:`solver_table`, and by the sweep and ablation files)."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from mbb_suite.task.schema import (CAR_BASES, COLLISION_MODES, EVENT_RESOLUTIONS, ROBOTS, Box, Collision, Model,
                                   Region, RobotSpec, Task, TaskError)


SOLVER_SECTIONS = ("vi", "mpc")   # tables owned (and validated) by mbb_suite.vi and mbb_suite.mpc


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
