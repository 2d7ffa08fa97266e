"""The ablation study's report as a page and a figure: :func:`markdown` (one table per group) and
:func:`plot` (the effect of every item with its CI). Both read the rows of
:func:`mbb_suite.experiments.ablations.report`."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def _ci(value: float, lo: float, hi: float, digits: int = 2) -> str:
    if math.isnan(value):
        return "—"
    if math.isnan(lo):
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def markdown(study, rows: list[dict]) -> str:
    """One table per group: item, arm rows with IQM success and return, the effect and whether it matters."""
    lines = [f"# Ablation study `{study.name}`", "",
             "IQM over seeds of the final success rate and return (last 100 training episodes) with 95 % "
             "bootstrap CIs; *return > 0 from*: per seed, the first step at which the mean return of the last 100 "
             "episodes was above 0 (— never); *KL cuts*: per seed, the epochs that the KL stop cut short over "
             "the whole run (0: it never fired, so the run is the one without it); *seeds*: finished of asked "
             "(*archived*: read from the per-seed ledger, their cells not on disk; *earlier table*: the row of an earlier "
             "report, its seeds in neither); effect = IQM success (MBB) - "
             "IQM success (baseline); *matters*: its CI excludes the compared item's effect.", ""]
    for group in study.groups.values():
        group_rows = [r for r in rows if r["group"] == group.name]
        if not group_rows:
            continue
        trap = any(float(v) > 0 for r in group_rows for v in r["trap_per_seed"].split())
        kl = any(r["kl_cut_per_seed"] for r in group_rows)
        lines += [f"## {group.label}", "", "| item | change | arm | seeds | success per seed | "
                  + ("trap per seed | " if trap else "") + "IQM success | IQM return | return > 0 from | "
                  + ("KL cuts | " if kl else "") + "effect | vs | matters |",
                  "|---|---|---|---|---|" + ("---|" if trap else "") + "---|---|---|" + ("---|" if kl else "")
                  + "---|---|---|"]
        for r in group_rows:
            effect = _ci(r["effect"], r["effect_lo"], r["effect_hi"]) if "effect" in r else ""
            traps = f"{r['trap_per_seed'] or '—'} | " if trap else ""
            cuts = f"{r['kl_cut_per_seed'] or '—'} | " if kl else ""
            archived = (" (earlier table)" if r.get("source") == "table"
                        else f" ({r['archived']} archived)" if r.get("archived") else "")
            lines.append(f"| {r['item']} | {r['label']} | {r['arm']} | {r['seeds']}/{r['of']}{archived} | "
                         f"{r['success_per_seed'] or '—'} | {traps}{_ci(r['success_iqm'], r['success_lo'], r['success_hi'])} | "
                         f"{_ci(r['return_iqm'], r['return_lo'], r['return_hi'], 0)} | {r['positive_from'] or '—'} | "
                         f"{cuts}{effect} | "
                         f"{r['compare'] if 'effect' in r else ''} | {r.get('matters', '')} |")
        lines.append("")
    return "\n".join(lines)


def plot(study, rows: list[dict], out: Path) -> Path:
    """The effect of every item with its CI, one panel per group; the dashed line is the group's start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mbb_suite.experiments.figures import save_figure

    effect_rows = [r for r in rows if "effect" in r]
    groups = [g for g in study.groups.values() if any(r["group"] == g.name for r in effect_rows)]
    fig, axes = plt.subplots(1, max(1, len(groups)), figsize=(5.5 * max(1, len(groups)), 0.45 * max(
        [sum(r["group"] == g.name for r in effect_rows) for g in groups] + [4]) + 1.2), squeeze=False)
    colours = {"start": "#7f7f7f", "add": "#1f77b4", "full": "#2ca02c", "leave-one-out": "#d62728"}
    for ax, group in zip(axes[0], groups):
        mine = [r for r in effect_rows if r["group"] == group.name]
        y = np.arange(len(mine))[::-1]
        for yi, r in zip(y, mine):
            lo, hi = r["effect_lo"], r["effect_hi"]
            if not math.isnan(lo):
                ax.plot([lo, hi], [yi, yi], color=colours[r["kind"]], lw=2)
            ax.plot([r["effect"]], [yi], "o", color=colours[r["kind"]])
        start = next((r for r in mine if r["kind"] == "start"), None)
        if start is not None and not math.isnan(start["effect"]):
            ax.axvline(start["effect"], color="#7f7f7f", ls="--", lw=1)
        ax.axvline(0.0, color="black", lw=0.5)
        ax.set_yticks(y, [f"{r['item']}  {r['label']}" for r in mine], fontsize=8)
        ax.set_xlim(-1.05, 1.05)
        ax.set_xlabel("effect on final success: IQM(MBB) - IQM(baseline)")
        ax.set_title(f"{group.label}\n({group.variants[1]} vs baseline)", fontsize=10)
    return save_figure(fig, out)
