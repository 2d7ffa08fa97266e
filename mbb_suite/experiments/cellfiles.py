"""What a cell writes and reads back, for either engine: progress rows (:data:`PROGRESS_FIELDS`), the
deterministic evaluation, training recorders (plugins), ``model.zip`` and the checkpoints that make a
cell resumable (:func:`save_checkpoint`, :func:`load_checkpoint`), and the progress modes. Used by
:mod:`mbb_suite.experiments.runner` (SB3 cells) and :mod:`mbb_suite.experiments.batched`.
"""

from __future__ import annotations

import csv
import math
import os
import sys
from pathlib import Path

import numpy as np

from mbb_suite import envs, task as task_lib
from mbb_suite.io.atomic import atomic_path
from mbb_suite.io.checks import UserError, check_choice


PROGRESS_FIELDS = ["timesteps", "episodes", "mean_return", "success_rate", "trap_rate", "collision_rate",
                   "vm_updated", "eval_return", "eval_success", "wall_time"]


EVAL_ARENAS = 100   # an arena family's cell is evaluated on the first this many arenas of the test split


def evaluation_env(model, task: task_lib.Task):
    """The env :func:`evaluate` runs: ``task``'s; for a model whose training env is an arena family's
    (``MBB/CarArena-v1``: an arena family's cell), that family's held-out test split (its first
    :data:`EVAL_ARENAS` arenas, one drawn per seeded episode)."""
    from mbb_suite.envs.arenas import ArenaEnv

    venv = getattr(model, "env", None)
    inner = venv.envs[0].unwrapped if venv is not None and getattr(venv, "envs", None) else None
    if isinstance(inner, ArenaEnv):
        from mbb_suite.vi.arenas import arena_env

        return arena_env(inner.family, "test", EVAL_ARENAS)
    return envs.make(task)


def evaluate(model, task: task_lib.Task, episodes: int, seed: int) -> tuple[float, float]:
    """Mean return and success rate of the deterministic policy over seeded episodes, on
    :func:`evaluation_env` (an arena family's cell: its test arenas)."""
    env = evaluation_env(model, task)
    returns, successes = [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, done, _, info = env.step(action)
            total += reward
        returns.append(total)
        successes.append(info["is_success"])
    return float(np.mean(returns)), float(np.mean(successes))


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    return f"{hours}h{rest // 60:02d}m" if hours else f"{rest // 60}m{rest % 60:02d}s"


PROGRESS_MODES = ("bar", "lines", "none")


RECORDERS = "mbb_suite.recorders"   # the entry-point group of training recorders (pyproject.toml)


def recorder(name: str = "rerun"):
    """The training recorder ``name``: ``f(model, task, run_dir, iteration, episodes, seed)``, called every
    ``replay_every`` iterations. Recorders are plugins (entry points of the group ``mbb_suite.recorders``;
    the suite's ``rerun`` is :func:`mbb_suite.viz.training.record_training_evaluation`), so training
    never imports the viz layer, which reads training's results."""
    from importlib.metadata import entry_points

    found = {ep.name: ep for ep in entry_points(group=RECORDERS)}
    if name not in found:
        raise UserError(f"replay_every: no training recorder {name!r} (entry points of {RECORDERS!r}: "
                        f"{sorted(found) or 'none'}); reinstall the package (`make setup` / pip install -e .)")
    return found[name].load()


def save_model(model, path: Path) -> None:
    with atomic_path(path) as tmp, tmp.open("wb") as fh:
        model.save(fh)


CHECKPOINT, PREVIOUS_CHECKPOINT = "checkpoint.zip", "checkpoint.prev.zip"


def save_checkpoint(model, run_dir: Path) -> Path:
    """Write ``checkpoint.zip`` completely (fsynced) before the previous one becomes
    ``checkpoint.prev.zip``: some readable checkpoint exists at every moment."""
    path, previous = run_dir / CHECKPOINT, run_dir / PREVIOUS_CHECKPOINT
    with atomic_path(path, fsync=True) as tmp:
        with tmp.open("wb") as fh:
            model.save(fh)
        if path.exists():
            os.replace(path, previous)
    return path


def load_checkpoint(algo_cls, run_dir: Path, env):
    """``(model, file name)`` of the newest readable checkpoint (``checkpoint.zip``, else
    ``checkpoint.prev.zip``), ``(None, None)`` if the cell has none; an unreadable newest one is
    reported and removed. Raises :class:`UserError` if none can be read."""
    candidates = [run_dir / name for name in (CHECKPOINT, PREVIOUS_CHECKPOINT) if (run_dir / name).exists()]
    errors = []
    for path in candidates:
        try:
            model = algo_cls.load(path, env=env, device="cpu")
        except Exception as exc:  # noqa: BLE001  (a truncated zip raises anything from AssertionError on)
            errors.append(f"{path.name}: {type(exc).__name__}: {exc}")
            print(f"{run_dir}: {path.name} is unreadable ({type(exc).__name__}: {exc})", flush=True)
            continue
        for broken in candidates[:candidates.index(path)]:
            broken.unlink(missing_ok=True)
        return model, path.name
    if candidates:
        raise UserError(f"{run_dir}: no readable checkpoint ({'; '.join(errors)}); delete {run_dir} to restart "
                        f"this cell")
    return None, None


def _truncate_progress(path: Path, timesteps: int) -> tuple[int, float]:
    """Drop progress rows written after the checkpoint; returns the episode count and the wall time
    of the last kept row (0, 0.0 without one)."""
    if not path.exists():
        return 0, 0.0
    with path.open() as fh:
        rows = [r for r in csv.DictReader(fh) if int(r["timesteps"]) <= timesteps]
    with atomic_path(path) as tmp, tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, PROGRESS_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    if not rows:
        return 0, 0.0
    try:
        wall = float(rows[-1].get("wall_time") or 0.0)
    except ValueError:
        wall = 0.0
    return int(rows[-1]["episodes"]), wall if math.isfinite(wall) else 0.0


def _progress_mode(progress: "str | bool | None") -> str:
    if progress is None:
        return "bar" if sys.stdout.isatty() else "lines"
    if progress is True:
        return "bar"
    if progress is False:
        return "none"
    return check_choice("progress", progress, PROGRESS_MODES)


def progress_row(t: int, episodes: int, infos: list, successes: list, vm_updates, wall_time: float) -> dict:
    """A ``progress.csv`` row (:data:`PROGRESS_FIELDS`) from the last 100 episodes' Monitor infos (``r``,
    ``event``) and success flags, the V^M update flags so far and the wall time; the evaluation columns
    empty (the caller fills them on evaluation rows). Both engines write their rows with it."""
    def rate(event):
        return np.mean([e.get("event") == event for e in infos]) if infos else math.nan

    return {"timesteps": t, "episodes": episodes,
            "mean_return": np.mean([e["r"] for e in infos]) if infos else math.nan,
            "success_rate": np.mean(successes) if successes else math.nan,
            "trap_rate": rate("trap"), "collision_rate": rate("collision"),
            "vm_updated": int(vm_updates[-1]) if vm_updates else "", "eval_return": "", "eval_success": "",
            "wall_time": round(wall_time, 2)}


def append_row(path: Path, row: dict) -> None:
    """Append ``row`` to the ``progress.csv`` at ``path`` (the header first when the file is new)."""
    new = not path.exists()
    with path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, PROGRESS_FIELDS)
        if new:
            writer.writeheader()
        writer.writerow(row)
