"""``mbb-suite sweep FILE``: run the cells of a sweep file on this machine or on a Ray cluster.

A sweep file (TOML, see ``baselines/sweeps/``) lists ``tasks`` x ``algos`` x ``variants`` x ``lams``
x ``seeds`` and the ``timesteps`` budget; every combination is a cell of :mod:`runner`. A ``tasks``
entry is a task name or path, or a task variant as an inline table
``{task = "quadrotor", set = ["robot.mass=1.25", "action.low=[5, 5]"]}`` (the ``--set`` overrides of
``mbb-suite train``; its cells go to ``<out>/<task>-set-<hash>/``)
(TD3 cells ignore ``lams``; TD3 has no "update" variants, so those combinations are skipped). Cells
already finished are skipped, a killed one resumes, and a failing cell is reported without stopping
the others.

Backends: ``local`` (default) a process pool over the cores, one torch thread per job; ``inline``
the cells one after the other in this process; ``ray`` one
Ray task per cell with one CPU each, on the cluster at ``--address`` or on a local Ray instance; its
nodes need no shared disk: a cell that runs on a node without this machine's results folder gets its
folder's files and V^M with the job and sends its files back (:func:`_run_ray`, ``docs/methods.md``).

Every field and every cell is checked when the file is read (a bad value raises ``TaskError`` naming
the file and the field), so a sweep never starts half-valid. Stopping: SIGINT or SIGTERM (Ctrl-C)
stops the sweep, its running cells save a checkpoint and stop, queued ones never start, and
:func:`run_sweep` raises :class:`SweepInterrupted` (``mbb-suite sweep`` exits 130; the same command
resumes). Local workers exit when the sweep process dies (even ``kill -9``), and a cell is locked
while a process trains it, so two sweeps never train one cell at once (the second reports it failed,
naming the holder).
"""

from __future__ import annotations

import os
import traceback
from concurrent.futures import FIRST_COMPLETED, BrokenExecutor, ProcessPoolExecutor, wait
from dataclasses import dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path

from mbb_suite.io.checks import UserError, check_choice, check_int
from mbb_suite.io.signals import STOP, Interrupted, init_worker_process, stop_on_signals, stop_reason, worker_job
from mbb_suite.experiments.cluster import batch_job
from mbb_suite.experiments.spec import CellSpec, RunConfig, resolve
from mbb_suite.task import TaskError, _Reader, read_toml


@dataclass(frozen=True)
class Sweep:
    name: str
    path: Path
    tasks: tuple   # of task names/paths or (task, overrides) pairs
    algos: tuple[str, ...]
    variants: tuple[str, ...]
    lams: tuple[float, ...]
    seeds: tuple[int, ...]
    timesteps: int | None
    out: str
    eval_every: int
    eval_episodes: int
    overrides: dict = field(default_factory=dict)
    snapshot_iterations: tuple[int, ...] = ()
    replay_every: int = 0
    replay_episodes: int = 2
    gradient_probe: bool = False
    ghost_critic: bool | None = None   # None: where something reads it (RunConfig.wants_ghost)
    protocol: str = "fair"
    protocol_options: dict = field(default_factory=dict)
    engine: str = "sb3"                # "batched": PPO cells of one arm train as one batch (D11)

    def cells(self, out: str | None = None) -> list[RunConfig]:
        """Every runnable cell, in file order (PPO x lambda; TD3 once, fixed variants only)."""
        cells = []
        for entry in self.tasks:
            task, task_set = task_entry(entry)
            for algo in self.algos:
                for variant in self.variants:
                    if algo == "td3" and variant.endswith("-update"):
                        continue
                    for lam in self.lams if algo == "ppo" else (1.0,):
                        for seed in self.seeds:
                            cells.append(RunConfig(task=task, task_set=task_set, algo=algo, variant=variant,
                                                   lam=lam, seed=seed,
                                                   timesteps=self.timesteps, out=out or self.out,
                                                   eval_every=self.eval_every, eval_episodes=self.eval_episodes,
                                                   snapshot_iterations=self.snapshot_iterations,
                                                   replay_every=self.replay_every,
                                                   replay_episodes=self.replay_episodes,
                                                   gradient_probe=self.gradient_probe,
                                                   ghost_critic=self.ghost_critic,
                                                   protocol=self.protocol,
                                                   protocol_options=dict(self.protocol_options),
                                                   overrides=dict(self.overrides.get(algo, {})),
                                                   engine=self.engine if not self.gradient_probe
                                                   else "sb3"))   # the gradient probe (fig6): SB3 only
        return cells


