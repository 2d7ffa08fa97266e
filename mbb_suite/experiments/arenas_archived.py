"""The arena experiment from the archive (D13): ``mbb-suite arenas-experiment --from-archive`` and the
arena figures of ``make figures FROM=archive``.

The experiment's cells are resolved as training resolves them (:func:`mbb_suite.experiments.arenas.cells`
under the same :class:`~mbb_suite.experiments.arenas.Settings`: the same
:class:`~mbb_suite.experiments.spec.CellSpec`, folders and identities, the family's content hash and
``n_arenas`` among them), and each is looked up in the archive by its key
(``<family>-n<N>/<cell>/seed<k>``) and identity. An arena cell is archived with its held-out evaluation
(``eval_arenas.json``, byte for byte), so the rebuild writes each cell into ``RESULTS/arenas/…`` as a
finished, evaluated cell (``config.json``, ``progress.csv``, ``DONE``, ``eval_arenas.json``) and the
report reads those evaluations: the same CSV bytes as the training run's, nothing trained or
evaluated, no VI solved. A cell whose stored evaluation does not fit the settings (another
``--test-arenas``) and every cell under ``reevaluate`` is evaluated again from its archived weights (its
``model.zip`` rebuilt, :func:`mbb_suite.experiments.archive.materialise`); the policy is deterministic
and the episodes seeded, so on the same machine this gives the stored numbers again (``reevaluated``
in the JSON says whether it did).

The JSON's ``arena_ids`` are read from the stored evaluations (the training run's come from the
catalogue: the same ids); its ``rejections`` are ``null`` (counting them needs the VI of every arena
before the last accepted one, which the rebuild does not solve).
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

from mbb_suite.io.atomic import write_text
from mbb_suite.io.checks import UserError

EXPERIMENT = "arenas"   # the figures table's ``experiment`` of an arena figure
SETTINGS_FIELDS = ("family", "train_arenas", "test_arenas", "seeds", "timesteps", "lam", "protocol", "engine", "quick")


def archive_key(spec) -> str:
    return f"{spec.task_folder}/{spec.cell}/seed{spec.seed}"


def locate(settings, root=None) -> tuple[list, list]:
    """``(found, missing)``: ``[(spec, entry)]`` of the settings' cells the archive holds and ``[spec]`` of
    those it does not."""
    from mbb_suite.experiments import archive, arenas
    from mbb_suite.experiments.spec import resolve

    found, missing = [], []
    for spec in (resolve(c) for c in arenas.cells(settings)):
        entry = archive.lookup(archive_key(spec), spec.identity, root)
        if entry is None:
            missing.append(spec)
        else:
            found.append((spec, entry))
    return found, missing


def _wanted(settings, spec) -> dict:
    from mbb_suite.experiments.arenas import EVAL_SEED

    return {"identity": spec.identity, "episodes": settings.test_arenas, "n_train_arenas": spec.n_arenas,
            "eval_seed": EVAL_SEED}


def materialise_cells(settings, root=None, reevaluate: bool = False) -> list:
    """Write every cell of ``settings`` from the archive into ``RESULTS/arenas/…``; returns their specs, in
    the experiment's order. A cell whose stored evaluation fits the settings gets it back
    (``eval_arenas.json``); the others, and every cell under ``reevaluate``, get the ``model.zip`` rebuilt
    from the stored weights and no evaluation (the report evaluates them). Raises :class:`UserError`
    naming the cells the archive does not hold, or a folder that holds another run."""
    from mbb_suite.experiments import archive
    from mbb_suite.experiments.arenas import EVAL_FILE

    found, missing = locate(settings, root)
    if missing:
        listed = ", ".join(f"{archive_key(s)} ({s.identity})" for s in missing[:8])
        raise UserError(f"arenas --from-archive: {len(missing)} of {len(found) + len(missing)} cells are not in the "
                        f"archive {archive.archive_root(root)}: {listed}{' ...' if len(missing) > 8 else ''}; train "
                        f"them (`mbb-suite arenas-experiment` with the same settings) and `mbb-suite archive add` "
                        f"them")
    for spec, _ in found:
        config = spec.run_dir / "config.json"
        if config.exists():
            old = json.loads(config.read_text()).get("identity")
            if old != spec.identity:
                raise UserError(f"{spec.run_dir} holds another run (identity {old}, the archived cell "
                                f"{spec.identity}): rebuild into another --results folder")
    for spec, entry in found:
        stored = archive.read_cell(entry["id"], root)
        evaluation = json.loads(stored["eval_arenas"]) if stored["eval_arenas"] else {}
        fits = all(evaluation.get(k) == v for k, v in _wanted(settings, spec).items())
        if reevaluate or not fits:
            archive.materialise(entry["id"], spec.run_dir, root)
            (spec.run_dir / EVAL_FILE).unlink(missing_ok=True)
            continue
        spec.run_dir.mkdir(parents=True, exist_ok=True)
        write_text(spec.run_dir / "config.json", stored["config_text"])
        write_text(spec.run_dir / "progress.csv", stored["progress_csv"])
        write_text(spec.run_dir / "DONE", stored["final"].get("done") or f"{spec.total_timesteps}\n")
        write_text(spec.run_dir / EVAL_FILE, stored["eval_arenas"])
    return [spec for spec, _ in found]


def _arena_ids(settings, evaluations: list[dict]) -> dict:
    """The train and test arena ids of the report, from the evaluations (the catalogue's where the
    evaluations do not show every train arena: fewer episodes than the largest N)."""
    test = evaluations[0]["test"]["arenas"]
    if any(ev["test"]["arenas"] != test for ev in evaluations):
        raise UserError("arenas --from-archive: the cells' evaluations ran on different test arenas")
    n = max(settings.train_arenas)
    widest = next(ev for ev in evaluations if ev["n_train_arenas"] == n)
    train = widest["train"]["arenas"][:n]
    if len(train) < n:
        from mbb_suite.vi.arenas import Catalogue

        train = Catalogue(settings.family, "train").ids(n)
    return {"train": [int(a) for a in train], "test": [int(a) for a in test]}


def rebuild(settings, root=None, reevaluate: bool = False, workers: "int | None" = None,
            progress: bool = True) -> dict:
    """The figure, CSV and JSON of the arena experiment under ``settings`` from the archive alone, into
    ``RESULTS/figures/`` (module docstring); returns the JSON's content."""
    from mbb_suite.experiments import archive, arenas
    from mbb_suite.io.checks import check_int

    check_int("--workers", workers, 1, optional=True)
    started = time.time()
    specs = materialise_cells(settings, root, reevaluate)
    written = time.time()
    again = [s for s in specs if not (s.run_dir / arenas.EVAL_FILE).exists()]
    stored = {}
    if reevaluate:
        for spec in specs:
            entry = archive.lookup(archive_key(spec), spec.identity, root)
            stored[str(spec.run_dir)] = json.loads(archive.read_cell(entry["id"], root)["eval_arenas"] or "{}")
    evaluations = arenas.evaluate_all(settings, specs, workers or 1, progress=False)
    extra = {"from_archive": {"archive": str(archive.archive_root(root)), "cells": len(specs),
                              "evaluated_from_weights": len(again)}}
    if reevaluate:
        differ = [str(s.run_dir) for s, ev in zip(specs, evaluations)
                  if any(ev[split][k] != stored[str(s.run_dir)].get(split, {}).get(k)
                         for split in ("test", "train") for k in ("arenas", "success", "returns"))]
        extra["reevaluated"] = {"cells": len(specs), "identical_to_stored": len(specs) - len(differ), "differ": differ}
    seconds = {"materialise": round(written - started, 1), "evaluate": round(time.time() - written, 1)}
    report = arenas.write_report(settings, specs, evaluations, _arena_ids(settings, evaluations), None, seconds,
                                 started, progress, extra)
    if progress:
        where = f"{len(specs)} archived cells ({archive.archive_root(root)})"
        if reevaluate:
            r = extra["reevaluated"]
            where += (f", every one evaluated again from its weights in {seconds['evaluate']:.0f} s: "
                      f"{r['identical_to_stored']} of {r['cells']} identical to the stored evaluation")
        print(f"arenas: from {where}", flush=True)
    return report


