"""fig4: TD(lambda) MBB: car VI-fixed and quadrotor MPC-fixed at lambda = 0.95, 0.85 vs the baseline."""

from __future__ import annotations

import time
from pathlib import Path

from mbb_suite.experiments.paper.common import (
    COLOURS, CURVE_FIELDS, Budget, _cell_dir, _cells_of, _curve, _finish, _label, _subplots, run_sweeps,
)


def fig4(results: Path, budget: Budget, workers=None) -> Path:
    """Return vs samples of MBB and the baseline with the TD(lambda) return, lambda = 0.95 and 0.85."""
    started = time.time()
    sweeps = run_sweeps("fig4", budget, results, workers)
    fig, axes = _subplots(1, len(sweeps), (6, 4.2))
    rows: list[dict] = []
    for ax, sweep in zip(axes[0], sweeps):
        (task,) = sweep.tasks
        for variant in sweep.variants:
            for lam, style in zip(sweep.lams, ("-", "--", ":")):
                _curve(ax, rows, _cell_dir(sweep, task, "ppo", variant, lam), "mean_return", task,
                       _label(variant, lam), COLOURS.get(variant), style)
        ax.set(xlabel="training samples (x1000)", ylabel="average return (last 100 episodes)", title=task)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    title = "Fig. 4: MBB with the TD(λ) return"
    return _finish(fig, title, results / "figures", "fig4", budget, rows, CURVE_FIELDS, started, _cells_of(sweeps))
