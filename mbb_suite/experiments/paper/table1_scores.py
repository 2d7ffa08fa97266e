"""table1: final return and success per variant and task over fig2's cells: mean +- std and IQM with
95 % stratified-bootstrap CIs (rliable's method, seeded), plus the IQM success over both tasks; also ``table1.md``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from mbb_suite.experiments.paper.common import COLOURS, Budget, _cell_dir, _cells_of, _finish, _subplots, run_sweeps


TABLE_FIELDS = ["task", "variant", "seeds", "return_mean", "return_std", "success_mean", "success_std",
                "return_iqm", "return_iqm_low", "return_iqm_high", "success_iqm", "success_iqm_low",
                "success_iqm_high"]


def final_scores(cell: Path, seeds=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-seed final average return and success rate (the last progress row: last 100 episodes); ``seeds``:
    only these seeds of the cell."""
    from mbb_suite.experiments.curves import load_cell

    return load_cell(cell, "mean_return", seeds)[1][:, -1], load_cell(cell, "success_rate", seeds)[1][:, -1]


def iqm_intervals(scores: dict[str, np.ndarray], reps: int = 2000, seed: int = 0) -> dict[str, tuple]:
    """IQM and its 95 % stratified-bootstrap percentile CI per key; ``scores[k]`` is (runs x tasks): each
    task's runs resampled on their own, the IQM (``scipy.stats.trim_mean(.., 0.25)`` of all resampled
    scores, rliable's ``aggregate_iqm``) of each of ``reps`` resamples. rliable's own
    ``get_interval_estimates`` (through arch) draws other resamples in every process whatever
    ``random_state`` it is given, so the same cells gave other CIs; here each key's resamples come
    from a generator seeded by ``seed`` and the key's name: the same scores give the same CI, whichever
    other keys are asked for."""
    import zlib

    from scipy import stats

    out = {}
    for key, values in scores.items():
        x = np.asarray(values, dtype=float)
        if x.ndim != 2 or not x.size:
            raise ValueError(f"scores[{key!r}]: expected a non-empty (runs x tasks) array, got shape {x.shape}")
        runs, tasks = x.shape
        rng = np.random.default_rng([seed, zlib.crc32(str(key).encode())])
        idx = rng.integers(0, runs, size=(reps, runs, tasks))
        resampled = np.take_along_axis(np.broadcast_to(x, (reps, runs, tasks)), idx, axis=1)
        boot = stats.trim_mean(resampled.reshape(reps, -1), 0.25, axis=1)
        low, high = np.percentile(boot, [2.5, 97.5])
        out[key] = (float(stats.trim_mean(x.ravel(), 0.25)), float(low), float(high))
    return out


def table1(results: Path, budget: Budget, workers=None) -> Path:
    """Final return and success per variant and task (fig2's runs): mean +- std, IQM [95 % CI]."""
    started = time.time()
    (sweep,) = run_sweeps("fig2", budget, results, workers)
    reps = 200 if budget.quick else 2000   # QUICK is a pipeline check
    rows, success_by_variant = [], {}
    for task in sweep.tasks:
        returns, successes = {}, {}
        for variant in sweep.variants:
            returns[variant], successes[variant] = final_scores(_cell_dir(sweep, task, "ppo", variant, 1.0), sweep.seeds)
        r_iqm = iqm_intervals({v: x[:, None] for v, x in returns.items()}, reps)
        s_iqm = iqm_intervals({v: x[:, None] for v, x in successes.items()}, reps)
        for v in sweep.variants:
            success_by_variant.setdefault(v, []).append(successes[v])
            rows.append({"task": task, "variant": v, "seeds": len(returns[v]),
                         "return_mean": returns[v].mean(), "return_std": returns[v].std(),
                         "success_mean": successes[v].mean(), "success_std": successes[v].std(),
                         "return_iqm": r_iqm[v][0], "return_iqm_low": r_iqm[v][1], "return_iqm_high": r_iqm[v][2],
                         "success_iqm": s_iqm[v][0], "success_iqm_low": s_iqm[v][1],
                         "success_iqm_high": s_iqm[v][2]})
    if len(sweep.tasks) > 1:   # one task: "all" would repeat it (its rows, its panel)
        n = min(len(x) for xs in success_by_variant.values() for x in xs)
        overall = iqm_intervals({v: np.stack([x[:n] for x in xs], axis=1) for v, xs in success_by_variant.items()},
                                reps)
        for v, (point, low, high) in overall.items():
            rows.append({"task": "all", "variant": v, "seeds": n, "success_iqm": point, "success_iqm_low": low,
                         "success_iqm_high": high})   # returns have no common scale across tasks: left empty
    out_dir = results / "figures"
    markdown = out_dir / f"{budget.stem('table1')}.md"   # as _finish names the rest
    _markdown_table(markdown, rows, budget)
    groups = [*sweep.tasks, "all"] if len(sweep.tasks) > 1 else list(sweep.tasks)   # one task: "all" repeats it
    fig, axes = _subplots(1, len(groups), (4, 3.2), sharey=True)
    for ax, group in zip(axes[0], groups):
        sub = [r for r in rows if r["task"] == group]
        y = np.arange(len(sub))
        for k, r in enumerate(sub):
            ax.plot([r["success_iqm_low"], r["success_iqm_high"]], [k, k], lw=6, alpha=0.5,
                    color=COLOURS.get(r["variant"]))
            ax.plot(r["success_iqm"], k, "k|", ms=12)
        ax.set_yticks(y, [r["variant"] for r in sub])
        ax.set(xlim=(-0.05, 1.05), xlabel="final success rate: IQM, 95 % CI", title=group)
        ax.grid(alpha=0.3, axis="x")
    title = "Table 1: final performance"
    return _finish(fig, title, out_dir, "table1", budget, rows, TABLE_FIELDS, started, _cells_of([sweep]),
                   {"markdown": str(markdown)})


def _markdown_table(path: Path, rows: list[dict], budget: Budget) -> None:
    from mbb_suite.io.atomic import write_text

    def ci(r, key):
        return f"{r[key]:.2f} [{r[key + '_low']:.2f}, {r[key + '_high']:.2f}]"

    lines = [f"Final performance ({budget.label}); mean ± std over seeds, IQM [95 % stratified-bootstrap CI].", "",
             "| task | variant | seeds | return | success | IQM return | IQM success |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["task"] == "all":
            lines.append(f"| all tasks | {r['variant']} | {r['seeds']} | | | | {ci(r, 'success_iqm')} |")
        else:
            lines.append(f"| {r['task']} | {r['variant']} | {r['seeds']} | {r['return_mean']:.0f} ± {r['return_std']:.0f} "
                         f"| {r['success_mean']:.2f} ± {r['success_std']:.2f} | {r['return_iqm']:.0f} "
                         f"[{r['return_iqm_low']:.0f}, {r['return_iqm_high']:.0f}] | {ci(r, 'success_iqm')} |")
    write_text(path, "\n".join(lines) + "\n")
