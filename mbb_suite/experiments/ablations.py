"""``mbb-suite ablations`` (``make ablations``): which setting causes the MBB effect?

The study file (``baselines/ablations.toml``) lists *items*: a task variant x protocol x options,
trained with a baseline and an MBB arm over the study's seeds. Per group (Trap-Goal, car, quadrotor):

* ``start`` -- the v0 task with the ``fair`` protocol;
* ``add`` -- the start with ONE setting changed (is it sufficient?);
* ``full`` -- the v1 task with the ``paper`` protocol;
* ``leave-one-out`` -- the full configuration with one setting undone (is it necessary?).

Reading, per item and arm: the final success rate and return of each seed (the last progress row: the
last 100 training episodes), their IQM (the mean of the middle half, as rliable) and a 95 % bootstrap
CI over seeds (2,000 resamples, seeded: the same runs give the same table). The *effect* of an item is
IQM(MBB) - IQM(baseline) of the success rate, its CI from resampling both arms' seeds; the item
*matters* when that CI excludes the effect of the item it is compared with (``compare``; default the
group's start for ``add``, the group's full item with the same lambda for ``leave-one-out``).
The table also says, per seed, when the mean return first rose above 0 and how many epochs the KL
stop cut short over the run (read from its saved model: 0 means the stop never fired, so the run is
the same as the run without it).

Cells go to ``RESULTS/ablations/runs/`` (items with identical settings share them; an item with
hyper-parameter ``overrides``, e.g. the A2C tuning's lr and gamma, has its own ``item-<name>/``
folder; finished cells are skipped, killed ones resume, and so are cells a ledger holds unless ``--retrain``); the table to ``RESULTS/figures/ablations.{csv,md,png}``. ``--from-archive``
writes the table from the archive's cells without training (:mod:`mbb_suite.experiments.ablations_archived`,
which adds that flag to this command's parser: items not archived are listed as missing). ``--report``
only reads what has finished (an item with missing seeds says so); seeds whose cells are gone are read
from the per-seed ledger (:mod:`mbb_suite.experiments.ledger`) that every report rewrites. ``--quick``: one seed, 512 PPO
steps in 256-step iterations (TD3: 1,000 steps, 256 of warm-up), into ``RESULTS/ablations/quick`` --
the whole pipeline in a few minutes.
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mbb_suite import task as task_lib
from mbb_suite.io.atomic import write_text
from mbb_suite.io.checks import UserError, check_int
from mbb_suite.experiments.ablations_table import markdown, plot
from mbb_suite.experiments.ablations_stats import BOOTSTRAP, bootstrap_ci, effect_ci, iqm  # noqa: F401 (the API)
from mbb_suite.experiments.ledger import (ledger_cell, ledger_paths, own_ledger, read_ledger, read_ledgers, read_table,
                                          recorded, seed_result, write_ledger, write_table)
from mbb_suite.task import TaskError, _Reader, parse_override, read_toml

KINDS = ("start", "add", "full", "leave-one-out")
QUICK = {"timesteps": {"ppo": 512, "td3": 1000}, "overrides": {"ppo": {"n_steps": 256, "batch_size": 64},
                                         "td3": {"learning_starts": 256, "batch_size": 64}}}


@dataclass(frozen=True)
class Item:
    name: str
    group: str
    kind: str
    label: str
    task: str
    task_set: tuple[str, ...] = ()
    protocol: str = "fair"
    options: dict = field(default_factory=dict)
    lam: float = 0.95
    compare: str | None = None     # the item whose effect this one is compared with
    overrides: dict = field(default_factory=dict)
    vm: str | None = None          # the MBB arm's V^M artifact (resolved path) in place of the task's default
    seeds: tuple[int, ...] | None = None   # the item's own seeds (a headline item at 10), else the study's


@dataclass(frozen=True)
class Group:
    name: str
    label: str
    timesteps: int
    variants: tuple[str, str]      # (baseline, MBB arm)
    algo: str = "ppo"


@dataclass(frozen=True)
class Study:
    name: str
    path: Path
    seeds: tuple[int, ...]
    eval_every: int
    ghost_critic: bool
    groups: dict
    items: tuple[Item, ...]

    def item(self, name: str) -> Item:
        for item in self.items:
            if item.name == name:
                return item
        raise UserError(f"{self.path}: no item {name!r} (have {', '.join(i.name for i in self.items)})")


def load_study(path: "str | Path") -> Study:
    """Read and check a study file; a bad field raises ``TaskError`` naming the file and field."""
    from mbb_suite.experiments.cell import RunConfig
    from mbb_suite.rl.ppo import VARIANTS
    from mbb_suite.rl.td3 import VARIANTS as TD3_VARIANTS

    path = Path(path)
    r = _Reader(path, read_toml(path, "ablation study"), "")
    name = r.string("name", path.stem)
    seeds = _seed_list(r, r._raw("seeds"))
    lam = r.number("lam", 0.95)
    eval_every = r.integer("eval_every", 10240, positive=True)
    ghost = r._raw("ghost_critic", False)
    if not isinstance(ghost, bool):
        raise r.error("ghost_critic", f"expected true or false, got {ghost!r}")
    groups_table = r.sub("groups")
    groups = {}
    for key in list(groups_table.table):
        g = groups_table.sub(key)
        variants = tuple(g.strings("variants", 2))
        algo = g.string("algo", "ppo")
        if algo not in ("ppo", "td3"):
            raise g.error("algo", f"expected 'ppo' or 'td3', got {algo!r}")
        allowed = VARIANTS[1:] if algo == "ppo" else TD3_VARIANTS[1:]
        if variants[0] != "baseline" or variants[1] not in allowed:
            raise g.error("variants", f"expected ['baseline', one of {list(allowed)}], got {list(variants)}")
        groups[key] = Group(key, g.string("label", key), g.integer("timesteps", positive=True), variants, algo)
        g.done()
    raw_items = r._raw("items")
    if not isinstance(raw_items, list) or not raw_items:
        raise r.error("items", "expected a non-empty array of [[items]] tables")
    items = []
    for k, table in enumerate(raw_items):
        t = _Reader(path, table, f"items[{k}].")
        item_name = t.string("name")
        group = t.string("group")
        if group not in groups:
            raise t.error("group", f"unknown group {group!r}, expected one of {sorted(groups)}")
        kind = t.string("kind")
        if kind not in KINDS:
            raise t.error("kind", f"expected one of {list(KINDS)}, got {kind!r}")
        sets = t._raw("set", [])
        if not isinstance(sets, list) or not all(isinstance(s, str) for s in sets):
            raise t.error("set", f"expected a list of 'key=value' strings, got {sets!r}")
        for text in sets:
            try:
                parse_override(text)
            except TaskError as exc:
                raise t.error("set", str(exc)) from None
        options = t._raw("options", {})
        overrides = t._raw("overrides", {})
        if not isinstance(overrides, dict):
            raise t.error("overrides", f"expected a table of PPO hyper-parameters, got {overrides!r}")
        vm = t.string("vm", None) if "vm" in t.table else None
        own_seeds = _seed_list(t, t._raw("seeds")) if "seeds" in t.table else None
        if vm is not None:   # relative to the study file's folder (baselines/ for the shipped study)
            vm = str(Path(vm) if Path(vm).is_absolute() else Path(path).parent / vm)
            if not Path(vm).is_file():
                raise t.error("vm", f"no such V^M artifact: {vm}")
        item = Item(item_name, group, kind, t.string("label", item_name), t.string("task"), tuple(sets),
                    t.string("protocol", "fair"), dict(options) if isinstance(options, dict) else options,
                    t.number("lam", lam), t.string("compare", None) if "compare" in t.table else None,
                    dict(overrides), vm, own_seeds)
        t.done()
        try:
            cfg = RunConfig(task=item.task, task_set=item.task_set, algo=groups[group].algo, lam=item.lam,
                            protocol=item.protocol, protocol_options=item.options)
        except UserError as exc:
            raise TaskError(f"{path}: items[{k}] ({item_name}): {exc}") from None
        if vm is not None:   # the artifact must be one for this item's task (its rays see the item's world)
            from mbb_suite import value

            try:
                value.check_metadata(value.read_metadata(vm), vm, task_lib.load(cfg.task, cfg.task_set))
            except (ValueError, OSError) as exc:
                raise TaskError(f"{path}: items[{k}] ({item_name}): field 'vm': {exc}") from None
        items.append(item)
    r.done()
    names = [i.name for i in items]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise TaskError(f"{path}: field 'items': item name {dupes[0]!r} is used twice")
    study = Study(name, path, tuple(seeds), eval_every, ghost, groups, tuple(items))
    for item in items:
        target = compared_with(study, item)
        if item.compare is not None and target is None:
            raise TaskError(f"{path}: item {item.name}: field 'compare': no item {item.compare!r}")
        if item.kind in ("add", "leave-one-out") and target is None:
            raise TaskError(f"{path}: item {item.name} ({item.kind}) has nothing to compare with: its group "
                            f"{item.group!r} needs a {'start' if item.kind == 'add' else 'full'} item "
                            f"(with lam {item.lam:g}), or set 'compare'")
    return study


def _seed_list(reader, seeds) -> tuple[int, ...]:
    """A ``seeds`` field: a non-empty list of distinct integers >= 0."""
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                          for s in seeds):
        raise reader.error("seeds", f"expected a non-empty list of integers >= 0, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise reader.error("seeds", f"seed {next(s for s in seeds if seeds.count(s) > 1)} is listed twice")
    return tuple(seeds)


def item_seeds(study: Study, item: Item, seeds: "int | tuple[int, ...] | None" = None,
               quick: bool = False) -> tuple[int, ...]:
    """The seeds an item trains and reports: its own ``seeds`` where it has them, else the study's (the
    first one with ``quick``). ``seeds`` an int N: the first N of those, continued past the last with the
    next integers (``--seeds 10`` on the 5-seed study: seeds 0-9; on a 10-seed item: its 10); a tuple:
    exactly those."""
    if seeds is not None and not isinstance(seeds, int):
        return tuple(seeds)
    base = item.seeds or study.seeds
    if seeds is None:
        return base[:1] if quick else base
    first = base[:seeds]
    return first + tuple(range(max(base) + 1, max(base) + 1 + seeds - len(first)))


def compared_with(study: Study, item: Item) -> Item | None:
    """The item whose effect ``item``'s is compared with (None for start and full items)."""
    if item.compare is not None:
        return next((i for i in study.items if i.name == item.compare), None)
    kind = {"add": "start", "leave-one-out": "full"}.get(item.kind)
    if kind is None:
        return None
    matches = [i for i in study.items if i.group == item.group and i.kind == kind
               and (kind == "start" or math.isclose(i.lam, item.lam))]
    return matches[0] if matches else None


