"""Learning curves from results trees: the IQM over seeds of ``progress.csv`` columns with a 95 %
stratified-bootstrap CI band (rliable's convention, :func:`iqm_band`), or mean +- std (``statistic="mean"``)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import NamedTuple

import numpy as np


def read_progress(path: "str | Path") -> list[dict]:
    """The rows of one ``progress.csv``; a file whose ``timesteps`` are not strictly increasing (two
    processes trained the cell at once, or rows were pasted together) raises ``ValueError`` naming it."""
    path = Path(path)
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    last = None
    for k, row in enumerate(rows, start=2):   # line numbers of the file (line 1: the header)
        try:
            t = int(row["timesteps"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{path}: line {k}: no integer 'timesteps' ({row.get('timesteps')!r})") from None
        if last is not None and t <= last:
            raise ValueError(f"{path}: timesteps are not strictly increasing (line {k}: {t} after {last}); "
                             f"was the cell trained by two processes at once? Delete its seed folder and rerun it")
        last = t
    return rows


def load_cell(cell_dir: "str | Path", column: str = "mean_return", seeds=None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(timesteps, values (seeds x T), seed names)`` of one cell, truncated to the shortest seed.

    Only finished seeds (``DONE``) and running ones with rows are read; ``seeds`` (ints): only these seed
    folders (a figure reads its budget's seeds, not every seed trained into the folder); empty cells,
    unknown columns and progress files whose timesteps are not strictly increasing raise ``ValueError``."""
    runs = []
    wanted = None if seeds is None else {f"seed{int(s)}" for s in seeds}
    for seed_dir in sorted(Path(cell_dir).glob("seed*")):
        if wanted is not None and seed_dir.name not in wanted:
            continue
        path = seed_dir / "progress.csv"
        if not path.exists():
            continue
        rows = read_progress(path)
        if rows and column not in rows[0]:
            raise ValueError(f"{path}: no column {column!r} (have {', '.join(rows[0])})")
        rows = [r for r in rows if r[column] not in ("", "nan")]
        if rows:
            runs.append((seed_dir.name, np.array([int(r["timesteps"]) for r in rows]),
                         np.array([float(r[column]) for r in rows])))
    if not runs:
        raise ValueError(f"{cell_dir}: no progress rows with {column!r}")
    n = min(len(t) for _, t, _ in runs)
    return runs[0][1][:n], np.stack([v[:n] for _, _, v in runs]), [name for name, _, _ in runs]


STATISTIC = "IQM, 95% stratified-bootstrap CI"   # what a curve figure's line and band are (its JSON says so)
STATISTICS = {"iqm": STATISTIC, "mean": "mean +- std over seeds"}
SEED_LINES = 10            # thin per-seed lines under the band where a cell has at most this many seeds
RATE_COLUMNS = ("success_rate", "trap_rate", "collision_rate", "timeout_rate", "tilt_rate")


def iqm(values: np.ndarray) -> np.ndarray:
    """The interquartile mean over axis 0 (``scipy.stats.trim_mean(values, 0.25, axis=0)``, rliable's
    ``aggregate_iqm``): the mean of the middle half, ``int(n / 4)`` values cut from each end."""
    values = np.sort(np.asarray(values, dtype=float), axis=0)
    n = len(values)
    k = int(0.25 * n)
    return values[k:n - k].mean(axis=0)


