"""``make arenas`` / ``mbb-suite arenas-experiment``: does the model-based baseline still guide PPO when the
layout changes every episode, and does what it learns carry to layouts it never saw (issue 26 item 4,
docs/design.md D12)?

The experiment, for one arena family (default ``car_arenas``):

* **Arms**: PPO ``baseline`` (its learned V^pi) and ``vi-fixed`` (V^M = the VI grid of the episode's
  arena, :class:`mbb_suite.value.arenas.ArenaValue`), both at GAE λ = :data:`LAM`, each trained on the
  first N accepted arenas of the family's train split for N in :data:`TRAIN_ARENAS` (1, 10, 100): six
  arms of ``seeds`` seeds (cells ``RESULTS/arenas/<family>-n<N>/ppo-<variant>-lam<λ>[-paper][-batched]/seed<k>``,
  :mod:`mbb_suite.experiments.spec`). Each reset draws one of the N arenas; the ``paper`` protocol
  (default) also resets at every rollout cut.
* **Evaluation** (after training, :func:`evaluate_cell`): the trained policy, deterministic, one
  episode on each of the first ``test_arenas`` (100) accepted arenas of the held-out test split, and as
  many episodes on its own train arenas (episode j on train arena j mod N); episode j starts from the
  start region drawn with seed ``EVAL_SEED + j``. Written per seed as ``eval_arenas.json`` (with the
  cell's identity and the settings: a file that matches is never recomputed).
* **Statistic**: per arm, the success rate (goal reached) of each seed, aggregated as the IQM over seeds
  with a 95 % percentile bootstrap CI (:func:`mbb_suite.experiments.curves.iqm_band`: 2,000 resamples,
  seeded), for the test arenas and the train arenas; the mean return likewise.
* **Outputs**: ``RESULTS/figures/<stem>.png`` (success against the number of train arenas: test solid,
  train dashed; return beside it), ``<stem>.csv`` (one row per arm, split and metric: IQM, CI, seeds, the
  per-seed values) and ``<stem>.json`` (budget, settings, timings, the per-seed numbers), ``<stem>`` =
  ``arenas`` plus the family, protocol and engine where they differ from the defaults.

Resumable as every experiment: finished cells (``DONE``) are skipped, killed ones resume, evaluations
are kept. ``--from-archive``: the same outputs from the archive's cells and their stored evaluations,
nothing trained (:mod:`mbb_suite.experiments.arenas_archived`). ``quick``: a pipeline check (1 and 2 train arenas, 3 test arenas, 1 seed, 512 steps).
"""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from mbb_suite.io.atomic import write_text
from mbb_suite.io.checks import UserError, check_choice, check_int, check_number

TRAIN_ARENAS = (1, 10, 100)
TEST_ARENAS = 100
LAM = 0.95
VARIANTS = ("baseline", "vi-fixed")
SEEDS = 5
EVAL_SEED = 50_000        # episode j of an evaluation starts from the start region drawn with EVAL_SEED + j
EVAL_FILE = "eval_arenas.json"
QUICK_PPO = {"n_steps": 128, "batch_size": 64, "n_epochs": 2}
COLOURS = {"baseline": "#d62728", "vi-fixed": "#1f77b4"}
CSV_FIELDS = ["family", "variant", "lam", "n_train_arenas", "split", "metric", "iqm", "ci_lo", "ci_hi", "seeds",
              "per_seed"]


