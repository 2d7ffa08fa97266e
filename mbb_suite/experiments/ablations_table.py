"""The ablation study's report as a page and a figure: :func:`markdown` (one table per group) and
:func:`plot` (a forest plot: the effect of every item with its CI, :func:`forest_figure`). Both read the rows of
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
                        else f" ({r['archived']} from a ledger)" if r.get("archived") else "")
            lines.append(f"| {r['item']} | {r['label']} | {r['arm']} | {r['seeds']}/{r['of']}{archived} | "
                         f"{r['success_per_seed'] or '—'} | {traps}{_ci(r['success_iqm'], r['success_lo'], r['success_hi'])} | "
                         f"{_ci(r['return_iqm'], r['return_lo'], r['return_hi'], 0)} | {r['positive_from'] or '—'} | "
                         f"{cuts}{effect} | "
                         f"{r['compare'] if 'effect' in r else ''} | {r.get('matters', '')} |")
        lines.append("")
    return "\n".join(lines)


KIND_COLOURS = {"start": "#7f7f7f", "add": "#1f77b4", "full": "#2ca02c", "leave-one-out": "#d62728"}
KIND_TEXT = {"start": "start", "add": "+ a setting", "full": "full", "leave-one-out": "- a setting"}
LABEL_SIZE = 9             # the items' labels, in points
ROW_INCHES = 0.3           # the height of one item's row


def forest_figure(study, rows: list[dict]):
    """The forest plot of the study (a matplotlib figure, laid out, not saved): one panel per group, stacked,
    one row per item with its label on the left, the effect on final success (IQM(MBB) - IQM(baseline)) with
    its 95 % CI on a shared x axis from -1 to 1, the compared item's effect as a hollow marker on the row
    (joined to the effect by a dotted line), the group's start as a dashed line, and the effect in numbers on
    the right (``*``: it matters, its CI excludes the compared item's effect). The size follows the number of
    rows and the width of the longest label, so that every text lies inside the figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.transforms import blended_transform_factory

    effect_rows = [r for r in rows if "effect" in r]
    effects = {r["item"]: r for r in effect_rows}
    groups = [g for g in study.groups.values() if any(r["group"] == g.name for r in effect_rows)]
    counts = [sum(r["group"] == g.name for r in effect_rows) for g in groups] or [1]
    panels = [ROW_INCHES * n + 1.2 for n in counts]     # + its title, x ticks and x label
    legend_h = 1.0
    fig = plt.figure(figsize=(11.0, sum(panels) + legend_h), dpi=110)
    grid = fig.add_gridspec(len(counts) + 1, 1, height_ratios=[*panels, legend_h])
    axes = []
    for k in range(len(counts)):
        axes.append(fig.add_subplot(grid[k], sharex=axes[0] if axes else None))
    for ax, group in zip(axes, groups):
        mine = [r for r in effect_rows if r["group"] == group.name]
        y = np.arange(len(mine))[::-1]
        to_data = blended_transform_factory(ax.transAxes, ax.transData)
        start = next((r for r in mine if r["kind"] == "start"), None)
        if start is not None and not math.isnan(start["effect"]):
            ax.axvline(start["effect"], color=KIND_COLOURS["start"], ls="--", lw=1, zorder=1)
        ax.axvline(0.0, color="black", lw=0.6, zorder=1)
        for yi, r in zip(y, mine):
            colour = KIND_COLOURS.get(r["kind"], "black")
            lo, hi, effect = r["effect_lo"], r["effect_hi"], r["effect"]
            ref = effects.get(r.get("compare") or "")
            if ref is not None and not math.isnan(ref["effect"]):
                if not math.isnan(effect):
                    ax.plot([ref["effect"], effect], [yi, yi], ":", color="#555555", lw=0.8, zorder=2)
                ax.plot([ref["effect"]], [yi], "o", mfc="white", mec=KIND_COLOURS.get(ref["kind"], "black"),
                        mew=1.3, ms=7, zorder=3)
            if not math.isnan(lo):
                ax.plot([lo, hi], [yi, yi], color=colour, lw=2.2, solid_capstyle="butt", zorder=4)
            ax.plot([effect], [yi], "o", color=colour, ms=6, zorder=5)
            number = "—" if math.isnan(effect) else _ci(effect + 0.0, lo + 0.0, hi + 0.0)   # no "-0.00"
            matters = r.get("matters") == "yes"
            ax.text(1.02, yi, number + (" *" if matters else ""), transform=to_data, va="center", ha="left",
                    fontsize=LABEL_SIZE - 1, fontweight="bold" if matters else "normal")
        ax.set_yticks(y, [f"{r['item']}   {r['label']}" for r in mine], fontsize=LABEL_SIZE)
        ax.set_ylim(-0.7, len(mine) - 0.3)
        ax.set_xlim(-1.05, 1.05)
        ax.set_xticks([-1, -0.5, 0, 0.5, 1])
        ax.tick_params(axis="x", labelbottom=True, labelsize=LABEL_SIZE)
        ax.grid(axis="x", alpha=0.3)
        ax.set_xlabel("effect on final success: IQM(MBB) − IQM(baseline), 95 % CI", fontsize=LABEL_SIZE)
        ax.set_title(f"{group.label}: {group.variants[1]} vs {group.variants[0]}", fontsize=LABEL_SIZE + 2,
                     loc="left", fontweight="bold")
    if groups:
        kinds = [k for k in KIND_COLOURS if any(r["kind"] == k for r in effect_rows)]
        handles = [Line2D([], [], color=KIND_COLOURS[k], lw=2.2, marker="o", ms=6) for k in kinds]
        labels = [f"effect, 95 % CI ({KIND_TEXT[k]})" for k in kinds]
        handles += [Line2D([], [], ls="none", marker="o", mfc="white", mec="#555555", mew=1.3, ms=7),
                    Line2D([], [], color=KIND_COLOURS["start"], ls="--", lw=1)]
        handles.append(Line2D([], [], ls="none"))
        labels += ["the compared item's effect", "the group's start",
                   "right: the effect [95 % CI]; bold *: it matters (its CI excludes the compared item's effect)"]
        key = fig.add_subplot(grid[-1])
        key.axis("off")
        key.legend(handles, labels, loc="center", ncol=2, fontsize=LABEL_SIZE - 1, frameon=False)
    # as wide as the longest label needs: the labels, 4.8 in of x axis, the numbers on the right
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    label_w = max([t.get_window_extent(renderer).width for ax in axes for t in ax.get_yticklabels()] + [0.0])
    fig.set_size_inches(label_w / fig.dpi + 4.8 + 1.9, fig.get_figheight())
    fig.tight_layout()
    return fig


def plot(study, rows: list[dict], out: Path) -> Path:
    """Write :func:`forest_figure` to ``out`` (PNG, cropped to what it draws)."""
    import matplotlib.pyplot as plt

    fig = forest_figure(study, rows)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight", pad_inches=0.15)
    plt.close(fig)
    return out
