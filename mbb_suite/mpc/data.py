"""MPC data generation: solve problem (15) from sampled starts and save the trajectories.

``mbb-suite mpc --task car --n 20 --seed 0 --out runs/mpc_car.npz`` (see :func:`add_mpc_parser`).
Structured for the later steps (value labels, rendered rays, a process pool): :func:`sample_starts`
-> :func:`solve_starts` (one solver, one start at a time; a pool would map it over chunks) ->
:func:`save_dataset` (atomic ``.npz``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from mbb_suite import task as task_lib
from mbb_suite.mpc.solver import MPCResult, MPCSolver

__all__ = ["sample_starts", "solve_starts", "save_dataset", "add_mpc_parser", "run_mpc"]


def sample_starts(task: "str | task_lib.Task", n: int, seed: int) -> np.ndarray:
    """``(n, state_dim)`` starts drawn uniformly from the task's start region (``np.random.default_rng(seed)``)."""
    task = task_lib.load(task)
    rng = np.random.default_rng(seed)
    return rng.uniform(task.start_low, task.start_high, size=(n, task.state_dim))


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


def save_dataset(path: "str | Path", task: task_lib.Task, starts: np.ndarray, results: list[MPCResult],
                 **extra) -> Path:
    """Write the trajectories to ``path`` (``.npz``) atomically (temp file in the same folder + os.replace).

    Arrays: ``starts (N, n)``, ``states (N, H+1, n)``, ``actions (N, H, 2)`` (physical units),
    ``statuses (N,)`` (IPOPT return status), ``success (N,)``, ``solve_times (N,)``, ``iterations (N,)``,
    ``costs (N,)``, ``max_violation (N,)``; metadata ``task``, ``task_hash``, ``dt``, ``horizon``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = dict(
        starts=np.asarray(starts, dtype=float),
        states=np.stack([r.states for r in results]) if results else np.zeros((0, 0, task.state_dim)),
        actions=np.stack([r.actions for r in results]) if results else np.zeros((0, 0, 2)),
        statuses=np.array([r.status for r in results], dtype=str),
        success=np.array([r.success for r in results], dtype=bool),
        solve_times=np.array([r.solve_time for r in results], dtype=float),
        iterations=np.array([r.iterations for r in results], dtype=int),
        costs=np.array([r.cost for r in results], dtype=float),
        max_violation=np.array([r.max_violation for r in results], dtype=float),
        task=np.array(task.name), task_hash=np.array(task.hash), dt=np.array(task.dt),
        horizon=np.array(results[0].horizon if results else 0),
    )
    arrays.update(extra)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def add_mpc_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``mbb-suite mpc`` on an argparse subparsers object."""
    p = subparsers.add_parser("mpc", help="solve the appendix MPC problem (15) from sampled starts, save an .npz")
    p.add_argument("--task", default="car", help="task name (car, quadrotor, trap_goal) or path to a .toml")
    p.add_argument("--n", type=int, default=10, help="number of sampled starts")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output .npz")
    p.set_defaults(func=run_mpc)
    return p


def run_mpc(args) -> int:
    task = task_lib.load(args.task)
    if args.n < 1:
        raise SystemExit(f"--n must be >= 1, got {args.n}")
    t0 = time.perf_counter()
    solver = MPCSolver(task)
    starts = sample_starts(task, args.n, args.seed)

    def progress(i, r):
        print(f"[{i + 1}/{args.n}] {r.status} iters {r.iterations} {r.solve_time * 1e3:.0f} ms", flush=True)

    results = solve_starts(task, starts, solver, progress)
    out = save_dataset(args.out, task, starts, results, seed=np.array(args.seed))
    ok = sum(r.success for r in results)
    print(f"{ok}/{len(results)} solved, median {np.median([r.solve_time for r in results]) * 1e3:.0f} ms; "
          f"wrote {out} ({time.perf_counter() - t0:.1f} s)")
    return 0