def cells_root(results: "str | Path", quick: bool = False) -> Path:
    """Where the study's cells live: ``RESULTS/ablations/runs`` (``quick``: ``RESULTS/ablations/quick``)."""
    return Path(results) / "ablations" / ("quick" if quick else "runs")


def _own_folder(item: Item, variant: str) -> bool:
    """Whether this arm of the item trains in the item's own folder (``item-NAME/``), not the shared one.

    A cell's folder name carries its task, arm, lambda, protocol and options, but not hyper-parameter
    overrides or an item's own V^M: an item with overrides gets its own folder for every arm, one with
    its own V^M for its MBB arms only (the baseline does not read a V^M, so it stays shared)."""
    return bool(item.overrides) or (item.vm is not None and variant != "baseline")


def cells(study: Study, results: "str | Path", quick: bool = False, timesteps: int | None = None,
          seeds: "int | tuple[int, ...] | None" = None, only: "tuple[str, ...] | None" = None, engine: str = "sb3") -> dict:
    """``{item name: {variant: [CellSpec per seed]}}`` of the study (``only``: these items; ``seeds``: see
    :func:`item_seeds`; ``engine``: ``batched``: PPO and TD3 groups alike): every cell resolved once (:func:`mbb_suite.experiments.spec.resolve`; a cell shared by items once)."""
    from mbb_suite.experiments.spec import RunConfig, resolve

    resolved: dict = {}

    def spec(**fields):
        cfg = RunConfig(**fields)
        key = json.dumps(asdict(cfg), sort_keys=True, default=str)
        if key not in resolved:
            resolved[key] = resolve(cfg)
        return resolved[key]

    out = str(cells_root(results, quick))
    chosen = [study.item(n) for n in only] if only else list(study.items)
    table = {}
    for item in chosen:
        group = study.groups[item.group]
        steps = QUICK["timesteps"][group.algo] if quick else (timesteps or group.timesteps)
        overrides = {**item.overrides, **(QUICK["overrides"][group.algo] if quick else {})}
        chosen_seeds = item_seeds(study, item, seeds, quick)
        table[item.name] = {
            variant: [spec(task=item.task, task_set=item.task_set, algo=group.algo, variant=variant,
                           lam=item.lam if group.algo == "ppo" else 1.0, seed=seed, timesteps=steps,
                           out=str(Path(out) / f"item-{item.name}") if _own_folder(item, variant) else out,
                           vm=item.vm if variant != "baseline" else None,
                           eval_every=study.eval_every, eval_episodes=1,
                           ghost_critic=study.ghost_critic, protocol=item.protocol,
                           protocol_options=dict(item.options), overrides=dict(overrides),
                           engine=engine)
                      for seed in chosen_seeds]
            for variant in group.variants}
    return table


