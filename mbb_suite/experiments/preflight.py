"""``mbb-suite preflight``: what the untrained policy does in a task, before any training.

The untrained PPO policy is a Gaussian with mean ~0 in Box(-1, 1) units (the middle of each physical
action range) and std ``[action] init_std`` (physical units). :func:`preflight` runs that action
distribution -- an independent Gaussian per step and action, optionally with its mean shifted -- in the
real MuJoCo env for many episodes and reports how the episodes end (goal, trap, collision, tilt,
timeout, each with a 95 % Wilson interval), the mean return and the mean episode length. It tells
whether a task's exploration signature holds (e.g. the car reaches its goal now and then, Trap-Goal's
trap only pays off for a policy that sinks) without training anything.
"""

from __future__ import annotations

import json
import math
import sys
import time
from numbers import Real

import numpy as np

from mbb_suite.io.checks import check_int

__all__ = ["OUTCOMES", "preflight", "wilson_interval", "format_report", "add_preflight_parser"]

# The outcomes reported, in this order (info["event"] at the end of every episode).
OUTCOMES = ("goal", "trap", "collision", "tilt", "timeout")
_Z95 = 1.959963984540054   # two-sided 95 % normal quantile


def wilson_interval(count: int, n: int, z: float = _Z95) -> tuple[float, float]:
    """The Wilson score interval ``(low, high)`` of a binomial proportion ``count / n`` (95 % by default)."""
    if n <= 0:
        raise ValueError(f"n must be >= 1, got {n!r}")
    if not 0 <= count <= n:
        raise ValueError(f"count must lie in [0, n={n}], got {count!r}")
    p, z2 = count / n, z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n)) / denom
    # Exact ends at count 0 and n (the formula gives them up to rounding).
    return (0.0 if count == 0 else max(0.0, centre - half), 1.0 if count == n else min(1.0, centre + half))


def _check_shift(shift) -> np.ndarray:
    if shift is None:
        return np.zeros(2)
    if isinstance(shift, (str, bytes)):
        raise ValueError(f"shift must be 2 finite numbers (physical units, one per action), got {shift!r}")
    try:
        values = list(shift)
    except TypeError:
        raise ValueError(f"shift must be 2 finite numbers (physical units, one per action), got {shift!r}") from None
    if len(values) != 2 or not all(isinstance(v, Real) and not isinstance(v, bool) and math.isfinite(v)
                                   for v in values):
        raise ValueError(f"shift must be 2 finite numbers (physical units, one per action), got {shift!r}")
    return np.array(values, dtype=float)


def preflight(task, episodes: int = 1000, shift=None, seed: int = 0, progress: bool = True) -> dict:
    """Run the untrained policy's action distribution in the task's MuJoCo env and count the outcomes.

    Each step's action is drawn independently per action from a Gaussian with mean = the middle of
    the physical range + ``shift`` and std = the task's ``[action] init_std`` (physical units), mapped
    linearly into Box(-1, 1) units and passed to ``env.step`` (which clips it to [-1, 1], i.e. to the
    physical range). Episode ``k`` starts from ``env.reset(seed=seed + k)``; the noise comes from one
    ``numpy.random.Generator`` seeded with ``seed``, a fixed ``(max_steps, 2)`` block per episode, so
    the first ``n`` episodes of a longer run are exactly those of an ``n``-episode run.

    Args:
        task: a task name (``"car"``, ``"trap_goal_v0"``, ...), a path to a task file or a loaded
            :class:`~mbb_suite.task.Task`.
        episodes: number of episodes (an integer >= 1).
        shift: ``None`` or 2 finite numbers: the shift of each action's mean in physical units
            (e.g. ``(-0.75, -0.75)`` lowers each motor's mean thrust by 0.75 N).
        seed: an integer >= 0.
        progress: show a tqdm progress bar (only when stderr is a terminal).

    Returns:
        A JSON-serialisable dict: ``task``, ``env_id``, ``episodes``, ``seed``, ``action_names``,
        ``mean`` and ``std`` (the per-action distribution, physical units; ``mean`` includes the shift),
        ``shift``, ``outcomes`` (per outcome in :data:`OUTCOMES`: ``count``, ``fraction``, ``ci_low``,
        ``ci_high``: the 95 % Wilson interval), ``mean_return``, ``return_se`` (its standard error;
        ``None`` for 1 episode), ``mean_length`` (steps), ``steps`` (total), ``label`` (the task file
        and overrides) and ``wall_s``. Everything but ``wall_s`` is a function of the arguments alone.

    Raises:
        ValueError: an argument is out of range (the message names it).
    """
    from tqdm import tqdm

    from mbb_suite import envs
    from mbb_suite import task as task_lib

    episodes, seed, shift_arr = check_int("episodes", episodes, 1), check_int("seed", seed, 0), _check_shift(shift)
    t = task_lib.load(task)
    env = envs.make(t)
    low, high = np.asarray(t.action_low, dtype=float), np.asarray(t.action_high, dtype=float)
    mid, half = 0.5 * (low + high), 0.5 * (high - low)
    std = np.asarray(t.action_init_std, dtype=float)
    # Box units: a = (mid + shift + std * z - mid) / half.
    box_mean, box_std = shift_arr / half, std / half
    rng = np.random.default_rng(seed)
    max_steps = t.max_steps

    counts = dict.fromkeys(OUTCOMES, 0)
    returns = np.empty(episodes)
    lengths = np.empty(episodes, dtype=np.int64)
    start = time.perf_counter()
    bar = tqdm(range(episodes), desc=f"preflight {t.name}", unit="ep", leave=False,
               disable=not progress or not sys.stderr.isatty())
    try:
        for k in bar:
            actions = box_mean + box_std * rng.standard_normal((max_steps, 2))   # rows: float64 (2,) views
            env.reset(seed=seed + k)
            step, total, n, info = env.step, 0.0, 0, None
            for action in actions:
                _, reward, terminated, truncated, info = step(action)
                total += reward
                n += 1
                if terminated or truncated:
                    break
            event = info["event"]
            if event not in counts:
                raise RuntimeError(f"episode {k} of {t.name} ended with event {event!r} after {n} steps "
                                   f"(expected one of {OUTCOMES} by step {max_steps})")
            counts[event] += 1
            returns[k], lengths[k] = total, n
    finally:
        bar.close()
        env.close()
    wall = time.perf_counter() - start

    outcomes = {}
    for name in OUTCOMES:
        lo, hi = wilson_interval(counts[name], episodes)
        outcomes[name] = {"count": counts[name], "fraction": counts[name] / episodes, "ci_low": lo, "ci_high": hi}
    se = float(returns.std(ddof=1) / math.sqrt(episodes)) if episodes > 1 else None
    return {
        "task": t.name, "env_id": envs.ENV_IDS.get(t.name, ""), "label": t.label,
        "episodes": episodes, "seed": seed, "action_names": list(t.action_names),
        "mean": (mid + shift_arr).tolist(), "std": std.tolist(), "shift": shift_arr.tolist(),
        "outcomes": outcomes, "mean_return": float(returns.mean()), "return_se": se,
        "mean_length": float(lengths.mean()), "steps": int(lengths.sum()), "wall_s": wall,
    }


