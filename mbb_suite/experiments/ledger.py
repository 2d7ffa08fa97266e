"""The ablation study's per-seed ledger: its finished seeds, kept when their cells are not.

Each report of ``mbb-suite ablations`` writes ``RESULTS/figures/ablations_seeds.csv``: one row per
finished seed, keyed by the cell's folder below the cells root and its identity (a digest of the
resolved task, the V^M's bytes, the budget, the hyper-parameters and the protocol options that can
change that arm: :attr:`mbb_suite.experiments.spec.CellSpec.identity`). A later report, on this or another
machine, reads the seeds it cannot find on disk from it (and from any ``--ledger`` file), so a table
survives the loss or deletion of its cells and a new item can be compared with an archived one. A cell
whose settings changed has another identity: its archived seeds are not used. Training skips a cell
the ledgers hold (:func:`recorded`): its row is its record, unless ``--retrain`` asks for its curves.

Items measured before the ledger existed survive only as rows of an earlier table (its
``ablations.csv``): :func:`read_table` reads them, and a report given ``--table FILE`` shows such an
item's rows as they were (marked *earlier table*) when it has no seed on disk or in a ledger.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

from mbb_suite.io.atomic import write_text
from mbb_suite.io.checks import UserError


@dataclass(frozen=True)
class SeedResult:
    """What the report reads of one finished seed: its final values, when its mean return first rose
    above 0 (None: never) and how many epochs its KL stop cut short (None: no KL stop in that run)."""
    success: float
    returns: float
    trap: float
    crossing: "int | None"
    kl_cut: "int | None"


def seed_result(spec) -> "SeedResult | None":
    """The finished cell's :class:`SeedResult` (``spec``: its :class:`~mbb_suite.experiments.spec.CellSpec`),
    None while it is not finished (or has no progress row)."""
    from mbb_suite.experiments.curves import read_progress
    from mbb_suite.rl.ppo import MBBPPO

    cfg, run_dir = spec, spec.run_dir
    if not (run_dir / "DONE").exists() or not (run_dir / "progress.csv").exists():
        return None
    rows = read_progress(run_dir / "progress.csv")
    stops = (MBBPPO.saved_kl_stops(run_dir / "model.zip")
             if cfg.algo == "ppo" and (run_dir / "model.zip").exists() else None)
    return SeedResult(float(rows[-1]["success_rate"]), float(rows[-1]["mean_return"]),
                      float(rows[-1].get("trap_rate") or 0.0),
                      next((int(r["timesteps"]) for r in rows if float(r["mean_return"]) > 0), None),
                      None if stops is None else int(sum(stops)))


LEDGER_FIELDS = ["cell", "identity", "success", "return", "trap", "positive_from", "kl_cuts"]


def ledger_cell(spec, root: "str | Path") -> str:
    """The ledger's key for a cell: its folder below the cells root ``root``."""
    return spec.run_dir.relative_to(Path(root)).as_posix()


def _optional_int(text: str) -> "int | None":
    return None if text == "" else int(text)


def own_ledger(results: "str | Path", quick: bool = False) -> Path:
    """The ledger a report of the results in ``results`` writes: ``RESULTS/figures/ablations[_quick]_seeds.csv``."""
    return Path(results) / "figures" / f"{'ablations_quick' if quick else 'ablations'}_seeds.csv"


def ledger_paths(results: "str | Path", quick: bool, extra=()) -> list[Path]:
    """The results' own ledger (:func:`own_ledger`, where it exists) and ``extra``, in the order a later
    file's entries win."""
    own = own_ledger(results, quick)
    return ([own] if own.exists() else []) + [Path(p) for p in extra]


def read_ledgers(paths) -> dict:
    """The entries of every ledger in ``paths`` (:func:`read_ledger`), a later file's winning."""
    entries = {}
    for path in paths:
        entries.update(read_ledger(path))
    return entries


def recorded(spec, root: "str | Path", ledger: dict) -> bool:
    """Does ``ledger`` hold this cell's seed, under the cell's current identity?"""
    return (ledger_cell(spec, root), spec.identity) in ledger