def run(study: Study, results: "str | Path", *, quick: bool = False, timesteps: int | None = None,
        seeds=None, only=None, workers: int | None = None, progress: bool = True, ledger=None,
        engine: str = "sb3", batch: int = 10) -> list[dict]:
    """Train every cell of the study not finished yet (shared cells once), as a sweep; a cell whose
    seed ``ledger`` holds (:func:`~mbb_suite.experiments.ledger.recorded`) is not trained again."""
    from mbb_suite.experiments.sweep import run_cells

    unique, held, root = {}, set(), cells_root(results, quick)
    for per_variant in cells(study, results, quick, timesteps, seeds, only, engine).values():
        for configs in per_variant.values():
            for spec in configs:
                if ledger and recorded(spec, root, ledger):
                    held.add(str(spec.run_dir))
                else:
                    unique.setdefault(str(spec.run_dir), spec)
    if held and progress:
        print(f"{len(held)} cells are in a ledger: not trained again (--retrain trains them)", flush=True)
    backend = "inline" if workers == 1 else "local"
    return run_cells(list(unique.values()), study.name, backend, workers, progress=progress, batch=batch)


@dataclass
class ArmFinal:
    """What the report reads of one arm of an item, over its finished seeds."""
    success: np.ndarray       # final success rate (the last 100 training episodes)
    returns: np.ndarray       # final mean return
    trap: np.ndarray          # final trap rate
    asked: int                # seeds asked for (finished or not)
    crossing: list            # first step with mean return > 0 (None: never), the paper's "crosses 0 at"
    kl_cut: list              # epochs the KL stop cut short over training (None: no KL stop in that run)
    archived: int = 0         # seeds read from the ledger (their cells are not on disk)


