"""What a task file becomes: the typed, immutable :class:`Task` and its parts (:class:`Region`,
:class:`Box`, :class:`Collision`, :class:`Model`, :class:`RobotSpec` and the known robots
:data:`ROBOTS`), the values some fields may take, :class:`TaskError` and :func:`wrap_angle`."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np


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
