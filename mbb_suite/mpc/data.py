"""The MPC value dataset (docs/methods.md, "MPC expert"): solve problem (15) from sampled starts, label every state
with its discounted sparse return, render the rays there, save one ``.npz``.

``mbb-suite mpc --task car --n 400 --seed 0 --gamma 0.998 --workers 2`` writes ``<data>/mpc_car.npz``,
``<data>`` being ``$MBB_DATA`` if set, else ``./data``; an existing file in the shipped ``baselines/``
is only replaced with ``--out`` there and ``--force`` (:func:`add_mpc_parser`; Python:
:func:`generate`). The metadata records ``payload_sha256`` of the arrays (:func:`save_dataset`).
Pipeline, per start ``i`` (all starts are drawn
up front from ``seed``, so the dataset does not depend on the worker count or the chunking):

1. :func:`sample_starts` -- ``n`` starts uniform in the task's free space where the MPC can start
   (see there), or ``region="start"``: the env's start box;
2. cold solve of problem (15) (:class:`MPCSolver`, heuristic guess then the task's
   ``guess_alternatives``); every failure is kept with IPOPT's status and every attempt's status;
3. :func:`label_trajectory` -- D5 events along the planned states ``s_0..s_H``, truncation after the
   first terminal state, ``V_j = r_j`` (terminal or last) else ``r_j + gamma V_{j+1}``;
4. the rays of every kept state, rendered in the MuJoCo scene with the robot teleported there
   (``env.reset(options={"state": s})``, no stepping; :func:`mbb_suite.envs.observations.render_observations`).
   States the scene finds in contact are dropped from ``observations`` and *recorded*
   (``dropped_trajectory`` / ``dropped_step``, ``metadata.counts.rays_dropped``).

Starts go in fixed chunks of ``chunk_size`` by index to a spawn process pool (one cached solver per
worker); each finished chunk is written atomically to ``<out>.parts/`` and a rerun skips finished
chunks (resume after a kill). The final ``.npz`` is assembled atomically, then the parts are removed.
SIGINT/SIGTERM stop the run cleanly: no new chunk starts, running ones stop at their next start,
finished chunks are kept and :class:`~mbb_suite.io.signals.Interrupted` is raised (``mbb-suite mpc`` exits
130; the same command resumes). Workers exit when the parent process dies (even ``kill -9``).

Dataset (``.npz``, read by :func:`mbb_suite.value.fit.mpc_dataset`), per start (``N = n``):
``starts (N, n_s)``, ``states (N, H+1, n_s)``, ``actions (N, H, 2)`` (physical units),
``statuses (N,)`` (IPOPT return status), ``attempts (N,)`` (status of every cold start tried, ``|``
separated), ``success (N,)``, ``included (N,)`` (its rows are in ``observations``), ``events (N,)``
(event ending the truncated trajectory, ``none`` if it never ends), ``lengths (N,)`` (rows after
truncation), ``solve_times``, ``iterations``, ``costs``, ``max_violation``; per row (``R``):
``observations (R, obs_dim)`` float32 ``[state, rays]``, ``labels (R,)``, ``trajectory (R,)`` (start
index), ``step (R,)`` (the state is ``states[trajectory, step]``); plus ``task``, ``task_hash``,
``dt``, ``horizon``, ``seed`` and ``metadata`` (JSON: task, task_hash, gamma, dt, horizon, n, seed,
solver settings, counts, version, source ``"mpc"``).

By default (``feasible_only=True``) only successful solves contribute rows; ``--no-feasible-only``
labels and includes the failed solves' trajectories too (the paper kept feasible and/or infeasible
ones, docs/methods.md). Either way every start's status is in the file.

Where the steps live: 1-2 in :mod:`mbb_suite.mpc.starts`, 3 in :mod:`mbb_suite.mpc.labels`; this module
runs the pipeline (chunks, pool, resume, assembly), writes the file and holds the CLI.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import time
from collections import Counter
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from mbb_suite import task as task_lib
from mbb_suite.io.atomic import atomic_path
from mbb_suite.io.checks import check_int, check_number
from mbb_suite.io.signals import (STOP, Interrupted, exit_if_orphaned, init_worker_process, stop_on_signals,
                                  stop_reason, worker_job)
from mbb_suite.mpc.config import MPCConfig
from mbb_suite.mpc.labels import GOAL_TOLERANCE, label_trajectory, state_events  # noqa: F401
from mbb_suite.mpc.starts import _sampling_box, sample_starts, solve_starts  # noqa: F401

__all__ = ["sample_starts", "solve_starts", "state_events", "label_trajectory", "generate", "save_dataset",
           "add_mpc_parser", "run_mpc", "GOAL_TOLERANCE"]

PART_FORMAT = "mbb-suite/mpc-parts/1"


# --- one chunk of starts (runs in a worker process) -----------------------------------------------
_WORKER: dict = {}


def _init_worker(task_source: str, task_hash: str, parent_pid: int | None = None, stop_event=None) -> None:
    """Load the task in this process; in a pool worker (``parent_pid``) also stop on the parent's
    ``stop_event`` or a signal and die with the parent (:func:`mbb_suite.io.signals.init_worker_process`)."""
    if parent_pid is not None:
        init_worker_process(parent_pid, stop_event)
    import mbb_suite  # noqa: F401  (MUJOCO_GL, env registration)

    task = task_lib.load(task_source)      # the resolved task (extends and overrides applied)
    if task.hash != task_hash:
        raise RuntimeError(f"the task changed while the MPC dataset was being generated")
    _WORKER.clear()
    _WORKER["task"] = task


def _solve_chunk_in_worker(index: np.ndarray, starts: np.ndarray, gamma: float) -> dict:
    """:func:`_solve_chunk` as a pool job: a worker whose parent died exits when the chunk stops."""
    with worker_job():
        return _solve_chunk(index, starts, gamma)


def _solve_chunk(index: np.ndarray, starts: np.ndarray, gamma: float) -> dict:
    """Solve, label and render the starts ``index`` of the dataset; returns the part's arrays."""
    from mbb_suite.mpc.policy import get_solver
    from mbb_suite.envs.observations import render_observations

    task = _WORKER["task"]
    solver = get_solver(task)
    results = []
    for s0 in starts:
        if STOP.is_set():   # a signal or the parent's stop: this chunk is dropped, a rerun redoes it
            exit_if_orphaned()
            raise Interrupted(f"chunk of starts {int(index[0])}..{int(index[-1])} stopped ({stop_reason()})")
        results.append(solver.solve(s0))
    rows_traj, rows_step, rows_label, rows_state, events, lengths = [], [], [], [], [], []
    for i, r in zip(index, results):
        labels, ev = label_trajectory(task, r.states, gamma)
        rows_traj.append(np.full(len(labels), i))
        rows_step.append(np.arange(len(labels)))
        rows_label.append(labels)
        rows_state.append(r.states[:len(labels)])
        events.append(ev[-1])
        lengths.append(len(labels))
    row_states = np.concatenate(rows_state)
    obs_kept, kept = render_observations(task, row_states, progress=False)
    rendered = np.zeros(len(row_states), dtype=bool)
    rendered[kept] = True
    obs = np.full((len(row_states), task.obs_dim), np.nan, dtype=np.float32)
    obs[kept] = obs_kept
    return dict(
        index=np.asarray(index, dtype=int), starts=np.asarray(starts, dtype=float),
        states=np.stack([r.states for r in results]), actions=np.stack([r.actions for r in results]),
        statuses=np.array([r.status for r in results], dtype=str),
        attempts=np.array(["|".join(r.attempts) for r in results], dtype=str),
        success=np.array([r.success for r in results], dtype=bool),
        solve_times=np.array([r.solve_time for r in results], dtype=float),
        iterations=np.array([r.iterations for r in results], dtype=int),
        costs=np.array([r.cost for r in results], dtype=float),
        max_violation=np.array([r.max_violation for r in results], dtype=float),
        events=np.array(events, dtype=str), lengths=np.array(lengths, dtype=int),
        row_trajectory=np.concatenate(rows_traj).astype(int), row_step=np.concatenate(rows_step).astype(int),
        row_labels=np.concatenate(rows_label), row_observations=obs, row_rendered=rendered,
    )


