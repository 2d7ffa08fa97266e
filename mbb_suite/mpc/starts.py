"""The starts of the MPC value dataset: drawn in the free space problem (15) can start from, or in the
env's start box (:func:`sample_starts`), and cold-solved one by one (:func:`solve_starts`)."""

from __future__ import annotations

import numpy as np

from mbb_suite import task as task_lib
from mbb_suite.mpc.config import MPCConfig
from mbb_suite.mpc.labels import state_events
from mbb_suite.mpc.solver import MPCResult, MPCSolver, box_distance, obstacle_boxes


def _sampling_box(task: task_lib.Task, config: MPCConfig) -> tuple[np.ndarray, np.ndarray]:
    """Box of the free-space starts: the positions over the arena shrunk by the robot radius, the
    other coordinates over the task's ``[vi.grid]`` box (its value-function domain; the angle over
    [-pi, pi] if there is none), everything intersected with the MPC state bounds S~."""
    radius = task.params["radius"]
    grid = task.extra.get("vi", {}).get("grid", {})
    if "low" in grid and "high" in grid:
        low, high = np.array(grid["low"], dtype=float), np.array(grid["high"], dtype=float)
    else:
        low, high = np.array(task.start_low, dtype=float), np.array(task.start_high, dtype=float)
        low[task.robot.angle_index], high[task.robot.angle_index] = -np.pi, np.pi
    pos = list(task.robot.position_index)
    low[pos], high[pos] = task.arena_low + radius, task.arena_high - radius
    low, high = np.maximum(low, config.state_low), np.minimum(high, config.state_high)
    if np.any(low > high):
        raise ValueError(f"{task.path}: the start sampling box is empty (low {low.tolist()}, high {high.tolist()})")
    return low, high


def sample_starts(task: "str | task_lib.Task", n: int, seed: int, region: str = "free") -> np.ndarray:
    """``(n, state_dim)`` starts from ``np.random.default_rng(seed)``.

    ``region="free"`` (the dataset default): uniform over :func:`_sampling_box`, rejecting states that
    are already terminal (D5 events: collision -- robot disc overlapping an obstacle or a wall --,
    tilt, goal, trap) and states problem (15) cannot start from (closer than ``d_min`` to an MPC
    obstacle box: the dual constraint holds at ``k = 0`` too). ``region="start"``: uniform over the
    env's start box ``[start] low..high``. Free space is the reduced model's (its obstacles).
    """
    task = task_lib.load(task).reduced()
    rng = np.random.default_rng(seed)
    if region == "start":
        return rng.uniform(task.start_low, task.start_high, size=(n, task.state_dim))
    if region != "free":
        raise ValueError(f"unknown start region {region!r}, expected 'free' or 'start'")
    config = MPCConfig.from_task(task)
    low, high = _sampling_box(task, config)
    boxes = obstacle_boxes(task, config)
    out, have, tries = np.empty((n, task.state_dim)), 0, 0
    while have < n:
        s = rng.uniform(low, high, size=(2 * (n - have) + 16, task.state_dim))
        ok = state_events(task, s) == "none"
        if len(boxes):
            ok &= np.all(box_distance(task.position(s), boxes) >= config.d_min, axis=-1)
        take = s[ok][: n - have]
        out[have:have + len(take)] = take
        have += len(take)
        tries += len(s)
        if tries > 1000 * n + 10_000 and have < n:
            raise ValueError(f"{task.path}: almost no free start in the box {low.tolist()}..{high.tolist()}")
    return out


def solve_starts(task: "str | task_lib.Task", starts: np.ndarray, solver: MPCSolver | None = None,
                 progress=None) -> list[MPCResult]:
    """Cold-solve problem (15) from every start (failures are kept, with their IPOPT status)."""
    task = task_lib.load(task)
    solver = solver if solver is not None else MPCSolver(task)
    results = []
    for i, s0 in enumerate(np.asarray(starts, dtype=float)):
        results.append(solver.solve(s0))
        if progress is not None:
            progress(i, results[-1])
    return results