@dataclass(frozen=True)
class Settings:
    """One run of the experiment (every field checked when made; :class:`UserError` naming the flag)."""

    results: Path = Path("results")
    family: str = "car_arenas"
    train_arenas: tuple = TRAIN_ARENAS
    test_arenas: int = TEST_ARENAS
    seeds: int = SEEDS
    timesteps: "int | None" = None          # default: the family's base task's n_timesteps (300K)
    lam: float = LAM
    protocol: str = "paper"
    engine: str = "batched"
    batch: int = 10
    quick: bool = False

    def __post_init__(self) -> None:
        from mbb_suite.rl.protocol import PROTOCOLS
        from mbb_suite.task import TaskError, families

        object.__setattr__(self, "results", Path(self.results))
        object.__setattr__(self, "train_arenas", tuple(self.train_arenas))
        if not self.train_arenas:
            raise UserError("--train-arenas: expected at least one number of train arenas, e.g. 1,10,100")
        for n in self.train_arenas:
            check_int("--train-arenas", n, 1)
        if len(set(self.train_arenas)) != len(self.train_arenas):
            raise UserError(f"--train-arenas {list(self.train_arenas)}: each number once")
        check_int("--test-arenas", self.test_arenas, 1)
        check_int("--seeds", self.seeds, 1)
        check_int("--timesteps", self.timesteps, 1, optional=True)
        check_number("--lam", self.lam, 0.0, 1.0)
        check_choice("--protocol", self.protocol, tuple(PROTOCOLS))
        check_choice("--engine", self.engine, ("sb3", "batched"))
        check_int("--batch", self.batch, 1)
        try:
            families.load_family(self.family)
        except TaskError as exc:
            raise UserError(f"--family: {exc}") from None

    @classmethod
    def make(cls, quick: bool = False, **changes) -> "Settings":
        """The settings with the quick budget's defaults under ``quick`` (explicit ``changes`` win; None
        values are left at the default)."""
        changes = {k: v for k, v in changes.items() if v is not None}
        if quick:
            changes = {"train_arenas": (1, 2), "test_arenas": 3, "seeds": 1, "timesteps": 512, **changes}
        return cls(quick=quick, **changes)

    @property
    def stem(self) -> str:
        """The figure's file name: ``arenas`` plus the family, protocol and engine where not the defaults."""
        parts = ["arenas"]
        if self.family != "car_arenas":
            parts.append(Path(self.family).stem)
        if self.protocol != "paper":
            parts.append(self.protocol)
        if self.engine != "batched":
            parts.append(self.engine)
        return "_".join(parts)

    @property
    def cells_root(self) -> Path:
        return self.results / "arenas"

    def label(self, total_timesteps: int) -> str:
        budget = (f"QUICK budget ({total_timesteps} steps x {self.seeds} seed): a pipeline check, not a result"
                  if self.quick else f"{total_timesteps // 1000}K steps x {self.seeds} seeds")
        return (f"{budget}; {self.protocol} protocol, {self.engine} engine, lambda {self.lam:g}; evaluated on "
                f"{self.test_arenas} test arenas")


def cells(settings: Settings) -> list:
    """The :class:`~mbb_suite.experiments.spec.RunConfig` of every cell: arms (variant x train arenas)
    in order, seeds within an arm."""
    from mbb_suite.experiments.spec import RunConfig

    quick = settings.quick
    out = []
    for n in settings.train_arenas:
        for variant in VARIANTS:
            for seed in range(settings.seeds):
                out.append(RunConfig(task=settings.family, n_arenas=n, variant=variant, lam=settings.lam, seed=seed,
                                     timesteps=settings.timesteps, out=str(settings.cells_root),
                                     eval_every=256 if quick else 10240, eval_episodes=1 if quick else 5,
                                     protocol=settings.protocol, engine=settings.engine,
                                     overrides=dict(QUICK_PPO) if quick else {}))
    return out


def prepare(settings: Settings, progress: bool = True) -> dict:
    """Decide the arenas the experiment reads and solve their V^M (cached in ``<data>/arenas``), so that
    the training workers only load them: the first ``max(train_arenas)`` train arenas and the first
    ``test_arenas`` test arenas. Returns ``{split: ids}`` and the rejections met."""
    from mbb_suite.vi.arenas import Catalogue, arena_task, solve_arena
    from mbb_suite.vi import DEFAULT_GAMMA

    started = time.time()
    out = {}
    for split, n in (("train", max(settings.train_arenas)), ("test", settings.test_arenas)):
        catalogue = Catalogue(settings.family, split)
        ids = catalogue.ids(n)
        for i in ids:   # the verdict solved them at the default gamma; the cells' gamma is the same (0.998)
            solve_arena(arena_task(settings.family, i), DEFAULT_GAMMA)
        out[split] = {"ids": ids, "rejections": catalogue.rejections(n)}
    if progress:
        print(f"arenas: {len(out['train']['ids'])} train and {len(out['test']['ids'])} test arenas ready "
              f"({time.time() - started:.0f} s; rejections: train {out['train']['rejections']}, test "
              f"{out['test']['rejections']})", flush=True)
    return out