def task_entry(entry) -> tuple[str, tuple[str, ...]]:
    """A sweep's task entry (a name or path, or a ``(task, overrides)`` variant) as ``(task, overrides)``."""
    return (entry, ()) if isinstance(entry, str) else (entry[0], tuple(entry[1]))


def _task_entries(r: _Reader) -> tuple:
    """``tasks``: names/paths, or ``{task = ..., set = [...]}`` variants; the overrides' syntax is checked
    now, the task itself when its cells run (a broken task file fails its cells, not the sweep)."""
    from mbb_suite import task as task_lib

    value = r._raw("tasks")
    if not isinstance(value, list) or not value:
        raise r.error("tasks", f"expected a non-empty list of task names or {{task = ..., set = [...]}} tables, got {value!r}")
    entries = []
    for i, entry in enumerate(value):
        if isinstance(entry, str):
            ref, sets = entry, ()
        elif isinstance(entry, dict):
            item = _Reader(r.file, entry, f"tasks[{i}].")
            ref = item.string("task")
            sets = item._raw("set", [])
            if not isinstance(sets, list) or not all(isinstance(s, str) for s in sets):
                raise item.error("set", f"expected a list of 'key=value' strings, got {sets!r}")
            item.done()
            sets = tuple(sets)
        else:
            raise r.error(f"tasks[{i}]", f"expected a task name or a {{task = ..., set = [...]}} table, got {entry!r}")
        for text in sets:
            try:
                task_lib.parse_override(text)
            except task_lib.TaskError as exc:
                raise r.error(f"tasks[{i}].set", str(exc)) from None
        entries.append(ref if not sets else (ref, sets))
    return tuple(entries)


def load_sweep(path: "str | Path") -> Sweep:
    """Read and validate a sweep file; problems raise ``TaskError`` naming the file and field."""
    path = Path(path)
    r = _Reader(path, read_toml(path, "sweep"), "")

    def strings(key, allowed=None):
        value = r._raw(key)
        if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
            raise r.error(key, f"expected a non-empty list of strings, got {value!r}")
        bad = [v for v in value if allowed is not None and v not in allowed]
        if bad:
            raise r.error(key, f"unknown value {bad[0]!r}, expected one of {sorted(allowed)}")
        return tuple(value)

    from mbb_suite.rl.ppo import VARIANTS

    name = r.string("name", path.stem)
    tasks = _task_entries(r)
    algos = strings("algos", {"ppo", "td3"})
    variants = strings("variants", set(VARIANTS))
    lams = tuple(float(v) for v in r.vector("lams", default=[1.0]))
    if not lams:
        raise r.error("lams", "expected a non-empty list of GAE lambdas")
    bad = [v for v in lams if not 0.0 <= v <= 1.0]
    if bad:
        raise r.error("lams", f"every lambda must be in [0, 1], got {bad[0]:g}")
    seeds_raw = r._raw("seeds")
    if not isinstance(seeds_raw, list) or not seeds_raw or not all(
            isinstance(s, int) and not isinstance(s, bool) for s in seeds_raw):
        raise r.error("seeds", f"expected a non-empty list of integers, got {seeds_raw!r}")
    bad = [s for s in seeds_raw if not 0 <= s < 2**32]
    if bad:
        raise r.error("seeds", f"every seed must be in [0, 2^32 - 1], got {bad[0]}")
    timesteps = r.integer("timesteps", None, positive=True) if "timesteps" in r.table else None
    out = r.string("out", "results")
    eval_every = r.integer("eval_every", 10240, positive=True)
    eval_episodes = r.integer("eval_episodes", 5, positive=True)
    snapshots = r._raw("snapshot_iterations", [])
    if not isinstance(snapshots, list) or not all(isinstance(k, int) and not isinstance(k, bool) and k >= 0
                                                  for k in snapshots):
        raise r.error("snapshot_iterations", f"expected a list of iterations >= 0, got {snapshots!r}")
    replay_every = r.integer("replay_every", 0) if "replay_every" in r.table else 0
    if replay_every < 0:
        raise r.error("replay_every", f"expected an iteration count >= 0 (0: no recordings), got {replay_every}")
    replay_episodes = r.integer("replay_episodes", 2, positive=True)
    probe = r._raw("gradient_probe", False)
    if not isinstance(probe, bool):
        raise r.error("gradient_probe", f"expected true or false, got {probe!r}")
    ghost = r._raw("ghost_critic", None)
    if ghost is not None and not isinstance(ghost, bool):
        raise r.error("ghost_critic", f"expected true or false, got {ghost!r}")
    protocol = r.string("protocol", "fair")
    protocol_options = r._raw("protocol_options", {})
    engine = r.string("engine", "sb3")
    overrides = r._raw("overrides", {})
    if not isinstance(overrides, dict) or not all(k in ("ppo", "td3") and isinstance(v, dict)
                                                  for k, v in overrides.items()):
        raise r.error("overrides", "expected tables [overrides.ppo] / [overrides.td3] of hyper-parameters")
    r.done()
    sweep = Sweep(name, path, tasks, algos, variants, lams, tuple(seeds_raw), timesteps, out, eval_every,
                  eval_episodes, overrides, tuple(snapshots), replay_every, replay_episodes, probe, ghost,
                  protocol, protocol_options, engine)
    try:
        sweep.cells()   # every cell's settings, checked by RunConfig
    except UserError as exc:
        raise TaskError(f"{path}: {exc}") from None
    return sweep


