"""Rerun recordings of training runs: evaluation episodes every N iterations, with V^M, V^pi and A.

``mbb-suite train`` (``replay_every`` > 0) calls :func:`record_training_evaluation` at iterations
0, N, 2N, ...: it runs a few deterministic episodes of the current policy, stores them in
``RUN/replay/iterNNN.npz`` and rewrites ``RUN/replay.rrd`` from every stored evaluation (atomic,
so a killed run keeps a valid file and a resumed one continues it). ``mbb-suite replay --run RUN``
re-renders the trained policy the same way into ``RUN/replay_final.rrd`` (or ``--out``).

Besides the layout of :mod:`mbb_suite.viz.rerun` every frame t < T carries
``values/vm`` (V^M(s_t), when the run has one, or the task's default VI V^M for a baseline run),
``values/vpi`` (the learned V^pi of a baseline run, the ghost V^pi of an MBB run) and ``advantage``
(the run's own GAE(lambda) advantage A_t along the episode: G_t^lambda minus its baseline), and
everything is also on an ``iteration`` timeline. The blueprint shows the 3-D arena beside these series.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from mbb_suite import envs, task as task_lib
from mbb_suite.io.atomic import atomic_path
from mbb_suite.experiments.episodes import EpisodeRecord, run_episode
from mbb_suite.viz.rerun import write_recording

_ARRAYS = ("states", "ray_origins", "ray_directions", "ray_distances", "actions", "rewards")


class _Recorder:
    """Deterministic policy of an SB3 model that remembers the observations it acted on."""

    def __init__(self, model):
        self.model, self.obs = model, []

    def __call__(self, obs):
        self.obs.append(np.array(obs, dtype=np.float32))
        return self.model.predict(obs, deterministic=True)[0]


def _series(model, vm_module, obs: np.ndarray, rewards: np.ndarray) -> dict[str, np.ndarray]:
    from mbb_suite.rl.ppo import gae

    frames = len(rewards) + 1
    x = torch.as_tensor(obs)
    with torch.no_grad():
        vm = vm_module(x).numpy().ravel() if vm_module is not None else None
        v_pi = model.v_pi(x) if hasattr(model, "v_pi") else None
        v_pi = v_pi.numpy().ravel() if v_pi is not None else None
    out = {}
    pad = lambda v: np.append(v, np.nan)   # noqa: E731  (no value at the terminal frame)
    if vm is not None:
        out["values/vm"] = pad(vm)
    if v_pi is not None:
        out["values/vpi"] = pad(v_pi)
    baseline = vm if getattr(model, "variant", "baseline") != "baseline" else v_pi
    if baseline is not None:
        lam = getattr(model, "gae_lambda", 1.0)
        adv = gae(rewards[:, None], baseline[:, None], np.zeros((len(rewards), 1)), np.zeros(1), np.ones(1),
                  model.gamma, lam)
        out["advantage"] = pad(adv.ravel())
    assert all(len(v) == frames for v in out.values())
    return out


def evaluation_episodes(model, task: task_lib.Task, episodes: int, seed: int, iteration: int | None = None
                        ) -> list[EpisodeRecord]:
    """``episodes`` deterministic episodes of ``model`` with V^M / V^pi / advantage series."""
    from mbb_suite.rl.common import model_vm

    vm_module = model_vm(model, task)
    env = envs.make(task)
    records = []
    try:
        for k in range(episodes):
            policy = _Recorder(model)
            ep = run_episode(env, policy, seed=seed + k, index=k)
            ep.scalars = _series(model, vm_module, np.stack(policy.obs), ep.rewards)
            ep.iteration = iteration
            records.append(ep)
    finally:
        env.close()
    return records


def _save(path: Path, records: list[EpisodeRecord]) -> None:
    data = {}
    for k, ep in enumerate(records):
        for name in _ARRAYS:
            data[f"{k}/{name}"] = getattr(ep, name)
        data[f"{k}/events"] = np.array(ep.events)
        data[f"{k}/meta"] = np.array([ep.index, -1 if ep.seed is None else ep.seed,
                                      -1 if ep.iteration is None else ep.iteration])
        for name, series in (ep.scalars or {}).items():
            data[f"{k}/scalar/{name}"] = series
    with atomic_path(path) as tmp, tmp.open("wb") as fh:
        np.savez(fh, count=len(records), **data)


def _load(path: Path) -> list[EpisodeRecord]:
    with np.load(path) as z:
        records = []
        for k in range(int(z["count"])):
            index, seed, iteration = (int(v) for v in z[f"{k}/meta"])
            prefix = f"{k}/scalar/"
            records.append(EpisodeRecord(index=index, seed=seed, **{n: z[f"{k}/{n}"] for n in _ARRAYS},
                                         events=[str(e) for e in z[f"{k}/events"]],
                                         scalars={n[len(prefix):]: z[n] for n in z.files if n.startswith(prefix)},
                                         iteration=iteration))
    return records


def write_training_recording(run_dir: "str | Path", task: task_lib.Task, out: "str | Path | None" = None) -> Path:
    """(Re)write ``RUN/replay.rrd`` from every ``RUN/replay/iterNNN.npz``; episodes are renumbered in order."""
    run_dir = Path(run_dir)
    records = [ep for path in sorted((run_dir / "replay").glob("iter*.npz")) for ep in _load(path)]
    for k, ep in enumerate(records):
        ep.index = k
    env = envs.make(task)
    try:
        return write_recording(env, records, out or run_dir / "replay.rrd",
                               name=f"{task.name}: {run_dir.parent.name}/{run_dir.name} during training")
    finally:
        env.close()


def record_training_evaluation(model, task: task_lib.Task, run_dir: "str | Path", iteration: int, episodes: int,
                               seed: int) -> Path:
    """Evaluate the current policy, store the episodes of ``iteration`` and rewrite ``RUN/replay.rrd``."""
    run_dir = Path(run_dir)
    (run_dir / "replay").mkdir(parents=True, exist_ok=True)
    _save(run_dir / "replay" / f"iter{iteration:03d}.npz",
          evaluation_episodes(model, task, episodes, seed, iteration))
    return write_training_recording(run_dir, task)


def recorded_task(config: dict, run_dir: "str | Path") -> "task_lib.Task":
    """The task a run trained on, from its ``config.json``: the resolved TOML it recorded (its ``--set``
    overrides applied; the task file may have moved or changed since), else (older runs) the task file
    with the recorded overrides. Refused (``TaskError``) when it is not the recorded task (hash)."""
    if config.get("task_toml"):
        task = task_lib.load(config["task_toml"])
    else:
        task = task_lib.load(config["task_file"], config.get("task_overrides", ()))
    if config.get("task_hash") and task.hash != config["task_hash"]:
        raise task_lib.TaskError(f"{run_dir}: config.json field 'task_hash': the task read back "
                                 f"({config['task_file']}) is not the one the run trained on")
    return task


def replay_run(run_dir: "str | Path", episodes: int = 3, seed: int = 0, out: "str | Path | None" = None,
               best_of: int = 0) -> dict:
    """Re-render a trained run (``model.zip``, else its checkpoint) with its values into an ``.rrd``:
    ``episodes`` deterministic evaluation episodes from ``seed`` on; ``best_of=N``: only the episode of
    highest return among N (the recording's name says so)."""
    from mbb_suite.experiments.policies import ModelPolicy

    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    if not config_path.exists():
        raise FileNotFoundError(f"{run_dir}: not a training run (no config.json)")
    config = json.loads(config_path.read_text())
    task = recorded_task(config, run_dir)
    model_path = run_dir / "model.zip" if (run_dir / "model.zip").exists() else run_dir / "checkpoint.zip"
    model = ModelPolicy(model_path).model
    records = evaluation_episodes(model, task, max(episodes, best_of), seed)
    chosen = ""
    if best_of:
        records = [max(records, key=lambda ep: ep.total_reward)]
        chosen = f", the best of {best_of} evaluation episodes"
    env = envs.make(task)
    try:
        path = write_recording(env, records, out or run_dir / "replay_final.rrd",
                               name=f"{task.name}: {run_dir.parent.name}/{run_dir.name} ({model_path.name}{chosen})")
    finally:
        env.close()
    return {"path": str(path), "model": str(model_path), "chosen": chosen.lstrip(", "),
            "events": [ep.outcome for ep in records],
            "returns": [ep.total_reward for ep in records], "steps": [ep.steps for ep in records],
            "series": sorted(records[0].scalars) if records else []}
