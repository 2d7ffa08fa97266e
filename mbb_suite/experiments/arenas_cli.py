"""``mbb-suite arenas-experiment``: the command line of the arena experiment (:mod:`mbb_suite.experiments.arenas`
trains and reports it, :mod:`mbb_suite.experiments.arenas_archived` rebuilds it from the archive; this module
is above both, so that neither imports the other's way back)."""

from __future__ import annotations

from mbb_suite.experiments.arenas import LAM, SEEDS, TEST_ARENAS, Settings, run
from mbb_suite.io.checks import UserError




def add_arenas_experiment_parser(subparsers) -> None:
    p = subparsers.add_parser("arenas-experiment",
                              help="PPO baseline vs VI-fixed trained on 1, 10, 100 arenas of a family, evaluated on "
                                   "held-out test arenas (make arenas)")
    p.add_argument("--results", default="results", help="results root: cells in RESULTS/arenas, the figure, CSV and "
                                                        "JSON in RESULTS/figures")
    p.add_argument("--family", default="car_arenas", help="arena family (tasks/families/), default car_arenas")
    p.add_argument("--quick", action="store_true", help="a pipeline check: 1 and 2 train arenas, 3 test arenas, "
                                                        "1 seed, 512 steps")
    p.add_argument("--timesteps", type=int, help="steps per cell (default: the base task's 300K)")
    p.add_argument("--seeds", type=int, help=f"seeds per arm (default {SEEDS})")
    p.add_argument("--workers", type=int, help="parallel batches / evaluations (default: all cores)")
    p.add_argument("--train-arenas", help="comma-separated numbers of train arenas (default 1,10,100)")
    p.add_argument("--test-arenas", type=int, help=f"held-out test arenas, one episode each (default {TEST_ARENAS})")
    p.add_argument("--lam", type=float, help=f"GAE lambda of both arms (default {LAM})")
    p.add_argument("--protocol", default="paper", help="training machinery: paper (default) | fair")
    p.add_argument("--engine", choices=["sb3", "batched"], default="batched",
                   help="batched (default: each arm's seeds as one batch) | sb3")
    p.add_argument("--batch", type=int, default=10, help="at most this many seeds per batch (--engine batched)")
    p.add_argument("--from-archive", action="store_true",
                   help="no training: the cells of these settings (budget flags as for training) are written from the "
                        "archive into RESULTS/arenas with their stored evaluations, then the figure, CSV and JSON "
                        "(docs/archive.md)")
    p.add_argument("--archive", metavar="DIR", help="archive folder for --from-archive (default: $MBB_ARCHIVE, "
                                                    "else baselines/archive)")
    p.add_argument("--reevaluate", action="store_true",
                   help="with --from-archive: evaluate every cell again from its archived weights (model.zip rebuilt) "
                        "instead of reading its stored evaluation, and say whether the two agree")
    p.set_defaults(func=_run_cli)


def _parse_counts(text: "str | None") -> "tuple | None":
    if text is None:
        return None
    try:
        return tuple(int(t) for t in text.split(","))
    except ValueError:
        raise UserError(f"--train-arenas {text!r}: expected comma-separated integers, e.g. 1,10,100") from None


def _run_cli(args) -> int:
    settings = Settings.make(args.quick, results=args.results, family=args.family,
                             train_arenas=_parse_counts(args.train_arenas), test_arenas=args.test_arenas,
                             seeds=args.seeds, timesteps=args.timesteps, lam=args.lam, protocol=args.protocol,
                             engine=args.engine, batch=args.batch)
    if args.from_archive:
        from mbb_suite.experiments import arenas_archived

        arenas_archived.rebuild(settings, args.archive, reevaluate=args.reevaluate, workers=args.workers)
        return 0
    if args.archive or args.reevaluate:
        raise UserError(f"{'--archive' if args.archive else '--reevaluate'}: only with --from-archive")
    run(settings, args.workers)
    return 0
