"""The value iteration itself: Gauss-Seidel sweeps over blocks of free nodes (numba backups,
:mod:`mbb_suite.vi._kernels`) until a sweep and then the Bellman residual are below ``tolerance``
(:func:`solve`), and the residual of a solution (:func:`bellman_residual`)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from mbb_suite.io.console import interactive, progress_bar
from mbb_suite import task as task_lib
from mbb_suite.vi import _kernels
from mbb_suite.vi.artifact import FORMAT_VERSION, VIResult, _check
from mbb_suite.vi.backup import EVENTS, NONE, _build_tables, _event_values, classify, discounting
from mbb_suite.vi.grid import Grid
from mbb_suite.vi.settings import DEFAULT_GAMMA, VISettings, read_settings

BOLTZMANN_SCALE = 100.0          # paper / reference code: p ∝ exp(Q / (100 τ))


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