def format_report(result: dict) -> str:
    """The human-readable report of a :func:`preflight` result."""
    names = result["action_names"]
    dist = ", ".join(f"{n} {m:.4g} ± {s:.4g}" for n, m, s in zip(names, result["mean"], result["std"]))
    shifted = any(result["shift"])
    env_id = f" ({result['env_id']})" if result["env_id"] else ""
    lines = [f"{result['task']}{env_id}: untrained policy, {result['episodes']} episodes, seed {result['seed']}",
             f"  action ~ N({dist})" + (f"  [mean shifted by {result['shift']}]" if shifted else "")
             + ", per step, clipped to the range"]
    for name, o in result["outcomes"].items():
        lines.append(f"  {name:9s} {100 * o['fraction']:6.2f} %   95 % CI [{100 * o['ci_low']:6.2f}, "
                     f"{100 * o['ci_high']:6.2f}] %   ({o['count']})")
    se = "n/a" if result["return_se"] is None else f"{result['return_se']:.1f}"
    lines.append(f"  mean return {result['mean_return']:+.1f} ± {se} (s.e.), mean length "
                 f"{result['mean_length']:.1f} steps")
    rate = result["steps"] / result["wall_s"] if result["wall_s"] > 0 else float("inf")
    lines.append(f"  wall time {result['wall_s']:.1f} s ({result['steps']} steps, {rate / 1000:.1f}K steps/s)")
    return "\n".join(lines)


def _parse_shift(text: str) -> tuple[float, float]:
    import argparse

    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected two finite numbers a1,a2 (physical units), got {text!r}")
    return values


def add_preflight_parser(subparsers) -> None:
    import re

    p = subparsers.add_parser(
        "preflight", help="outcome fractions of the untrained policy's action distribution in a task",
        description="Run the untrained policy's action distribution (per-step Gaussian: the middle of the "
                    "action range + --shift, std [action] init_std) in the MuJoCo env and print the outcome "
                    "fractions with 95 % Wilson intervals, the mean return and the mean episode length.")
    p.add_argument("--task", required=True, help="task name or path to a .toml")
    p.add_argument("--episodes", type=int, default=1000, help="number of episodes (default 1000)")
    p.add_argument("--shift", type=_parse_shift, default=None, metavar="A1,A2",
                   help="shift of each action's mean, physical units (e.g. --shift -0.75,-0.75 N)")
    p.add_argument("--seed", type=int, default=0, help="episode k resets with seed + k (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    # "--shift -0.75,-0.75": let this parser read such a value as an argument, not an option (it
    # has no option that looks like a negative number).
    p._negative_number_matcher = re.compile(r"^-[\d.]")
    p.set_defaults(func=_run_preflight)


def _run_preflight(args) -> int:
    try:
        result = preflight(args.task, args.episodes, args.shift, args.seed, progress=not args.json)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(result) if args.json else format_report(result))
    return 0