class SweepInterrupted(Interrupted):
    """A signal stopped the sweep; ``results`` holds every cell's status (``interrupted``: it saved a
    checkpoint and stopped; ``not started``; or what it finished with)."""

    def __init__(self, message: str, results: list[dict]):
        super().__init__(message)
        self.results = results


def _status(job: dict, status: str, **extra) -> dict:
    """A job's status; a batch job's is one status per cell (``{"batch": [...]}``)."""
    if "batch" in job:
        return {"batch": [{"cell": label, "status": status, **extra} for label in job["batch"]]}
    return {"cell": job["label"], "status": status, **extra}


def _flatten(results: list) -> list[dict]:
    return [r for result in results for r in (result["batch"] if "batch" in result else [result])]


def _batches(jobs: list[dict], size: int) -> list[dict]:
    """The ``engine = "batched"`` cells grouped into batches of at most ``size`` cells of one arm
    (:func:`mbb_suite.experiments.batched.arm_key`); every other job as it is."""
    from mbb_suite.experiments.batched import arm_key

    out, arms = [], {}
    for job in jobs:
        spec = job.get("spec")
        if spec is None or spec.engine != "batched":
            out.append(job)
            continue
        arms.setdefault(arm_key(spec), []).append(spec)
    for specs in arms.values():
        for i in range(0, len(specs), size):
            out.append(batch_job(specs[i:i + size]))
    return out


def _job(cell: "RunConfig | CellSpec") -> dict:
    """A cell resolved once, here (the workers train the spec and never resolve it again); a cell that
    does not resolve (a broken task file, a missing V^M) becomes a job that fails with that error."""
    if isinstance(cell, CellSpec):
        return {"label": str(cell.run_dir), "spec": cell}
    try:
        spec = resolve(cell)
    except Exception as exc:  # noqa: BLE001  (reported as the cell's failure, not the sweep's)
        return {"label": cell.label, "spec": None, "error": f"{type(exc).__name__}: {exc}"}
    return {"label": str(spec.run_dir), "spec": spec}