def register(settings, root=None, name: "str | None" = None) -> dict:
    """Record the arena figure of ``settings`` in the archive's ``figures`` table (as ``name``, default
    ``docs/img/arenas/<stem>``, where the committed figure lives): the keys of its cells, rebuildable
    where every cell is archived, with ``experiment`` and the ``settings`` it rebuilds with
    (:func:`rebuild_registered`, ``make figures FROM=archive``)."""
    from mbb_suite.experiments import archive

    with tempfile.TemporaryDirectory() as tmp:
        from dataclasses import replace

        found, missing = locate(replace(settings, results=Path(tmp)), root)
    keys = [archive_key(s) for s, _ in found]
    why = f"{len(missing)} of its {len(found) + len(missing)} cells are not archived" if missing else ""
    fields = asdict(settings)
    record = {k: (list(fields[k]) if isinstance(fields[k], tuple) else fields[k]) for k in SETTINGS_FIELDS}
    return archive.set_figure(name or f"docs/img/arenas/{settings.stem}", keys, not missing, why, root,
                              extra={"experiment": EXPERIMENT, "settings": record})


def registered(root=None) -> dict:
    """``{name: entry}`` of the arena figures of the archive's ``figures`` table."""
    from mbb_suite.experiments import archive

    return {name: f for name, f in sorted(archive.read_manifest(root)["figures"].items())
            if f.get("experiment") == EXPERIMENT}


def rebuild_registered(name: str, results, root=None, progress: bool = True) -> dict:
    """Rebuild the registered arena figure ``name`` into ``results`` with the settings it was registered with."""
    from mbb_suite.experiments.arenas import Settings

    figures = registered(root)
    if name not in figures:
        raise UserError(f"no arena figure {name!r} in the archive's figures table (has: {', '.join(figures) or 'none'})")
    recorded = dict(figures[name]["settings"])
    quick = bool(recorded.pop("quick", False))
    return rebuild(Settings.make(quick, results=results, **recorded), root, progress=progress)
