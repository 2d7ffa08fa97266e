"""``mbb-suite train``: one training run (a *cell*) of PPO/TD3 with or without V^M, resumable.

The cell's configuration, hyper-parameters, V^M and SB3 model are :mod:`mbb_suite.experiments.cell`
(re-exported here); this module trains it: progress rows, evaluations, checkpoints, resuming.

A cell writes ``DIR/<task>/<algo>-<variant>-lam<lambda>/seed<k>/``:

* ``config.json``   everything needed to rerun it (hyper-parameters, task hash, V^M path and sha256);
* ``progress.csv``  one row per PPO iteration (1024 steps) / TD3 1000 steps: timesteps, episodes,
                    mean return and success rate of the last 100 episodes, V^M-update flag, and every
                    ``eval_every`` steps the deterministic evaluation return and success rate;
* ``checkpoint.zip`` the model every ``checkpoint_every`` steps (atomic), ``model.zip`` at the end;
* ``DONE``          the completion marker: a finished cell is never redone or overwritten.

Killed mid-run, the same command resumes from ``checkpoint.zip`` (progress rows after it are dropped;
the env restarts a fresh episode there, so a resumed run is not bit-identical to an uninterrupted one).

Reliability:

* every argument is checked when the :class:`RunConfig` is made (``--lam must be in [0, 1], got 1.5``),
  so the command line, sweeps and the Python API refuse the same things (:class:`UserError`);
* SIGINT/SIGTERM stop a cell cleanly: it saves a checkpoint at the last completed PPO iteration and
  raises :class:`~mbb_suite.io.signals.Interrupted`; a second signal stops at once;
* a cell is locked while a process trains it (``lock``: pid and host of the holder); a second
  process refuses, naming the holder; the lock of a dead process is taken over;
* resuming refuses a changed task (``task_hash`` of ``config.json``) or V^M artifact (``vm.sha256``);
* the previous checkpoint is kept as ``checkpoint.prev.zip`` until the new one is completely on disk;
  an unreadable ``checkpoint.zip`` falls back to it (the run says which one it resumed from);
* ``wall_time`` accumulates over resumes; SB3 writes no logger folder (``$TMPDIR/SB3-*``) and MuJoCo
  no ``MUJOCO_LOG.TXT``;
* progress: a live bar on a terminal, else one line per progress row (steps, steps/s, mean return,
  success, ETA).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from tqdm import tqdm

import mbb_suite
from mbb_suite import envs, task as task_lib  # noqa: F401  (runner.envs, runner.task_lib: tests, scripts)
from mbb_suite.io.atomic import write_text
from mbb_suite.io.checks import UserError
from mbb_suite.io.console import quiet_mujoco_log
from mbb_suite.io.locks import FileLock
from mbb_suite.io.signals import STOP, Interrupted, stop_on_signals, stop_reason
# The cell's request, its resolution and its model (re-exported: ``runner.RunConfig``, ``runner.resolve``, ...).
from mbb_suite.experiments.cell import (CellSpec, RunConfig, _policy_kwargs, build_model, changed_since,  # noqa: F401
                                        check_cell, check_resume, make_env, parse_options, resolve)
from mbb_suite.experiments.cellfiles import (CHECKPOINT, PREVIOUS_CHECKPOINT, PROGRESS_FIELDS,  # noqa: F401
                                             PROGRESS_MODES, RECORDERS, _duration, _progress_mode,
                                             _truncate_progress, append_row, evaluate, load_checkpoint,
                                             progress_row, recorder,
                                             save_checkpoint, save_model)
from mbb_suite.rl import MBBPPO, MBBTD3
from mbb_suite.rl.common import model_vm  # noqa: F401  (the V^M of a trained model)
from mbb_suite.experiments.spec import recorded_identity


class _Progress(BaseCallback):
    """Writes progress rows, runs evaluations and checkpoints, reports progress and stops on :data:`STOP`.

    ``mode``: ``bar`` (a live tqdm bar: steps, steps/s, ETA, mean return, success), ``lines`` (one
    plain line per progress row, for logs) or ``none``."""

    def __init__(self, spec: CellSpec, row_every: int, episodes: int = 0, wall_time: float = 0.0,
                 mode: str = "bar"):
        super().__init__()
        self.episodes = episodes
        self.spec, self.cfg, self.dir, self.task = spec, spec.run, spec.run_dir, spec.task
        self.row_every, self.total = row_every, spec.total_timesteps
        self.next_row = self.next_eval = self.next_ckpt = 0
        self.mode, self.bar = mode, None
        self.start = time.time() - wall_time   # wall_time accumulates over resumes
        self.session_start, self.session_steps = time.time(), 0
        self.stopped = False
        self.in_rollout, self.rollout_start, self.last_checkpoint = False, 0, -1

    @property
    def name(self) -> str:
        return self.spec.name

    def _on_training_start(self):
        t = self.model.num_timesteps
        self.session_steps = t
        self.last_checkpoint = max(self.last_checkpoint, t)
        self.next_row = (t // self.row_every + 1) * self.row_every
        self.next_eval = (t // self.cfg.eval_every + 1) * self.cfg.eval_every
        self.next_ckpt = (t // self.cfg.checkpoint_every + 1) * self.cfg.checkpoint_every
        if self.mode == "bar":
            self.bar = tqdm(total=self.total, initial=t, desc=self.name, unit="step", leave=False, dynamic_ncols=True)

    def _on_step(self) -> bool:
        if STOP.is_set():
            self.stopped = True
            return False
        t = self.model.num_timesteps
        self.episodes += int(np.sum(self.locals["dones"]))
        if self.bar is not None:
            self.bar.update(t - self.bar.n)
        if t >= self.next_row:
            self.next_row += self.row_every
            self._write_row(t)
        if self.cfg.algo != "ppo" and t >= self.next_ckpt:   # PPO: after the update (_on_rollout_start)
            self._periodic_checkpoint(t)
        return True

    def _periodic_checkpoint(self, t: int) -> None:
        while self.next_ckpt <= t:
            self.next_ckpt += self.cfg.checkpoint_every
        self.checkpoint()

    def _write_row(self, t: int) -> None:
        row = progress_row(t, self.episodes, list(self.model.ep_info_buffer), list(self.model.ep_success_buffer),
                           getattr(self.model, "vm_updates", None), time.time() - self.start)
        if t >= self.next_eval:
            self.next_eval += self.cfg.eval_every
            row["eval_return"], row["eval_success"] = evaluate(self.model, self.task, self.cfg.eval_episodes,
                                                               seed=10_000 + self.cfg.seed * 100)
        append_row(self.dir / "progress.csv", row)
        self._report(t, row)

    def _report(self, t: int, row: dict) -> None:
        if self.bar is not None:
            self.bar.set_postfix(ret=f"{row['mean_return']:.0f}", succ=f"{row['success_rate']:.2f}")
        elif self.mode == "lines":
            elapsed = time.time() - self.session_start
            speed = (t - self.session_steps) / elapsed if elapsed > 0 else math.nan
            eta = (self.total - t) / speed if speed > 0 else math.nan
            evaluation = (f"  eval {float(row['eval_return']):+.1f} ({float(row['eval_success']):.2f})"
                          if row["eval_return"] != "" else "")
            print(f"{self.name}: {t}/{self.total} steps ({100 * t / self.total:.0f}%)  {speed:.0f} steps/s  "
                  f"return {row['mean_return']:+.1f}  success {row['success_rate']:.2f}{evaluation}  "
                  f"ETA {_duration(eta)}", flush=True)

    def checkpoint(self) -> None:
        save_checkpoint(self.model, self.dir)
        self.last_checkpoint = self.model.num_timesteps

    def resume_point(self) -> int | None:
        """Steps at which a stopped or interrupted run can be saved consistently, or None.

        PPO: the start of the rollout being collected (the policy is still the one of that step; the
        partial rollout is dropped); none while an update runs. TD3: the current step (its replay
        buffer is never checkpointed)."""
        if not self.in_rollout or self.model is None:
            return None
        return self.rollout_start if self.cfg.algo == "ppo" else self.model.num_timesteps

    def save_resume_point(self) -> int | None:
        """Checkpoint at :meth:`resume_point` if that is newer than the last checkpoint; returns the
        steps of the newest checkpoint (None if there is none)."""
        t = self.resume_point()
        if t is not None and t > self.last_checkpoint:
            now = self.model.num_timesteps
            self.model.num_timesteps = t
            try:
                save_checkpoint(self.model, self.dir)
            finally:
                self.model.num_timesteps = now
            self.last_checkpoint = t
        return self.last_checkpoint if self.last_checkpoint > 0 else None

    def _record(self, iteration: int) -> None:
        recorder(self.cfg.recorder)(self.model, self.task, self.dir, iteration, self.cfg.replay_episodes,
                                    seed=20_000 + self.cfg.seed * 100)

    def _on_rollout_start(self) -> None:
        self.in_rollout, self.rollout_start = True, self.model.num_timesteps
        if self.cfg.algo != "ppo":
            return
        if self.model.num_timesteps >= self.next_ckpt:   # the policy has been updated with every step so far
            self._periodic_checkpoint(self.model.num_timesteps)
        iteration = self.model.num_timesteps // self.model.n_steps   # updates done so far
        if iteration in self.cfg.snapshot_iterations:
            path = self.dir / "snapshots" / f"iter{iteration:03d}.zip"
            if not path.exists():
                path.parent.mkdir(exist_ok=True)
                save_model(self.model, path)
        if self.cfg.replay_every and iteration % self.cfg.replay_every == 0:
            self._record(iteration)

    def _on_rollout_end(self) -> None:
        self.in_rollout = False

    def _on_training_end(self):
        if self.bar is not None:
            self.bar.close()
        if self.stopped:
            return
        if self.cfg.algo == "ppo" and self.cfg.replay_every:   # the trained policy closes the recording
            iteration = self.model.num_timesteps // self.model.n_steps
            if not (self.dir / "replay" / f"iter{iteration:03d}.npz").exists():
                self._record(iteration)


def _quiet_logger() -> Logger:
    """An SB3 logger with no outputs: SB3's default one makes a ``$TMPDIR/SB3-<date>`` folder per run."""
    return Logger(folder=None, output_formats=[])