def _run_cell(job: dict, progress: str = "none") -> dict:
    """One cell in a worker: returns its status instead of raising, so one failure stops nothing."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    import mbb_suite  # noqa: F401  (envs)
    from mbb_suite.experiments import runner

    torch.set_num_threads(1)
    if "specs" in job:
        return _run_batch(job, progress)
    if job["spec"] is None:
        return _status(job, "failed", error=job["error"])
    with worker_job():   # the sweep process died: the cell stops, and nobody waits for its result
        try:
            if STOP.is_set():
                return _status(job, "not started")
            _, trained = runner.run_cell(job["spec"], progress=progress)   # checks the budget, skips a finished cell
            return _status(job, "done" if trained else "skipped")
        except KeyboardInterrupt as exc:   # Interrupted (a signal: checkpoint saved) or a cancelled Ray task
            return _status(job, "interrupted", error=str(exc) or type(exc).__name__)
        except Exception as exc:  # noqa: BLE001  (reported, not raised)
            return _status(job, "failed", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())


def _run_batch(job: dict, progress: str) -> dict:
    """One batch of cells (``--engine batched``) in a worker: one status per cell."""
    from mbb_suite.experiments.batched import train_batch

    with worker_job():
        try:
            if STOP.is_set():
                return _status(job, "not started")
            done = train_batch(job["specs"], progress=progress)
            return {"batch": [{"cell": str(d), "status": "done" if trained else "skipped"} for d, trained in done]}
        except KeyboardInterrupt as exc:
            return _status(job, "interrupted", error=str(exc) or type(exc).__name__)
        except Exception as exc:  # noqa: BLE001  (reported, not raised)
            return _status(job, "failed", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())


def _reporter(total: int, enabled: bool):
    """Prints one line per finished cell (plain lines: workers print theirs too)."""
    count = [0]

    def report(result: dict) -> None:
        for one in result["batch"] if "batch" in result else [result]:
            count[0] += 1
            if enabled:
                error = f"  {one['error']}" if one["status"] == "failed" else ""
                print(f"[{count[0]}/{total}] {one['status']:8s} {one['cell']}{error}", flush=True)

    return report


def _run_local(jobs: list[dict], workers: int, cell_progress: str, report) -> list[dict]:
    """The cells on a spawn process pool, at most ``workers`` submitted at a time so that a stop leaves
    the queued ones unstarted; workers die with this process (``init_worker_process``)."""
    context = get_context("spawn")
    stop_event = context.Event()
    queue, running, results = list(jobs), {}, []
    pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context,
                               initializer=init_worker_process, initargs=(os.getpid(), stop_event))
    try:
        while queue or running:
            while queue and len(running) < workers and not STOP.is_set():
                job = queue.pop(0)
                try:
                    running[pool.submit(_run_cell, job, cell_progress)] = job
                except BrokenExecutor as exc:   # a worker died earlier: the pool takes no more jobs
                    result = _status(job, "failed", error=f"{type(exc).__name__}: {exc}")
                    results.append(result)
                    report(result)
            if STOP.is_set():
                stop_event.set()   # running cells checkpoint and stop
            if not running:
                break
            done, _ = wait(running, timeout=0.5, return_when=FIRST_COMPLETED)
            for future in done:
                job = running.pop(future)
                try:
                    result = future.result()
                except Exception as exc:  # noqa: BLE001  (a worker died: report the cell)
                    result = _status(job, "failed", error=f"{type(exc).__name__}: {exc}")
                results.append(result)
                report(result)
    except BaseException:   # a second signal: stop waiting (the workers stop on the event)
        stop_event.set()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return results + [_status(job, "not started") for job in queue]


def _run_ray(jobs: list[dict], workers: int, address: str | None, cell_progress: str, report) -> list[dict]:
    """The cells as Ray tasks of one CPU each. Cells finished in this machine's folder are skipped here
    (nothing is sent); the others go with their folder's files and their V^M; a task on a node that
    does not see this machine's results folder trains in a temporary folder and sends the cell's files
    back, which are written into this machine's folder (:mod:`mbb_suite.experiments.cluster`)."""
    import ray

    from mbb_suite.experiments import cluster

    started = not ray.is_initialized()
    if started:
        ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                 log_to_driver=False)
    results = []
    try:
        remote = ray.remote(num_cpus=1)(cluster.run_cell_ray)
        node, vm_refs, queue = ray.get_runtime_context().get_node_id(), {}, []
        for job in jobs:
            finished, todo = cluster.split_finished(job)
            if finished is not None:   # skipped (or failing at once: no spec) here, without sending anything
                result = _run_cell(finished, cell_progress)
                results.append(result)
                report(result)
            if todo is not None:
                queue.append(todo)
        pending = {}
        for job in queue:
            try:
                shipped = cluster.ray_job(job, node, vm_refs)
            except Exception as exc:  # noqa: BLE001  (an unreadable folder or V^M: the cell's failure)
                shipped = {"error": f"{type(exc).__name__}: {exc}"}
            if "error" in shipped:   # another process holds the cell's folder
                result = _status(job, "failed", error=shipped["error"])
                results.append(result)
                report(result)
            else:
                pending[remote.remote(shipped, cell_progress, _run_cell)] = shipped
        cancelled = False
        while pending:
            if STOP.is_set() and not cancelled:   # queued tasks never start; running ones get KeyboardInterrupt
                for ref in pending:
                    ray.cancel(ref)
                cancelled = True
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            for ref in ready:
                job = pending.pop(ref)
                try:
                    reply = ray.get(ref)
                    result = (_status(job, "failed", error=reply["error"]) if "error" in reply
                              else cluster.write_back(job, reply))
                except ray.exceptions.TaskCancelledError:
                    result = _status(job, "interrupted", error="cancelled by a stop")
                except Exception as exc:  # noqa: BLE001  (a worker died: report the cell)
                    result = _status(job, "failed", error=f"{type(exc).__name__}: {exc}")
                results.append(result)
                report(result)
    finally:
        if started:
            ray.shutdown()
    return results


