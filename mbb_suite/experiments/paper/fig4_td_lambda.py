"""fig4: TD(lambda) MBB: car VI-fixed and quadrotor MPC-fixed at lambda = 0.95, 0.85 vs the baseline. Four
curves are too many for one panel: one panel per task and lambda, the baseline and MBB at that lambda."""

from __future__ import annotations

import time
from pathlib import Path

from mbb_suite.experiments.paper.common import (
    COLOURS, CURVE_FIELDS, CURVE_NOTE, CURVE_STATISTIC, Budget, _cell_dir, _cells_of, _curve, _finish, _label,
    _subplots, run_sweeps,
)


def fig4(results: Path, budget: Budget, workers=None) -> Path:
    """Return vs samples of MBB and the baseline with the TD(lambda) return, lambda = 0.95 and 0.85: one row
    per task, one panel per lambda (rows share their y axis)."""
    from mbb_suite.experiments.curves import steps_axis

    started = time.time()
    sweeps = run_sweeps("fig4", budget, results, workers)
    cols = max(len(s.lams) for s in sweeps)
    fig, axes = _subplots(len(sweeps), cols, (4.8, 3.6), sharey="row")
    rows: list[dict] = []
    for r, sweep in enumerate(sweeps):
        (task,) = sweep.tasks
        for k, lam in enumerate(sweep.lams):
            ax = axes[r, k]
            for variant in sweep.variants:
                _curve(ax, rows, _cell_dir(sweep, task, "ppo", variant, lam), "mean_return", task,
                       _label(variant, lam), COLOURS.get(variant), seeds=sweep.seeds)
            steps_axis(ax)
            ax.set(title=f"{task}, λ = {lam:g}")
            if k == 0:
                ax.set_ylabel("average return (last 100 episodes)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        for k in range(len(sweep.lams), cols):
            axes[r, k].set_visible(False)
    title = f"Fig. 4: MBB with the TD(λ) return ({CURVE_NOTE})"
    return _finish(fig, title, results / "figures", "fig4", budget, rows, CURVE_FIELDS, started, _cells_of(sweeps),
                   {"statistic": CURVE_STATISTIC})
