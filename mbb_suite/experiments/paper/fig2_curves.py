"""fig2: return and success rate vs samples, PPO lambda = 1, the baseline and the 4 MBB variants, car and
quadrotor (its cells are also table1's).
"""

from __future__ import annotations

import time
from pathlib import Path

from mbb_suite.experiments.paper.common import (
    COLOURS, CURVE_FIELDS, Budget, _cell_dir, _cells_of, _curve, _finish, _subplots, run_sweeps,
)


def fig2(results: Path, budget: Budget, workers=None) -> Path:
    """Return and success rate vs samples, PPO lambda = 1, every variant, car and quadrotor."""
    started = time.time()
    (sweep,) = run_sweeps("fig2", budget, results, workers)
    fig, axes = _subplots(2, len(sweep.tasks), (6, 3.75))
    rows: list[dict] = []
    for j, task in enumerate(sweep.tasks):
        for i, (column, ylabel) in enumerate((("mean_return", "average return"), ("success_rate", "success rate"))):
            ax = axes[i, j]
            for variant in sweep.variants:
                _curve(ax, rows, _cell_dir(sweep, task, "ppo", variant, 1.0), column, task, variant,
                       COLOURS.get(variant))
            ax.set(xlabel="training samples (x1000)", ylabel=f"{ylabel} (last 100 episodes)", title=f"{task}, λ = 1")
            ax.grid(alpha=0.3)
        axes[0, j].legend(fontsize=8)
    title = "Fig. 2: PPO with a model-based baseline vs the learned V^π"
    return _finish(fig, title, results / "figures", "fig2", budget, rows, CURVE_FIELDS, started, _cells_of([sweep]))
