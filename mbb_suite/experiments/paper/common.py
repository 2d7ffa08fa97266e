"""What every paper target shares: the :class:`Budget`, running a target's sweep files, the cell
folders, the colours, and writing a figure with its CSV and JSON (``_finish``).
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

from mbb_suite.paths import data_dir


COLOURS = {"baseline": "#d62728", "vi-fixed": "#1f77b4", "vi-update": "#17becf", "mpc-fixed": "#2ca02c",
           "mpc-update": "#bcbd22"}
QUICK_PPO = {"n_steps": 128, "batch_size": 64, "n_epochs": 2}
QUICK_TD3 = {"learning_starts": 1000, "batch_size": 64}


@dataclass(frozen=True)
class Budget:
    """How much of the paper's experiment to run: ``None`` fields keep the sweep file's values."""

    timesteps: int | None = None
    seeds: int | None = None
    quick: bool = False
    protocol: str = "paper"      # the training machinery (mbb_suite.rl.protocol): the reference's by default
    v0: bool = False             # the v0 tasks (car_v0, ...) instead of the v1 ones
    tasks: tuple = ()            # only these of a target's tasks (its panels), e.g. ("car",); () = all
    options: tuple = ()          # protocol options flipped on top of the protocol, e.g. {"forced_reset": "fresh"}
                                 # (a dict or (key, value) pairs; kept sorted)
    engine: str = "sb3"          # "batched": the cells train as batches of seeds (D11; PPO and TD3; fig6: SB3)
    batch: int = 10              # at most this many seeds per batch

    def __post_init__(self) -> None:
        from mbb_suite.io.checks import check_choice, check_int
        from mbb_suite.rl.protocol import PROTOCOLS, check

        check_int("--timesteps", self.timesteps, 1, optional=True)
        check_int("--seeds", self.seeds, 1, optional=True)
        check_choice("--protocol", self.protocol, tuple(PROTOCOLS))
        check_choice("--engine", self.engine, ("sb3", "batched"))
        check_int("--batch", self.batch, 1)
        options = dict(self.options)
        check(self.protocol, options)
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "options", tuple(sorted(options.items())))

    def stem(self, target: str) -> str:
        """The target's file name under this budget: ``fig4``, ``fig4_car`` (``tasks``),
        ``fig4_car_forced_reset-fresh`` (``options``), so that a part or a variant of a figure does not
        overwrite the whole; ``fig4_batched_10seeds`` (``seeds``: a count asked for, so that a
        10-seed figure does not overwrite the sweep files' 5-seed one)."""
        return "_".join((target, *self.tasks, *(f"{k}-{_option_text(v)}" for k, v in self.options),
                         *(("batched",) if self.engine == "batched" else ()),
                         *((f"{self.seeds}seeds",) if self.seeds and not self.quick else ())))

    @property
    def label(self) -> str:
        return self.label_for(None)

    def label_for(self, seeds_run: int | None) -> str:
        """The budget in words; ``seeds_run`` (the seeds a target actually used) replaces the default
        count, which is the sweep files' (5 for the paper's curves, 1 for fig6)."""
        setting = f"{'v0' if self.v0 else 'v1'} tasks, {self.protocol} protocol"
        if self.options:
            setting += " with " + ", ".join(f"{k} = {_option_text(v)}" for k, v in self.options)
        if self.tasks:
            setting += f"; only {', '.join(self.tasks)}"
        if self.engine != "sb3":
            setting += f"; {self.engine} engine"
        if self.quick:
            return f"QUICK budget (1 seed, a few hundred steps): a pipeline check, not a result; {setting}"
        steps = f"{self.timesteps // 1000}K steps" if self.timesteps else "300K steps (paper)"
        n = self.seeds or seeds_run
        seeds = f"{n} seed{'' if n == 1 else 's'}" if n else "the sweep files' seeds (paper)"
        return f"budget: {steps} x {seeds}; {setting}"

    def apply(self, sweep):
        """The sweep with this budget applied (timesteps, seeds, quick hyper-parameters, protocol and its
        options on top of the sweep file's, v0 tasks)."""
        changes = {"protocol": self.protocol, "protocol_options": {**sweep.protocol_options, **dict(self.options)},
                   "engine": self.engine}
        tasks = sweep.tasks
        if self.tasks:
            tasks = tuple(t for t in tasks if _task_name(t) in self.tasks)
        if self.v0:
            tasks = tuple(f"{t}_v0" if isinstance(t, str) else t for t in tasks)
        if tasks != sweep.tasks:
            changes["tasks"] = tasks
        if self.quick:
            ppo = "ppo" in sweep.algos
            changes.update(timesteps=512 if ppo else 2000, seeds=(0,), eval_every=256 if ppo else 1000,
                           eval_episodes=1, replay_episodes=1, replay_every=2 if sweep.replay_every else 0,
                           snapshot_iterations=tuple(range(1, len(sweep.snapshot_iterations) + 1)),
                           overrides={"ppo": dict(QUICK_PPO), "td3": dict(QUICK_TD3)})
        if self.timesteps:
            changes["timesteps"] = self.timesteps
        if self.seeds:
            changes["seeds"] = tuple(range(self.seeds))
        return replace(sweep, **changes)


def _option_text(value) -> str:
    """An option's value as written in TOML and on the command line: ``true``, ``fresh``, ``0.5``."""
    return str(value).lower() if isinstance(value, bool) else str(value)


def _task_name(entry) -> str:
    """A sweep's task entry by its task name (a variant's base task)."""
    from mbb_suite.experiments.sweep import task_entry

    return task_entry(entry)[0]


# Each target's sweep files, by exact name (baselines/sweeps/<name>.toml): a new file joins a target only here.
SWEEP_FILES = {"fig2": ("fig2",), "fig3": ("fig3",), "fig4": ("fig4_car", "fig4_quadrotor"), "fig6": ("fig6",),
               "fig7": ("fig7",)}


def _sweeps(name: str) -> list[Path]:
    """The sweep files of ``name`` (:data:`SWEEP_FILES`; a name not listed there is one file of that name)."""
    folder = data_dir("baselines").joinpath("sweeps")
    files = [folder / f"{stem}.toml" for stem in SWEEP_FILES.get(name, (name,))]
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise FileNotFoundError(f"no sweep file {', '.join(str(m) for m in missing)} (target {name})")
    return files


def run_sweeps(name: str, budget: Budget, results: Path, workers: int | None = None, progress: bool = True):
    """Run the sweep files of ``name`` under ``budget`` into ``results``; returns the applied sweeps."""
    from mbb_suite.experiments.sweep import load_sweep, run_sweep

    files = [(path, load_sweep(path)) for path in _sweeps(name)]
    if budget.tasks:
        known = sorted({_task_name(t) for _, s in files for t in s.tasks})
        unknown = [t for t in budget.tasks if t not in known]
        if unknown:
            from mbb_suite.io.checks import UserError

            raise UserError(f"--tasks {','.join(unknown)}: {name} trains only {', '.join(known)}")
    sweeps = []
    for path, sweep in files:
        sweep = budget.apply(sweep)
        if not sweep.tasks:      # none of this file's panels were asked for
            continue
        sweep = replace(sweep, out=str(results / Path(sweep.out).name))
        statuses = run_sweep(sweep, "inline" if workers == 1 else "local", workers, progress=progress,
                             batch=budget.batch)
        failed = [s for s in statuses if s["status"] == "failed"]
        if failed:
            details = "\n".join(f"  {s['cell']}: {s['error']}" for s in failed)
            raise RuntimeError(f"{len(failed)} cell(s) of {path.name} failed:\n{details}")
        sweeps.append(sweep)
    return sweeps


def _cell_dir(sweep, task, algo: str, variant: str, lam: float) -> Path:
    """The folder (every seed) of the sweep's cell for ``task`` (a task entry of the sweep), ``algo``,
    ``variant`` and ``lam``: its first seed's :attr:`CellSpec.run_dir` parent, resolved as training does."""
    from mbb_suite.experiments.spec import resolve

    for cfg in sweep.cells():
        entry = cfg.task if not cfg.task_set else (cfg.task, cfg.task_set)
        if (task in (cfg.task, entry) and cfg.algo == algo and cfg.variant == variant
                and (algo != "ppo" or cfg.lam == lam)):
            return resolve(cfg).run_dir.parent
    raise ValueError(f"{sweep.name}: no cell for task {task!r}, {algo} {variant} lambda {lam:g}")


def _write_csv(path: Path, fields: list[str], rows: list[dict]) -> Path:
    from mbb_suite.io.atomic import atomic_path

    with atomic_path(path) as tmp, tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fields)
        writer.writeheader()
        writer.writerows(rows)
    return path


