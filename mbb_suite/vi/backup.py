"""What one backup is made of: the D5 event of a reduced state (:func:`classify`), the reduced model
integrated over one VI step from every state for every action (:func:`_transitions`, tabulated for the
whole grid by :func:`_build_tables`), and the discount of a value ``t`` seconds ahead
(:func:`discounting`: D6, or ``[vi] discount_per_backup``)."""

from __future__ import annotations

import numpy as np
from tqdm.auto import tqdm

from mbb_suite import models
from mbb_suite.io.console import interactive
from mbb_suite import task as task_lib
from mbb_suite.vi.grid import Grid
from mbb_suite.vi.settings import VISettings

EVENTS = ("none", "goal", "collision", "tilt", "trap")   # codes; same names as mbb_suite.envs.EVENTS
NONE, GOAL, COLLISION, TILT, TRAP = range(5)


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
