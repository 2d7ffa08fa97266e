"""``engine``: per-learner PPO throughput of the seed-batched engine (:class:`mbb_suite.rl.batched.BatchedPPO`,
N = 10 learners in lockstep) against the SB3 path (``MBBPPO`` built as the runner builds a cell), on the
car (``MBB/Car-v1``), one torch thread.

Per arm (``vi-fixed`` and ``baseline``, ``fair`` protocol, the YAML's 1024 steps per iteration): 10 SB3
cells of seeds 0..9 built by ``mbb_suite.experiments.cell.build_model``, batched with
``BatchedPPO.from_sb3`` (their envs and weights), and one more SB3 cell of seed 0 trained as the runner
does (``learn``). Each repetition times one whole iteration (rollout + update) of each, SB3 and batched
in alternating order; a repetition's ratio is ``SB3 s/iteration / (batched s/iteration / 10)``. The
headline ``ppo_throughput_ratio`` is the lower of the two arms' median ratios (target >= 6, issue 24).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

from .common import Options, _table, benchmark, busy_warning

ENGINE_TARGET_RATIO = 6.0     # per-learner throughput, batched at N = 10 / SB3
ENGINE_LEARNERS = 10
ENGINE_ARMS = ("vi-fixed", "baseline")


def _sb3_cell(variant: str, seed: int, **overrides):
    """The SB3 model of a car cell as the runner builds it (the resolved-spec API, or the earlier one);
    ``overrides``: hyper-parameters (the tests' tiny budgets)."""
    from mbb_suite.experiments import cell

    cfg = cell.RunConfig(task="car", variant=variant, seed=seed, overrides=overrides)
    if hasattr(cell, "resolve"):
        spec = cell.resolve(cfg)
        return cell.build_model(spec, cell.make_env(spec))
    task = cfg.load_task()
    return cell.build_model(cfg, task, cell._make_env(task, seed))


def _timed(fn) -> dict[str, float]:
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    wall = time.perf_counter() - t0
    return {"wall": wall, "cpu_share": (time.process_time() - c0) / wall}


@benchmark("engine", "per-learner PPO throughput on the car: the batched engine at N=10 vs SB3 MBB-PPO (target >= 6x)")
def _bench_engine(opts: Options) -> dict:
    import stable_baselines3 as sb3
    import torch

    from mbb_suite.rl.batched import BatchedPPO

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out: dict[str, Any] = {"learners": ENGINE_LEARNERS, "repeats": opts.repeats, "torch_threads": 1,
                               "target": ENGINE_TARGET_RATIO, "arms": {}}
        setups = {}
        for variant in ENGINE_ARMS:
            reference = _sb3_cell(variant, opts.seed)
            engine = BatchedPPO.from_sb3([_sb3_cell(variant, opts.seed + k) for k in range(ENGINE_LEARNERS)])
            n_steps = reference.n_steps
            reference.learn(total_timesteps=n_steps)   # warm-up: one iteration each
            engine.iterate()
            setups[variant] = (reference, engine, n_steps)
        runs: dict[str, list[dict[str, float]]] = {v: [] for v in ENGINE_ARMS}
        for rep in range(opts.repeats):   # interleaved: SB3 and batched alternate who goes first
            for variant, (reference, engine, n_steps) in setups.items():
                sb3_run = lambda: reference.learn(total_timesteps=n_steps, reset_num_timesteps=False)
                order = [("sb3", sb3_run), ("batched", engine.iterate)]
                timings = dict((name, _timed(fn)) for name, fn in (order if rep % 2 == 0 else order[::-1]))
                sb3_s, batched_s = timings["sb3"]["wall"], timings["batched"]["wall"]
                runs[variant].append({"sb3_s_per_iter": sb3_s, "batched_s_per_iter": batched_s,
                                      "ratio": sb3_s / (batched_s / ENGINE_LEARNERS),
                                      "cpu_share": min(timings["sb3"]["cpu_share"], timings["batched"]["cpu_share"])})
        rows = []
        for variant, rs in runs.items():
            med = lambda key: statistics.median(r[key] for r in rs)
            arm = {"n_steps": setups[variant][2], "sb3_s_per_iter": med("sb3_s_per_iter"),
                   "batched_s_per_iter": med("batched_s_per_iter"),
                   "batched_s_per_learner_iter": med("batched_s_per_iter") / ENGINE_LEARNERS,
                   "ratio": med("ratio"), "all_ratios": [r["ratio"] for r in rs],
                   "cpu_share_best": max(r["cpu_share"] for r in rs), "cpu_share_all": [r["cpu_share"] for r in rs]}
            out["arms"][variant] = arm
            rows.append([variant, f"{arm['sb3_s_per_iter']:.3f}", f"{arm['batched_s_per_iter']:.3f}",
                         f"{arm['batched_s_per_learner_iter']:.3f}", f"{arm['ratio']:.2f}",
                         " ".join(f"{x:.2f}" for x in arm["all_ratios"]), f"{min(arm['cpu_share_all']):.0%}"])
        ratio = min(arm["ratio"] for arm in out["arms"].values())
        out["ppo_throughput_ratio"], out["pass"] = ratio, ratio >= ENGINE_TARGET_RATIO
        print(f"PPO on MBB/Car-v1, fair protocol: seconds per whole iteration (rollout + update), median of "
              f"{opts.repeats} interleaved repetitions after one warm-up iteration; batched = {ENGINE_LEARNERS} "
              f"learners (seeds {opts.seed}..{opts.seed + ENGINE_LEARNERS - 1}); torch 1 thread, torch "
              f"{torch.__version__}, SB3 {sb3.__version__}")
        print(_table(["arm", "SB3 s/iter", f"batched s/iter (N={ENGINE_LEARNERS})", "per learner", "ratio",
                      "ratios", "cpu min"], rows))
        print(f"ppo_throughput_ratio = {ratio:.2f} {'PASS' if out['pass'] else 'MISS'} (target >= "
              f"{ENGINE_TARGET_RATIO}; the lower arm's median of per-repetition SB3 / (batched / {ENGINE_LEARNERS}))")
        out["busy_warning"] = busy_warning(out["arms"])
        if out["busy_warning"]:
            print(out["busy_warning"])
        return out
    finally:
        torch.set_num_threads(threads)