def iqm_band(values: np.ndarray, reps: int = 2000, seed: int = 0, confidence: float = 0.95,
             limits: "tuple[float, float] | None" = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(iqm, ci_lo, ci_hi)`` at every x of ``values`` (seeds x T): the IQM over seeds and its percentile
    bootstrap CI, seeds resampled with replacement (whole curves: one resample serves every x), ``reps``
    resamples from ``numpy.random.default_rng(seed)`` so that a figure is the same each time it is drawn.
    With one task this is rliable's stratified bootstrap (``get_interval_estimates``, ``method="percentile"``)
    at each x. ``limits``: the band is clipped to the metric's range. One seed: the band is the line."""
    values = np.asarray(values, dtype=float)
    if values.ndim == 1:
        values = values[:, None]
    n, t = values.shape
    centre = iqm(values)
    if n == 1:
        lo, hi = centre.copy(), centre.copy()
    else:
        idx = np.random.default_rng(seed).integers(0, n, size=(reps, n))
        stats = np.empty((reps, t))
        step = max(1, 4_000_000 // (n * t))          # resamples per chunk: at most ~32 MB at a time
        for a in range(0, reps, step):
            stats[a:a + step] = iqm(np.swapaxes(values[idx[a:a + step]], 0, 1))
        alpha = (1.0 - confidence) / 2
        lo, hi = np.percentile(stats, [100 * alpha, 100 * (1 - alpha)], axis=0)
    if limits is not None:
        lo, hi = np.clip(lo, *limits), np.clip(hi, *limits)
    return centre, lo, hi


def metric_range(column: str, cell: "str | Path | None" = None, task=None) -> "tuple[float, float] | None":
    """The range a ``progress.csv`` column can take: ``[0, 1]`` for rates, the task's return range
    (:func:`mbb_suite.value.return_range`) for returns: of the task a seed's ``config.json`` in ``cell``
    trained on (the exact task file), else of ``task`` (a name or a Task); ``None`` where it is not known."""
    if column in RATE_COLUMNS or column.endswith("_rate"):
        return 0.0, 1.0
    if "return" not in column:
        return None
    from mbb_suite import task as task_lib
    from mbb_suite.value import return_range

    if cell is not None:
        import json

        for config in sorted(Path(cell).glob("seed*/config.json")):
            text = json.loads(config.read_text()).get("task_toml")
            if text:
                return return_range(task_lib.loads(text, origin=config))
    if isinstance(task, tuple):   # a sweep's (task, variant set) entry: its base task
        task = task[0]
    return None if task is None else return_range(task)


def steps_axis(ax, label: str = "environment steps") -> None:
    """The x axis in environment steps, ticks as 0, 50K, 100K, ... 1M (below 1000: 256, 384, ...)."""
    from matplotlib.ticker import FuncFormatter

    def text(x, _):
        if abs(x) < 1e3:
            return f"{x:g}"
        return f"{x / 1e6:g}M" if abs(x) >= 1e6 else f"{x / 1e3:g}K"

    ax.xaxis.set_major_formatter(FuncFormatter(text))
    ax.set_xlabel(label)


def seeds_text(n: int) -> str:
    return f"{n} seed{'' if n == 1 else 's'}"


class Band(NamedTuple):
    steps: np.ndarray
    centre: np.ndarray     # the IQM (or the mean)
    lo: np.ndarray         # the CI (or mean - std), clipped to the metric's range
    hi: np.ndarray
    seeds: int
    values: np.ndarray     # seeds x T


def plot_band(ax, cell: "str | Path", column: str, label: str, colour=None, style: str = "-",
              limits: "tuple[float, float] | None | str" = "auto", statistic: str = "iqm",
              seed_lines: bool = True, lw: float = 1.8, zorder: float = 2, seeds=None) -> Band:
    """Draw one cell's curve on ``ax``, x in environment steps: the IQM over seeds with its 95 %
    stratified-bootstrap CI (:func:`iqm_band`; ``statistic="mean"``: mean +- std), the band clipped to
    ``limits`` (``"auto"``: :func:`metric_range` of the cell), and, with at most :data:`SEED_LINES` seeds,
    each seed as a thin line (``seed_lines``). ``label`` gets the seed count appended ("1 seed", "5 seeds").
    ``seeds``: only these seeds of the cell (:func:`load_cell`)."""
    if statistic not in STATISTICS:
        raise ValueError(f"statistic {statistic!r}: one of {', '.join(STATISTICS)}")
    steps, values, seeds = load_cell(cell, column, seeds)
    if limits == "auto":
        limits = metric_range(column, cell)
    if statistic == "iqm":
        centre, lo, hi = iqm_band(values, limits=limits)
    else:
        centre, std = values.mean(axis=0), values.std(axis=0)
        lo, hi = centre - std, centre + std
        if limits is not None:
            lo, hi = np.clip(lo, *limits), np.clip(hi, *limits)
    (line,) = ax.plot(steps, centre, style, color=colour, lw=lw, zorder=zorder + 0.2,
                      label=f"{label} ({seeds_text(len(seeds))})")
    colour = line.get_color()
    if len(seeds) > 1:
        ax.fill_between(steps, lo, hi, color=colour, alpha=0.2, lw=0, zorder=zorder)
        if seed_lines and len(seeds) <= SEED_LINES:
            for v in values:
                ax.plot(steps, v, "-", color=colour, lw=0.5, alpha=0.35, zorder=zorder + 0.1, label="_seed")
    return Band(steps, centre, lo, hi, len(seeds), values)


def plot_cells(cells: dict[str, "str | Path"], out: "str | Path", column: str = "mean_return",
               title: str = "", ylabel: str = "average return (last 100 episodes)", statistic: str = "iqm") -> Path:
    """Plot the curves of ``column`` for labelled cells (:func:`plot_band`: IQM with a 95 % bootstrap CI, or
    ``statistic="mean"``: mean +- std) and write ``out`` (PNG) and ``out.csv`` (``cell, timesteps, iqm,
    ci_lo, ci_hi, seeds``, or ``cell, timesteps, mean, std, seeds``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mbb_suite.experiments.figures import save_figure, wrap_title

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    table = []
    for label, cell in cells.items():
        band = plot_band(ax, cell, column, label, statistic=statistic)
        if statistic == "iqm":
            table += [(label, int(s), float(m), float(a), float(b), band.seeds)
                      for s, m, a, b in zip(band.steps, band.centre, band.lo, band.hi)]
        else:
            table += [(label, int(s), float(m), float(d), band.seeds)
                      for s, m, d in zip(band.steps, band.centre, band.values.std(axis=0))]
    steps_axis(ax)
    ax.set_ylabel(ylabel)
    ax.set_title(wrap_title(title, 6.4 * 0.8, fontsize=10), fontsize=10)   # the axes' width, not the figure's
    ax.grid(alpha=0.3)
    ax.legend(title="IQM over seeds, 95 % bootstrap CI" if statistic == "iqm" else "mean ± std over seeds",
              title_fontsize=8)
    save_figure(fig, out)
    with out.with_suffix(".csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["cell", "timesteps", *(("iqm", "ci_lo", "ci_hi") if statistic == "iqm" else ("mean", "std")),
                         "seeds"])
        writer.writerows(table)
    return out


def add_curves_parser(subparsers) -> None:
    p = subparsers.add_parser("curves", help="plot learning curves (IQM over seeds with a 95-percent bootstrap CI band) of result cells")
    p.add_argument("cells", nargs="+", help="cell folders, e.g. results/car/ppo-vi-fixed-lam1 (label=folder to rename)")
    p.add_argument("--column", default="mean_return", help="progress.csv column (mean_return, success_rate, ...)")
    p.add_argument("--title", default="")
    p.add_argument("--statistic", choices=sorted(STATISTICS), default="iqm",
                   help="iqm (default): IQM over seeds with a 95 %% stratified-bootstrap CI band; mean: mean +- std")
    p.add_argument("--out", required=True, help="PNG path; the numbers go beside it as .csv")
    p.set_defaults(func=_run_curves)


def _run_curves(args) -> int:
    cells = {}
    for spec in args.cells:
        label, _, folder = spec.rpartition("=")
        if not Path(folder).is_dir():
            raise FileNotFoundError(f"{folder}: no such cell folder (expected e.g. results/car/ppo-vi-fixed-lam1)")
        cells[label or Path(folder).name] = folder
    ylabel = {"mean_return": "average return (last 100 episodes)",
              "success_rate": "success rate (last 100 episodes)"}.get(args.column, args.column)
    out = plot_cells(cells, args.out, args.column, args.title, ylabel, args.statistic)
    print(f"wrote {out} and {out.with_suffix('.csv')}")
    return 0
