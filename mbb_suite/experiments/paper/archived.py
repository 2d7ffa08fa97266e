"""Figures rebuilt from the archive, without training (``mbb-suite figure NAME --from-archive``,
``make figures FROM=archive``; D13).

A target's cells are resolved as training resolves them (its sweep files under the budget: the same
:class:`~mbb_suite.experiments.spec.CellSpec`, the same folders and identities), looked up in the archive
by their key (``<task folder>/<cell>/seed<k>``) and identity, and written into ``RESULTS/runs/…`` as
finished cells (``config.json``, ``progress.csv``, ``DONE``; a ``model.zip`` rebuilt from the stored
weights only where the figure replays the policy: fig3's trajectories). The figure then runs as usual:
every cell is finished, so nothing trains, and the figure, its CSV and its JSON are written from the
archived rows. A target whose cells are not all archived is refused, naming the missing cells;
targets that read what the archive does not hold (fig5: policy snapshots; fig6: the gradient probe)
are not rebuildable from it.
"""

from __future__ import annotations

from pathlib import Path

from mbb_suite.io.atomic import write_text
from mbb_suite.io.checks import UserError

# What the archive cannot give a target (it holds the final policy and the progress rows only).
NOT_REBUILDABLE = {"fig5": "it reads policy snapshots after iterations 60/130/200, which the archive does not hold",
                   "fig6": "it reads the gradient probe's per-iteration dumps, which the archive does not hold"}
NEEDS_MODELS = {"fig3"}   # replays the trained policies (its trajectory panels)


def target_specs(name: str, budget, results: Path) -> list:
    """The resolved cells a target trains under ``budget`` into ``results`` (its sweep files, as
    :func:`mbb_suite.experiments.paper.common.run_sweeps` applies them)."""
    from dataclasses import replace

    from mbb_suite.experiments.paper.common import _sweeps, _task_name
    from mbb_suite.experiments.spec import resolve
    from mbb_suite.experiments.sweep import load_sweep

    sweep_name = {"table1": "fig2", "fig5": "fig3"}.get(name, name)
    specs = []
    for path in _sweeps(sweep_name):
        sweep = budget.apply(load_sweep(path))
        if budget.tasks:
            sweep = replace(sweep, tasks=tuple(t for t in sweep.tasks if _task_name(t) in budget.tasks))
        if not sweep.tasks:
            continue
        sweep = replace(sweep, out=str(results / Path(sweep.out).name))
        specs += [resolve(cfg) for cfg in sweep.cells()]
    return specs


def missing_cells(name: str, budget, root=None) -> list[str]:
    """``key (identity)`` of every cell of target ``name`` under ``budget`` that the archive does not hold."""
    import tempfile

    from mbb_suite.experiments import archive

    with tempfile.TemporaryDirectory() as tmp:
        specs = target_specs(name, budget, Path(tmp))
    return [f"{k} ({s.identity})" for s in specs
            if archive.lookup(k := f"{s.task_folder}/{s.cell}/seed{s.seed}", s.identity, root) is None]


def materialise_target(name: str, budget, results: "str | Path", root=None) -> list[Path]:
    """Write every cell of target ``name`` under ``budget`` from the archive into ``results``; returns
    their folders. Raises :class:`UserError` naming the cells the archive does not hold."""
    from mbb_suite.experiments import archive

    if name in NOT_REBUILDABLE:
        raise UserError(f"{name} is not rebuildable from the archive: {NOT_REBUILDABLE[name]}")
    results = Path(results)
    specs = target_specs(name, budget, results)
    found, missing = [], []
    for spec in specs:
        key = f"{spec.task_folder}/{spec.cell}/seed{spec.seed}"
        entry = archive.lookup(key, spec.identity, root)
        (found if entry else missing).append((spec, entry, key))
    if missing:
        listed = ", ".join(f"{key} ({spec.identity})" for spec, _, key in missing[:8])
        raise UserError(f"{name}: {len(missing)} of {len(specs)} cells are not in the archive "
                        f"{archive.archive_root(root)}: {listed}{' ...' if len(missing) > 8 else ''}; train them "
                        f"(`mbb-suite figure {name}` with the same budget) and `mbb-suite archive add` them")
    out = []
    for spec, entry, _ in found:
        if name in NEEDS_MODELS:
            archive.materialise(entry["id"], spec.run_dir, root)
        else:
            stored = archive.read_cell(entry["id"], root)
            spec.run_dir.mkdir(parents=True, exist_ok=True)
            write_text(spec.run_dir / "config.json", stored["config_text"])
            write_text(spec.run_dir / "progress.csv", stored["progress_csv"])
            write_text(spec.run_dir / "DONE", stored["final"].get("done") or f"{spec.total_timesteps}\n")
        out.append(spec.run_dir)
    return out


def rebuild(name: str, budget, results: "str | Path", draw, root=None) -> Path:
    """Rebuild target ``name`` from the archive into ``results`` (its cells materialised, then the figure
    drawn by ``draw(name, results, budget, workers=1)``: :func:`mbb_suite.experiments.paper.make_target`,
    passed in by the package that imports this module) with nothing to train; returns the PNG."""
    materialise_target(name, budget, results, root)
    return draw(name, Path(results), budget, workers=1)


def budget_record(budget) -> dict:
    """The fields of a :class:`~mbb_suite.experiments.paper.common.Budget`, as the figures table records them."""
    return {"timesteps": budget.timesteps, "seeds": budget.seeds, "quick": budget.quick, "protocol": budget.protocol,
            "v0": budget.v0, "tasks": list(budget.tasks), "options": dict(budget.options), "engine": budget.engine,
            "batch": budget.batch}


def registered_targets(root=None) -> dict:
    """``{entry name: (target, Budget)}``: the paper figures of the archive's ``figures`` table that record
    their target and budget and rebuild from the archive (``make figures FROM=archive`` draws each)."""
    from mbb_suite.experiments import archive
    from mbb_suite.experiments.paper.common import Budget

    out = {}
    for name, entry in sorted(archive.read_manifest(root)["figures"].items()):
        if entry.get("rebuildable") and "target" in entry and "budget" in entry:
            b = dict(entry["budget"])
            out[name] = (entry["target"], Budget(b["timesteps"], b["seeds"], b["quick"], b["protocol"], b["v0"],
                                                 tuple(b["tasks"]), tuple(b["options"].items()), b["engine"],
                                                 b["batch"]))
    return out


def register(name: str, budget, root=None, stem: "str | None" = None) -> dict:
    """Record target ``name`` under ``budget`` in the archive's ``figures`` table (as ``stem``, default the
    figure's file stem, e.g. ``fig4_car_batched``) with the keys of its cells, the target and the budget
    (:func:`registered_targets`), rebuildable from the archive where every cell is archived and the
    target reads nothing else (:data:`NOT_REBUILDABLE`)."""
    import tempfile

    from mbb_suite.experiments import archive

    with tempfile.TemporaryDirectory() as tmp:
        specs = target_specs(name, budget, Path(tmp))
    keys = [f"{s.task_folder}/{s.cell}/seed{s.seed}" for s in specs]
    missing = [k for k, s in zip(keys, specs) if archive.lookup(k, s.identity, root) is None]
    why = NOT_REBUILDABLE.get(name, "") or (f"{len(missing)} of its {len(keys)} cells are not archived" if missing else "")
    return archive.set_figure(stem or budget.stem(name), keys if not missing else [k for k in keys if k not in missing],
                              not why, why, root, extra={"target": name, "budget": budget_record(budget)})