def read_ledger(path: "str | Path") -> dict:
    """``{(cell, identity): SeedResult}`` of a ledger file; a bad file raises ``UserError`` naming the
    file and line."""
    entries = {}
    for line, row in _rows("ledger", path, LEDGER_FIELDS, f"expected {LEDGER_FIELDS}"):
        try:
            entries[(row["cell"], row["identity"])] = SeedResult(
                float(row["success"]), float(row["return"]), float(row["trap"]),
                _optional_int(row["positive_from"]), _optional_int(row["kl_cuts"]))
        except (TypeError, ValueError) as exc:
            raise UserError(f"ledger {path}, line {line}: {exc}") from None
    return entries


def _rows(what: str, path: "str | Path", fields, expected: str):
    """``(line, row)`` of a csv file with the columns ``fields``; ``UserError`` naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{what} {path}: no such file")
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [f for f in fields if f not in (reader.fieldnames or [])]
        if missing:
            raise UserError(f"{what} {path}: missing column(s) {', '.join(missing)} ({expected})")
        yield from enumerate(reader, start=2)


def write_ledger(path: "str | Path", entries: dict) -> Path:
    """Write ``entries`` (as :func:`read_ledger` returns them) sorted by cell, atomically."""
    import io

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(LEDGER_FIELDS)
    for (cell, identity), r in sorted(entries.items()):
        writer.writerow([cell, identity, repr(r.success), repr(r.returns), repr(r.trap),
                         "" if r.crossing is None else r.crossing, "" if r.kl_cut is None else r.kl_cut])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text(path, buffer.getvalue())
    return path


FIELDS = ["group", "item", "kind", "label", "compare", "arm", "seeds", "of", "success_per_seed", "success_iqm",
          "success_lo", "success_hi", "return_iqm", "return_lo", "return_hi", "trap_per_seed", "positive_from",
          "kl_cut_per_seed", "effect", "effect_lo", "effect_hi", "matters", "archived", "source"]   # ablations.csv
# archived: how many of the row's seeds this report read from a ledger (their cells not on disk); source:
# "cells" (the row was computed from cells and ledger seeds) or "table" (an earlier table's row, reused as it
# is; tables written before this column said "table" under archived)


def write_table(path: "str | Path", rows: list[dict]) -> Path:
    """The study's table as ``ablations.csv`` (columns :data:`FIELDS`; floats to 4 decimals), atomically."""
    import io

    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, FIELDS, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in row.items()})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text(path, buffer.getvalue())
    return path


TABLE_NUMBERS = ("success_iqm", "success_lo", "success_hi", "return_iqm", "return_lo", "return_hi", "effect",
                 "effect_lo", "effect_hi")
TABLE_FIELDS = ("item", "arm", "seeds", "of", "success_per_seed", "trap_per_seed", "positive_from") + TABLE_NUMBERS
TABLE_LATER = ("kl_cut_per_seed",)   # columns that tables written before them lack: read as "" (not recorded)


def read_table(path: "str | Path") -> dict:
    """``{(item, arm): row}`` of an earlier report's ``ablations.csv``, its numbers parsed (an empty
    effect: the baseline's row, no effect). Its seeds cannot be checked against the cells' identities:
    a report uses a row only for an item it has no seed of, and says so. A table written before the
    KL cuts were counted has no ``kl_cut_per_seed``: its rows show none. A bad file raises
    ``UserError`` naming the file and line."""
    import math

    rows = {}
    for line, raw in _rows("table", path, TABLE_FIELDS, "an ablations.csv of `mbb-suite ablations`"):
        row = {**dict.fromkeys(TABLE_LATER, ""),
               **{k: v for k, v in raw.items() if k not in TABLE_NUMBERS and k != "matters"}}
        try:
            row["seeds"], row["of"] = int(raw["seeds"]), int(raw["of"])
            for k in TABLE_NUMBERS:
                if raw[k] != "":
                    row[k] = float(raw[k])
                elif not k.startswith("effect"):
                    row[k] = math.nan
        except (TypeError, ValueError) as exc:
            raise UserError(f"table {path}, line {line}: {exc}") from None
        rows[(row["item"], row["arm"])] = row
    return rows