# --- evaluation --------------------------------------------------------------------------------------

def _episodes(model, envs: list, arenas: list[int], seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``(success (M,), return (M,))`` of the deterministic policy of ``model``: episode j in ``envs[j]``
    on arena ``arenas[j]`` from the start drawn with ``seed + j``, all M episodes stepped together (one
    policy call per step for the live ones)."""
    m = len(arenas)
    obs = np.stack([envs[j].reset(seed=seed + j, options={"arena": int(arenas[j])})[0] for j in range(m)])
    live = np.ones(m, dtype=bool)
    success = np.zeros(m, dtype=bool)
    returns = np.zeros(m)
    while live.any():
        rows = np.flatnonzero(live)
        actions, _ = model.predict(obs[rows], deterministic=True)
        for a, j in zip(actions, rows):
            o, r, terminated, truncated, info = envs[j].step(a)
            returns[j] += r
            obs[j] = o
            if terminated or truncated:
                live[j] = False
                success[j] = info.get("event") == "goal"
    return success, returns


_POOLS: dict = {}


def _pool(family: str, split: str, m: int) -> list:
    """``m`` arena envs of ``split``, kept for the next evaluation (an env keeps its arena's model)."""
    from mbb_suite.vi.arenas import arena_env

    envs = _POOLS.setdefault((family, split), [])
    while len(envs) < m:
        envs.append(arena_env(family, split, 1))
    return envs[:m]


def evaluation_arenas(family: str, n_train: int, episodes: int) -> dict[str, list[int]]:
    """The arena of each evaluation episode: ``test`` the first ``episodes`` test arenas (one each),
    ``train`` train arena ``j mod n_train`` for episode j."""
    from mbb_suite.vi.arenas import Catalogue

    train = Catalogue(family, "train").ids(n_train)
    return {"test": Catalogue(family, "test").ids(episodes), "train": [train[j % n_train] for j in range(episodes)]}


def evaluate_cell(run_dir: "str | Path", family: str, n_train: int, episodes: int) -> dict:
    """The evaluation of one finished cell (its ``model.zip``), written to ``run_dir/eval_arenas.json``
    and returned; a file already there for the same identity and settings is read back instead."""
    from mbb_suite.experiments.spec import recorded_identity
    from mbb_suite.rl import MBBPPO

    run_dir = Path(run_dir)
    identity = recorded_identity(run_dir)
    want = {"identity": identity, "episodes": episodes, "n_train_arenas": n_train, "eval_seed": EVAL_SEED}
    path = run_dir / EVAL_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text())
            if all(old.get(k) == v for k, v in want.items()):
                return old
        except ValueError:
            pass
    if not (run_dir / "DONE").exists():
        raise UserError(f"{run_dir}: not finished (no DONE): train it first")
    started = time.time()
    import torch

    torch.set_num_threads(1)
    model = MBBPPO.load(run_dir / "model.zip", device="cpu")
    out = dict(want)
    for split, arenas in evaluation_arenas(family, n_train, episodes).items():
        success, returns = _episodes(model, _pool(family, split, len(arenas)), arenas, EVAL_SEED)
        out[split] = {"arenas": [int(a) for a in arenas], "success": success.astype(int).tolist(),
                      "returns": [round(float(r), 3) for r in returns], "success_rate": float(success.mean()),
                      "mean_return": float(returns.mean())}
    out["seconds"] = round(time.time() - started, 2)
    write_text(path, json.dumps(out, indent=1) + "\n")
    return out


def _evaluate_job(job: tuple) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import mbb_suite  # noqa: F401  (registers the envs)

    return evaluate_cell(*job)


def evaluate_all(settings: Settings, specs: list, workers: int = 1, progress: bool = True) -> list[dict]:
    """:func:`evaluate_cell` of every cell (``specs``, in order), ``workers`` processes at a time."""
    jobs = [(str(s.run_dir), settings.family, s.n_arenas, settings.test_arenas) for s in specs]
    started = time.time()
    if workers <= 1 or len(jobs) == 1:
        results = [evaluate_cell(*job) for job in jobs]
    else:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=get_context("spawn")) as pool:
            results = list(pool.map(_evaluate_job, jobs))
    if progress:
        print(f"arenas: {len(jobs)} cells evaluated on {settings.test_arenas} test and train episodes each "
              f"({time.time() - started:.0f} s)", flush=True)
    return results


