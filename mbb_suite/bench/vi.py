"""``vi``: value-iteration solve times (car default grid, car 101x101x72, quadrotor 6-D default grid).

Times whole solves (car default: interleaved best-of ``--repeats``; the others one run each);
``--vi-quick`` only the car default grid, ``--vi-no-quadrotor`` skips the 6-D solve."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .common import Options, _table, benchmark, busy_warning


VI_TARGETS = {"car default": 2.0, "car 101x101x72": 60.0, "quadrotor default": 600.0}   # s, total solve
VI_STRETCH = {"quadrotor default": 120.0}


def _vi_case(task: str, grid_size, gamma: float) -> dict[str, Any]:
    """One full :func:`mbb_suite.vi.solve` (tables + sweeps + final residual) with wall and CPU time."""
    from mbb_suite import vi

    c0, t0 = time.process_time(), time.perf_counter()
    result = vi.solve(task, gamma, grid_size=grid_size, progress=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    m, sweeps = result.metadata, result.history[:, 2]
    settings = vi.read_settings(task, grid_size)
    return {"grid": list(result.grid.size), "nodes": result.grid.n_nodes,
            "free_nodes": int((result.events == vi.NONE).sum()), "actions": len(settings.action_grid()),
            "table_seconds": float(m["table_seconds"]), "sweeps": int(m["sweeps"]),
            "sweep_seconds_mean": float(sweeps.mean()) if len(sweeps) else 0.0,
            "sweep_seconds_median": float(np.median(sweeps)) if len(sweeps) else 0.0,
            "sweeps_seconds": float(sweeps.sum()),
            "other_seconds": float(m["seconds"] - m["table_seconds"] - sweeps.sum()),   # final residual(s)
            "solve_seconds": float(m["seconds"]), "wall_seconds": wall, "cpu_share": cpu / wall,
            "converged": bool(m["converged"]), "residual": float(m["residual"])}


@benchmark("vi", "value-iteration solve time: car default grid, car 101x101x72, quadrotor 6-D default grid")
def _bench_vi(opts: Options) -> dict:
    import numba

    from mbb_suite import vi

    gamma = vi.DEFAULT_GAMMA
    cases = [("car default", "car", None, opts.repeats)]
    if not opts.vi_quick:
        cases.append(("car 101x101x72", "car", (101, 101, 72), 1))
        if not opts.vi_no_quadrotor:
            cases.append(("quadrotor default", "quadrotor", None, 1))
    # warm-up: a tiny solve per robot compiles (or loads from numba's cache) every kernel it will use
    warm = {}
    for task, size in (("car", (5, 5, 4)), ("quadrotor", (5, 5, 5, 5, 5, 5))):
        if any(t == task for _, t, _, _ in cases):
            t0 = time.perf_counter()
            vi.solve(task, gamma, grid_size=size, progress=False, max_sweeps=2)
            warm[task] = time.perf_counter() - t0
    result: dict[str, Any] = {"gamma": gamma, "warmup_seconds": warm, "targets": VI_TARGETS,
                              "stretch_targets": VI_STRETCH, "cases": {}}
    rows = []
    for label, task, size, repeats in cases:
        runs = [_vi_case(task, size, gamma) for _ in range(repeats)]
        best = min(runs, key=lambda r: r["wall_seconds"])
        best["all_wall_seconds"] = [r["wall_seconds"] for r in runs]
        target, stretch = VI_TARGETS[label], VI_STRETCH.get(label)
        best["target_seconds"], best["pass"] = target, best["wall_seconds"] <= target
        verdict = f"{'PASS' if best['pass'] else 'MISS'} (<= {target:g} s)"
        if stretch is not None:
            best["stretch_seconds"], best["stretch_pass"] = stretch, best["wall_seconds"] <= stretch
            verdict += f", stretch {'PASS' if best['stretch_pass'] else 'MISS'} (<= {stretch:g} s)"
        result["cases"][label] = best
        rows.append([label, "x".join(map(str, best["grid"])), f"{best['free_nodes']:,}", str(best["actions"]),
                     f"{best['table_seconds']:.2f}", str(best["sweeps"]), f"{1e3 * best['sweep_seconds_mean']:.1f}",
                     f"{best['sweeps_seconds']:.2f}", f"{best['other_seconds']:.2f}", f"{best['wall_seconds']:.2f}",
                     f"{best['cpu_share']:.0%}", "yes" if best["converged"] else "NO", verdict])
        print(f"  {label}: {best['wall_seconds']:.2f} s", flush=True)
    print(f"value iteration (gamma {gamma}, numba {numba.__version__}; car default best of {opts.repeats}, "
          f"others one run; times in s)")
    print(_table(["case", "grid", "free nodes", "acts", "tables", "sweeps", "ms/sweep", "sweeps_s", "resid_s",
                  "total", "cpu", "conv", "target"], rows))
    print("warm-up (numba compile or cache load, tiny solve): "
          + ", ".join(f"{k} {v:.2f} s" for k, v in warm.items())
          + "; total = wall of vi.solve (tables + sweeps + final Bellman residual); cpu = CPU/wall of it")
    busy = {k: {"cpu_share_best": v["cpu_share"]} for k, v in result["cases"].items()}
    warning = busy_warning(busy)
    result["busy_warning"] = warning
    if warning:
        print(warning)
    return result