# --- driver ---------------------------------------------------------------------------------------
def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def _solver_settings(task: task_lib.Task) -> dict:
    raw = {k: v for k, v in task.extra.get("mpc", {}).items() if k != "policy"}
    return _jsonable(dict(raw, nlp="CasADi + IPOPT (MUMPS), cold start: heuristic guess then guess_alternatives",
                          goal_tolerance_labels=GOAL_TOLERANCE))


@contextmanager
def _single_threaded_children():
    """Workers each get one BLAS/OpenMP thread (the pool already uses every core)."""
    keys = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    old = {k: os.environ.get(k) for k in keys}
    for k in keys:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def save_dataset(path: "str | Path", arrays: dict, metadata: dict) -> Path:
    """Write ``arrays`` plus the JSON ``metadata`` to ``path`` (``.npz``) atomically; the metadata gets
    ``payload_sha256`` of the arrays (:func:`mbb_suite.vi.npz_sha256`)."""
    from mbb_suite.vi import CHECKSUM_KEY, npz_sha256

    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    metadata = dict(_jsonable(metadata), **{CHECKSUM_KEY: npz_sha256(arrays)})
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays, metadata=np.array(json.dumps(metadata, sort_keys=True)))
    return Path(path)


def _parts_dir(out: Path) -> Path:
    return out.with_name(out.name + ".parts")