def train(cfg: "RunConfig | CellSpec", progress: "str | bool | None" = None) -> Path:
    """Run (or resume, or skip if finished) one cell; returns its directory.

    ``cfg``: a :class:`RunConfig` (resolved here, once) or a :class:`CellSpec`. ``progress``: ``"bar"``,
    ``"lines"`` (one line per progress row), ``"none"``; default: a bar when stdout is a terminal, else
    lines. Raises :class:`UserError` for a cell it cannot run as asked (budget, task or V^M changed,
    locked by another process, no readable checkpoint) and :class:`Interrupted` when a signal stopped
    it (after saving a checkpoint)."""
    return run_cell(cfg, progress)[0]


def run_cell(cfg: "RunConfig | CellSpec", progress: "str | bool | None" = None) -> "tuple[Path, bool]":
    """:func:`train`, also saying whether this call trained (``False``: the cell had finished earlier and
    was reused; a line says which folder and identity)."""
    spec = cfg if isinstance(cfg, CellSpec) else resolve(cfg)
    run = spec.run
    if run.gradient_probe and (run.algo != "ppo" or run.variant == "baseline"):
        raise UserError("gradient_probe needs a PPO MBB variant (it compares V^M and ghost V^pi advantages)")
    if spec.engine == "batched":   # a batch of one (mbb_suite.experiments.batched trains many)
        from mbb_suite.experiments.batched import train_batch

        return train_batch([spec], progress)[0]
    mode = _progress_mode(progress)
    torch.set_num_threads(1)
    quiet_mujoco_log()
    run_dir = spec.run_dir
    check_cell(spec)
    if (run_dir / "DONE").exists():
        _report_reused(spec, changed_since(spec))
        return run_dir, False
    if STOP.is_set():
        raise Interrupted(f"{run_dir}: not started ({stop_reason()})")
    run_dir.mkdir(parents=True, exist_ok=True)
    with FileLock(run_dir / "lock", what=str(run_dir)) as lock, stop_on_signals():
        if lock.taken_over:
            print(f"{run_dir}: took over the stale lock of {FileLock.describe(lock.taken_over)}", flush=True)
        if (run_dir / "DONE").exists():   # finished by the process that held the lock before us
            _report_reused(spec, "")
            return run_dir, False
        return _train_locked(spec, mode), True


