"""The ``replay`` command: record episodes of a task (:mod:`mbb_suite.viz.rerun`) or re-render a trained
run (:mod:`mbb_suite.viz.training`, ``--run``) into a Rerun ``.rrd`` file.

``mbb-suite replay --task car --policy random --episodes 1 --seed 0 --out runs/car.rrd``, or stand-alone
``python -m mbb_suite.viz.replay --task car ...``; ``--family F [--split test] [--arenas N | --arena-ids
I,J]`` replays one policy across arenas of a family, one episode per arena
(:mod:`mbb_suite.viz.arena_replay`; ``--run`` of an arena family's cell does too).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from mbb_suite import task as task_lib
from mbb_suite.io.checks import UserError
from mbb_suite.viz.rerun import record_episodes


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def add_replay_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``replay`` to an ``argparse`` sub-parser set; it dispatches through ``args.func = run_replay``."""
    parser = subparsers.add_parser(
        "replay", help="record episodes of a task into a Rerun .rrd file",
        description="Run episodes of a task with a policy and write them to a Rerun .rrd file "
                    "(open it with `rerun FILE`).")
    parser.add_argument("--task", help=f"task name ({', '.join(task_lib.available())}) or path to a task .toml")
    parser.add_argument("--run", help="a training run folder (results/<task>/<cell>/seed<k>): re-render its trained "
                                      "policy with V^M, V^pi and advantages (default out: RUN/replay_final.rrd)")
    parser.add_argument("--archive", metavar="ID", help="an archived cell (`mbb-suite archive list`): rebuilt in a "
                                                        "temporary folder and re-rendered as --run (default out: "
                                                        "runs/ID.rrd)")
    parser.add_argument("--policy", default="random",
                        help="random | vi-greedy | mpc (its plan is drawn) | path to a model.zip or run dir")
    parser.add_argument("--episodes", type=_positive_int, default=None, help="number of episodes (default: 1)")
    arenas = parser.add_argument_group("arena families (one episode per arena, each drawn with its own boxes)")
    arenas.add_argument("--family", help="an arena family (tasks/families/: car_arenas, quadrotor_arenas) or its "
                                         ".toml, instead of --task")
    arenas.add_argument("--split", choices=("train", "test"), default=None, help="which split's arenas (default: test)")
    arenas.add_argument("--arenas", type=_positive_int, default=None, metavar="N",
                        help="the first N accepted arenas of the split (default: 3)")
    arenas.add_argument("--arena-ids", default=None, metavar="I,J,...",
                        help="these arena ids instead (e.g. 1048576,1048577: ids of the split)")
    parser.add_argument("--seed", type=int, default=0, help="episode k resets with seed + k (default: 0)")
    parser.add_argument("--out", default=None, help="output .rrd file (default: runs/<task>.rrd)")
    parser.set_defaults(func=run_replay)
    return parser


def run_replay(args: argparse.Namespace) -> int:
    for name in ("family", "split", "arenas", "arena_ids"):   # a Namespace built by hand may lack them
        if not hasattr(args, name):
            setattr(args, name, None)
    from mbb_suite.viz.arena_replay import run_arena_replay, wants_arenas

    if wants_arenas(args):
        try:
            return run_arena_replay(args)
        except UserError as exc:
            print(f"error: {exc}")
            return 2
    if getattr(args, "archive", None) is not None and args.task is None and args.run is None:
        from mbb_suite.experiments.archive import materialised

        out = args.out or str(Path("runs") / f"{args.archive}.rrd")
        with materialised(args.archive) as folder:
            return run_replay(argparse.Namespace(**{**vars(args), "archive": None, "run": str(folder), "out": out}))
    if (args.task is None) == (args.run is None):
        print("error: give exactly one of --task (with --policy), --family, --run or --archive")
        return 2
    if args.run is not None:
        from mbb_suite.viz.training import replay_run   # torch: only for --run

        summary = replay_run(args.run, args.episodes or 1, args.seed, args.out)
        for k, (event, steps, ret) in enumerate(zip(summary["events"], summary["steps"], summary["returns"])):
            print(f"episode {k} (seed {args.seed + k}): {event} after {steps} steps, return {ret:g}")
        print(f"wrote {summary['path']} ({summary['model']}; series: {', '.join(summary['series'])})")
        print(f"open it with: rerun {summary['path']}")
        return 0
    try:
        task = task_lib.load(args.task)
    except task_lib.TaskError as exc:
        print(f"error: {exc}")
        return 2
    out = Path(args.out) if args.out is not None else Path("runs") / f"{task.name}.rrd"
    summary = record_episodes(task, args.policy, args.episodes or 1, out, seed=args.seed)
    for k in range(summary["episodes"]):
        print(f"episode {k} (seed {summary['seeds'][k]}): {summary['events'][k]} after {summary['steps'][k]} steps, "
              f"return {summary['returns'][k]:g}")
    print(f"wrote {summary['path']} ({summary['total_steps']} steps, {summary['frames']} frames)")
    print(f"open it with: rerun {summary['path']}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry point: ``python -m mbb_suite.viz.replay --task car ...``."""
    parser = argparse.ArgumentParser(prog="mbb-suite")
    sub = parser.add_subparsers(dest="command", required=True)
    add_replay_parser(sub)
    args = parser.parse_args(["replay", *(argv if argv is not None else sys.argv[1:])])
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