def final_values(cfgs, root: "str | Path | None" = None, ledger: "dict | None" = None,
                 record: "dict | None" = None) -> ArmFinal:
    """The finished seeds' final values, how many seeds were asked for, when each crossed 0 and how often
    its KL stop fired. A seed whose cell is not finished on disk is read from ``ledger`` (see
    :func:`read_ledger`; keyed by the cell's folder below ``root`` and its identity) when it is
    there; every seed finished on disk is added to ``record`` under the same key (the identity its
    ``config.json`` records)."""
    from mbb_suite.experiments.spec import recorded_identity

    results, archived = [], 0
    for spec in cfgs:
        result = seed_result(spec)
        if result is not None:
            if record is not None and root is not None:
                identity = recorded_identity(spec.run_dir)
                if identity:
                    record[(ledger_cell(spec, root), identity)] = result
        elif ledger and root is not None:
            result = ledger.get((ledger_cell(spec, root), spec.identity))
            archived += result is not None
        if result is not None:
            results.append(result)   # otherwise not finished: counted in "seeds n/of"
    return ArmFinal(np.array([r.success for r in results]), np.array([r.returns for r in results]),
                    np.array([r.trap for r in results]), len(cfgs), [r.crossing for r in results],
                    [r.kl_cut for r in results], archived)


def _steps(crossing: list) -> str:
    """``[212992, None]`` -> ``"213K —"``."""
    return " ".join("—" if t is None else f"{t / 1000:.0f}K" for t in crossing)


