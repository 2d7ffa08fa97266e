"""Grid value iteration on a task's reduced model: the model-based value function V^M (D6, D7a).

The solver works on a regular N-D grid over the reduced state (car ``[x, y, theta]``, quadrotor
``[x, vx, z, vz, phi, omega]``, axes in the task's state order, so ``V^M(obs[:D])`` is a direct
lookup). Everything it needs comes from the task file: the ``[vi]`` table (grid, actions, time step,
margin, mode, tolerance; validated here) and the task's regions, obstacles and rewards.

Backup (semi-Lagrangian). For a grid node ``s`` and an action ``a`` of the action grid, the reduced
model is integrated over one VI step ``Δt`` in ``substeps`` equal sub-steps (Euler or RK4, action
held). After every sub-step the events are tested in the D5 order
(collision → tilt → goal → trap): collision is the robot's reference point inside an obstacle grown by
``margin`` or closer than ``margin`` to (or beyond) the arena boundary; tilt is ``|angle| > tilt_angle``;
goal and trap are the task's :class:`~mbb_suite.task.Region` sets. The first event at sub-step ``j``
ends the branch with ``Q = γ^(j Δt / (substeps dt)) · reward[event]``. Without an event,
``Q = γ^(Δt/dt) · V(s')`` with ``V(s')`` the multilinear interpolation of the grid (periodic on the
``periodic`` axes, e.g. the car heading; an ordinary axis clamps ``s'`` to the grid edge: states
beyond the arena are collisions already, so clamping only happens on velocity axes or a grid that is
smaller than the arena). ``γ`` is the RL discount per env step and ``dt`` the env control period, so
V^M is in env reward units and env time (D6). Grid nodes where an event holds are terminal and keep
the event's reward. ``max`` takes ``max_a Q``; ``boltzmann`` (the paper's) takes ``Σ_a p_a Q_a`` with
``p_a ∝ exp(Q_a / (100 τ))``.

Overriding D6. The optional ``[vi] discount_per_backup = d`` (in (0, 1]) replaces ``γ^(Δt/dt)`` by
``d`` per backup, as the reference code did (0.93 per 0.6 s car backup); an event at sub-step ``j``
is then discounted ``d^(j / substeps)``, the same fraction of the backup. Such an artifact records
``discount_override: true`` (and still the γ it is meant to be used with): :func:`load` with a
``gamma`` refuses it (``ValueError`` naming ``discount_per_backup``) unless called with
``discount_override=True``.

Conventions worth knowing: a terminal node holds the reward itself, so a state ``k`` env steps before
an event gets ``γ^k R`` (the env's return is ``γ^(k-1) R``: V^M is low by one factor γ ≈ 0.2 %). The
env's timeout is not modelled (infinite horizon).

Sweeps are Gauss-Seidel over blocks of states (each block is one vectorised numba backup over all of
its states and actions; the block order alternates every sweep). When a sweep changes no value by
``tolerance`` or more, one synchronous (Jacobi) backup of the whole grid measures the Bellman residual
``max |T V − V|``; the solve stops when that is below ``tolerance`` too, and the residual is saved.

Artifacts are ``.npz`` files (written atomically) holding the axes, the values, the node events, the
convergence history and JSON metadata, which records ``payload_sha256``, the sha256 of every array but
``metadata`` (:func:`npz_sha256`); :func:`load` refuses an artifact of another task hash or γ, a
truncated file and a checksum mismatch (``ValueError`` naming the file), and loads one without a
checksum (older files) with a warning. ``mbb-suite vi`` writes ``<data>/vi_<task>.npz`` by default,
``<data>`` being ``$MBB_DATA`` if set, else ``./data``; it never replaces the shipped
``baselines/vi_<task>.npz`` unless given ``--out`` there and ``--force``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm.auto import tqdm

from mbb_suite import models
from mbb_suite._io import interactive, progress_bar
from mbb_suite import task as task_lib
from mbb_suite.task import _Reader

from mbb_suite.vi import _kernels

__all__ = [
    "EVENTS", "Grid", "VISettings", "VIResult", "read_settings", "classify", "solve", "bellman_residual",
    "save", "load", "greedy_policy", "add_vi_parser", "run_vi", "DEFAULT_GAMMA",
    "npz_sha256", "read_npz", "read_npz_artifact", "save_npz", "verify_checksum", "CHECKSUM_KEY",
    "discounting", "check_discount",
]

DEFAULT_GAMMA = 0.998            # PPO's discount (D8); TD3 uses 0.99
EVENTS = ("none", "goal", "collision", "tilt", "trap")   # codes; same names as mbb_suite.envs.EVENTS
NONE, GOAL, COLLISION, TILT, TRAP = range(5)
MODES = ("max", "boltzmann")
INTEGRATORS = ("euler", "rk4")
BOLTZMANN_SCALE = 100.0          # paper / reference code: p ∝ exp(Q / (100 τ))
FORMAT_VERSION = 1


# --- grid ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Grid:
    """A regular grid. An ordinary axis has ``size`` nodes from ``low`` to ``high`` inclusive; a
    periodic axis has ``size`` nodes ``low + k (high − low) / size`` (``high`` is ``low`` again)."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    size: tuple[int, ...]
    periodic: tuple[bool, ...]

    @property
    def ndim(self) -> int:
        return len(self.size)

    @property
    def n_nodes(self) -> int:
        return int(np.prod(self.size))

    @property
    def spacing(self) -> np.ndarray:
        span = np.subtract(self.high, self.low)
        div = np.where(self.periodic, self.size, np.subtract(self.size, 1))
        return span / div

    @property
    def axes(self) -> list[np.ndarray]:
        return [lo + h * np.arange(n) for lo, h, n in zip(self.low, self.spacing, self.size)]

    def points(self) -> np.ndarray:
        """All nodes ``(n_nodes, D)`` in C order of the value array."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=-1)

    def coords(self, states: np.ndarray) -> np.ndarray:
        """Grid coordinates ``(..., D)`` of states: periodic axes reduced into ``[0, n)``, the others
        clamped into ``[0, n − 1]`` (the documented edge clamp)."""
        c = (np.asarray(states, dtype=float) - np.asarray(self.low)) / self.spacing
        for d, (n, per) in enumerate(zip(self.size, self.periodic)):
            col = c[..., d]
            if per:
                col -= n * np.floor(col / n)
                col[col >= n] = 0.0             # -tiny reduces to n - tiny, which rounds to n
            else:
                np.clip(col, 0.0, n - 1.0, out=col)
        return c

    def kernel_args(self):
        shape = np.asarray(self.size, dtype=np.int64)
        strides = np.ones(self.ndim, dtype=np.int64)
        for d in range(self.ndim - 2, -1, -1):
            strides[d] = strides[d + 1] * shape[d + 1]
        return shape, strides, np.asarray(self.periodic, dtype=np.bool_)

    def to_dict(self) -> dict:
        return {"low": list(map(float, self.low)), "high": list(map(float, self.high)),
                "size": list(map(int, self.size)), "periodic": list(map(bool, self.periodic))}


# --- settings -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class VISettings:
    """The ``[vi]`` table of a task file (see the task files for the meaning of each key)."""

    grid: Grid
    action_size: tuple[int, int]
    action_low: tuple[float, float]
    action_high: tuple[float, float]
    dt: float                       # Δt of one backup, s
    substeps: int
    integrator: str
    margin: float                   # m, obstacles grown by it, arena shrunk by it
    mode: str
    temperature: float              # τ of the Boltzmann backup
    tolerance: float                # on max |ΔV| and on the final Bellman residual
    max_sweeps: int
    block_size: int                 # states per vectorised Gauss-Seidel block
    policy_action_size: tuple[int, int]
    policy_dt: float
    policy_substeps: int
    discount_per_backup: float | None = None   # overrides gamma ** (dt / task dt) per backup (D6 overridden)

    def replace(self, **changes) -> "VISettings":
        data = {f: getattr(self, f) for f in self.__dataclass_fields__}
        data.update(changes)
        return VISettings(**data)

    def to_dict(self) -> dict:
        out = {f: getattr(self, f) for f in self.__dataclass_fields__ if f != "grid"}
        out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items()}
        out["grid"] = self.grid.to_dict()
        return out

    def action_grid(self, size: tuple[int, int] | None = None) -> np.ndarray:
        """The action grid ``(A, 2)`` in physical units (an axis of size 1 takes the range's middle)."""
        size = self.action_size if size is None else size
        axes = [np.linspace(lo, hi, n) if n > 1 else np.array([0.5 * (lo + hi)])
                for lo, hi, n in zip(self.action_low, self.action_high, size)]
        a0, a1 = np.meshgrid(*axes, indexing="ij")
        return np.stack([a0.ravel(), a1.ravel()], axis=-1)


def _boolean_list(reader: _Reader, key: str, length: int, default) -> tuple[bool, ...]:
    value = reader._raw(key, default)
    if not isinstance(value, list) or len(value) != length or not all(isinstance(v, bool) for v in value):
        raise reader.error(key, f"expected a list of {length} booleans, got {value!r}")
    return tuple(value)


def _int_list(reader: _Reader, key: str, length: int, default=..., minimum: int = 1) -> tuple[int, ...]:
    value = reader._raw(key, default)
    if (not isinstance(value, list) or len(value) != length
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        raise reader.error(key, f"expected a list of {length} integers, got {value!r}")
    if any(v < minimum for v in value):
        raise reader.error(key, f"every entry must be >= {minimum}, got {value!r}")
    return tuple(value)


def _choice(reader: _Reader, key: str, choices, default) -> str:
    value = reader.string(key, default)
    if value not in choices:
        raise reader.error(key, f"expected one of {list(choices)}, got {value!r}")
    return value


def read_settings(task: "str | Path | task_lib.Task", grid_size=None) -> VISettings:
    """Validate the task's ``[vi]`` table; ``grid_size`` overrides ``vi.grid.size``.

    Unknown keys, wrong types or bad values raise :class:`~mbb_suite.task.TaskError` naming the file
    and the field, e.g. ``tasks/car.toml: field 'vi.grid.size': ...``.
    """
    task = task_lib.load(task).reduced()     # the action grid spans the reduced model's action set
    top = task_lib.solver_table(task, "vi", "value iteration settings")
    dim = task.state_dim

    g = top.sub("grid")
    low, high = g.vector("low", dim), g.vector("high", dim)
    size = _int_list(g, "size", dim, minimum=2)
    periodic = _boolean_list(g, "periodic", dim, [False] * dim)
    if np.any(low >= high):
        raise g.error("high", f"must exceed low {low.tolist()} on every axis, got {high.tolist()}")
    g.done()
    if grid_size is not None:
        grid_size = tuple(int(n) for n in grid_size)
        if len(grid_size) != dim or any(n < 2 for n in grid_size):
            raise ValueError(f"grid size override must have {dim} entries >= 2 "
                             f"({', '.join(task.robot.state_names)}), got {list(grid_size)}")
        size = grid_size
    grid = Grid(tuple(map(float, low)), tuple(map(float, high)), tuple(size), periodic)

    act = top.sub("actions")
    action_size = _int_list(act, "size", 2)
    a_low = act.vector("low", 2, None)
    a_high = act.vector("high", 2, None)
    a_low = task.action_low if a_low is None else a_low
    a_high = task.action_high if a_high is None else a_high
    if np.any(a_low >= a_high):
        raise act.error("high", f"must exceed low {a_low.tolist()}, got {a_high.tolist()}")
    for key, bad in (("low", np.any(a_low < task.action_low - 1e-12)), ("high", np.any(a_high > task.action_high + 1e-12))):
        if bad:
            raise act.error(key, f"action grid [{a_low.tolist()}, {a_high.tolist()}] leaves the model's action "
                                 f"range [{task.action_low.tolist()}, {task.action_high.tolist()}] ([model.action])")
    act.done()

    dt = top.number("dt", positive=True)
    substeps = top.integer("substeps", 1, positive=True)
    integrator = _choice(top, "integrator", INTEGRATORS, "euler")
    margin = top.number("margin", nonnegative=True)
    mode = _choice(top, "mode", MODES, "boltzmann")
    temperature = top.number("temperature", 1.0, positive=True)
    tolerance = top.number("tolerance", positive=True)
    max_sweeps = top.integer("max_sweeps", positive=True)
    block_size = top.integer("block_size", 16384, positive=True)
    discount_per_backup = top.number("discount_per_backup", None)
    if discount_per_backup is not None and not 0.0 < discount_per_backup <= 1.0:
        raise top.error("discount_per_backup", f"must be in (0, 1] (the discount of one {dt:g} s backup), "
                                               f"got {discount_per_backup!r}")

    pol = top.sub("policy", required=False)
    if pol is None:
        policy_action_size, policy_dt, policy_substeps = action_size, dt, substeps
    else:
        policy_action_size = _int_list(pol, "action_size", 2, list(action_size))
        policy_dt = pol.number("dt", dt, positive=True)
        policy_substeps = pol.integer("substeps", substeps, positive=True)
        pol.done()
    top.done()
    return VISettings(
        grid=grid, action_size=action_size, action_low=tuple(map(float, a_low)),
        action_high=tuple(map(float, a_high)), dt=dt, substeps=substeps, integrator=integrator,
        margin=margin, mode=mode, temperature=temperature, tolerance=tolerance, max_sweeps=max_sweeps,
        block_size=block_size, policy_action_size=policy_action_size, policy_dt=policy_dt,
        policy_substeps=policy_substeps, discount_per_backup=discount_per_backup,
    )


# --- events and transitions ---------------------------------------------------------------------

def classify(task: task_lib.Task, states: np.ndarray, margin: float) -> np.ndarray:
    """Event code (``EVENTS`` index) of reduced states ``(..., D)``, first match in D5 order."""
    states = np.asarray(states, dtype=float)
    pos, ang = task.position(states), task.angle(states)
    code = np.full(states.shape[:-1], NONE, dtype=np.int8)
    if task.trap is not None:
        code[_in_region(task.trap, pos, ang)] = TRAP
    code[_in_region(task.goal, pos, ang)] = GOAL
    if task.tilt_angle is not None:
        code[np.abs(ang) > task.tilt_angle] = TILT
    code[task.in_obstacle(pos, margin) | task.outside_arena(pos, margin)] = COLLISION
    return code


def _in_region(region: task_lib.Region, pos: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """``region.contains`` evaluated only where the position is in the region's bounding box (the
    exact test stays the Region's own; the prefilter only saves time on big batches)."""
    if region.is_disc:
        low, high = region.center - region.radius, region.center + region.radius
    else:
        low, high = region.low, region.high
    near = np.all((pos >= low) & (pos <= high), axis=-1)
    out = np.zeros(pos.shape[:-1], dtype=bool)
    if near.any():
        out[near] = region.contains(pos[near], ang[near])
    return out


def _event_values(task: task_lib.Task) -> np.ndarray:
    r = task.rewards
    return np.array([0.0, r["goal"], r["collision"], r["tilt"], r["trap"]])


def _step_fn(integrator: str):
    return models.rk4_step if integrator == "rk4" else models.euler_step


def discounting(settings: VISettings, gamma: float, task: task_lib.Task) -> tuple[float, float]:
    """``(base, unit)``: a value ``t`` seconds ahead is discounted ``base ** (t / unit)``. D6:
    ``(gamma, task.dt)``; with ``settings.discount_per_backup`` set: ``(discount_per_backup, settings.dt)``."""
    if settings.discount_per_backup is not None:
        return float(settings.discount_per_backup), float(settings.dt)
    return float(gamma), float(task.dt)


def _transitions(task, model, grid: Grid, states, actions, dt, substeps, integrator, margin, base, unit):
    """For states ``(P, D)`` and actions ``(A, 2)``: grid coordinates of s' ``(P, A, D)`` and the
    discounted terminal value ``(P, A)`` (NaN where no event happened during the step); an event
    ``t`` seconds into the step is discounted ``base ** (t / unit)`` (:func:`discounting`)."""
    step = _step_fn(integrator)
    p, a = states.shape[0], actions.shape[0]
    s = np.broadcast_to(states[:, None, :], (p, a, states.shape[1])).astype(float)
    act = np.broadcast_to(actions[None, :, :], (p, a, 2))
    h = dt / substeps
    values = _event_values(task)
    terminal = np.full((p, a), np.nan)
    alive = np.ones((p, a), dtype=bool)
    for j in range(1, substeps + 1):
        s = step(model, s, act, h)
        code = classify(task, s, margin)
        hit = alive & (code != NONE)
        terminal[hit] = values[code[hit]] * base ** (j * h / unit)
        alive &= ~hit
    return grid.coords(s), terminal


def _build_tables(task, settings: VISettings, gamma: float, free_states: np.ndarray, progress: bool):
    model = models.from_task(task)
    actions = settings.action_grid()
    n, na, dim = free_states.shape[0], actions.shape[0], settings.grid.ndim
    coords = np.empty((n, na, dim), dtype=np.float32)
    terminal = np.empty((n, na), dtype=np.float32)
    block = max(1, min(settings.block_size, 250_000 // max(na, 1)))   # keeps the temporaries in cache
    base, unit = discounting(settings, gamma, task)
    for lo in tqdm(range(0, n, block), desc=f"vi {task.name}: transitions", disable=not progress or not interactive(),
                   leave=False):
        hi = min(lo + block, n)
        c, t = _transitions(task, model, settings.grid, free_states[lo:hi], actions, settings.dt,
                            settings.substeps, settings.integrator, settings.margin, base, unit)
        coords[lo:hi], terminal[lo:hi] = c, t
    return coords, terminal


# --- result -------------------------------------------------------------------------------------

@dataclass
class VIResult:
    """A solved (or loaded) V^M grid.

    ``values`` has the grid's shape; ``events`` the event code of every node (``EVENTS``);
    ``history`` one row per sweep: ``[max |ΔV|, mean |ΔV|, seconds]``; ``metadata`` a JSON-able dict
    (task, task_hash, gamma, dt, vi_dt, grid, settings, mode, version, residual, converged, ...).
    """

    grid: Grid
    values: np.ndarray
    events: np.ndarray
    history: np.ndarray
    metadata: dict

    @property
    def axes(self) -> list[np.ndarray]:
        return self.grid.axes

    @property
    def gamma(self) -> float:
        return float(self.metadata["gamma"])

    @property
    def settings(self) -> VISettings:
        s = dict(self.metadata["settings"])
        g = s.pop("grid")
        grid = Grid(tuple(g["low"]), tuple(g["high"]), tuple(g["size"]), tuple(g["periodic"]))
        s = {k: (tuple(v) if isinstance(v, list) else v) for k, v in s.items()}
        return VISettings(grid=grid, **s)

    def value(self, states: np.ndarray) -> np.ndarray:
        """V^M by multilinear interpolation at states or observations ``(..., >= D)``: the first D
        entries are the reduced state (the D7a grid form; the rays are ignored)."""
        s = np.asarray(states, dtype=float)
        lead = s.shape[:-1]
        s = s[..., : self.grid.ndim].reshape(-1, self.grid.ndim)
        shape, strides, periodic = self.grid.kernel_args()
        out = _kernels.interpolate(np.ascontiguousarray(self.values, dtype=float).ravel(), shape, strides,
                                   periodic, self.grid.coords(s))
        return out.reshape(lead)

    def save(self, path: "str | Path") -> Path:
        return save(self, path)


# --- solver -------------------------------------------------------------------------------------

def _mode_code(mode: str) -> int:
    return _kernels.MODE_MAX if mode == "max" else _kernels.MODE_BOLTZMANN


def _sweep_blocks(n: int, block: int) -> list[tuple[int, int]]:
    return [(lo, min(lo + block, n)) for lo in range(0, n, block)]


def solve(task: "str | Path | task_lib.Task", gamma: float = DEFAULT_GAMMA, settings: VISettings | None = None,
          grid_size=None, progress: bool = True, max_sweeps: int | None = None) -> VIResult:
    """Run value iteration for a task; returns the :class:`VIResult`.

    ``gamma`` is the RL discount per env step (each backup discounts by ``gamma ** (Δt / dt)``, or by
    ``settings.discount_per_backup`` when the task's ``[vi]`` sets it: D6 overridden, recorded as
    ``metadata["discount_override"]``).
    ``settings`` default to the task's ``[vi]`` table; ``grid_size`` overrides its grid size and
    ``max_sweeps`` its sweep limit (if the limit is hit first, ``metadata["converged"]`` is False).
    """
    task = task_lib.load(task).reduced()     # VI solves the reduced model ([model]), never the full system
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma!r}")
    if settings is None:
        settings = read_settings(task, grid_size)
    elif grid_size is not None:
        settings = settings.replace(grid=Grid(settings.grid.low, settings.grid.high, tuple(grid_size),
                                              settings.grid.periodic))
    limit = settings.max_sweeps if max_sweeps is None else int(max_sweeps)
    grid = settings.grid
    started = time.perf_counter()

    points = grid.points()
    events = classify(task, points, settings.margin)
    values = _event_values(task)[events]          # free nodes start at 0
    free = np.flatnonzero(events == NONE)
    coords, terminal = _build_tables(task, settings, gamma, points[free], progress)
    table_seconds = time.perf_counter() - started

    shape, strides, periodic = grid.kernel_args()
    base, unit = discounting(settings, gamma, task)
    discount = base ** (settings.dt / unit)
    mode = _mode_code(settings.mode)
    scale = BOLTZMANN_SCALE * settings.temperature
    blocks = _sweep_blocks(free.size, settings.block_size)
    history, residual, converged = [], math.inf, False

    bar = progress_bar(range(limit), desc=f"vi {task.name} ({settings.mode}, grid {'x'.join(map(str, grid.size))})",
                       unit="sweeps", enabled=progress)
    for sweep in bar:
        t0 = time.perf_counter()
        max_delta, total_delta = 0.0, 0.0
        order = blocks if sweep % 2 == 0 else blocks[::-1]
        inner = tqdm(order, desc=f"sweep {sweep + 1}", leave=False,
                     disable=not progress or len(order) < 8 or not interactive())
        for lo, hi in inner:
            idx = free[lo:hi]
            new = _kernels.backup(values, shape, strides, periodic, coords[lo:hi], terminal[lo:hi],
                                  discount, mode, scale)
            delta = np.abs(new - values[idx])
            max_delta = max(max_delta, float(delta.max(initial=0.0)))
            total_delta += float(delta.sum())
            values[idx] = new
        history.append([max_delta, total_delta / max(free.size, 1), time.perf_counter() - t0])
        bar.set_postfix(max_dV=f"{max_delta:.3g}")
        if max_delta < settings.tolerance:
            residual = _residual(values, free, shape, strides, periodic, coords, terminal, discount, mode,
                                 scale, blocks)
            if residual < settings.tolerance:
                converged = True
                break
    bar.close()
    if not converged:
        residual = _residual(values, free, shape, strides, periodic, coords, terminal, discount, mode, scale,
                             blocks)
    elapsed = time.perf_counter() - started

    import mbb_suite

    metadata = {
        "format_version": FORMAT_VERSION,
        "task": task.name, "model_hash": task.model_hash, "task_path": str(task.path), "task_toml": task.source,
        "gamma": float(gamma), "dt": float(task.dt), "vi_dt": float(settings.dt),
        "discount_per_backup": float(discount), "mode": settings.mode,
        "state_names": list(task.robot.state_names), "grid": grid.to_dict(),
        "settings": settings.to_dict(), "version": mbb_suite.__version__,
        "event_names": list(EVENTS), "event_values": _event_values(task).tolist(),
        "sweeps": len(history), "converged": converged, "residual": float(residual),
        "seconds": elapsed, "table_seconds": table_seconds,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if settings.discount_per_backup is not None:
        metadata["discount_override"] = True      # D6 overridden: the backup is not gamma ** (vi_dt / dt)
    return VIResult(grid, values.reshape(grid.size), events.reshape(grid.size),
                    np.asarray(history, dtype=float).reshape(-1, 3), metadata)


def _residual(values, free, shape, strides, periodic, coords, terminal, discount, mode, scale, blocks) -> float:
    worst = 0.0
    for lo, hi in blocks:
        new = _kernels.backup(values, shape, strides, periodic, coords[lo:hi], terminal[lo:hi], discount, mode,
                              scale)
        worst = max(worst, float(np.abs(new - values[free[lo:hi]]).max(initial=0.0)))
    return worst


def bellman_residual(result: VIResult, task: "str | Path | task_lib.Task") -> float:
    """``max |T V − V|`` over the free nodes of a solution: one more synchronous backup."""
    task = task_lib.load(task).reduced()
    _check(result.metadata, task, result.gamma, "<in memory>", discount_override=True)
    settings = result.settings
    values = np.ascontiguousarray(result.values, dtype=float).ravel()
    free = np.flatnonzero(result.events.ravel() == NONE)
    coords, terminal = _build_tables(task, settings, result.gamma, result.grid.points()[free], progress=False)
    shape, strides, periodic = result.grid.kernel_args()
    base, unit = discounting(settings, result.gamma, task)
    return _residual(values, free, shape, strides, periodic, coords, terminal,
                     base ** (settings.dt / unit), _mode_code(settings.mode),
                     BOLTZMANN_SCALE * settings.temperature, _sweep_blocks(free.size, settings.block_size))


# --- artifacts ----------------------------------------------------------------------------------

CHECKSUM_KEY = "payload_sha256"


def npz_sha256(arrays: dict) -> str:
    """sha256 of an ``.npz`` artifact's payload: every array except ``metadata``, in name order, each
    as its name, dtype, shape and C-order bytes."""
    h = hashlib.sha256()
    for name in sorted(k for k in arrays if k != "metadata"):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def read_npz(path: "str | Path") -> dict:
    """All arrays of an ``.npz`` artifact, read eagerly (``allow_pickle=False``). A truncated or
    otherwise unreadable file raises ``ValueError`` naming the path."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise
    except Exception as exc:   # what np.load raises on a damaged file: BadZipFile, EOFError, OSError, ValueError, ...
        raise ValueError(f"{path}: unreadable artifact (truncated or not an .npz file): "
                         f"{type(exc).__name__}: {exc}") from exc


def verify_checksum(path: "str | Path", metadata: dict, actual: str) -> None:
    """Refuse a payload whose sha256 differs from ``metadata["payload_sha256"]`` (``ValueError`` naming
    the file). An artifact without a checksum (written before checksums existed) is accepted with a
    ``UserWarning`` asking to re-save it."""
    want = metadata.get(CHECKSUM_KEY)
    if want is None:
        warnings.warn(f"{path}: artifact has no payload checksum ({CHECKSUM_KEY}; written before checksums "
                      f"existed): it is loaded unverified; re-save it to protect it", UserWarning, stacklevel=3)
        return
    if want != actual:
        raise ValueError(f"{path}: payload checksum mismatch: the file is corrupt or was edited "
                         f"(recorded {CHECKSUM_KEY} {str(want)[:12]}..., payload has {actual[:12]}...)")


def read_npz_artifact(path: "str | Path") -> tuple[dict, dict]:
    """``(arrays, metadata)`` of an ``.npz`` artifact (VI grid or MPC dataset) after verifying its
    payload checksum; ``ValueError`` naming the path for an unreadable, corrupt or metadata-less file."""
    path = Path(path)
    arrays = read_npz(path)
    if "metadata" not in arrays:
        raise ValueError(f"{path}: field 'metadata': missing from the artifact")
    try:
        metadata = json.loads(str(arrays["metadata"]))
    except ValueError as exc:
        raise ValueError(f"{path}: field 'metadata': not valid JSON ({exc})") from exc
    if not isinstance(metadata, dict):
        raise ValueError(f"{path}: field 'metadata': expected a JSON object")
    verify_checksum(path, metadata, npz_sha256(arrays))
    return arrays, metadata


def save_npz(path: "str | Path", arrays: dict, metadata: dict) -> Path:
    """Write ``arrays`` and the JSON ``metadata`` (plus ``payload_sha256`` of the arrays) to ``path``
    atomically: a temp file beside it, then ``os.replace``. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(v) for k, v in arrays.items() if k != "metadata"}
    metadata = dict(metadata, **{CHECKSUM_KEY: npz_sha256(arrays)})
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays, metadata=np.array(json.dumps(metadata, sort_keys=True)))
        os.chmod(tmp, 0o644)                  # mkstemp makes it 0600; an artifact is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save(result: VIResult, path: "str | Path") -> Path:
    """Write ``result`` to ``path`` (``.npz``) atomically, with the ``payload_sha256`` of its arrays in
    the metadata (:func:`load` verifies it)."""
    arrays = {f"axis_{d}": ax for d, ax in enumerate(result.axes)}
    arrays.update(values=np.asarray(result.values, dtype=np.float64), events=np.asarray(result.events, np.int8),
                  history=np.asarray(result.history, dtype=np.float64))
    return save_npz(path, arrays, result.metadata)


def check_discount(metadata: dict, source: str, gamma: float | None, discount_override: bool = False) -> None:
    """D6 guard: an artifact marked ``discount_override`` (its V^M discounts ``discount_per_backup`` per
    ``vi_dt`` backup, not ``gamma`` per env step) is refused when the caller gives a ``gamma``, unless the
    caller also says ``discount_override=True`` (``ValueError`` naming ``discount_per_backup``)."""
    if gamma is None or discount_override or not metadata.get("discount_override"):
        return
    per, vi_dt = metadata.get("discount_per_backup"), metadata.get("vi_dt")
    per = f"{per:g}" if isinstance(per, (int, float)) else repr(per)
    vi_dt = f"{vi_dt:g}" if isinstance(vi_dt, (int, float)) else repr(vi_dt)
    raise ValueError(f"{source}: field 'discount_per_backup': artifact discounts {per} per {vi_dt} s backup, "
                     f"not gamma per step (D6 overridden); pass discount_override=True to use it")


def _check(metadata: dict, task: task_lib.Task, gamma: float | None, source: str,
           discount_override: bool = False) -> None:
    """A VI grid is valid for every task with its model hash (reduced model and its sets, arena,
    rewards, tilt, dt): e.g. ``car`` and ``car_v0`` share one; a changed goal or model refuses it.
    With a ``gamma``, an artifact whose discount overrides D6 needs ``discount_override=True``
    (:func:`check_discount`)."""
    if metadata.get("model_hash") != task.model_hash:
        raise ValueError(f"{source}: field 'model_hash': artifact was solved for task {metadata.get('task')!r} "
                         f"with model hash {metadata.get('model_hash')!r}, but {task.label} has "
                         f"{task.model_hash!r} (its reduced model, goal, obstacles or rewards differ: "
                         f"re-run `mbb-suite vi --task {task.name}`)")
    check_discount(metadata, source, gamma, discount_override)
    if gamma is not None and not math.isclose(float(metadata.get("gamma", math.nan)), float(gamma),
                                              rel_tol=0.0, abs_tol=1e-12):
        raise ValueError(f"{source}: field 'gamma': artifact has gamma={metadata.get('gamma')!r}, caller expects "
                         f"gamma={gamma!r} (D6: V^M must use the RL discount)")


def load(path: "str | Path", task: "str | Path | task_lib.Task", gamma: float | None, *,
         discount_override: bool = False) -> VIResult:
    """Load an artifact and check it against ``task`` (its model hash) and ``gamma``.

    Raises ``ValueError`` naming the field (``model_hash``, ``gamma``, or a missing array)
    when the artifact does not match, and naming the file when it is unreadable (truncated) or its
    payload checksum does not match (corrupt or edited); an artifact without a checksum loads with a
    warning (:func:`verify_checksum`). ``gamma=None`` skips the γ check (for inspection only).
    An artifact with ``discount_override: true`` (``[vi] discount_per_backup``, the imported reference
    grid) is refused when ``gamma`` is given (field ``discount_per_backup``) unless
    ``discount_override=True``.
    """
    path = Path(path)
    task = task_lib.load(task)
    data, metadata = read_npz_artifact(path)
    files = set(data)
    for key in ("values", "events", "history"):
        if key not in files:
            raise ValueError(f"{path}: field '{key}': missing from the artifact")
    values, events, history = data["values"], data["events"], data["history"]
    axes = [data[f"axis_{d}"] for d in range(values.ndim) if f"axis_{d}" in files]
    _check(metadata, task, gamma, str(path), discount_override)
    g = metadata["grid"]
    grid = Grid(tuple(g["low"]), tuple(g["high"]), tuple(g["size"]), tuple(g["periodic"]))
    if tuple(values.shape) != grid.size or len(axes) != grid.ndim:
        raise ValueError(f"{path}: field 'values': shape {values.shape} does not match grid {grid.size}")
    for d, ax in enumerate(axes):
        if not np.allclose(ax, grid.axes[d]):
            raise ValueError(f"{path}: field 'axis_{d}': does not match the grid in the metadata")
    return VIResult(grid, values, events, history, metadata)


# --- greedy policy ------------------------------------------------------------------------------

def greedy_policy(result: VIResult, task: "str | Path | task_lib.Task", action_size=None, dt: float | None = None,
                  substeps: int | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """One-step-lookahead greedy policy on V^M.

    For an observation (or a batch ``(B, obs_dim)``) it integrates the reduced model from the
    observation's first D entries for every action of a grid (default ``[vi.policy]``), scores each
    with the event value or ``γ^(Δt/dt) V^M(s')`` exactly like a backup (with the artifact's own
    ``discount_per_backup`` where it overrides D6), and returns the best action
    mapped into the env's ``[-1, 1]^2`` (float32, shape ``(2,)`` or ``(B, 2)``).
    """
    full = task_lib.load(task)
    task = full.reduced()
    _check(result.metadata, task, result.gamma, "<VIResult>", discount_override=True)
    settings = result.settings
    size = tuple(action_size) if action_size is not None else settings.policy_action_size
    dt = settings.policy_dt if dt is None else float(dt)
    substeps = settings.policy_substeps if substeps is None else int(substeps)
    actions = settings.action_grid(size)
    # Model actions in the env's Box(-1, 1) (the full system's mapping; the env clips what it cannot do).
    normalised = ((actions - 0.5 * (full.action_high + full.action_low))
                  / (0.5 * (full.action_high - full.action_low))).clip(-1.0, 1.0).astype(np.float32)
    model = models.from_task(task)
    values = np.ascontiguousarray(result.values, dtype=float).ravel()
    shape, strides, periodic = result.grid.kernel_args()
    base, unit = discounting(settings, result.gamma, task)
    discount = base ** (dt / unit)
    dim = result.grid.ndim

    def policy(obs: np.ndarray) -> np.ndarray:
        o = np.asarray(obs, dtype=float)
        single = o.ndim == 1
        states = o.reshape(-1, o.shape[-1])[:, :dim]
        coords, terminal = _transitions(task, model, result.grid, states, actions, dt, substeps,
                                        settings.integrator, settings.margin, base, unit)
        q = _kernels.q_values(values, shape, strides, periodic, coords, terminal, discount)
        best = normalised[np.argmax(q, axis=1)]
        return best[0] if single else best

    policy.actions = actions
    return policy


# --- CLI ----------------------------------------------------------------------------------------

def _default_out(task_name: str) -> Path:
    """The default output of ``mbb-suite vi``: ``<user data>/vi_<task>.npz`` (``$MBB_DATA`` or ``./data``,
    :func:`mbb_suite.paths.user_data_dir`), never the shipped ``baselines/``."""
    from mbb_suite import paths

    return paths.user_data_dir() / f"vi_{task_name}.npz"


def _grid_arg(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers like 101,101,72, got {text!r}")
    if any(n < 2 for n in sizes):
        raise argparse.ArgumentTypeError(f"every grid size must be >= 2, got {text!r}")
    return sizes


def add_vi_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``vi`` sub-command: ``mbb-suite vi --task car [--grid 101,101,72] [--gamma 0.998] [--out P]``."""
    p = subparsers.add_parser("vi", help="solve the grid value iteration V^M of a task's reduced model",
                              description="Grid value iteration on the reduced model; settings from the task's "
                                          "[vi] table. Writes an .npz artifact, by default <data>/vi_<task>.npz "
                                          "where <data> is $MBB_DATA if set, else ./data (the shipped "
                                          "baselines/ are only written with an explicit --out there, and an "
                                          "existing file there is only replaced with --force).")
    p.add_argument("--task", required=True, help="task name (car, quadrotor, trap_goal) or path to a task .toml")
    p.add_argument("--grid", type=_grid_arg, default=None, help="grid sizes per state axis, e.g. 101,101,72")
    p.add_argument("--gamma", type=float, default=DEFAULT_GAMMA,
                   help=f"RL discount per env step (default {DEFAULT_GAMMA}, PPO; TD3 uses 0.99)")
    p.add_argument("--mode", choices=MODES, default=None, help="backup (default: the task's vi.mode)")
    p.add_argument("--max-sweeps", type=int, default=None, help="sweep limit (default: the task's vi.max_sweeps)")
    p.add_argument("--out", type=Path, default=None,
                   help="output .npz (default <data>/vi_<task>.npz, <data> = $MBB_DATA or ./data)")
    p.add_argument("--force", action="store_true",
                   help="allow --out to replace an existing shipped artifact in baselines/")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run_vi)
    return p


def run_vi(args: argparse.Namespace) -> int:
    from mbb_suite._io import check_int, check_number

    check_number("--gamma", args.gamma, 0.0, 1.0, low_open=True)
    check_int("--max-sweeps", getattr(args, "max_sweeps", None), 1, optional=True)
    from mbb_suite import paths

    task = task_lib.load(args.task)
    out = paths.output_path(args.out, f"vi_{task.name}.npz", getattr(args, "force", False))
    settings = read_settings(task, args.grid)
    if getattr(args, "mode", None):
        settings = settings.replace(mode=args.mode)
    result = solve(task, gamma=args.gamma, settings=settings, progress=not getattr(args, "quiet", False),
                   max_sweeps=getattr(args, "max_sweeps", None))
    out = save(result, out)
    m = result.metadata
    discount = (f"discount {m['discount_per_backup']:g} per backup (D6 overridden)" if m.get("discount_override")
                else f"gamma {m['gamma']}")
    print(f"vi {task.name}: grid {'x'.join(map(str, result.grid.size))}, {m['mode']}, {discount}, "
          f"Δt {m['vi_dt']} s: {m['sweeps']} sweeps in {m['seconds']:.1f} s, residual {m['residual']:.3g} "
          f"({'converged' if m['converged'] else 'NOT converged'}) -> {out}")
    return 0 if m["converged"] else 1
