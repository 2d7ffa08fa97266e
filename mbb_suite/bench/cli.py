"""The driver of ``python -m mbb_suite.bench``: :func:`run` the registered benchmarks, :func:`main` the
command line (options, ``--list``, ``--json PATH`` with the machine and library versions)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
import traceback
from typing import Any

import numpy as np

from .cell_overhead import _cell_settings
from .common import BENCHMARKS, Options

__all__ = ["run", "main"]

DESCRIPTION = "Benchmarks of the suite: ``python -m mbb_suite.bench [--only NAME ...] [--json PATH]``."


def _machine() -> dict[str, Any]:
    import gymnasium
    import mujoco

    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"python": platform.python_version(), "numpy": np.__version__, "mujoco": mujoco.__version__,
            "gymnasium": gymnasium.__version__, "platform": platform.platform(), "cpu": cpu,
            "cpu_count": os.cpu_count(), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def run(names: list[str] | None = None, opts: Options = Options()) -> tuple[dict[str, Any], bool]:
    """Run the named benchmarks (all by default): ``({name: result}, any_crashed)``."""
    results, crashed = {}, False
    for name in names or list(BENCHMARKS):
        print(f"== {name}: {BENCHMARKS[name].help}", flush=True)
        t0 = time.perf_counter()
        try:
            results[name] = BENCHMARKS[name].fn(opts)
        except Exception as exc:   # noqa: BLE001 - a crash of one benchmark doesn't hide the others
            traceback.print_exc()
            results[name] = {"error": f"{type(exc).__name__}: {exc}"}
            crashed = True
        print(f"({name}: {time.perf_counter() - t0:.1f} s)\n", flush=True)
    return results, crashed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mbb_suite.bench", description=DESCRIPTION)
    parser.add_argument("--only", action="append", metavar="NAME",
                        help=f"run only this benchmark (repeatable); one of: {', '.join(BENCHMARKS)}")
    parser.add_argument("--json", metavar="PATH", help="write all results (and machine info) as JSON")
    parser.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    parser.add_argument("--seconds", type=float, default=Options.seconds, help="seconds per timed repeat")
    parser.add_argument("--repeats", type=int, default=Options.repeats)
    parser.add_argument("--seed", type=int, default=Options.seed)
    parser.add_argument("--vi-quick", action="store_true", help="vi: only the car default grid")
    parser.add_argument("--vi-no-quadrotor", action="store_true", help="vi: skip the quadrotor 6-D solve")
    parser.add_argument("--ppo-iters", type=int, default=Options.ppo_iters,
                        help="ppo: PPO iterations (n_steps env steps each) per timed repeat")
    parser.add_argument("--cell-steps", type=int, default=Options.cell_steps,
                        help="cell_overhead: env steps of each bare-PPO / cell run")
    parser.add_argument("--cell-repeats", type=int, default=Options.cell_repeats,
                        help="cell_overhead: interleaved (bare, cell) pairs per variant; medians reported")
    parser.add_argument("--cell-set", action="append", default=[], metavar="KEY=VALUE",
                        help="cell_overhead: a RunConfig setting of the timed cells instead of its default "
                             "(repeatable), e.g. --cell-set ghost_critic=false --cell-set replay_every=50")
    args = parser.parse_args(argv)
    if args.list:
        for name, entry in BENCHMARKS.items():
            print(f"{name:12s} {entry.help}")
        return 0
    unknown = [n for n in args.only or [] if n not in BENCHMARKS]
    if unknown:
        parser.error(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(BENCHMARKS)}")
    if args.seconds <= 0 or args.repeats < 1 or args.ppo_iters < 1 or args.cell_steps < 1 or args.cell_repeats < 1:
        parser.error("--seconds must be > 0, --repeats, --ppo-iters, --cell-steps and --cell-repeats >= 1")
    try:
        _cell_settings(args.cell_set)
    except ValueError as exc:
        parser.error(str(exc))
    opts = Options(seconds=args.seconds, repeats=args.repeats, seed=args.seed, vi_quick=args.vi_quick,
                   vi_no_quadrotor=args.vi_no_quadrotor, ppo_iters=args.ppo_iters, cell_steps=args.cell_steps,
                   cell_repeats=args.cell_repeats, cell_set=tuple(args.cell_set))
    results, crashed = run(args.only, opts)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": _machine(), "options": dataclasses.asdict(opts),
                       "results": results}, f, indent=2, default=float)
            f.write("\n")
        print(f"wrote {args.json}")
    return 1 if crashed else 0
