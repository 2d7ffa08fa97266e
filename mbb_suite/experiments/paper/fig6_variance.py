"""fig6: (a) raw advantage ranges per 10-iteration bin, (b) largest singular value of the covariance of
1024 per-sample gradients per iteration, VI-fixed vs the ghost baseline (the gradient-probe run).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from mbb_suite.experiments.paper.common import Budget, _cells_of, _finish, _subplots, run_sweeps


FIG6_FIELDS = ["panel", "series", "x", "min", "q25", "median", "q75", "max", "value"]


def fig6(results: Path, budget: Budget, workers=None, bin_iterations: int = 10, max_iterations: int = 150) -> Path:
    """(a) raw advantages pooled per ``bin_iterations``; (b) gradient-covariance norm per iteration."""
    from mbb_suite.rl.gradients import read_probe_rows

    started = time.time()
    (sweep,) = run_sweeps("fig6", budget, results, workers)
    (cfg,) = sweep.cells()
    probe = cfg.run_dir() / "probe"
    files = sorted(probe.glob("iter*.npz"))[:max_iterations]
    if not files:
        raise ValueError(f"{probe}: no probe records")
    bin_iterations = min(bin_iterations, max(1, len(files) // 2)) if budget.quick else bin_iterations
    pooled: dict[int, dict[str, list]] = {}
    for path in files:
        k = int(path.stem[4:]) // bin_iterations
        with np.load(path) as z:
            for series in ("mbb", "baseline"):
                pooled.setdefault(k, {"mbb": [], "baseline": []})[series].append(z[series])
    fig, ((ax_a, ax_b),) = _subplots(1, 2, (6, 4.4))
    rows = []
    bins = sorted(pooled)
    for offset, series, colour, name in ((-0.2, "mbb", "#1f77b4", "VI-fixed (V^M)"),
                                          (0.2, "baseline", "#d62728", "baseline (ghost V^π)")):
        data = [np.concatenate(pooled[b][series]) for b in bins]
        ax_a.boxplot(data, positions=np.array(bins) + offset, widths=0.35, showfliers=False, patch_artist=True,
                     boxprops=dict(facecolor=colour, alpha=0.4), medianprops=dict(color=colour), label=name)
        for b, d in zip(bins, data):
            q = np.percentile(d, [0, 25, 50, 75, 100])
            rows.append({"panel": "a", "series": series, "x": b, "min": q[0], "q25": q[1], "median": q[2],
                         "q75": q[3], "max": q[4]})
    ax_a.set_xticks(bins, [str(b) for b in bins])
    ax_a.set(xlabel=f"iteration bin ({bin_iterations} iterations each)", ylabel="advantage estimate (raw)",
             title="(a) advantage ranges")
    ax_a.legend(fontsize=8)
    ax_a.grid(alpha=0.3)
    probe_rows = read_probe_rows(probe / "gradients.csv")
    its = sorted(probe_rows)
    for series, colour, name in (("baseline", "#1f77b4", "baseline (ghost V^π)"), ("mbb", "#ff7f0e", "VI-fixed")):
        values = [probe_rows[i][f"sigma_{series}"] for i in its]
        ax_b.plot(its, values, ".", color=colour, label=name, ms=4)
        rows += [{"panel": "b", "series": series, "x": i, "value": v} for i, v in zip(its, values)]
    ax_b.set(xlabel="training iteration", ylabel="largest singular value of Cov(g_i) (K = 1024 or the batch)",
             title="(b) policy-gradient variance")
    ax_b.legend(fontsize=8)
    ax_b.grid(alpha=0.3)
    run = cfg.run_dir()
    shown = run.relative_to(results) if run.is_relative_to(Path(results)) else run   # no machine paths in the title
    title = f"Fig. 6: car VI-fixed λ = 1 ({shown})"
    return _finish(fig, title, results / "figures", "fig6", budget, rows, FIG6_FIELDS, started, _cells_of([sweep]))
