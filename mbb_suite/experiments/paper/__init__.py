"""The paper's figures and table, one function per ``make`` target (``mbb-suite figure NAME``).

Every target runs its sweep files (``baselines/sweeps/<name>*.toml``; finished cells are skipped, a
killed one resumes), aggregates the cells and writes ``RESULTS/figures/<name>.png``, ``<name>.csv``
(the numbers behind it) and ``<name>.json`` (budget, cells, wall time). All runs live in
``RESULTS/runs`` (shared between targets: fig2 and table1 read the same cells) and the gradient-probe
run of fig6 in ``RESULTS/probe``.

Budgets: the default is the paper's (the sweep files: 300K steps, 5 seeds); ``timesteps``/``seeds``
override it; ``quick`` runs the same pipeline at a tiny budget (1 seed, a few short PPO iterations,
a short TD3 warm-up) in about a minute per target, which is what the tests use. A results folder
holds a single budget: reusing it with another one is an error (see ``runner``).

==========  ======================================================================================
target      what
==========  ======================================================================================
fig2        return and success rate vs samples, PPO lambda = 1, baseline + 4 MBB variants, car/quad
table1      final return and success per variant and task: mean +- std and IQM with 95 % stratified
            bootstrap CIs (rliable), over seeds; plus the IQM success over both tasks
fig3        Trap-Goal goal and trap rates vs samples, baseline vs VI-fixed (lambda = 0.95), and
            example trajectories of the final policies
fig4        TD(lambda) MBB: car VI-fixed and quadrotor MPC-fixed at lambda = 0.95, 0.85 vs baseline
fig5        cosine similarity of estimated vs full-sample policy gradients over sample sizes 2^7...,
            Trap-Goal trap- and goal-reaching policies at fig3's snapshots (iterations 60/130/200)
fig6        (a) raw advantage ranges per 10-iteration bin, (b) largest singular value of the
            covariance of 1024 per-sample gradients per iteration, VI-fixed vs ghost baseline
fig7        TD3 vs MBB-TD3, car and quadrotor
==========  ======================================================================================

Layout: :mod:`~mbb_suite.experiments.paper.common` (the budget, running sweeps, cell folders, writing
a figure's PNG/CSV/JSON) and one module per target: ``fig2_curves``, ``table1_scores``,
``fig3_trap_goal``, ``fig4_td_lambda``, ``fig5_gradients``, ``fig6_variance``, ``fig7_td3``. This
package re-exports their public names (``paper.fig5``, ``paper.cosine_curves``, ...).
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from mbb_suite.experiments.paper.common import (
    COLOURS, CURVE_FIELDS, QUICK_PPO, QUICK_TD3, Budget, run_sweeps,
)
from mbb_suite.experiments.paper.fig2_curves import fig2
from mbb_suite.experiments.paper.fig3_trap_goal import fig3
from mbb_suite.experiments.paper.fig4_td_lambda import fig4
from mbb_suite.experiments.paper.fig5_gradients import (
    FIG5_FIELDS, PAIRS, advantages_on, choose_trap_and_goal_runs, collect_samples, cosine_curves, fig5,
)
from mbb_suite.experiments.paper.fig6_variance import FIG6_FIELDS, fig6
from mbb_suite.experiments.paper.fig7_td3 import fig7
from mbb_suite.experiments.paper.table1_scores import TABLE_FIELDS, final_scores, iqm_intervals, table1

__all__ = [
    "TARGETS", "FIGURES", "Budget", "make_target", "add_figure_parser", "run_sweeps", "COLOURS", "QUICK_PPO",
    "QUICK_TD3", "CURVE_FIELDS", "TABLE_FIELDS", "FIG5_FIELDS", "FIG6_FIELDS", "PAIRS", "fig2", "table1", "fig3",
    "fig4", "fig5", "fig6", "fig7", "final_scores", "iqm_intervals", "choose_trap_and_goal_runs",
    "collect_samples", "advantages_on", "cosine_curves",
]

TARGETS = ("fig2", "table1", "fig3", "fig4", "fig5", "fig6", "fig7")

FIGURES = {"fig2": fig2, "table1": table1, "fig3": fig3, "fig4": fig4, "fig5": fig5, "fig6": fig6, "fig7": fig7}


def make_target(name: str, results: "str | Path" = "results", budget: Budget = Budget(), workers: int | None = None
                ) -> Path:
    """Run one target (``fig2`` ... ``fig7``, ``table1``) and return the PNG it wrote."""
    if name not in FIGURES:
        raise ValueError(f"unknown target {name!r}, expected one of {', '.join(TARGETS)} or 'all'")
    return FIGURES[name](Path(results), budget, workers)


def add_figure_parser(subparsers) -> None:
    p = subparsers.add_parser("figure", help="reproduce a figure/table of the paper (runs its sweep, then plots)")
    p.add_argument("name", choices=[*TARGETS, "all"])
    p.add_argument("--results", default="results", help="results root: runs in RESULTS/runs, figures in RESULTS/figures")
    p.add_argument("--quick", action="store_true", help="tiny budget (a pipeline check in about a minute)")
    p.add_argument("--timesteps", type=int, help="steps per run (default: the paper's 300K)")
    p.add_argument("--seeds", type=int, help="seeds per cell (default: the paper's 5)")
    p.add_argument("--workers", type=int, help="parallel cells (default: all cores; 1 runs them in this process)")
    p.add_argument("--protocol", default="paper", help="training machinery: paper (the reference's, default) | fair")
    p.add_argument("--v0", action="store_true", help="the v0 tasks (car_v0, quadrotor_v0, trap_goal_v0)")
    p.add_argument("--tasks", help="only these of the target's tasks (its panels), comma-separated, e.g. car")
    p.add_argument("--engine", choices=["sb3", "batched"], default="sb3",
                   help="sb3 (default) | batched: each arm's PPO seeds as one batch (TD3 and fig6 stay sb3); "
                        "the figure is written as NAME_..._batched.*")
    p.add_argument("--batch", type=int, default=10, help="at most this many seeds per batch (--engine batched)")
    p.add_argument("--from-archive", action="store_true",
                   help="rebuild from the archive without training: the target's cells (same budget) are written "
                        "from it into RESULTS/runs, then the figure is drawn (docs/archive.md)")
    p.add_argument("--archive", default=None, help="archive folder for --from-archive (default: $MBB_ARCHIVE, "
                                                    "else baselines/archive)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="flip one protocol option on top of --protocol (repeatable), e.g. --option forced_reset=fresh; "
                        "the figure is written as NAME_KEY-VALUE.* beside the protocol's own")
    p.set_defaults(func=_run_figure)


def _run_figure(args) -> int:
    from mbb_suite.io.checks import UserError, check_int

    check_int("--workers", args.workers, 1, optional=True)
    tasks = tuple(t.strip() for t in args.tasks.split(",")) if args.tasks else ()
    if args.tasks is not None and (not tasks or not all(tasks)):
        raise UserError(f"--tasks {args.tasks!r}: expected comma-separated task names, e.g. car,quadrotor")
    from mbb_suite.experiments.cell import parse_options

    budget = Budget(args.timesteps, args.seeds, args.quick, args.protocol, args.v0, tasks, parse_options(args.option),
                    args.engine, args.batch)
    rebuilt = 0
    for name in TARGETS if args.name == "all" else (args.name,):
        started = time.time()
        if args.from_archive:
            from mbb_suite.experiments.paper.archived import NOT_REBUILDABLE, missing_cells, rebuild

            if args.name == "all" and name in NOT_REBUILDABLE:
                print(f"{name}: not rebuildable from the archive ({NOT_REBUILDABLE[name]}), skipped")
                continue
            if args.name == "all":   # every rebuildable figure: a target whose cells are not archived is skipped
                absent = missing_cells(name, budget, args.archive)
                if absent:
                    print(f"{name}: skipped, {len(absent)} of its cells not in the archive (e.g. {absent[0]})")
                    continue
            png = rebuild(name, budget, Path(args.results), make_target, args.archive)
        else:
            png = make_target(name, args.results, budget, args.workers)
        rebuilt += 1
        print(f"{name}: wrote {png}, {png.with_suffix('.csv')} ({time.time() - started:.0f} s, {budget.label})")
    if args.name == "all" and args.from_archive:
        from mbb_suite.experiments import arenas_archived
        from mbb_suite.experiments.paper.archived import registered_targets, rebuild

        for entry, (name, recorded) in registered_targets(args.archive).items():   # each at its own budget
            if recorded == budget:
                continue                                    # drawn above
            started = time.time()
            png = rebuild(name, recorded, Path(args.results), make_target, args.archive)
            rebuilt += 1
            print(f"{entry}: wrote {png}, {png.with_suffix('.csv')} ({time.time() - started:.0f} s, {recorded.label})")

        for name, entry in arenas_archived.registered(args.archive).items():   # the arena experiment's figures
            if not entry["rebuildable"]:
                print(f"{name}: skipped ({entry['why']})")
                continue
            started = time.time()
            # each registered arena figure in its own results folder (two budgets' cells share folder names),
            # then its files copied into RESULTS/figures under the registered name (arenas, arenas_153k, ...)
            own = Path(args.results) / "arenas_from_archive" / Path(name).name
            report = arenas_archived.rebuild_registered(name, own, args.archive, progress=False)
            figures = Path(args.results) / "figures"
            figures.mkdir(parents=True, exist_ok=True)
            for ext in ("png", "csv", "json"):
                shutil.copyfile(own / "figures" / f"{report['figure']}.{ext}", figures / f"{Path(name).name}.{ext}")
            rebuilt += 1
            print(f"{name}: wrote {figures / Path(name).name}.png/.csv/.json "
                  f"({time.time() - started:.0f} s, {report['budget']})")
        if not rebuilt:
            raise UserError(f"figure all --from-archive: no figure of this budget ({budget.label}) has its cells in "
                            f"the archive")
    return 0