def _subplots(rows: int, cols: int, panel: tuple[float, float], **kwargs):
    """A figure of ``rows x cols`` panels of ``panel`` inches each; ``axes`` is always 2-D."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(rows, cols, figsize=(panel[0] * cols, panel[1] * rows), dpi=110, squeeze=False, **kwargs)


def _label(variant: str, lam: float | None = None) -> str:
    return variant if lam is None else f"{variant} λ={lam:g}"


CURVE_FIELDS = ["task", "series", "metric", "timesteps", "iqm", "ci_lo", "ci_hi", "seeds"]
CURVE_STATISTIC = "IQM, 95% stratified-bootstrap CI"   # every curve figure's JSON "statistic"
CURVE_NOTE = "lines: IQM over seeds, bands: 95 % stratified-bootstrap CI, thin lines: single seeds"
REFERENCE = "#8c8c8c"      # the baseline drawn as a grey reference in small multiples
MAX_ARMS = 3               # a panel with more arms than this becomes small multiples (:func:`_arm_panels`)


def _arm_panels(variants, baseline: str = "baseline") -> list[list[str]]:
    """The arms of each panel: all of them in one panel where there are at most :data:`MAX_ARMS`, else small
    multiples: one panel per arm, each with ``baseline`` (drawn as a grey reference, :func:`_curve`'s
    ``reference``) first."""
    variants = list(variants)
    if len(variants) <= MAX_ARMS:
        return [variants]
    others = [v for v in variants if v != baseline]
    return [[baseline, v] if baseline in variants else [v] for v in others]


def _curve(ax, rows: list, cell: Path, column: str, task: str, series: str, colour=None, style="-",
           reference: bool = False, seeds=None) -> None:
    """Plot a cell's curve (``curves.plot_band``: IQM over seeds, 95 % stratified-bootstrap CI band clipped to
    the metric's range, thin per-seed lines) and add its numbers to ``rows`` (CURVE_FIELDS).
    ``reference``: the cell drawn in grey behind the others (small multiples' baseline); ``seeds``: the
    budget's seeds (the sweep's), so that seeds trained into the folder by another budget are left out."""
    from mbb_suite.experiments.curves import metric_range, plot_band

    limits = metric_range(column, cell, task)
    band = plot_band(ax, cell, column, series, REFERENCE if reference else colour, style, limits=limits,
                     lw=1.3 if reference else 1.8, zorder=1 if reference else 2, seeds=seeds)
    rows += [{"task": task, "series": series, "metric": column, "timesteps": int(s), "iqm": float(m),
              "ci_lo": float(a), "ci_hi": float(b), "seeds": band.seeds}
             for s, m, a, b in zip(band.steps, band.centre, band.lo, band.hi)]


def _rate_axis(ax, column: str) -> None:
    """Rates on [0, 1] (with a margin); returns as they fall."""
    if column.endswith("_rate"):
        ax.set_ylim(-0.05, 1.05)


def _finish(fig, title: str, out_dir: Path, name: str, budget: Budget, rows, fields, started: float,
            cells: list[str], extra: dict | None = None) -> Path:
    """Title the figure with its budget; write NAME.png, NAME.csv and NAME.json (``--tasks``: NAME_TASKS.*,
    e.g. ``fig4_quadrotor.png``, so that drawing some panels does not overwrite the whole figure; ``--option``:
    NAME[_TASKS]_KEY-VALUE.*, e.g. ``fig4_car_forced_reset-fresh.png``, beside the protocol's own figure)."""
    from mbb_suite.io.atomic import write_text
    from mbb_suite.experiments.figures import save_figure, wrap_title

    target, name = name, budget.stem(name)

    counted = [int(r["seeds"]) for r in rows if str(r.get("seeds", "")).isdigit()]   # the seeds the rows read
    seeds_run = max(counted, default=0) or max((len(list(Path(c).glob("seed*"))) for c in cells), default=0) or None
    label = budget.label_for(seeds_run)
    # wrapped to the figure's width: one panel must show it all
    fig.suptitle(wrap_title(f"{title} — {label}", fig.get_figwidth()), fontsize=9)
    png = save_figure(fig, out_dir / f"{name}.png")
    _write_csv(out_dir / f"{name}.csv", fields, rows)
    meta = {"target": target, "budget": label, "timesteps": budget.timesteps, "seeds": budget.seeds or seeds_run,
            "quick": budget.quick, "protocol": budget.protocol, "options": dict(budget.options), "cells": cells, "wall_s": round(time.time() - started, 1), **(extra or {})}
    write_text(out_dir / f"{name}.json", json.dumps(meta, indent=2))
    return png


def _cells_of(sweeps) -> list[str]:
    """Every cell folder (all seeds) of the sweeps, resolved as training does."""
    from mbb_suite.experiments.spec import resolve

    return sorted({str(resolve(c).run_dir.parent) for s in sweeps for c in s.cells()})
