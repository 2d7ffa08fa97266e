"""Cells of one arm trained as one batch by the seed-batched engine (``--engine batched``, D11).

:func:`train_batch` takes the :class:`~mbb_suite.experiments.spec.CellSpec` of N cells that differ only
in their seed (one arm: task, algorithm, variant, λ, protocol and options, hyper-parameters, budget,
V^M) and trains them in lockstep with :class:`mbb_suite.rl.batched.BatchedPPO`. Each learner writes
the folder an SB3 cell writes (``mbb_suite.experiments.runner``): ``config.json`` (its spec, ``engine =
"batched"``), ``progress.csv`` with the same columns and the same row times (one row per rollout,
written after the rollout and before its update, as the SB3 callback does), evaluations every
``eval_every`` steps (the deterministic policy, the same seeds), ``checkpoint.zip`` and at the end a
``model.zip`` that ``stable_baselines3.PPO.load`` / ``MBBPPO.load`` and ``mbb-suite eval --policy``
accept, and ``DONE``. So replays, figures, the ablation study, the ledger and the archive read a
batched cell as they read an SB3 one.

Reliability, as a single cell: finished learners are skipped (never retrained), every cell is locked
while the batch trains it, SIGINT/SIGTERM stop at the next iteration boundary with every learner
checkpointed (a rerun resumes), and a kill loses at most the steps since the last checkpoint (every
``checkpoint_every`` steps, as SB3 cells). Learners whose checkpoints stand at different steps resume
as separate batches. Policy snapshots (``snapshot_iterations``) and Rerun recordings (``replay_every``)
are taken at the same iterations as the SB3 path's; the gradient probe (fig6) is SB3-only.
"""

from __future__ import annotations

import json
import math
import time
from collections import deque
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import torch

import mbb_suite
from mbb_suite.experiments.cellfiles import append_row, progress_row
from mbb_suite.experiments.cell import build_model, changed_since, check_cell, check_resume, make_env
from mbb_suite.experiments.spec import CellSpec, recorded_identity
from mbb_suite.io.atomic import write_text
from mbb_suite.io.checks import UserError
from mbb_suite.io.console import quiet_mujoco_log
from mbb_suite.io.locks import FileLock
from mbb_suite.io.signals import STOP, Interrupted, stop_on_signals, stop_reason

# The fields an arm's cells share: everything but the seed (and so the folder's last part).
ARM_FIELDS = ("engine", "wants_ghost", "algo", "variant", "lam", "protocol", "options", "hyperparameters", "total_timesteps",
              "vm_sha256", "task_hash", "cell", "task_folder")


def arm_key(spec: CellSpec) -> tuple:
    """What a batch's cells must share (their folder up to ``seed<k>``, and every resolved setting)."""
    return (str(spec.run_dir.parent), spec.identity)


def check_batch(specs: "list[CellSpec]") -> None:
    """Refuse a batch that is not one arm of the batched engine, naming the field."""
    if not specs:
        raise UserError("a batch needs at least one cell")
    first = specs[0]
    for spec in specs:
        if spec.engine != "batched":
            raise UserError(f"{spec.run_dir}: engine {spec.engine!r}: train_batch trains --engine batched cells")
        if spec.algo not in ("ppo", "td3"):
            raise UserError(f"{spec.run_dir}: --engine batched trains PPO and TD3, not {spec.algo!r}")
        run = spec.run
        if run.gradient_probe:
            raise UserError(f"{spec.run_dir}: gradient_probe is SB3-only (fig6): train this cell with --engine sb3")
        for name in ARM_FIELDS:
            if getattr(spec, name) != getattr(first, name):
                raise UserError(f"{spec.run_dir} and {first.run_dir} differ in {name}: a batch trains one arm "
                                f"(cells that differ only in their seed)")
        if any(getattr(spec.run, f) != getattr(first.run, f) for f in
               ("out", "eval_every", "eval_episodes", "checkpoint_every", "snapshot_iterations", "replay_every",
                "replay_episodes", "recorder")):
            raise UserError(f"{spec.run_dir} and {first.run_dir} differ in out/eval settings: one batch, one arm")
    seeds = [s.seed for s in specs]
    if len(set(seeds)) != len(seeds):
        raise UserError(f"a batch holds each seed once, got seeds {seeds}")