def table_stem(quick: bool = False, engine: str = "sb3") -> str:
    """The table's file name: ``ablations[_quick][_batched]`` (the ledger is shared: its keys hold the
    engine, through the cell's folder and identity)."""
    return "ablations" + ("_quick" if quick else "") + ("_batched" if engine == "batched" else "")


def report(study: Study, results: "str | Path", quick: bool = False, timesteps=None, seeds=None, only=None,
           ledgers=(), tables=(), engine: str = "sb3") -> list[dict]:
    """The study's table (one row per item and arm, the effect on the MBB arm's row; items with no
    finished seed are left out), written to ``RESULTS/figures/ablations[_quick].{csv,md,png}``;
    returns the rows. Seeds not finished on disk are read from the ledger
    ``RESULTS/figures/ablations[_quick]_seeds.csv`` and the ``ledgers`` files where they are there;
    the ledger is then rewritten with every seed it held plus those finished on disk. An item with an arm
    that has no seed (on disk or in a ledger) takes both its rows from the earlier tables ``tables``
    (:func:`read_table`) where they have it."""
    table = cells(study, results, quick, timesteps, seeds, only, engine)
    figures = Path(results) / "figures"
    stem = table_stem(quick, engine)
    root, own = cells_root(results, quick), own_ledger(results, quick)
    ledger = read_ledgers(ledger_paths(results, quick, ledgers))
    record, earlier = dict(ledger), {}
    for path in tables:
        earlier.update(read_table(path))
    rows, effects = [], {}
    for item in study.items:
        if item.name not in table:
            continue
        # one bootstrap stream per item: its CIs do not depend on which other items have finished
        rng = np.random.default_rng([0, zlib.crc32(item.name.encode())])
        base_variant, mbb_variant = study.groups[item.group].variants
        arms = {v: final_values(table[item.name][v], root, ledger, record) for v in (base_variant, mbb_variant)}
        compare = compared_with(study, item)
        compare_name = compare.name if compare else ""
        # an arm with nothing finished (e.g. a baseline shared with a retrained item, the MBB arm not yet):
        # the item's rows from an earlier table where it has them (an item's two rows come from one
        # source, so its effect is one run's), else what there is; nothing finished at all: no rows
        empty = [v for v in arms if not len(arms[v].success)]
        if empty:
            old = [earlier.get((item.name, v)) for v in (base_variant, mbb_variant)]
            if all(old) and "effect" in old[1]:
                rows += [{**r, "group": item.group, "kind": item.kind, "label": item.label, "archived": 0, "source": "table",
                          "compare": compare_name} for r in old]
                effects[item.name] = (old[1]["effect"], old[1]["effect_lo"], old[1]["effect_hi"])
                continue
            if len(empty) == len(arms):
                continue
        s_base, s_mbb = arms[base_variant].success, arms[mbb_variant].success
        effect = iqm(s_mbb) - iqm(s_base) if len(s_mbb) and len(s_base) else math.nan
        lo, hi = effect_ci(s_mbb, s_base, rng)
        effects[item.name] = (effect, lo, hi)
        for variant in (base_variant, mbb_variant):
            arm = arms[variant]
            success, returns = arm.success, arm.returns
            row = {"group": item.group, "item": item.name, "kind": item.kind, "label": item.label,
                   "compare": compare_name,
                   "arm": variant, "seeds": len(success), "of": arm.asked, "archived": arm.archived, "source": "cells",
                   "success_per_seed": " ".join(f"{v:.2f}" for v in success),
                   "trap_per_seed": " ".join(f"{v:.2f}" for v in arm.trap),
                   "positive_from": _steps(arm.crossing),
                   "kl_cut_per_seed": ("" if all(k is None for k in arm.kl_cut)
                                       else " ".join("—" if k is None else str(k) for k in arm.kl_cut)),
                   "success_iqm": iqm(success) if len(success) else math.nan,
                   "return_iqm": iqm(returns) if len(returns) else math.nan}
            row["success_lo"], row["success_hi"] = bootstrap_ci(success, rng)
            row["return_lo"], row["return_hi"] = bootstrap_ci(returns, rng)
            if variant == mbb_variant:
                row.update(effect=effect, effect_lo=lo, effect_hi=hi)
            rows.append(row)
    for row in rows:   # "matters": the effect's CI excludes the compared item's effect
        if "effect" not in row or not row["compare"] or row["compare"] not in effects:
            continue
        reference = effects[row["compare"]][0]
        if math.isnan(row["effect_lo"]) or math.isnan(reference):
            row["matters"] = "?"
        else:
            row["matters"] = "yes" if not row["effect_lo"] <= reference <= row["effect_hi"] else "no"
    write_table(figures / f"{stem}.csv", rows)
    write_ledger(own, record)
    write_text(figures / f"{stem}.md", markdown(study, rows))
    plot(study, rows, figures / f"{stem}.png")
    return rows


