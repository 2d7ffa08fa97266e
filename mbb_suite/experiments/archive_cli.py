"""``mbb-suite archive add | verify | list | materialise``: the command line of :mod:`mbb_suite.experiments.archive`
(the archive of finished cells, ``baselines/archive``; docs/archive.md)."""

from __future__ import annotations

import json

from mbb_suite.experiments import archive as _archive
from mbb_suite.experiments.archive import (ARCHIVE_ENV, ARENA_FIELDS, ENTRY_FIELDS, add, archive_root, list_cells,
                                          materialise, verify)


def add_archive_parser(subparsers) -> None:
    p = subparsers.add_parser("archive", help="the archive of finished cells (baselines/archive): add, verify, list",
                              description=_archive.__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="archive_command", required=True)
    root_help = f"archive folder (default: ${ARCHIVE_ENV}, else the shipped baselines/archive)"
    q = sub.add_parser("add", help="archive every finished cell below RESULTS_DIR (refuses unfinished ones)")
    q.add_argument("results", nargs="+", metavar="RESULTS_DIR")
    q.add_argument("--skip-unfinished", action="store_true", help="list unfinished cells as skipped, not refuse")
    q.add_argument("--root", help=root_help)
    q.set_defaults(func=_run_add)
    q = sub.add_parser("verify", help="check every file's sha256, every identity and every figure's cells")
    q.add_argument("--root", help=root_help)
    q.set_defaults(func=_run_verify)
    q = sub.add_parser("list", help="the archived cells with their bytes")
    q.add_argument("--json", action="store_true", help="one JSON object per cell")
    q.add_argument("--root", help=root_help)
    q.set_defaults(func=_run_list)
    q = sub.add_parser("materialise", help="write an archived cell as a run folder (config, progress, model.zip)")
    q.add_argument("id")
    q.add_argument("--out", required=True, help="the run folder to write")
    q.add_argument("--root", help=root_help)
    q.set_defaults(func=lambda args: print(f"wrote {materialise(args.id, args.out, args.root)}") or 0)


def _run_add(args) -> int:
    report = add(args.results, args.root, args.skip_unfinished)
    for cid in report["added"]:
        print(f"added {cid}")
    for cid in report["same"]:
        print(f"same  {cid} (already archived)")
    for folder in report["skipped"]:
        print(f"skip  {folder} (unfinished)")
    print(f"{len(report['added'])} added, {len(report['same'])} already archived -> {archive_root(args.root)}")
    return 0


def _run_verify(args) -> int:
    problems = verify(args.root)
    for problem in problems:
        print(f"problem: {problem}")
    n = len(list_cells(args.root)) if not problems else "?"
    print(f"{archive_root(args.root)}: " + (f"{len(problems)} problem(s)" if problems else f"{n} cells, all verified"))
    return 1 if problems else 0


def _run_list(args) -> int:
    cells = list_cells(args.root)
    for e in cells:
        if args.json:
            print(json.dumps({k: e.get(k) for k in ENTRY_FIELDS + ARENA_FIELDS}, sort_keys=True))
        else:
            lam = "-" if e["lam"] is None else f"{e['lam']:g}"
            arenas = f"{e['family']} n_arenas {e['n_arenas']} " if e.get("family") else ""
            print(f"{e['id']}  {arenas}{e['algo']} {e['variant']} lam {lam} seed {e['seed']} {e['timesteps']} steps "
                  f"{e['protocol']} {e['engine']}  {e['bytes']} bytes")
    if not args.json:
        print(f"{len(cells)} cells, {sum(e['bytes'] for e in cells)} bytes in {archive_root(args.root)}")
    return 0
