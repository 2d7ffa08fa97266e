"""``ppo``: seconds per 1K car env steps of MBB-PPO vs plain SB3 PPO vs our baseline arm, one torch
thread; interleaved repeats of ``--ppo-iters`` PPO iterations, best-of."""

from __future__ import annotations

import statistics
import time
from typing import Any

from .common import Options, _table, benchmark, busy_warning


PPO_TARGET_RATIO = 1.1        # MBB-PPO wall time per step <= 1.1 x plain SB3 PPO's


def _timed_ppo(model):
    """Wrap ``model.collect_rollouts`` and ``model.train`` (instance attributes, so SB3's ``learn``
    calls the wrappers) to accumulate their wall seconds in the returned dict."""
    acc = {"collect": 0.0, "train": 0.0}

    def timed(fn, key):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                acc[key] += time.perf_counter() - t0
        return wrapper

    model.collect_rollouts = timed(model.collect_rollouts, "collect")
    model.train = timed(model.train, "train")
    return acc


@benchmark("ppo", "wall time per 1K env steps on the car: MBB-PPO (vi-fixed) vs plain SB3 PPO vs our baseline")
def _bench_ppo(opts: Options) -> dict:
    import stable_baselines3 as sb3
    import torch
    from stable_baselines3.common.monitor import Monitor

    from mbb_suite import envs, task as task_lib
    from mbb_suite.experiments import runner

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        task = task_lib.load("car")
        env_id = envs.ENV_IDS["car"]
        hyper = dict(runner.resolve(runner.RunConfig(task="car")).source_hyperparameters)   # the YAML's for env_id
        n_steps = int(hyper["n_steps"])

        def env():
            e = Monitor(envs.make(task))
            e.reset(seed=opts.seed)
            e.action_space.seed(opts.seed)
            return e

        plain_kwargs = {k: v for k, v in hyper.items() if k not in ("n_envs", "n_timesteps", "policy", "policy_kwargs")}
        models = {
            "plain SB3 PPO": sb3.PPO(hyper["policy"], env(), policy_kwargs=runner._policy_kwargs(hyper["policy_kwargs"]),
                                     seed=opts.seed, device="cpu", verbose=0, **plain_kwargs),
            "MBB-PPO vi-fixed": runner.build_model(runner.resolve(runner.RunConfig(
                task="car", variant="vi-fixed", seed=opts.seed, ghost_critic=False)), env()),
            "MBB-PPO vi-fixed + ghost V^pi": runner.build_model(
                runner.resolve(runner.RunConfig(task="car", variant="vi-fixed", seed=opts.seed)), env()),
            "ours baseline": runner.build_model(runner.resolve(runner.RunConfig(task="car", variant="baseline",
                                                                                seed=opts.seed)), env()),
        }
        iters = opts.ppo_iters
        accs = {name: _timed_ppo(m) for name, m in models.items()}
        runs: dict[str, list[dict[str, float]]] = {name: [] for name in models}
        for name, m in models.items():                      # warm-up: one iteration each
            m.learn(total_timesteps=n_steps, reset_num_timesteps=True)
        for _ in range(opts.repeats):                       # interleaved repeats of `iters` iterations
            for name, m in models.items():
                acc = accs[name]
                acc["collect"] = acc["train"] = 0.0
                t_before = m.num_timesteps
                c0, t0 = time.process_time(), time.perf_counter()
                m.learn(total_timesteps=iters * n_steps, reset_num_timesteps=False)
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                k = (m.num_timesteps - t_before) / 1000.0
                runs[name].append({"s_per_1k": wall / k, "collect_s_per_1k": acc["collect"] / k,
                                   "train_s_per_1k": acc["train"] / k, "cpu_share": cpu / wall})
        out: dict[str, Any] = {"n_steps": n_steps, "iterations_per_repeat": iters, "repeats": opts.repeats,
                               "torch_threads": 1, "target_mbb_over_plain": PPO_TARGET_RATIO, "arms": {}}
        for name, rs in runs.items():
            best = min(rs, key=lambda r: r["s_per_1k"])
            out["arms"][name] = {**best, "median_s_per_1k": statistics.median(r["s_per_1k"] for r in rs),
                                 "all_s_per_1k": [r["s_per_1k"] for r in rs],
                                 "cpu_share_best": best["cpu_share"],
                                 "projected_300k_hours": best["s_per_1k"] * 300 / 3600}
        plain = out["arms"]["plain SB3 PPO"]["s_per_1k"]
        rows = []
        for name, a in out["arms"].items():
            a["over_plain"] = a["s_per_1k"] / plain
            rows.append([name, f"{a['s_per_1k']:.3f}", f"{a['median_s_per_1k']:.3f}", f"{a['collect_s_per_1k']:.3f}",
                         f"{a['train_s_per_1k']:.3f}", f"{a['over_plain']:.2f}", f"{a['cpu_share']:.0%}",
                         f"{a['projected_300k_hours'] * 60:.1f} min"])
        ratio = out["arms"]["MBB-PPO vi-fixed"]["over_plain"]
        out["mbb_over_plain"], out["pass"] = ratio, ratio <= PPO_TARGET_RATIO
        out["baseline_over_plain"] = out["arms"]["ours baseline"]["over_plain"]
        print(f"PPO on {env_id}: seconds per 1K env steps, best of {opts.repeats} interleaved repeats x {iters} "
              f"iterations x {n_steps} steps (after 1 warm-up iteration); torch 1 thread, torch {torch.__version__}, "
              f"SB3 {sb3.__version__}")
        print(_table(["arm", "s/1k best", "s/1k median", "collect", "train", "vs plain", "cpu", "300K steps"], rows))
        print(f"MBB/plain = {ratio:.2f} {'PASS' if out['pass'] else 'MISS'} (target <= {PPO_TARGET_RATIO}); "
              f"ours-baseline/plain = {out['baseline_over_plain']:.2f}. collect = collect_rollouts (env steps + "
              "policy/value forward + GAE), train = PPO epochs; 300K steps = projected wall of a 300K-step car run "
              "on one core from the best repeat (excludes mbb-suite train's evaluations and checkpoints)")
        warning = busy_warning(out["arms"])
        out["busy_warning"] = warning
        if warning:
            print(warning)
        return out
    finally:
        torch.set_num_threads(threads)