# --- aggregate, CSV, figure ----------------------------------------------------------------------------

def aggregate(settings: Settings, specs: list, evaluations: list[dict]) -> list[dict]:
    """One row per arm, split and metric (``success``, ``return``): the IQM over seeds and its 95 %
    bootstrap CI (:func:`mbb_suite.experiments.curves.iqm_band`), the seeds and the per-seed values."""
    from mbb_suite.experiments.curves import iqm_band
    from mbb_suite import value

    low, high = value.return_range(specs[0].task)
    arms: dict = {}
    for spec, ev in zip(specs, evaluations):
        arms.setdefault((spec.n_arenas, spec.variant), []).append(ev)
    rows = []
    for (n, variant), evs in arms.items():
        for split in ("test", "train"):
            for metric, key, limits in (("success", "success_rate", (0.0, 1.0)), ("return", "mean_return", (low, high))):
                values = np.array([ev[split][key] for ev in evs])
                centre, lo, hi = (float(x[0]) for x in iqm_band(values, limits=limits))
                rows.append({"family": Path(settings.family).stem, "variant": variant, "lam": settings.lam,
                             "n_train_arenas": n, "split": split, "metric": metric, "iqm": round(centre, 6),
                             "ci_lo": round(lo, 6), "ci_hi": round(hi, 6), "seeds": len(values),
                             "per_seed": ";".join(f"{v:.6g}" for v in values)})
    return rows


DODGE = {"baseline": 0.94, "vi-fixed": 1.06}   # the arms' points a little apart on the log x axis


def plot(settings: Settings, rows: list[dict], out: Path, label: str, returns: tuple = (-400.0, 1000.0)) -> Path:
    """Success (left) and return (right, on ``returns``, the task's range) against the number of train
    arenas: test arenas solid with their CI band and bars, train arenas dashed; the two arms' points a
    little apart (:data:`DODGE`) so that equal values stay visible."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mbb_suite.experiments.figures import save_figure, wrap_title

    fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.0), dpi=110)
    ns = sorted(settings.train_arenas)
    for ax, metric in zip(axes, ("success", "return")):
        for variant in VARIANTS:
            for split, style in (("test", "-"), ("train", "--")):
                sel = sorted((r for r in rows if r["variant"] == variant and r["split"] == split and r["metric"] == metric),
                             key=lambda r: r["n_train_arenas"])
                if not sel:
                    continue
                x = [r["n_train_arenas"] * DODGE[variant] for r in sel]
                y = np.array([r["iqm"] for r in sel])
                colour = COLOURS[variant]
                ax.plot(x, y, style, marker="o" if split == "test" else "s", color=colour, lw=1.8 if split == "test" else 1.2,
                        mfc=colour if split == "test" else "white",
                        label=f"{variant}, {'held-out test' if split == 'test' else 'its train'} arenas")
                if split == "test":
                    lo, hi = np.array([r["ci_lo"] for r in sel]), np.array([r["ci_hi"] for r in sel])
                    ax.fill_between(x, lo, hi, color=colour, alpha=0.15, lw=0)
                    ax.errorbar(x, y, yerr=[y - lo, hi - y], fmt="none", ecolor=colour, capsize=3, lw=1)
        ax.set_xscale("log")
        ax.set_xticks(ns, [str(n) for n in ns])
        ax.minorticks_off()
        ax.set_xlabel("train arenas")
        ax.set_ylabel("success rate (goal reached)" if metric == "success" else "mean return")
        low, high = (0.0, 1.0) if metric == "success" else returns
        ax.set_ylim(low - 0.03 * (high - low), high + 0.03 * (high - low))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7.5, loc="best")
    fig.suptitle(wrap_title(f"Arena families ({Path(settings.family).stem}): PPO baseline vs VI-fixed, trained on N arenas, "
                            f"IQM over seeds, band: 95 % bootstrap CI; {label}", 10.0), fontsize=9)
    fig.tight_layout()
    path = save_figure(fig, out)
    plt.close(fig)
    return path


def run(settings: Settings, workers: "int | None" = None, progress: bool = True) -> dict:
    """Train (or resume, or skip) every cell, evaluate every trained policy on the test and train arenas,
    and write the figure, CSV and JSON into ``RESULTS/figures/``; returns the JSON's content."""
    from mbb_suite.experiments.spec import resolve
    from mbb_suite.experiments.sweep import run_cells

    check_int("--workers", workers, 1, optional=True)
    workers = workers or os.cpu_count() or 1
    started = time.time()
    arenas = prepare(settings, progress)
    specs = [resolve(c) for c in cells(settings)]
    statuses = run_cells(specs, "arenas", "inline" if workers == 1 else "local", workers, progress=progress,
                         batch=settings.batch)
    failed = [s for s in statuses if s["status"] == "failed"]
    if failed:
        details = "\n".join(f"  {s['cell']}: {s['error']}" for s in failed)
        raise RuntimeError(f"{len(failed)} cell(s) of the arena experiment failed:\n{details}")
    trained = time.time()
    evaluations = evaluate_all(settings, specs, workers, progress)
    return write_report(settings, specs, evaluations, {k: v["ids"] for k, v in arenas.items()},
                        {k: v["rejections"] for k, v in arenas.items()},
                        {"train": round(trained - started, 1), "evaluate": round(time.time() - trained, 1)},
                        started, progress)


