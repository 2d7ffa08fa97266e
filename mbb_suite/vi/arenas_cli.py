"""``mbb-suite arenas``: list (and precompute) the arenas of a family's split -- per arena its id, task
hash, box count, VI seconds, V^M at the start and the greedy VI policy's success in the MuJoCo env
(:func:`arena_rows`, :func:`greedy_success`) -- with the rejections met on the way."""

from __future__ import annotations

import argparse
import json
import sys
import time

from mbb_suite.io.console import interactive
from mbb_suite.task import families
from mbb_suite.vi.arenas import Catalogue, arena_env, solve_arena, verdict
from mbb_suite.vi.policy import greedy_policy


def greedy_success(env, i: int, episodes: int = 5, seed: int = 0) -> float:
    """The greedy VI policy's success rate on arena ``i`` in ``env`` (an arena env of ``i``'s split):
    ``episodes`` episodes from the seeds ``seed, seed + 1, ...`` of the start region."""
    task = env.catalogue.task(i)
    policy = greedy_policy(solve_arena(task), task)
    wins = 0
    for k in range(episodes):
        obs, info = env.reset(seed=seed + k, options={"arena": i})
        terminated = truncated = False
        while not (terminated or truncated):
            obs, _, terminated, truncated, info = env.step(policy(obs))
        wins += info["event"] == "goal"
    return wins / episodes if episodes else float("nan")


def arena_rows(family, split: str, n: int, episodes: int = 5, progress: bool = True) -> dict:
    """The first ``n`` accepted arenas of ``split`` (their V^M solved or read from the cache) with the
    greedy policy's success over ``episodes`` episodes each (0: not run), and the rejections."""
    fam = families.load_family(family)
    catalogue = Catalogue(fam, split)
    env = arena_env(fam, split, n_arenas=max(n, 1)) if episodes else None
    rows, started = [], time.perf_counter()
    for k in range(n):
        i = catalogue.id(k)
        v = verdict(fam, i)
        row = {"id": i, "hash": v.hash, "model_hash": v.model_hash, "boxes": v.boxes,
               "vi_seconds": v.vi_seconds, "start_value": v.start_value}
        if env is not None:
            row["greedy_success"] = greedy_success(env, i, episodes)
        rows.append(row)
        if progress:
            end = "" if interactive() else "\n"
            success = f", greedy {row['greedy_success']:.0%}" if env is not None else ""
            print(f"\rarenas {fam.name} {split}: {k + 1}/{n} (id {i}: VI {v.vi_seconds:.2f} s, V^M(start) "
                  f"{v.start_value:.0f}{success}) {time.perf_counter() - started:.0f} s", end=end,
                  file=sys.stderr, flush=True)
    if progress and n and interactive():
        print(file=sys.stderr)
    if env is not None:
        env.close()
    seconds = [r["vi_seconds"] for r in rows]
    summary = {"family": fam.name, "family_hash": fam.hash, "split": split, "n": n, "episodes": episodes,
               "rejections": catalogue.rejections(n), "vi_seconds_mean": sum(seconds) / n if n else None,
               "vi_seconds_median": float(sorted(seconds)[n // 2]) if n else None,
               "vi_seconds_max": max(seconds) if n else None}
    if episodes and n:
        summary["greedy_success"] = sum(r["greedy_success"] for r in rows) / n
    return {"summary": summary, "arenas": rows}


def add_arenas_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("arenas", help="list (and precompute the V^M of) the arenas of a family's split",
                              description="The first N accepted arenas of an arena family's split (docs/tasks.md, "
                                          "'Arena families'): id, task hash, boxes, VI seconds, V^M at the start "
                                          "region's centre and the greedy VI policy's success in MuJoCo, then the "
                                          "rejections. V^M grids are cached in <data>/arenas ($MBB_DATA or ./data).")
    p.add_argument("--family", default="car_arenas", help="family name (tasks/families/) or path to a family .toml")
    p.add_argument("--split", default="test", choices=sorted(families.SPLITS))
    p.add_argument("--n", type=int, default=20, help="number of accepted arenas (default 20)")
    p.add_argument("--episodes", type=int, default=5, help="greedy VI episodes per arena (0: none)")
    p.add_argument("--precompute", action="store_true",
                   help="only solve and cache the V^M of the arenas (no greedy episodes)")
    p.add_argument("--json", action="store_true", help="print the rows and the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=run_arenas)
    return p


def run_arenas(args: argparse.Namespace) -> int:
    from mbb_suite.io.checks import check_int

    check_int("--n", args.n, 1)
    check_int("--episodes", args.episodes, 0)
    episodes = 0 if args.precompute else args.episodes
    report = arena_rows(args.family, args.split, args.n, episodes, progress=not args.quiet)
    s = report["summary"]
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    if not args.precompute:
        print(f"{'id':>8s}  {'hash':12s}  boxes  VI s   V^M(start)  greedy")
        for r in report["arenas"]:
            greedy = f"{r['greedy_success']:.0%}" if "greedy_success" in r else "-"
            print(f"{r['id']:8d}  {r['hash'][:12]}  {r['boxes']:5d}  {r['vi_seconds']:4.2f}  {r['start_value']:10.1f}  "
                  f"{greedy}")
    greedy = f", greedy VI success {s['greedy_success']:.0%}" if "greedy_success" in s else ""
    print(f"{s['family']} {s['split']}: {s['n']} arenas, VI {s['vi_seconds_median']:.2f} s median / "
          f"{s['vi_seconds_max']:.2f} s max{greedy}; rejected on the way: {s['rejections']['placement']} placement, "
          f"{s['rejections']['no path']} no path")
    return 0
