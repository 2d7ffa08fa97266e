"""The ablation study read from the archive (D13): ``mbb-suite ablations --from-archive`` and the study
items of ``mbb-suite compare --against ablations:ITEM:ARM``.

An item's cells are resolved as training resolves them (:func:`mbb_suite.experiments.ablations.cells`:
the same :class:`~mbb_suite.experiments.spec.CellSpec`, folders and identities, for one engine), and each
is looked up in the archive by its key (``<task folder>/<cell>/seed<k>``) and identity; a cell the
archive does not hold may be read from a results folder's study cells instead (``results``: the
finished cell in ``RESULTS/ablations/runs/…`` whose ``config.json`` records the same identity). A cell
whose settings changed has another identity and is not used. Nothing is trained and nothing is made up:
an item with a cell found nowhere is *missing*, named with the cells it lacks.

``ablations --from-archive`` writes every cell of each complete item into ``RESULTS/ablations/runs/…``
as a finished cell (PPO: ``config.json``, ``progress.csv``, ``DONE`` and the ``model.zip`` rebuilt from
the stored weights, whose saved KL stops the table reads; TD3: the rows only), then writes the study's
table from them exactly as a report of the trained cells does (the same CSV bytes); the missing items
are left out of the table and listed. This module builds the ``mbb-suite ablations`` parser
(:func:`add_ablations_parser`: the study's own, with ``--from-archive`` and ``--archive``), so that the
study's module does not import it back.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from mbb_suite.io.atomic import write_text
from mbb_suite.io.checks import UserError, check_int

ENGINES = ("sb3", "batched")


def archive_key(spec) -> str:
    """The archive's key of a cell (``archive._key_of``): ``<task folder>/<cell>/seed<k>``, without the
    ``item-NAME/`` folder of an item with overrides (its identity tells such cells apart)."""
    return f"{spec.task_folder}/{spec.cell}/seed{spec.seed}"


@dataclass
class Found:
    """Where each cell of one item's arms is: ``sources[variant]`` per seed ``("archive", entry)``,
    ``("results", folder)`` or ``None`` (found nowhere)."""
    item: str
    engine: str
    specs: dict                                   # {variant: [CellSpec per seed]}
    base: Path                                    # the cells root they were resolved under
    sources: dict = field(default_factory=dict)   # {variant: [source per seed]}

    def rel(self, spec) -> tuple[str, ...]:
        """The parts of the cell's folder below the study's cells root."""
        return spec.run_dir.relative_to(self.base).parts

    @property
    def missing(self) -> list[str]:
        """``key (identity)`` of every cell found nowhere."""
        return [f"{archive_key(s)} ({s.identity})" for v, specs in self.specs.items()
                for s, src in zip(specs, self.sources[v]) if src is None]

    @property
    def complete(self) -> bool:
        return not self.missing

    def found(self, variant: str) -> int:
        return sum(src is not None for src in self.sources[variant])


def locate(study, items, engine: str, results=None, root=None, *, quick: bool = False, timesteps=None,
           seeds=None) -> dict:
    """``{item name: Found}`` for ``items`` (names) of ``study`` trained by ``engine``: every cell looked
    up in the archive ``root`` and, where it is not there, among the finished study cells of the results
    folder ``results`` (``RESULTS/ablations/runs``; ``quick``: ``…/quick``)."""
    from mbb_suite.experiments import ablations, archive

    if engine not in ENGINES:
        raise UserError(f"engine {engine!r}: expected one of {', '.join(ENGINES)}")
    entries = {(e["key"], e["identity"]): e for e in archive.list_cells(root)}
    with tempfile.TemporaryDirectory() as tmp:
        table = ablations.cells(study, tmp, quick, timesteps, seeds, tuple(items), engine)
        base = ablations.cells_root(tmp, quick)
    results_root = ablations.cells_root(results, quick) if results is not None else None
    out = {}
    for name, per_variant in table.items():
        found = Found(name, engine, per_variant, base)
        for variant, specs in per_variant.items():
            sources = []
            for spec in specs:
                entry = entries.get((archive_key(spec), spec.identity))
                folder = None if entry else _results_cell(spec, found.rel(spec), results_root)
                sources.append(("archive", entry) if entry else ("results", folder) if folder else None)
            found.sources[variant] = sources
        out[name] = found
    return out


def _results_cell(spec, rel: tuple, results_root: "Path | None") -> "Path | None":
    from mbb_suite.experiments.spec import recorded_identity

    if results_root is None:
        return None
    folder = results_root.joinpath(*rel)
    if (folder / "DONE").is_file() and (folder / "progress.csv").is_file() and recorded_identity(folder) == spec.identity:
        return folder
    return None


def _write_cell(spec, source, dest: Path, root=None) -> None:
    """Write the cell found at ``source`` into ``dest`` as a finished cell (module docstring)."""
    from mbb_suite.experiments import archive
    from mbb_suite.experiments.spec import recorded_identity

    kind, where = source
    if kind == "results":
        if where.resolve() == dest.resolve():
            return
        raise UserError(f"{dest}: --from-archive reads cells of another results folder ({where}); "
                        f"write into that folder or archive it (`mbb-suite archive add {where.parent}`)")
    if (dest / "config.json").exists() and recorded_identity(dest) != spec.identity:
        raise UserError(f"{dest} holds another run (identity {recorded_identity(dest)}, the archived cell "
                        f"{spec.identity}): rebuild into another --results folder")
    if spec.algo == "ppo":   # the table reads the KL stops from the saved model
        archive.materialise(where["id"], dest, root)
        return
    stored = archive.read_cell(where["id"], root)
    dest.mkdir(parents=True, exist_ok=True)
    write_text(dest / "config.json", stored["config_text"])
    write_text(dest / "progress.csv", stored["progress_csv"])
    write_text(dest / "DONE", stored["final"].get("done") or f"{spec.total_timesteps}\n")


def materialise_study(study, results, engine: str = "sb3", root=None, *, only=None, quick: bool = False,
                      timesteps=None, seeds=None) -> tuple[list[str], dict, dict]:
    """Write the cells of every complete item (``only``: of these items) from the archive into the study's
    folder below ``results``; returns ``(complete item names, {missing item name: [missing cells]},
    {item name: its number of cells})``."""
    from mbb_suite.experiments import ablations

    names = list(only) if only else [i.name for i in study.items]
    located = locate(study, names, engine, None, root, quick=quick, timesteps=timesteps, seeds=seeds)
    complete = [n for n in names if located[n].complete]
    missing = {n: located[n].missing for n in names if not located[n].complete}
    counts = {n: sum(len(specs) for specs in located[n].specs.values()) for n in names}
    base = ablations.cells_root(results, quick)
    written = set()
    for name in complete:
        for variant, specs in located[name].specs.items():
            for spec, source in zip(specs, located[name].sources[variant]):
                dest = base.joinpath(*located[name].rel(spec))
                if dest not in written:
                    _write_cell(spec, source, dest, root)
                    written.add(dest)
    return complete, missing, counts


def rebuild(study, results, engine: str = "sb3", root=None, *, only=None, quick: bool = False, timesteps=None,
            seeds=None) -> dict:
    """The study's table from the archive alone into ``RESULTS/figures/<stem>.{csv,md,png}`` (the stem of
    :func:`~mbb_suite.experiments.ablations.table_stem`): the complete items' cells materialised, then
    :func:`~mbb_suite.experiments.ablations.report` over them. Returns ``{"rows", "items", "missing",
    "cells" (per item), "stem"}``; raises :class:`UserError` when no item is complete, naming the missing
    items (and the other engine's complete items where it has some)."""
    from mbb_suite.experiments import ablations, archive

    complete, missing, counts = materialise_study(study, results, engine, root, only=only, quick=quick,
                                                  timesteps=timesteps, seeds=seeds)
    if not complete:
        other = next(e for e in ENGINES if e != engine)
        names = list(only) if only else [i.name for i in study.items]
        there = [n for n, f in locate(study, names, other, None, root, quick=quick, timesteps=timesteps,
                                      seeds=seeds).items() if f.complete]
        hint = (f"; the archive holds every {other} cell of {', '.join(there)} (--engine {other})" if there else "")
        raise UserError(f"ablations --from-archive: no item has all its {engine} cells in the archive "
                        f"{archive.archive_root(root)} (missing: {', '.join(missing)}){hint}")
    rows = ablations.report(study, results, quick=quick, timesteps=timesteps, seeds=seeds, only=tuple(complete),
                            engine=engine)
    return {"rows": rows, "items": complete, "missing": missing, "cells": counts,
            "stem": ablations.table_stem(quick, engine)}


def register(study, engine: str = "batched", root=None, name: "str | None" = None, quick: bool = False) -> dict:
    """Record the study's table for ``engine`` (``quick``: at its quick budget) in the archive's ``figures``
    table (as ``name``, default its table stem, e.g. ``ablations_batched``): the keys of the cells of its
    complete items, and those items (``archive verify`` then checks the cells are present)."""
    from mbb_suite.experiments import ablations, archive

    located = locate(study, [i.name for i in study.items], engine, None, root, quick=quick)
    complete = sorted(n for n, f in located.items() if f.complete)
    keys = sorted({archive_key(s) for n in complete for specs in located[n].specs.values() for s in specs})
    why = (f"rebuilds the items whose {engine} cells are all archived ({len(complete)} of {len(located)}: "
           f"{', '.join(complete) or 'none'}); the others are reported missing")
    return archive.set_figure(name or ablations.table_stem(quick, engine), keys, bool(complete), why, root,
                              items=complete)


def item_runs(study, against: str, item: str, arm: str, engines=ENGINES, results=None, root=None,
              quick: bool = False) -> tuple[str, list]:
    """``(label, [(key, progress text, where)])``: the seeds of ``arm`` of study ``item`` (the reference
    ``against`` of ``compare``; ``quick``: at the study's quick budget), from the first engine of
    ``engines`` with a cell found (archive first, then the results folder ``results``). Raises :class:`UserError` naming the item, the arm and the cells
    found nowhere."""
    from mbb_suite.experiments import archive

    names = [i.name for i in study.items]
    if item not in names:
        raise UserError(f"--against {against!r}: the study {study.path} has no item {item!r} "
                        f"(has: {', '.join(names)})")
    arms = study.groups[study.item(item).group].variants
    if arm not in arms:
        raise UserError(f"--against {against!r}: item {item} has no arm {arm!r} (its arms: {', '.join(arms)})")
    tried = []
    for engine in engines:
        found = locate(study, [item], engine, results, root, quick=quick)[item]
        if not found.found(arm):
            tried.append(f"{engine}: {', '.join(f'{archive_key(s)} ({s.identity})' for s in found.specs[arm])}")
            continue
        runs, absent = [], []
        for spec, source in zip(found.specs[arm], found.sources[arm]):
            if source is None:
                absent.append(archive_key(spec))
            elif source[0] == "archive":
                runs.append((archive_key(spec), archive.read_cell(source[1]["id"], root)["progress_csv"],
                             source[1]["id"]))
            else:
                runs.append((archive_key(spec), (source[1] / "progress.csv").read_text(), str(source[1])))
        archived = sum(src is not None and src[0] == "archive" for src in found.sources[arm])
        origin = [f"{archived} archived"] * bool(archived) + [f"{len(runs) - archived} from {results}"] * bool(
            len(runs) - archived) + [f"{len(absent)} not found: {', '.join(absent)}"] * bool(absent)
        return f"study item {item} {arm} ({engine}; {', '.join(origin)})", runs
    where = f"the archive {archive.archive_root(root)}" + (f" or {results}" if results is not None else "")
    raise UserError(f"--against {against!r}: no cell of item {item}'s {arm} arm in {where} (looked for "
                    f"{'; '.join(tried)}); `--results DIR` reads a results folder's study cells")


def study_file(path=None):
    """The study (``path``, default the shipped ``baselines/ablations.toml``)."""
    from mbb_suite.experiments import ablations
    from mbb_suite.paths import data_dir

    return ablations.load_study(path or data_dir("baselines") / "ablations.toml")


def describe(result: dict) -> str:
    """What :func:`rebuild` read and what it left out, in two lines (the missing items by name)."""
    missing, total = result["missing"], result.get("cells", {})
    lines = [f"from the archive: {len(result['items'])} item(s): {', '.join(result['items'])}"]
    if missing:
        first = next(iter(missing.values()))[0]
        lines.append(f"missing, left out of the table ({len(missing)} item(s), cells not in the archive): "
                     + ", ".join(f"{n} ({len(c)} of {total.get(n, len(c))} cells)" for n, c in missing.items())
                     + f"; e.g. {first}")
    return "\n".join(lines)


def add_ablations_parser(subparsers) -> None:
    """``mbb-suite ablations``: :func:`mbb_suite.experiments.ablations.add_ablations_parser` plus
    ``--from-archive`` and ``--archive DIR``."""
    from mbb_suite.experiments import ablations

    ablations.add_ablations_parser(subparsers)
    p = subparsers.choices["ablations"]
    p.add_argument("--from-archive", action="store_true",
                   help="write the table from the archive's cells (no training; the items whose cells are not "
                        "all archived are listed as missing and left out)")
    p.add_argument("--archive", metavar="DIR", help="archive folder for --from-archive (default: $MBB_ARCHIVE, "
                                                    "else baselines/archive)")
    train = p.get_default("func")
    p.set_defaults(func=lambda args: _run(args, train))


def _run(args, train) -> int:
    if not args.from_archive:
        if args.archive:
            raise UserError("--archive DIR: only with --from-archive")
        return train(args)
    clash = [flag for flag, used in (("--report", args.report), ("--ledger", args.ledger), ("--table", args.table),
                                     ("--retrain", args.retrain)) if used]
    if clash:
        raise UserError(f"--from-archive reads the archive alone: not with {', '.join(clash)}")
    study = study_file(args.study)
    check_int("--timesteps", args.timesteps, 1, optional=True)
    check_int("--seeds", args.seeds, 1, optional=True)
    only = tuple(s.strip() for s in args.items.split(",") if s.strip()) if args.items else None
    for name in only or ():
        study.item(name)
    result = rebuild(study, args.results, args.engine, args.archive, only=only, quick=args.quick,
                     timesteps=args.timesteps, seeds=args.seeds)
    print(describe(result))
    print(f"wrote {Path(args.results) / 'figures' / result['stem']}.csv/.md/.png ({len(result['rows'])} rows)")
    return 0
