"""``mbb-suite vi``: solve a task's V^M, or an arena's (``--family F --arena I``: docs/design.md D12), and
write the artifact (:func:`add_vi_parser`, :func:`run_vi`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from mbb_suite import task as task_lib
from mbb_suite.vi.artifact import save
from mbb_suite.vi.settings import DEFAULT_GAMMA, MODES, read_settings
from mbb_suite.vi.solver import solve


def _default_out(task_name: str) -> Path:
    """The default output of ``mbb-suite vi``: ``<user data>/vi_<task>.npz`` (``$MBB_DATA`` or ``./data``,
    :func:`mbb_suite.paths.user_data_dir`), never the shipped ``baselines/``."""
    from mbb_suite import paths

    return paths.user_data_dir() / f"vi_{task_name}.npz"


def _grid_arg(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers like 101,101,72, got {text!r}")
    if any(n < 2 for n in sizes):
        raise argparse.ArgumentTypeError(f"every grid size must be >= 2, got {text!r}")
    return sizes


def _task_of(args: argparse.Namespace):
    """``(task, is_arena)``: ``--task``'s task, or arena ``--arena`` of ``--family`` (exactly one of them)."""
    from mbb_suite.io.checks import UserError

    family, arena = getattr(args, "family", None), getattr(args, "arena", None)
    if (args.task is None) == (family is None):
        raise UserError("give exactly one of --task and --family")
    if family is None:
        if arena is not None:
            raise UserError("--arena: needs --family (an arena family), not --task")
        return task_lib.load(args.task), False
    if arena is None:
        raise UserError("--family: needs --arena (the arena id: train 0 .. 2^20 - 1, test from 2^20)")
    from mbb_suite.task import TaskError, families

    if arena < 0:
        raise UserError(f"--arena must be an id >= 0, got {arena}")
    try:
        return families.arena(families.load_family(family), arena), True
    except (TaskError, ValueError) as exc:
        raise UserError(f"--family {family} --arena {arena}: {exc}") from None


def add_vi_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``vi`` sub-command: ``mbb-suite vi --task car [--grid 101,101,72] [--gamma 0.998] [--out P]``, or
    ``mbb-suite vi --family quadrotor_arenas --arena 1048576 [...]`` for an arena of a family."""
    p = subparsers.add_parser("vi", help="solve the grid value iteration V^M of a task's reduced model",
                              description="Grid value iteration on the reduced model; settings from the task's "
                                          "[vi] table. Writes an .npz artifact, by default <data>/vi_<task>.npz "
                                          "where <data> is $MBB_DATA if set, else ./data (the shipped "
                                          "baselines/ are only written with an explicit --out there, and an "
                                          "existing file there is only replaced with --force). With --family "
                                          "and --arena: the V^M of that arena of the family (its reduced model and "
                                          "the family's [vi]), read from or added to the arena cache "
                                          "<data>/arenas unless --grid, --mode or --max-sweeps change it; by "
                                          "default written to <data>/vi_<family>-<arena>.npz.")
    p.add_argument("--task", default=None, help="task name (car, quadrotor, trap_goal) or path to a task .toml")
    p.add_argument("--family", default=None,
                   help="an arena family (tasks/families/, or a family .toml) instead of --task; needs --arena")
    p.add_argument("--arena", type=int, default=None,
                   help="with --family: the arena id (train 0 .. 2^20 - 1, test from 2^20)")
    p.add_argument("--split", choices=["train", "test"], default=None,
                   help="with --family and --n (no --arena): precompute the V^M of the split's first N accepted "
                        "arenas into the arena cache (as `mbb-suite arenas --precompute`)")
    p.add_argument("--n", type=int, default=None, help="with --family --split: how many accepted arenas")
    p.add_argument("--grid", type=_grid_arg, default=None, help="grid sizes per state axis, e.g. 101,101,72")
    p.add_argument("--gamma", type=float, default=DEFAULT_GAMMA,
                   help=f"RL discount per env step (default {DEFAULT_GAMMA}, PPO; TD3 uses 0.99)")
    p.add_argument("--mode", choices=MODES, default=None, help="backup (default: the task's vi.mode)")
    p.add_argument("--max-sweeps", type=int, default=None, help="sweep limit (default: the task's vi.max_sweeps)")
    p.add_argument("--out", type=Path, default=None,
                   help="output .npz (default <data>/vi_<task>.npz, <data> = $MBB_DATA or ./data)")
    p.add_argument("--force", action="store_true",
                   help="allow --out to replace an existing shipped artifact in baselines/")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run_vi)
    return p


def run_vi(args: argparse.Namespace) -> int:
    from mbb_suite.io.checks import UserError, check_int, check_number

    check_number("--gamma", args.gamma, 0.0, 1.0, low_open=True)
    check_int("--max-sweeps", getattr(args, "max_sweeps", None), 1, optional=True)
    from mbb_suite import paths

    split, n = getattr(args, "split", None), getattr(args, "n", None)
    if split is not None or n is not None:          # precompute a split's arenas (docs/tasks.md, arena families)
        if getattr(args, "family", None) is None or getattr(args, "arena", None) is not None or split is None or n is None:
            raise UserError("--split and --n: give both, with --family and without --arena (the V^M of the split's "
                            "first N accepted arenas)")
        from mbb_suite.vi.arenas_cli import run_arenas

        return run_arenas(argparse.Namespace(family=args.family, split=split, n=n, episodes=0, precompute=True,
                                             json=False, quiet=False))
    task, cached = _task_of(args)
    out = paths.output_path(args.out, f"vi_{task.name}.npz", getattr(args, "force", False))
    settings = read_settings(task, args.grid)
    if getattr(args, "mode", None):
        settings = settings.replace(mode=args.mode)
    if cached and args.grid is None and not getattr(args, "mode", None) and getattr(args, "max_sweeps", None) is None:
        from mbb_suite.vi.arenas import solve_arena

        result = solve_arena(task, args.gamma)        # the arena's cached V^M (solved and cached if new)
    else:
        result = solve(task, gamma=args.gamma, settings=settings, progress=not getattr(args, "quiet", False),
                       max_sweeps=getattr(args, "max_sweeps", None))
    out = save(result, out)
    m = result.metadata
    discount = (f"discount {m['discount_per_backup']:g} per backup (D6 overridden)" if m.get("discount_override")
                else f"gamma {m['gamma']}")
    print(f"vi {task.name}: grid {'x'.join(map(str, result.grid.size))}, {m['mode']}, {discount}, "
          f"Δt {m['vi_dt']} s: {m['sweeps']} sweeps in {m['seconds']:.1f} s, residual {m['residual']:.3g} "
          f"({'converged' if m['converged'] else 'NOT converged'}) -> {out}")
    return 0 if m["converged"] else 1