def _report_reused(spec: CellSpec, note: str) -> None:
    print(f"{spec.run_dir}: finished earlier, skipped: reused that cell (identity "
          f"{recorded_identity(spec.run_dir) or '?'}), nothing trained{note}", flush=True)


def _train_locked(spec: CellSpec, mode: str) -> Path:
    run_dir = spec.run_dir
    env = make_env(spec)
    algo_cls = MBBPPO if spec.algo == "ppo" else MBBTD3
    episodes, wall_time = 0, 0.0
    if any((run_dir / name).exists() for name in (CHECKPOINT, PREVIOUS_CHECKPOINT)):
        check_resume(spec)
    model, source = load_checkpoint(algo_cls, run_dir, env)
    if model is not None:
        episodes, wall_time = _truncate_progress(run_dir / "progress.csv", model.num_timesteps)
        print(f"{run_dir}: resuming at {model.num_timesteps} steps from {source}", flush=True)
    else:
        (run_dir / "progress.csv").unlink(missing_ok=True)
        model = build_model(spec, env)
    model.set_logger(_quiet_logger())
    config = {**spec.to_config(),
              "versions": {"mbb_suite": mbb_suite.__version__, "torch": torch.__version__,
                           "stable_baselines3": __import__("stable_baselines3").__version__}}
    write_text(run_dir / "config.json", json.dumps(config, indent=2, default=str))
    row_every = model.n_steps if spec.algo == "ppo" else 1000
    callback = _Progress(spec, row_every, episodes, wall_time, mode)
    if spec.run.gradient_probe:
        from mbb_suite.rl.gradients import GradientProbe

        model.batch_hooks = [GradientProbe(run_dir / "probe")]
    try:
        model.learn(total_timesteps=max(0, spec.total_timesteps - model.num_timesteps), callback=callback,
                    reset_num_timesteps=False)
    except KeyboardInterrupt:   # Ctrl-C without our handlers, a second signal, a cancelled Ray task
        callback.save_resume_point()
        raise
    if callback.stopped:
        saved = callback.save_resume_point()
        where = f"checkpoint at {saved} steps" if saved else "no checkpoint yet"
        raise Interrupted(f"{run_dir}: stopped ({stop_reason() or 'on request'}), {where}; "
                          f"rerun the same command to resume")
    save_model(model, run_dir / "model.zip")
    write_text(run_dir / "DONE", f"{model.num_timesteps}\n")
    for name in (CHECKPOINT, PREVIOUS_CHECKPOINT):
        (run_dir / name).unlink(missing_ok=True)
    return run_dir


