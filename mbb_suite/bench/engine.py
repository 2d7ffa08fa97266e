"""``engine``: per-learner PPO throughput of the seed-batched engine (:class:`mbb_suite.rl.batched.BatchedPPO`,
N = 10 learners in lockstep) against the SB3 path (``MBBPPO`` built as the runner builds a cell), on the
car (``MBB/Car-v1``), one torch thread.

Per arm (``vi-fixed`` and ``baseline``, ``fair`` protocol, the YAML's 1024 steps per iteration): 10 SB3
cells of seeds 0..9 built by ``mbb_suite.experiments.cell.build_model``, batched with
``BatchedPPO.from_sb3`` (their envs and weights), and one more SB3 cell of seed 0 trained as the runner
does (``learn``). Each repetition times one whole iteration (rollout + update) of each, SB3 and batched
in alternating order; a repetition's ratio is ``SB3 s/iteration / (batched s/iteration / 10)``. The
headline ``ppo_throughput_ratio`` is the lower of the two arms' median ratios (target >= 6, issue 24).

TD3 (:class:`mbb_suite.rl.batched.td3.BatchedTD3`, N = 5, the YAML's 256-256 networks and batch 256,
``learning_starts`` lowered to 512 so updates start at once): per arm (``baseline``, ``vi-fixed``) 5 SB3 cells
batched and one SB3 cell of seed 0; after a warm-up past ``learning_starts``, each repetition times
``TD3_STEPS`` whole steps (collection + one update) of each, interleaved. ``td3_throughput_ratio`` is the
lower arm's median of ``SB3 s / (batched s / 5)`` (target >= 1.3). Beside it the achieved GFLOP/s of an
update (the FLOPs of its matmuls, :func:`td3_update_flops`, over the update's time) and of a single
``256 x 256 @ 256 x 256`` matmul timed in the same run, the kernel the update is made of.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

from .common import Options, _table, benchmark, busy_warning

ENGINE_TARGET_RATIO = 6.0     # per-learner throughput, batched at N = 10 / SB3
ENGINE_LEARNERS = 10
ENGINE_ARMS = ("vi-fixed", "baseline")
TD3_TARGET_RATIO = 1.3
TD3_LEARNERS = 5
TD3_STEPS = 100          # steps per timed repetition
TD3_STARTS = 512         # learning_starts of the benchmark's cells (the YAML's 25,000 would time the warm-up)


def _sb3_cell(variant: str, seed: int, algo: str = "ppo", **overrides):
    """The SB3 model of a car cell as the runner builds it (the resolved-spec API, or the earlier one);
    ``overrides``: hyper-parameters (the tests' tiny budgets)."""
    from mbb_suite.experiments import cell

    cfg = cell.RunConfig(task="car", algo=algo, variant=variant, seed=seed, overrides=overrides)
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
        out["td3"] = _bench_td3(opts)
        out["td3_throughput_ratio"] = out["td3"]["td3_throughput_ratio"]
        return out
    finally:
        torch.set_num_threads(threads)


def td3_update_flops(obs_dim: int, act_dim: int, hidden: list[int], batch: int, n_critics: int = 2,
                     policy_delay: int = 2, model_target: bool = False) -> float:
    """Matmul FLOPs of one TD3 update, averaged over ``policy_delay`` updates (2 per multiply-add; a layer's
    forward ``2 B i o``, its backward ``2 B i o`` per gradient taken: of its input and of its weight).
    Critic step: the target actor and critics forward (none for a V^M target), the critics forward and
    backward (weights; inputs from the second layer on). Actor step (every ``policy_delay``): actor and
    first critic forward, the critic's backward to its input, the actor's backward."""
    def layers(i: int, o: int) -> list[tuple[int, int]]:
        sizes = [i, *hidden, o]
        return list(zip(sizes[:-1], sizes[1:]))

    def fwd(ls):
        return sum(2 * batch * i * o for i, o in ls)

    actor, critic = layers(obs_dim, act_dim), layers(obs_dim + act_dim, 1)
    target = 0 if model_target else fwd(actor) + n_critics * fwd(critic)
    critic_step = n_critics * (2 * fwd(critic) + fwd(critic[1:]))
    actor_step = 2 * fwd(actor) + fwd(actor[1:]) + 2 * fwd(critic)
    return float(target + critic_step + actor_step / policy_delay)


def _matmul_gflops(size: int = 256, repeats: int = 200) -> float:
    import torch

    a, b = torch.randn(size, size), torch.randn(size, size)
    for _ in range(10):
        a @ b
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * size ** 3 * repeats / (time.perf_counter() - t0) / 1e9


def _bench_td3(opts: Options) -> dict:
    """The TD3 half of the engine benchmark (the module docstring)."""
    from mbb_suite.rl.batched.td3 import BatchedTD3

    out: dict[str, Any] = {"learners": TD3_LEARNERS, "steps_per_repeat": TD3_STEPS, "learning_starts": TD3_STARTS,
                           "target": TD3_TARGET_RATIO, "arms": {}}
    rows = []
    for variant in ENGINE_ARMS:
        cell = lambda seed: _sb3_cell(variant, seed, algo="td3", learning_starts=TD3_STARTS)
        reference = cell(opts.seed)
        engine = BatchedTD3.from_sb3([cell(opts.seed + k) for k in range(TD3_LEARNERS)])
        warm = TD3_STARTS + 20
        reference.learn(total_timesteps=warm)
        engine.learn(warm)
        flops = td3_update_flops(engine.obs_dim, engine.act_dim, _hidden(reference), engine.batch_size,
                                 engine.n_critics, engine.policy_delay, model_target=variant != "baseline")
        rs = []
        for rep in range(opts.repeats):
            sb3_run = lambda: reference.learn(total_timesteps=TD3_STEPS, reset_num_timesteps=False)
            batched_run = lambda: engine.learn(engine.num_timesteps + TD3_STEPS)
            order = [("sb3", sb3_run), ("batched", batched_run)]
            timings = dict((name, _timed(fn)) for name, fn in (order if rep % 2 == 0 else order[::-1]))
            update = _timed(lambda: engine.train(TD3_STEPS // 4))
            matmul = _matmul_gflops()
            rs.append({"sb3_s": timings["sb3"]["wall"], "batched_s": timings["batched"]["wall"],
                       "ratio": timings["sb3"]["wall"] / (timings["batched"]["wall"] / TD3_LEARNERS),
                       "update_gflops": flops * TD3_LEARNERS * (TD3_STEPS // 4) / update["wall"] / 1e9,
                       "matmul_gflops": matmul,
                       "cpu_share": min(t["cpu_share"] for t in timings.values())})
        med = lambda key: statistics.median(r[key] for r in rs)
        arm = {"sb3_ms_per_step": 1e3 * med("sb3_s") / TD3_STEPS,
               "batched_ms_per_learner_step": 1e3 * med("batched_s") / TD3_STEPS / TD3_LEARNERS,
               "ratio": med("ratio"), "all_ratios": [r["ratio"] for r in rs], "update_mflop": flops / 1e6,
               "update_gflops": med("update_gflops"), "matmul_gflops": med("matmul_gflops"),
               "cpu_share_all": [r["cpu_share"] for r in rs]}
        out["arms"][variant] = arm
        rows.append([variant, f"{arm['sb3_ms_per_step']:.2f}", f"{arm['batched_ms_per_learner_step']:.2f}",
                     f"{arm['ratio']:.2f}", " ".join(f"{x:.2f}" for x in arm["all_ratios"]),
                     f"{arm['update_mflop']:.0f}", f"{arm['update_gflops']:.1f}", f"{arm['matmul_gflops']:.1f}",
                     f"{min(arm['cpu_share_all']):.0%}"])
    ratio = min(arm["ratio"] for arm in out["arms"].values())
    out["td3_throughput_ratio"], out["pass"] = ratio, ratio >= TD3_TARGET_RATIO
    print(f"TD3 on MBB/Car-v1: ms per env step (collection + one update, batch 256), median of {opts.repeats} "
          f"interleaved repetitions of {TD3_STEPS} steps; batched = {TD3_LEARNERS} learners")
    print(_table(["arm", "SB3 ms/step", f"batched ms/learner-step (N={TD3_LEARNERS})", "ratio", "ratios",
                  "MFLOP/update", "update GFLOP/s", "256^3 matmul GFLOP/s", "cpu min"], rows))
    print(f"td3_throughput_ratio = {ratio:.2f} {'PASS' if out['pass'] else 'MISS'} (target >= {TD3_TARGET_RATIO})")
    return out


def _hidden(model) -> list[int]:
    arch = model.policy_kwargs.get("net_arch", [400, 300])
    return list(arch["qf"] if isinstance(arch, dict) else arch)
