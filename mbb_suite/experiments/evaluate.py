"""``mbb-suite eval``: seeded episodes of any policy in the MuJoCo env, with event counts."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
from tqdm import tqdm

from mbb_suite import envs
from mbb_suite.io.checks import check_int
from mbb_suite.envs import EVENTS
from mbb_suite.experiments.policies import make_policy


def evaluate_policy(task, policy, episodes: int = 20, seed: int = 0, progress: bool = True) -> dict:
    """Episode ``k`` starts from ``reset(seed=seed + k)``. Returns ``episodes``, ``success_rate``,
    ``mean_return``, ``events`` (count per event) and the per-episode ``returns``/``outcomes``.
    ``episodes`` must be >= 1 and ``seed`` >= 0 (``UserError`` otherwise)."""
    check_int("--episodes", episodes, 1)
    check_int("--seed", seed, 0, 2**32 - 1)
    env = envs.make(task)
    pol = make_policy(policy, env, seed)
    returns, outcomes = [], []
    for k in tqdm(range(episodes), desc=f"eval {env.task.name}", disable=not progress, leave=False):
        obs, info = env.reset(seed=seed + k)
        if hasattr(pol, "reset"):
            pol.reset()
        total, done = 0.0, False
        while not done:
            obs, reward, done, _, info = env.step(pol(obs))
            total += reward
        returns.append(total)
        outcomes.append(info["event"])
    counts = Counter(outcomes)
    return {"task": env.task.name, "policy": str(policy), "seed": seed, "episodes": episodes,
            "success_rate": float(np.mean([o == "goal" for o in outcomes])),
            "mean_return": float(np.mean(returns)), "events": {e: counts.get(e, 0) for e in EVENTS if e != "none"},
            "returns": returns, "outcomes": outcomes}


def add_eval_parser(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate a policy (random, vi-greedy, mpc or a model.zip)")
    p.add_argument("--task", required=True)
    p.add_argument("--policy", default="random", help="random | vi-greedy | mpc | path to model.zip / run dir")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_run_eval)


def _run_eval(args) -> int:
    result = evaluate_policy(args.task, args.policy, args.episodes, args.seed, progress=not args.json)
    if args.json:
        print(json.dumps({k: result[k] for k in ("episodes", "success_rate", "mean_return", "events")}))
    else:
        events = ", ".join(f"{k} {v}" for k, v in result["events"].items() if v)
        print(f"{result['task']} / {args.policy}: {result['episodes']} episodes, success {result['success_rate']:.0%}, "
              f"mean return {result['mean_return']:+.1f} ({events})")
    return 0