def run_sweep(sweep: Sweep, backend: str = "local", workers: int | None = None, address: str | None = None,
              out: str | None = None, progress: bool = True, batch: int = 10) -> list[dict]:
    """Run every cell; returns one status dict per cell (``done``, ``skipped`` or ``failed`` + error).

    Every cell is checked before any starts (``UserError``). ``progress``: one line per finished cell
    and the cells' own progress lines. SIGINT/SIGTERM stop the sweep: running cells save a checkpoint
    and stop, queued ones never start, and :class:`SweepInterrupted` (with every status) is raised."""
    return run_cells(sweep.cells(out), sweep.name, backend, workers, address, progress, batch)


def run_cells(cells: "list[RunConfig | CellSpec]", name: str, backend: str = "local", workers: int | None = None,
              address: str | None = None, progress: bool = True, batch: int = 10) -> list[dict]:
    """Run a list of cells (requests or resolved specs) like a sweep (:func:`run_sweep`; ``name`` for its
    messages). Each request is resolved once, in this process. Cells of ``engine = "batched"`` run as
    batches of at most ``batch`` seeds of one arm, one batch per worker."""
    check_choice("backend", backend, ("local", "inline", "ray"))
    check_int("--workers", workers, 1, optional=True)
    check_int("--batch", batch, 1)
    jobs = [_job(c) for c in cells]
    total = len(jobs)
    jobs = _batches(jobs, batch)
    workers = workers or os.cpu_count() or 1
    cell_progress = "lines" if progress else "none"
    report = _reporter(total, progress)
    results: list[dict] = []
    with stop_on_signals():
        if backend == "inline":   # one cell after the other in this process (tests, debugging)
            for job in jobs:
                result = _status(job, "not started") if STOP.is_set() else _run_cell(job, cell_progress)
                results.append(result)
                report(result)
        elif backend == "local" and jobs:
            results = _run_local(jobs, workers, cell_progress, report)
        elif backend == "ray" and jobs:
            results = _run_ray(jobs, workers, address, cell_progress, report)
        stopped = stop_reason()
    results = sorted(_flatten(results), key=lambda r: r["cell"])
    if stopped:
        counts = {s: sum(r["status"] == s for r in results) for s in ("interrupted", "not started")}
        raise SweepInterrupted(f"sweep {name} stopped ({stopped}): {counts['interrupted']} running cell(s) "
                               f"saved a checkpoint and stopped, {counts['not started']} not started; rerun the "
                               f"same command to resume", results)
    return results


def add_sweep_parser(subparsers) -> None:
    p = subparsers.add_parser("sweep", help="run a sweep file (tasks x algos x variants x lambdas x seeds)")
    p.add_argument("file", help="sweep TOML, e.g. baselines/sweeps/car_curve.toml")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--address", help="Ray cluster address HEAD:PORT (default: start a local Ray instance); the "
                   "cells' files come back to --out, no shared disk needed")
    p.add_argument("--workers", type=int, help="parallel cells (default: all cores)")
    p.add_argument("--out", help="results folder (default: the file's `out`, else results/)")
    p.add_argument("--engine", choices=["sb3", "batched"], help="override the file's engine (default: its `engine`, "
                   "else sb3); batched: each arm's seeds (PPO or TD3) train as one batch per worker (fig6's gradient probe stays sb3)")
    p.add_argument("--batch", type=int, default=10, help="at most this many seeds per batch (--engine batched)")
    p.set_defaults(func=_run_sweep_cli)


def _print_results(results: list[dict]) -> None:
    for r in results:
        print(f"{r['status']:8s} {r['cell']}" + (f"  {r['error']}" if r["status"] == "failed" else ""))


def _run_sweep_cli(args) -> int:
    check_int("--workers", args.workers, 1, optional=True)
    sweep = load_sweep(args.file)
    if args.engine:
        sweep = replace(sweep, engine=args.engine)
    try:
        results = run_sweep(sweep, args.backend, args.workers, args.address, args.out, batch=args.batch)
    except SweepInterrupted as exc:
        _print_results(exc.results)
        raise
    _print_results(results)
    failed = sum(r["status"] == "failed" for r in results)
    print(f"{len(results)} cells: {len(results) - failed} ok, {failed} failed")
    return 1 if failed else 0
