"""fig2: return and success rate vs samples, PPO lambda = 1, the baseline and the 4 MBB variants, car and
quadrotor (its cells are also table1's). Five arms are too many for one panel: one panel per MBB variant,
the baseline in grey behind each (small multiples, ``_arm_panels``).
"""

from __future__ import annotations

import time
from pathlib import Path

from mbb_suite.experiments.paper.common import (
    COLOURS, CURVE_FIELDS, CURVE_NOTE, CURVE_STATISTIC, Budget, _arm_panels, _cell_dir, _cells_of, _curve, _finish,
    _rate_axis, _subplots, run_sweeps,
)


def fig2(results: Path, budget: Budget, workers=None) -> Path:
    """Return and success rate vs samples, PPO lambda = 1, every variant, car and quadrotor: one row per task
    and metric, one panel per MBB variant with the baseline as a grey reference."""
    from mbb_suite.experiments.curves import steps_axis

    started = time.time()
    (sweep,) = run_sweeps("fig2", budget, results, workers)
    panels = _arm_panels(sweep.variants)
    metrics = (("mean_return", "average return"), ("success_rate", "success rate"))
    fig, axes = _subplots(len(sweep.tasks) * len(metrics), len(panels), (4.0, 3.0), sharey="row")
    rows: list[dict] = []
    for j, task in enumerate(sweep.tasks):
        for i, (column, ylabel) in enumerate(metrics):
            r = j * len(metrics) + i
            for k, arms in enumerate(panels):
                ax = axes[r, k]
                small = len(panels) > 1
                for variant in arms:
                    reference = small and variant == "baseline"   # in every panel, its rows recorded once
                    _curve(ax, [] if reference and k > 0 else rows, _cell_dir(sweep, task, "ppo", variant, 1.0),
                           column, task, variant, COLOURS.get(variant), reference=reference, seeds=sweep.seeds)
                steps_axis(ax)
                ax.set_title(f"{task}, λ = 1" + (f": {arms[-1]}" if small else ""), fontsize=9)
                if k == 0:
                    ax.set_ylabel(f"{ylabel}\n(last 100 episodes)")
                _rate_axis(ax, column)
                ax.grid(alpha=0.3)
                ax.legend(fontsize=7)
    title = f"Fig. 2: PPO with a model-based baseline vs the learned V^π ({CURVE_NOTE})"
    return _finish(fig, title, results / "figures", "fig2", budget, rows, CURVE_FIELDS, started, _cells_of([sweep]),
                   {"statistic": CURVE_STATISTIC})