def _run_pool(task, chunks, starts, gamma, pending, workers, write_part, bar) -> None:
    """The pending chunks on a spawn pool whose workers stop on a signal or on this process's stop
    (a shared event) and die with it; a stop cancels the queued chunks and keeps the finished ones."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    context = multiprocessing.get_context("spawn")
    stop_event = context.Event()
    with _single_threaded_children():
        pool = ProcessPoolExecutor(max_workers=min(workers, len(pending)), mp_context=context,
                                   initializer=_init_worker,
                                   initargs=(task.source, task.hash, os.getpid(), stop_event))
        try:
            futures = {pool.submit(_solve_chunk_in_worker, chunks[k], starts[chunks[k]], gamma): k for k in pending}
            waiting = set(futures)
            while waiting:
                if STOP.is_set() and not stop_event.is_set():
                    stop_event.set()
                    for fut in waiting:
                        fut.cancel()
                done, waiting = wait(waiting, timeout=0.5, return_when=FIRST_COMPLETED)
                for fut in done:
                    if fut.cancelled():
                        continue
                    error = fut.exception()
                    if isinstance(error, Interrupted) and STOP.is_set():
                        continue
                    if error is not None:
                        raise error
                    k = futures[fut]
                    write_part(k, fut.result())
                    bar.update(len(chunks[k]))
        except BaseException:
            stop_event.set()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


def generate(task: "str | task_lib.Task", out: "str | Path", n: int | None = None, *, seed: int = 0,
             starts: np.ndarray | None = None, gamma: float = 0.998, workers: int | None = None,
             chunk_size: int = 10, feasible_only: bool = True, region: str = "free", progress: bool = True,
             max_chunks: int | None = None) -> Path | None:
    """Build the labelled MPC dataset at ``out`` (see the module docstring) and return its path.

    ``starts`` overrides the sampled starts (``n`` is then their number). ``workers`` (default: all
    cores) processes solve chunks of ``chunk_size`` starts; ``workers=1`` runs in this process.
    Finished chunks live in ``<out>.parts/`` until the dataset is assembled; a rerun with the same
    settings resumes from them (different settings raise ``ValueError``). ``max_chunks`` stops after
    that many new chunks without assembling (returns ``None``): an interruption, for tests.
    """
    task = task_lib.load(task)
    out = Path(out)
    t0 = time.perf_counter()
    check_int("workers", workers, 1, optional=True)
    check_number("gamma", gamma, 0.0, 1.0, low_open=True)
    if starts is None:
        if n is None or n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        starts = sample_starts(task, n, seed, region)
        start_source = region
    else:
        starts = np.asarray(starts, dtype=float).reshape(-1, task.state_dim)
        start_source = "explicit"
    n = len(starts)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    workers = int(workers or os.cpu_count() or 1)
    config = MPCConfig.from_task(task)
    settings = _solver_settings(task)
    manifest = {"format": PART_FORMAT, "task": task.name, "task_path": str(task.path), "value_hash": task.value_hash,
                "n": n, "seed": seed, "starts": start_source, "gamma": float(gamma), "chunk_size": chunk_size,
                "solver": settings}
    parts = _parts_dir(out)
    parts.mkdir(parents=True, exist_ok=True)
    manifest_path = parts / "manifest.json"
    if manifest_path.is_file():
        old = json.loads(manifest_path.read_text())
        for key in manifest:
            if old.get(key) != manifest[key]:
                raise ValueError(f"{parts}: field '{key}': the unfinished run there has {old.get(key)!r}, this one "
                                 f"{manifest[key]!r}; rerun with the same settings or delete {parts}")
    else:
        with atomic_path(manifest_path) as tmp:
            tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))

    chunks = [np.arange(i, min(i + chunk_size, n)) for i in range(0, n, chunk_size)]
    part_path = [parts / f"chunk_{k:05d}.npz" for k in range(len(chunks))]

    def finished(k):
        if not part_path[k].is_file():
            return False
        with np.load(part_path[k]) as z:
            if not np.array_equal(z["starts"], starts[chunks[k]]):
                raise ValueError(f"{part_path[k]}: its starts differ from this run's; delete {parts}")
        return True

    pending = [k for k in range(len(chunks)) if not finished(k)]
    done = n - sum(len(chunks[k]) for k in pending)
    if max_chunks is not None:
        pending = pending[:max_chunks]

    def write_part(k, arrays):
        with atomic_path(part_path[k]) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)

    from mbb_suite.io.console import progress_bar

    bar = progress_bar(total=n, initial=done, desc=f"mpc {task.name}", unit="traj", enabled=progress, smoothing=0.1)
    try:
        with stop_on_signals():
            if workers == 1 or len(pending) <= 1:
                _init_worker(task.source, task.hash)
                for k in pending:
                    if STOP.is_set():
                        break
                    try:
                        arrays = _solve_chunk(chunks[k], starts[chunks[k]], gamma)
                    except Interrupted:
                        break
                    write_part(k, arrays)
                    bar.update(len(chunks[k]))
            else:
                _run_pool(task, chunks, starts, gamma, pending, workers, write_part, bar)
            stopped = stop_reason()
    finally:
        bar.close()
    if stopped:
        have = sum(p.is_file() for p in part_path)
        raise Interrupted(f"mpc {task.name}: stopped ({stopped}) with {have} of {len(chunks)} chunks done in {parts}; "
                          f"rerun the same command to resume")
    if any(not p.is_file() for p in part_path):
        return None

    # --- assemble -------------------------------------------------------------------------------
    loaded = []
    for p in part_path:
        with np.load(p) as z:
            loaded.append({key: z[key] for key in z.files})
    cat = {key: np.concatenate([d[key] for d in loaded]) for key in loaded[0]}
    if not np.array_equal(cat["index"], np.arange(n)):
        raise RuntimeError(f"{parts}: the chunks do not cover starts 0..{n - 1}")
    included = cat["success"] | (not feasible_only)
    row_in = included[cat["row_trajectory"]]
    keep = row_in & cat["row_rendered"]
    dropped = row_in & ~cat["row_rendered"]
    horizon = int(cat["actions"].shape[1])
    counts = {
        "starts": n, "solved": int(cat["success"].sum()), "failed": int((~cat["success"]).sum()),
        "failed_by_status": dict(Counter(cat["statuses"][~cat["success"]].tolist())),
        "statuses": dict(Counter(cat["statuses"].tolist())),
        "trajectories_included": int(included.sum()), "rows": int(keep.sum()),
        "rows_labelled": int(row_in.sum()), "rays_dropped": int(dropped.sum()),
        "rays_dropped_all_trajectories": int((~cat["row_rendered"]).sum()),
        "events_included": dict(Counter(cat["events"][included].tolist())),
        "events_all": dict(Counter(cat["events"].tolist())),
    }
    import mbb_suite

    metadata = {
        "source": "mpc", "task": task.name, "value_hash": task.value_hash, "model_hash": task.model_hash,
        "task_toml": task.source, "gamma": float(gamma), "dt": task.dt,
        "horizon": horizon, "n": n, "seed": seed, "starts": start_source,
        "start_box": _jsonable(_sampling_box(task, config)) if start_source == "free" else None,
        "feasible_only": bool(feasible_only), "solver": settings, "counts": counts,
        "labels": "discounted sparse return along the plan, D5 events (collision > tilt > goal > trap), "
                  "absorbing, truncated after the first terminal state, gamma per step (T_s = dt)",
        "collision_test": "position in an obstacle grown by robot radius or outside the arena shrunk by it",
        "chunk_size": chunk_size, "workers": workers, "seconds": round(time.perf_counter() - t0, 1),
        "version": mbb_suite.__version__,
    }
    arrays = dict(
        starts=cat["starts"], states=cat["states"], actions=cat["actions"], statuses=cat["statuses"],
        attempts=cat["attempts"], success=cat["success"], included=included, events=cat["events"],
        lengths=cat["lengths"], solve_times=cat["solve_times"], iterations=cat["iterations"], costs=cat["costs"],
        max_violation=cat["max_violation"],
        observations=cat["row_observations"][keep], labels=cat["row_labels"][keep],
        trajectory=cat["row_trajectory"][keep], step=cat["row_step"][keep],
        dropped_trajectory=cat["row_trajectory"][dropped], dropped_step=cat["row_step"][dropped],
        task=np.array(task.name), value_hash=np.array(task.value_hash), dt=np.array(task.dt),
        horizon=np.array(horizon), seed=np.array(seed), gamma=np.array(float(gamma)),
    )
    save_dataset(out, arrays, metadata)
    shutil.rmtree(parts, ignore_errors=True)
    return out


# --- CLI ------------------------------------------------------------------------------------------
def add_mpc_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``mbb-suite mpc`` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "mpc", help="MPC value dataset: solve problem (15) from sampled free starts, label the states with "
                    "their discounted return, render the rays, save an .npz (resumable)",
        description="Writes <data>/mpc_<task>.npz by default, <data> being $MBB_DATA if set, else ./data; the "
                    "shipped baselines/ are only written with an explicit --out there, and an existing file "
                    "there is only replaced with --force.")
    p.add_argument("--task", default="car", help="task name (car, quadrotor, trap_goal) or path to a .toml")
    p.add_argument("--n", type=int, default=400, help="number of starts (paper: 400 car, 800 quadrotor)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gamma", type=float, default=0.998, help="label discount per env step (D6: the RL gamma)")
    p.add_argument("--workers", type=int, default=None, help="solver processes (default: all cores)")
    p.add_argument("--chunk-size", type=int, default=10, help="starts per resumable chunk")
    p.add_argument("--feasible-only", action=argparse.BooleanOptionalAction, default=True,
                   help="rows from successful solves only (default); --no-feasible-only adds the failed ones")
    p.add_argument("--region", choices=["free", "start"], default="free",
                   help="starts uniform over the free space (default) or the env's start box")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--out", default=None,
                   help="output .npz (default <data>/mpc_<task>.npz, <data> = $MBB_DATA or ./data)")
    p.add_argument("--force", action="store_true",
                   help="allow --out to replace an existing shipped dataset in baselines/")
    p.set_defaults(func=run_mpc)
    return p


def run_mpc(args) -> int:
    check_int("--n", args.n, 1)
    check_int("--seed", args.seed, 0, 2**32 - 1)
    check_int("--workers", getattr(args, "workers", None), 1, optional=True)
    check_int("--chunk-size", getattr(args, "chunk_size", 10), 1)
    check_number("--gamma", getattr(args, "gamma", 0.998), 0.0, 1.0, low_open=True)
    from mbb_suite import paths

    task = task_lib.load(args.task)
    out = paths.output_path(args.out, f"mpc_{task.name}.npz", getattr(args, "force", False))
    t0 = time.perf_counter()
    path = generate(task, out, args.n, seed=args.seed, gamma=getattr(args, "gamma", 0.998),
                    workers=getattr(args, "workers", None), chunk_size=getattr(args, "chunk_size", 10),
                    feasible_only=getattr(args, "feasible_only", True), region=getattr(args, "region", "free"),
                    progress=not getattr(args, "no_progress", False))
    with np.load(path, allow_pickle=False) as data:
        c = json.loads(str(data["metadata"]))["counts"]
        times = data["solve_times"]
    failed = ", ".join(f"{k} {v}" for k, v in sorted(c["failed_by_status"].items())) or "none"
    print(f"{c['solved']}/{c['starts']} solved (failed: {failed}); median solve {np.median(times) * 1e3:.0f} ms; "
          f"{c['rows']} rows from {c['trajectories_included']} trajectories, {c['rays_dropped']} dropped in contact; "
          f"events {c['events_included']}; wrote {path} ({time.perf_counter() - t0:.1f} s)")
    return 0