def train_batch(specs: "list[CellSpec]", progress: "str | bool | None" = None) -> "list[tuple[Path, bool]]":
    """Train (or resume, or skip when finished) the cells of one arm as one batch; returns
    ``(run_dir, trained)`` per cell, in the order given. Raises :class:`UserError` for a batch it
    cannot train as asked and :class:`Interrupted` when a signal stopped it (after checkpointing)."""
    from mbb_suite.experiments.cellfiles import _progress_mode

    check_batch(specs)
    mode = _progress_mode(progress)
    quiet_mujoco_log()
    results: dict = {}
    todo = []
    for spec in specs:
        check_cell(spec)
        if (spec.run_dir / "DONE").exists():
            _reused(spec, changed_since(spec))
            results[spec.run_dir] = False
        else:
            todo.append(spec)
    if todo:
        if STOP.is_set():
            raise Interrupted(f"{todo[0].run_dir.parent}: not started ({stop_reason()})")
        with ExitStack() as stack:
            stack.enter_context(stop_on_signals())
            live = []
            for spec in todo:
                spec.run_dir.mkdir(parents=True, exist_ok=True)
                lock = stack.enter_context(FileLock(spec.run_dir / "lock", what=str(spec.run_dir)))
                if lock.taken_over:
                    print(f"{spec.run_dir}: took over the stale lock of {FileLock.describe(lock.taken_over)}",
                          flush=True)
                if (spec.run_dir / "DONE").exists():   # finished by the process that held the lock before us
                    _reused(spec, "")
                    results[spec.run_dir] = False
                else:
                    live.append(spec)
            train = _train_td3_locked if live and live[0].algo == "td3" else _train_locked
            for group in _by_resume_point(live):
                train(group, "none" if mode == "none" else "lines")
                results.update({s.run_dir: True for s in group})
    return [(s.run_dir, results[s.run_dir]) for s in specs]


def _reused(spec: CellSpec, note: str) -> None:
    print(f"{spec.run_dir}: finished earlier, skipped: reused that cell (identity "
          f"{recorded_identity(spec.run_dir) or '?'}), nothing trained{note}", flush=True)


class _Learner:
    """One cell of a running batch: its SB3 model (the engine's bridge), rows and episode window."""

    def __init__(self, spec: CellSpec):
        from mbb_suite.experiments.cellfiles import (CHECKPOINT, PREVIOUS_CHECKPOINT, _truncate_progress,
                                                  load_checkpoint)
        from mbb_suite.rl import MBBPPO, MBBTD3

        self.spec, self.dir = spec, spec.run_dir
        env = make_env(spec)
        if any((self.dir / name).exists() for name in (CHECKPOINT, PREVIOUS_CHECKPOINT)):
            check_resume(spec)
        model, source = load_checkpoint(MBBPPO if spec.algo == "ppo" else MBBTD3, self.dir, env)
        self.episodes, wall = 0, 0.0
        if model is not None:
            self.episodes, wall = _truncate_progress(self.dir / "progress.csv", model.num_timesteps)
            print(f"{self.dir}: resuming at {model.num_timesteps} steps from {source}", flush=True)
        else:
            (self.dir / "progress.csv").unlink(missing_ok=True)
            model = build_model(spec, env)
        self.model, self.start = model, time.time() - wall
        self.window: deque = deque(maxlen=100)   # SB3's ep_info_buffer: the last 100 episodes
        config = {**spec.to_config(), "versions": {"mbb_suite": mbb_suite.__version__, "torch": torch.__version__,
                                                   "stable_baselines3": __import__("stable_baselines3").__version__}}
        write_text(self.dir / "config.json", json.dumps(config, indent=2, default=str))


def _by_resume_point(specs: "list[CellSpec]") -> "list[list[CellSpec]]":
    """The cells grouped by the steps their newest checkpoint holds (0: none), so each group resumes
    in lockstep."""
    import zipfile

    groups: dict = {}
    for spec in specs:
        steps = 0
        for name in ("checkpoint.zip", "checkpoint.prev.zip"):
            path = spec.run_dir / name
            if path.exists():
                try:
                    with zipfile.ZipFile(path) as z:
                        steps = int(json.loads(z.read("data"))["num_timesteps"])
                    break
                except Exception:  # noqa: BLE001  (unreadable: load_checkpoint reports and falls back)
                    continue
        groups.setdefault(steps, []).append(spec)
    return [groups[k] for k in sorted(groups)]


