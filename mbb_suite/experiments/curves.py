"""Learning curves from results trees: mean +- std over seeds of ``progress.csv`` columns."""

from __future__ import annotations

import csv
from pathlib import Path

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


def load_cell(cell_dir: "str | Path", column: str = "mean_return") -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(timesteps, values (seeds x T), seed names)`` of one cell, truncated to the shortest seed.

    Only finished seeds (``DONE``) and running ones with rows are read; empty cells, unknown columns
    and progress files whose timesteps are not strictly increasing raise ``ValueError``."""
    runs = []
    for seed_dir in sorted(Path(cell_dir).glob("seed*")):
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


def plot_band(ax, cell: "str | Path", column: str, label: str, colour=None, style: str = "-",
              scale: float = 1000.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Draw one cell's mean +- std over seeds on ``ax`` (x in units of ``scale`` steps);
    returns ``(timesteps, mean, std, seeds)``. ``label`` gets the seed count appended."""
    steps, values, seeds = load_cell(cell, column)
    mean, std = values.mean(axis=0), values.std(axis=0)
    (line,) = ax.plot(steps / scale, mean, style, color=colour, label=f"{label} ({len(seeds)} seed{'' if len(seeds) == 1 else 's'})")
    ax.fill_between(steps / scale, mean - std, mean + std, color=line.get_color(), alpha=0.2)   # the line's colour
    return steps, mean, std, len(seeds)


def plot_cells(cells: dict[str, "str | Path"], out: "str | Path", column: str = "mean_return",
               title: str = "", ylabel: str = "average return (last 100 episodes)") -> Path:
    """Plot mean +- std bands of ``column`` for labelled cells and write ``out`` (PNG) and ``out.csv``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mbb_suite.experiments.figures import save_figure, wrap_title

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    table = []
    for label, cell in cells.items():
        steps, mean, std, n = plot_band(ax, cell, column, label)
        table += [(label, int(s), float(m), float(d), n) for s, m, d in zip(steps, mean, std)]
    ax.set_xlabel("training samples (x1000)")
    ax.set_ylabel(ylabel)
    ax.set_title(wrap_title(title, 6.4 * 0.8, fontsize=10), fontsize=10)   # the axes' width, not the figure's
    ax.grid(alpha=0.3)
    ax.legend()
    save_figure(fig, out)
    with out.with_suffix(".csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["cell", "timesteps", "mean", "std", "seeds"])
        writer.writerows(table)
    return out


def add_curves_parser(subparsers) -> None:
    p = subparsers.add_parser("curves", help="plot learning curves (mean +- std over seeds) of result cells")
    p.add_argument("cells", nargs="+", help="cell folders, e.g. results/car/ppo-vi-fixed-lam1 (label=folder to rename)")
    p.add_argument("--column", default="mean_return", help="progress.csv column (mean_return, success_rate, ...)")
    p.add_argument("--title", default="")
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
    out = plot_cells(cells, args.out, args.column, args.title, ylabel)
    print(f"wrote {out} and {out.with_suffix('.csv')}")
    return 0