def write_report(settings: Settings, specs: list, evaluations: list[dict], arena_ids: dict, rejections: "dict | None",
                 seconds: dict, started: float, progress: bool = True, extra: "dict | None" = None) -> dict:
    """The figure, CSV and JSON of the cells ``specs`` and their evaluations into ``RESULTS/figures/`` (from
    :func:`run`, or from the archive: :mod:`mbb_suite.experiments.arenas_archived`); returns the JSON's
    content. The CSV depends on the evaluations alone."""
    from mbb_suite import value
    from mbb_suite.experiments.paper.common import _write_csv

    rows = aggregate(settings, specs, evaluations)
    figures = settings.results / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    total = specs[0].total_timesteps
    label = settings.label(total)
    _write_csv(figures / f"{settings.stem}.csv", CSV_FIELDS, rows)
    plot(settings, rows, figures / f"{settings.stem}.png", label, value.return_range(specs[0].task))
    report = {"figure": settings.stem, "family": Path(settings.family).stem, "budget": label,
              "total_timesteps": total, "seeds": settings.seeds, "lam": settings.lam, "protocol": settings.protocol,
              "engine": settings.engine, "train_arenas": list(settings.train_arenas),
              "test_arenas": settings.test_arenas, "eval_seed": EVAL_SEED,
              "statistic": "IQM over seeds, 95% percentile bootstrap CI (2000 resamples)",
              "arena_ids": {"train": list(arena_ids["train"]), "test": list(arena_ids["test"])},
              "rejections": rejections, "seconds": seconds, **(extra or {}),
              "cells": [{"run_dir": str(s.run_dir), "identity": s.identity, "variant": s.variant,
                         "n_train_arenas": s.n_arenas, "seed": s.seed,
                         "test_success": ev["test"]["success_rate"], "train_success": ev["train"]["success_rate"],
                         "test_return": ev["test"]["mean_return"], "train_return": ev["train"]["mean_return"]}
                        for s, ev in zip(specs, evaluations)],
              "rows": rows}
    write_text(figures / f"{settings.stem}.json", json.dumps(report, indent=1) + "\n")
    if progress:
        print(f"arenas: wrote {figures / settings.stem}.png/.csv/.json ({_minutes(time.time() - started)})", flush=True)
        for r in rows:
            if r["metric"] == "success":
                print(f"  {r['variant']:9s} n={r['n_train_arenas']:<3d} {r['split']:5s} success IQM {r['iqm']:.2f} "
                      f"[{r['ci_lo']:.2f}, {r['ci_hi']:.2f}]  seeds {r['per_seed']}", flush=True)
    return report


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if math.isfinite(seconds) else "?"