def _train_locked(specs: "list[CellSpec]", mode: str) -> None:
    from mbb_suite.experiments.cellfiles import PROGRESS_FIELDS, evaluate, save_checkpoint
    from mbb_suite.rl.batched import BatchedPPO

    learners = [_Learner(spec) for spec in specs]
    engine = BatchedPPO.from_sb3([lr.model for lr in learners])
    engine.num_timesteps = learners[0].model.num_timesteps
    first, total = specs[0], specs[0].total_timesteps
    run = first.run
    t = engine.num_timesteps
    next_eval = (t // run.eval_every + 1) * run.eval_every
    next_ckpt = (t // run.checkpoint_every + 1) * run.checkpoint_every
    session_start, session_steps = time.time(), t
    name = f"{first.task.name} {first.cell} seeds {','.join(str(s.seed) for s in specs)}"

    def checkpoint() -> None:
        for k, lr in enumerate(learners):
            save_checkpoint(engine.export_sb3(k, lr.model), lr.dir)

    while engine.num_timesteps < total:
        _stop_if_asked(engine, first, session_steps, checkpoint)
        _at_rollout_start(engine, learners, run)
        rollout = engine.collect()
        t = engine.num_timesteps
        evaluating = t >= next_eval
        if evaluating:
            next_eval += run.eval_every
        for k, lr in enumerate(learners):   # the row of this rollout, before its update (as the SB3 callback)
            lr.episodes += len(rollout.episodes[k])
            lr.window.extend(rollout.episodes[k])
            row = _row(t, lr, engine.vm_updates[k])
            if evaluating:
                model = engine.export_sb3(k, lr.model)
                row["eval_return"], row["eval_success"] = evaluate(model, lr.spec.task, run.eval_episodes,
                                                                   seed=10_000 + lr.spec.seed * 100)
            _append(lr.dir / "progress.csv", PROGRESS_FIELDS, row)
        engine.train_on(rollout)
        if mode == "lines":
            _report(name, t, total, session_start, session_steps, learners)
        if t >= next_ckpt and t < total:
            while next_ckpt <= t:
                next_ckpt += run.checkpoint_every
            checkpoint()
    if run.replay_every:   # the trained policy closes the recording (as the SB3 callback)
        iteration = engine.num_timesteps // engine.n_steps
        for k, lr in enumerate(learners):
            if not (lr.dir / "replay" / f"iter{iteration:03d}.npz").exists():
                _record(engine, k, lr, run, iteration)
    _finish(engine, learners)


REPLAY_STATE = "replay.npz"   # a batched TD3 cell's replay buffer and random streams at its checkpoint
TD3_ROW_EVERY = 1000          # steps between progress rows (the SB3 runner's TD3 rows)


def _train_td3_locked(specs: "list[CellSpec]", mode: str) -> None:
    """The TD3 cells of one arm in lockstep (:class:`mbb_suite.rl.batched.td3.BatchedTD3`), writing what the
    SB3 runner's TD3 cells write: a row every 1000 steps (after the step, before its update and before its
    finished episodes join the window, as SB3's callback sees them), evaluations every ``eval_every``,
    checkpoints every ``checkpoint_every`` steps -- ``checkpoint.zip`` and, unlike the SB3 path, the replay
    buffer and random streams (``replay.npz``, plain arrays), so a resumed learner goes on with its buffer
    (a checkpoint whose ``replay.npz`` is missing or from other steps resumes with an empty buffer, as SB3
    cells do, and says so) -- and ``model.zip`` + ``DONE`` at the end."""
    from mbb_suite.experiments.cellfiles import evaluate, save_checkpoint
    from mbb_suite.io.atomic import atomic_path
    from mbb_suite.rl.batched.td3 import BatchedTD3

    learners = [_Learner(spec) for spec in specs]
    engine = BatchedTD3.from_sb3([lr.model for lr in learners])
    for k, lr in enumerate(learners):
        path = lr.dir / REPLAY_STATE
        if engine.num_timesteps == 0:
            continue
        state = dict(np.load(path)) if path.exists() else None
        if state is not None and int(state["timesteps"]) == engine.num_timesteps:
            engine.load_buffer_state(k, state)
        else:
            print(f"{lr.dir}: no replay buffer saved at {engine.num_timesteps} steps: resuming with an empty one "
                  f"(as an SB3 TD3 cell)", flush=True)
    first, total, run = specs[0], specs[0].total_timesteps, specs[0].run
    t = engine.num_timesteps
    next_row = (t // TD3_ROW_EVERY + 1) * TD3_ROW_EVERY
    next_eval = (t // run.eval_every + 1) * run.eval_every
    next_ckpt = (t // run.checkpoint_every + 1) * run.checkpoint_every
    session_start, session_steps = time.time(), t
    name = f"{first.task.name} {first.cell} seeds {','.join(str(s.seed) for s in specs)}"

    def checkpoint() -> None:
        for k, lr in enumerate(learners):
            with atomic_path(lr.dir / REPLAY_STATE) as tmp, tmp.open("wb") as fh:
                np.savez(fh, **engine.buffer_state(k))
            save_checkpoint(engine.export_sb3(k, lr.model), lr.dir)

    while engine.num_timesteps < total:
        _stop_if_asked(engine, first, session_steps, checkpoint)
        engine.collect_step()
        t = engine.num_timesteps
        if t >= next_row:
            next_row += TD3_ROW_EVERY
            evaluating = t >= next_eval
            if evaluating:
                next_eval += run.eval_every
            for k, lr in enumerate(learners):
                lr.episodes += len(engine.episodes[k])
                row = _row(t, lr, [], successes=True)
                if evaluating:
                    model = engine.export_sb3(k, lr.model)
                    row["eval_return"], row["eval_success"] = evaluate(model, lr.spec.task, run.eval_episodes,
                                                                       seed=10_000 + lr.spec.seed * 100)
                _append(lr.dir / "progress.csv", None, row)
                lr.window.extend(engine.episodes[k])
                engine.episodes[k].clear()
            if mode == "lines":
                _report(name, t, total, session_start, session_steps, learners)
        else:
            for k, lr in enumerate(learners):
                lr.episodes += len(engine.episodes[k])
                lr.window.extend(engine.episodes[k])
                engine.episodes[k].clear()
        if t > engine.learning_starts:
            engine.train(engine.gradient_steps)
        if t >= next_ckpt and t < total:
            while next_ckpt <= t:
                next_ckpt += run.checkpoint_every
            checkpoint()
    _finish(engine, learners, REPLAY_STATE)


def _stop_if_asked(engine, first: CellSpec, session_steps: int, checkpoint) -> None:
    """On a stop request (signal, STOP): checkpoint every learner (if this session trained) and raise."""
    if STOP.is_set():
        if engine.num_timesteps > session_steps:
            checkpoint()
        raise Interrupted(f"{first.run_dir.parent}: batch stopped ({stop_reason() or 'on request'}) at "
                          f"{engine.num_timesteps} steps, every learner checkpointed; rerun to resume")


def _finish(engine, learners: list, *extra: str) -> None:
    """Each learner's model.zip and DONE; its checkpoints (and ``extra`` files) removed."""
    from mbb_suite.experiments.cellfiles import CHECKPOINT, PREVIOUS_CHECKPOINT, save_model

    for k, lr in enumerate(learners):
        model = engine.export_sb3(k, lr.model)
        save_model(model, lr.dir / "model.zip")
        write_text(lr.dir / "DONE", f"{model.num_timesteps}\n")
        for file in (CHECKPOINT, PREVIOUS_CHECKPOINT, *extra):
            (lr.dir / file).unlink(missing_ok=True)


def _at_rollout_start(engine, learners: list, run) -> None:
    """The SB3 callback's ``_on_rollout_start``: a policy snapshot after the asked iterations, a Rerun
    recording every ``replay_every`` iterations (iteration = updates done so far)."""
    from mbb_suite.experiments.cellfiles import save_model

    iteration = engine.num_timesteps // engine.n_steps
    for k, lr in enumerate(learners):
        if iteration in run.snapshot_iterations:
            path = lr.dir / "snapshots" / f"iter{iteration:03d}.zip"
            if not path.exists():
                path.parent.mkdir(exist_ok=True)
                save_model(engine.export_sb3(k, lr.model), path)
        if run.replay_every and iteration % run.replay_every == 0:
            _record(engine, k, lr, run, iteration)


def _record(engine, k: int, lr: "_Learner", run, iteration: int) -> None:
    from mbb_suite.experiments.cellfiles import recorder

    recorder(run.recorder)(engine.export_sb3(k, lr.model), lr.spec.task, lr.dir, iteration, run.replay_episodes,
                           seed=20_000 + lr.spec.seed * 100)


def _row(t: int, lr: _Learner, vm_updates: list, successes: bool = False) -> dict:
    """A progress row as the SB3 callback writes it (success = the goal event, SB3's ``is_success``; with
    ``successes``, the episodes' own ``is_success``, SB3's success buffer)."""
    infos = list(lr.window)
    flags = [bool(e.get("is_success")) for e in infos] if successes else [e.get("event") == "goal" for e in infos]
    return progress_row(t, lr.episodes, infos, flags, vm_updates, time.time() - lr.start)


def _append(path: Path, fields: list, row: dict) -> None:
    append_row(path, row)


def _report(name: str, t: int, total: int, start: float, steps0: int, learners: list) -> None:
    from mbb_suite.experiments.cellfiles import _duration

    elapsed = time.time() - start
    speed = (t - steps0) / elapsed if elapsed > 0 else math.nan   # per learner
    eta = (total - t) / speed if speed > 0 else math.nan
    returns = [np.mean([e["r"] for e in lr.window]) for lr in learners if lr.window]
    success = [np.mean([e.get("event") == "goal" for e in lr.window]) for lr in learners if lr.window]
    summary = (f"return {np.mean(returns):+.1f} [{np.min(returns):+.0f}, {np.max(returns):+.0f}]  "
               f"success {np.mean(success):.2f}" if returns else "no episode yet")
    print(f"{name}: {t}/{total} steps ({100 * t / total:.0f}%)  {speed * len(learners):.0f} steps/s "
          f"({len(learners)} learners)  {summary}  ETA {_duration(eta)}", flush=True)