def add_ablations_parser(subparsers) -> None:
    p = subparsers.add_parser("ablations", help="the ablation study: which setting causes the MBB effect "
                              "(trains its cells, then writes the table and figure)")
    p.add_argument("--study", default=None, help="study file (default: baselines/ablations.toml)")
    p.add_argument("--results", default="results", help="results root (cells in RESULTS/ablations/runs)")
    p.add_argument("--quick", action="store_true", help="one seed, 512 steps: the pipeline in minutes")
    p.add_argument("--items", default=None, help="comma-separated item names (default: every item)")
    p.add_argument("--timesteps", type=int, help="override every group's budget")
    p.add_argument("--seeds", type=int, help="the first N seeds of each item (its own `seeds`, else the "
                   "study's), continued past the last with the next integers (10: seeds 0-9)")
    p.add_argument("--workers", type=int, help="parallel cells (default: all cores)")
    p.add_argument("--engine", choices=["sb3", "batched"], default="sb3",
                   help="sb3 (default) | batched: each arm's seeds as one batch (PPO and TD3)")
    p.add_argument("--batch", type=int, default=10, help="at most this many seeds per batch (--engine batched)")
    p.add_argument("--report", action="store_true", help="only write the table from the finished cells")
    p.add_argument("--ledger", action="append", default=[], metavar="FILE",
                   help="a per-seed ledger (e.g. docs/img/ablations/ablations_seeds.csv) to read the seeds "
                        "whose cells are not on disk from (repeatable; RESULTS/figures/ablations_seeds.csv "
                        "is always read)")
    p.add_argument("--retrain", action="store_true",
                   help="train the cells a ledger holds too (for their curves; by default their row is their record)")
    p.add_argument("--table", action="append", default=[], metavar="FILE",
                   help="an earlier ablations.csv whose rows stand in for items with no seed on disk or in a "
                        "ledger (repeatable; e.g. docs/img/ablations/ablations.csv)")
    p.set_defaults(func=_run_ablations)


def _run_ablations(args) -> int:
    from mbb_suite.paths import data_dir

    study = load_study(args.study or data_dir("baselines") / "ablations.toml")
    check_int("--timesteps", args.timesteps, 1, optional=True)
    check_int("--seeds", args.seeds, 1, optional=True)
    seeds = args.seeds
    only = tuple(s.strip() for s in args.items.split(",") if s.strip()) if args.items else None
    for name in only or ():
        study.item(name)
    for flag, paths in (("--ledger", args.ledger), ("--table", args.table)):   # before training: a typo
        for path in paths:                                                       # must not wait hours
            if not Path(path).is_file():
                raise UserError(f"{flag}: no such file {path}")
    if not args.report:
        ledger = None if args.retrain else read_ledgers(ledger_paths(args.results, args.quick, args.ledger))
        statuses = run(study, args.results, quick=args.quick, timesteps=args.timesteps, seeds=seeds, only=only,
                       workers=args.workers, ledger=ledger, engine=args.engine, batch=args.batch)
        failed = [s for s in statuses if s["status"] == "failed"]
        for s in failed:
            print(f"failed  {s['cell']}: {s.get('error', '').strip().splitlines()[-1] if s.get('error') else ''}")
    rows = report(study, args.results, quick=args.quick, timesteps=args.timesteps, seeds=seeds, only=only,
                  ledgers=args.ledger, tables=args.table, engine=args.engine)
    stem = table_stem(args.quick, args.engine)
    print(f"wrote {Path(args.results) / 'figures' / stem}.csv/.md/.png ({len(rows)} rows)")
    return 0
