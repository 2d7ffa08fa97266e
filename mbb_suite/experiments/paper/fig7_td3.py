"""fig7: TD3 vs MBB-TD3 (the V^M target), training return vs iterations, car and quadrotor."""

from __future__ import annotations

import time
from pathlib import Path

from mbb_suite.experiments.paper.common import (
    COLOURS, CURVE_FIELDS, CURVE_NOTE, CURVE_STATISTIC, Budget, _cell_dir, _cells_of, _curve, _finish, _subplots,
    run_sweeps,
)


def fig7(results: Path, budget: Budget, workers=None) -> Path:
    """Training return vs environment steps (1 TD3 iteration = 1000 steps) of TD3 and MBB-TD3, car and quadrotor."""
    from mbb_suite.experiments.curves import steps_axis

    started = time.time()
    (sweep,) = run_sweeps("fig7", budget, results, workers)
    fig, axes = _subplots(1, len(sweep.tasks), (6, 4.2))
    rows: list[dict] = []
    for ax, task in zip(axes[0], sweep.tasks):
        for variant in sweep.variants:
            _curve(ax, rows, _cell_dir(sweep, task, "td3", variant, 1.0), "mean_return", task, variant,
                   COLOURS.get(variant), seeds=sweep.seeds)
        steps_axis(ax, "environment steps (1 TD3 iteration = 1000 steps)")
        ax.set(ylabel="average training return (last 100 episodes)", title=f"{task}: TD3")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    title = f"Fig. 7: TD3 vs MBB-TD3 (V^M target; {CURVE_NOTE})"
    return _finish(fig, title, results / "figures", "fig7", budget, rows, CURVE_FIELDS, started, _cells_of([sweep]),
                   {"statistic": CURVE_STATISTIC})
