"""``mbb-suite sweep FILE``: run the cells of a sweep file on this machine or on a Ray cluster.

A sweep file (TOML, see ``baselines/sweeps/``) lists ``tasks`` x ``algos`` x ``variants`` x ``lams``
x ``seeds`` and the ``timesteps`` budget; every combination is a cell of :mod:`runner`
(TD3 cells ignore ``lams``; TD3 has no "update" variants, so those combinations are skipped). Cells
already finished are skipped, a killed one resumes, and a failing cell is reported without stopping
the others.

Backends: ``local`` (default) a process pool over the cores, one torch thread per job; ``inline``
the cells one after the other in this process; ``ray`` one
Ray task per cell with one CPU each, on the cluster at ``--address`` or on a local Ray instance.
"""

from __future__ import annotations

import math
import os
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

from mbb_suite.experiments.runner import RunConfig
from mbb_suite.task import _Reader, read_toml


@dataclass(frozen=True)
class Sweep:
    name: str
    path: Path
    tasks: tuple[str, ...]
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

    def cells(self, out: str | None = None) -> list[RunConfig]:
        """Every runnable cell, in file order (PPO x lambda; TD3 once, fixed variants only)."""
        cells = []
        for task in self.tasks:
            for algo in self.algos:
                for variant in self.variants:
                    if algo == "td3" and variant.endswith("-update"):
                        continue
                    for lam in self.lams if algo == "ppo" else (1.0,):
                        for seed in self.seeds:
                            cells.append(RunConfig(task=task, algo=algo, variant=variant, lam=lam, seed=seed,
                                                   timesteps=self.timesteps, out=out or self.out,
                                                   eval_every=self.eval_every, eval_episodes=self.eval_episodes,
                                                   snapshot_iterations=self.snapshot_iterations,
                                                   replay_every=self.replay_every,
                                                   replay_episodes=self.replay_episodes,
                                                   gradient_probe=self.gradient_probe,
                                                   overrides=dict(self.overrides.get(algo, {}))))
        return cells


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
    tasks = strings("tasks")
    algos = strings("algos", {"ppo", "td3"})
    variants = strings("variants", set(VARIANTS))
    lams = tuple(float(v) for v in r.vector("lams", default=[1.0]))
    seeds_raw = r._raw("seeds")
    if not isinstance(seeds_raw, list) or not seeds_raw or not all(isinstance(s, int) for s in seeds_raw):
        raise r.error("seeds", f"expected a non-empty list of integers, got {seeds_raw!r}")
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
    overrides = r._raw("overrides", {})
    if not isinstance(overrides, dict) or not all(k in ("ppo", "td3") and isinstance(v, dict)
                                                  for k, v in overrides.items()):
        raise r.error("overrides", "expected tables [overrides.ppo] / [overrides.td3] of hyper-parameters")
    r.done()
    return Sweep(name, path, tasks, algos, variants, lams, tuple(seeds_raw), timesteps, out, eval_every,
                 eval_episodes, overrides, tuple(snapshots), replay_every, replay_episodes, probe)


def _run_cell(cfg_fields: dict) -> dict:
    """One cell in a worker: returns its status instead of raising, so one failure stops nothing."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    import mbb_suite  # noqa: F401  (envs)
    from mbb_suite.experiments import runner

    torch.set_num_threads(1)
    cfg = RunConfig(**cfg_fields)
    try:
        finished = (cfg.run_dir() / "DONE").exists()
        runner.train(cfg)   # checks the budget, skips a finished cell
        return {"cell": cfg.label, "status": "skipped" if finished else "done"}
    except Exception as exc:  # noqa: BLE001  (reported, not raised)
        return {"cell": cfg.label, "status": "failed", "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc()}


def run_sweep(sweep: Sweep, backend: str = "local", workers: int | None = None, address: str | None = None,
              out: str | None = None, progress: bool = True) -> list[dict]:
    """Run every cell; returns one status dict per cell (``done``, ``skipped`` or ``failed`` + error)."""
    jobs = [asdict(c) for c in sweep.cells(out)]
    workers = workers or os.cpu_count() or 1
    bar = tqdm(total=len(jobs), desc=f"sweep {sweep.name} ({backend})", unit="cell", disable=not progress)
    results = []
    if backend == "inline":   # one cell after the other in this process (tests, debugging)
        for job in jobs:
            results.append(_run_cell(job))
            bar.update()
    elif backend == "local":
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=get_context("spawn")) as pool:
            for future in as_completed([pool.submit(_run_cell, job) for job in jobs]):
                results.append(future.result())
                bar.update()
    elif backend == "ray":
        import ray

        started = not ray.is_initialized()
        if started:
            ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                     log_to_driver=False)
        try:
            remote = ray.remote(num_cpus=1)(_run_cell)
            pending = {remote.remote(job): job for job in jobs}
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                job = pending.pop(ready[0])
                try:
                    results.append(ray.get(ready[0]))
                except Exception as exc:  # noqa: BLE001  (a worker died: report the cell)
                    results.append({"cell": RunConfig(**job).label, "status": "failed",
                                    "error": f"{type(exc).__name__}: {exc}"})
                bar.update()
        finally:
            if started:
                ray.shutdown()
    else:
        raise ValueError(f"unknown backend {backend!r}, expected 'local', 'inline' or 'ray'")
    bar.close()
    return sorted(results, key=lambda r: r["cell"])


def add_sweep_parser(subparsers) -> None:
    p = subparsers.add_parser("sweep", help="run a sweep file (tasks x algos x variants x lambdas x seeds)")
    p.add_argument("file", help="sweep TOML, e.g. baselines/sweeps/car_curve.toml")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--address", help="Ray cluster address (default: start a local Ray instance)")
    p.add_argument("--workers", type=int, help="parallel cells (default: all cores)")
    p.add_argument("--out", help="results folder (default: the file's `out`, else results/)")
    p.set_defaults(func=_run_sweep_cli)


def _run_sweep_cli(args) -> int:
    results = run_sweep(load_sweep(args.file), args.backend, args.workers, args.address, args.out)
    for r in results:
        print(f"{r['status']:8s} {r['cell']}" + (f"  {r['error']}" if r["status"] == "failed" else ""))
    failed = sum(r["status"] == "failed" for r in results)
    print(f"{len(results)} cells: {len(results) - failed} ok, {failed} failed")
    return 1 if failed else 0