def add_train_parser(subparsers) -> None:
    p = subparsers.add_parser("train", help="train PPO/TD3 with or without V^M (one resumable cell)")
    p.add_argument("--task", required=True, help="task name or path to a .toml")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a task-file setting (repeatable), e.g. --set robot.mass=1.25")
    p.add_argument("--algo", choices=["ppo", "td3"], default="ppo")
    p.add_argument("--variant", default="baseline",
                   help="baseline | vi-fixed | vi-update | mpc-fixed | mpc-update (TD3: baseline | vi-fixed | mpc-fixed)")
    p.add_argument("--lam", type=float, default=1.0, help="GAE lambda (PPO)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", help="several seeds, e.g. 0-4 or 0,2,5 (with --engine batched: one batch)")
    p.add_argument("--engine", choices=["sb3", "batched"], default="sb3",
                   help="sb3 (the reference implementation, default) | batched (N seeds in one process, PPO)")
    p.add_argument("--timesteps", type=int, help="default: n_timesteps of baselines/<algo>.yml (300K)")
    p.add_argument("--out", default="results")
    p.add_argument("--vm", help="V^M artifact for an MBB variant. Default: under --protocol paper the reference's "
                   "recovered V^M where one exists (the car's VI network); otherwise the artifact whose value hash "
                   "and gamma match the task, looked up in the user data folder first, then baselines/ "
                   "(mbb_suite.value.default_artifact). Another artifact trains another cell (folder suffix "
                   "-vm<hash>)")
    p.add_argument("--eval-every", type=int, default=10240)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--protocol", default="fair", help="training machinery: fair (equal for every arm, default) | "
                   "paper (the reference code's; docs/design.md)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="flip one protocol option (repeatable), e.g. --option kl_stop=0.5 --option forced_reset=true")
    p.set_defaults(func=_run_train)


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,2,5"`` -> [0, 2, 5]; ranges and lists combine (``"0-2,7"``)."""
    seeds = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            seeds += list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
        except ValueError:
            raise UserError(f"--seeds {text!r}: expected seeds like 0-4 or 0,2,5") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise UserError(f"--seeds {text!r}: expected distinct seeds >= 0, e.g. 0-4")
    return seeds


def _run_train(args) -> int:
    seeds = parse_seeds(args.seeds) if args.seeds else [args.seed]
    cfgs = [RunConfig(task=args.task, task_set=tuple(args.set), algo=args.algo, variant=args.variant, lam=args.lam,
                      seed=seed, timesteps=args.timesteps, out=args.out, vm=args.vm, eval_every=args.eval_every,
                      eval_episodes=args.eval_episodes, protocol=args.protocol,
                      protocol_options=parse_options(args.option), engine=args.engine) for seed in seeds]
    specs = [resolve(cfg) for cfg in cfgs]
    if args.engine == "batched":
        from mbb_suite.experiments.batched import train_batch

        done = train_batch(specs)
    else:
        done = [run_cell(spec) for spec in specs]
    for run_dir, trained in done:
        if trained:
            print(f"wrote {run_dir}  (model.zip, progress.csv, config.json)")
    return 0
