"""``mbb-suite compare RUN_DIR... --against fig4:car:vi-fixed-lam0.95 --out cmp.png``: your runs over an archived band.

The reference is ``<figure>:<task folder>:<cell>``: the archived cells (:mod:`mbb_suite.experiments.archive`)
whose manifest key is ``<task folder>/<cell>/seed*``, among the cells the manifest's ``figures`` table
lists for ``<figure>``: every entry named ``<figure>`` or whose file stem is ``<figure>`` or starts with
``<figure>_`` (``fig4`` reads ``docs/img/paper_v1/fig4``, ``fig4_batched``, ``fig4_car_batched``, …;
``archive`` instead of a figure name: any archived cell). ``<cell>`` is a cell folder's name
(``ppo-vi-fixed-lam0.95-paper``) or its start without the algorithm (``vi-fixed-lam0.95`` matches
``ppo-vi-fixed-lam0.95-paper`` and ``ppo-vi-fixed-lam0.95-paper-batched``); it must name one cell folder.

``ablations:<item>:<arm>`` is an arm of an item of the ablation study (``--study``, default
``baselines/ablations.toml``; e.g. ``ablations:Cfull:vi-fixed``): its cells resolved as training
resolves them, looked up in the archive by key and identity and, where not archived, among the finished
study cells of ``--results DIR`` (:mod:`mbb_suite.experiments.ablations_archived`); the SB3 engine's
cells where any is found, else the batched engine's (``ablations_batched:<item>:<arm>``: the batched
engine's only); ``--quick``: the study's cells at its quick budget.

A run is any folder with a ``progress.csv`` holding at least ``timesteps``, ``mean_return`` and
``success_rate`` (the suite's columns, ``runner.PROGRESS_FIELDS``; a folder without one: every
``progress.csv`` below it). Each side is drawn as the IQM over its seeds with a 95 % stratified-bootstrap
CI (rliable; without it, a numpy percentile bootstrap over seeds, which for one task is the same
resampling), against environment steps, each seed interpolated onto the steps of the side's shortest
run. The finals (the last row of each seed: the last 100 training episodes) are printed with their CIs.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from mbb_suite.io.checks import UserError

REQUIRED = ("timesteps", "mean_return", "success_rate")
REPS = 2000
MAX_POINTS = 200


def read_rows(text: str, where: str) -> tuple[np.ndarray, dict]:
    """``(timesteps, {column: values})`` of a progress CSV's text; ``UserError`` naming ``where``."""
    reader = csv.DictReader(io.StringIO(text))
    missing = [c for c in REQUIRED if c not in (reader.fieldnames or [])]
    if missing:
        raise UserError(f"{where}: progress.csv lacks column(s) {', '.join(missing)} (needs {', '.join(REQUIRED)})")
    rows = [r for r in reader if r["timesteps"] not in ("", None)]
    try:
        steps = np.array([int(float(r["timesteps"])) for r in rows])
        values = {c: np.array([float(r[c]) if r[c] not in ("", None) else math.nan for r in rows])
                  for c in REQUIRED[1:]}
    except ValueError as exc:
        raise UserError(f"{where}: progress.csv: {exc}") from None
    if len(steps) == 0:
        raise UserError(f"{where}: progress.csv has no rows")
    if np.any(np.diff(steps) <= 0):
        raise UserError(f"{where}: progress.csv timesteps are not strictly increasing")
    return steps, values


def user_runs(dirs) -> list[tuple[str, np.ndarray, dict]]:
    """``(name, timesteps, values)`` of every run below ``dirs``."""
    runs = []
    for d in dirs:
        d = Path(d)
        paths = [d / "progress.csv"] if (d / "progress.csv").is_file() else sorted(d.rglob("progress.csv"))
        if not paths:
            raise UserError(f"{d}: no progress.csv in or below it")
        for path in paths:
            runs.append((str(path.parent), *read_rows(path.read_text(), str(path))))
    return runs


STUDY_ENGINES = {"ablations": ("sb3", "batched"), "ablations_batched": ("batched",)}


def figure_entries(figure: str, figures: dict) -> list[str]:
    """The names of the manifest's ``figures`` entries that ``<figure>`` names (module docstring)."""
    def stem(name):
        return name.rsplit("/", 1)[-1]

    exact = [n for n in figures if n == figure or stem(n) == figure]
    return sorted(set(exact + [n for n in figures if stem(n).startswith(figure + "_")]))


def archived_runs(against: str, root=None, results=None, study=None,
                  quick: bool = False) -> tuple[str, list[tuple[str, np.ndarray, dict]]]:
    """``(label, runs)`` of the reference ``<figure>:<task folder>:<cell>`` or ``ablations:<item>:<arm>``
    (module docstring; ``results``, ``study``, ``quick``: a study item's results folder, study file and
    the study's quick budget)."""
    from mbb_suite.experiments import archive

    parts = against.split(":")
    if len(parts) != 3 or not all(parts):
        raise UserError(f"--against {against!r}: expected <figure>:<task folder>:<cell> (e.g. "
                        f"fig4:car:vi-fixed-lam0.95) or ablations:<item>:<arm> (e.g. ablations:Cfull:vi-fixed)")
    figure, task, cell = parts
    if figure in STUDY_ENGINES:
        from mbb_suite.experiments.ablations_archived import item_runs, study_file

        label, found = item_runs(study_file(study), against, task, cell, STUDY_ENGINES[figure], results, root, quick)
        return label, [(key, *read_rows(text, where)) for key, text, where in found]
    if results is not None or study is not None or quick:
        raise UserError("--results, --study and --quick name a study item's cells: only with --against "
                        "ablations:<item>:<arm>")
    manifest = archive.read_manifest(root)
    entries = manifest["cells"]
    if figure not in ("archive", "*"):
        names = figure_entries(figure, manifest["figures"])
        if not names:
            raise UserError(f"--against: the archive's figures table has no {figure!r} (has: "
                            f"{', '.join(sorted(manifest['figures'])) or 'none'}); archive:<task>:<cell> matches "
                            f"any archived cell")
        listed = {k for n in names for k in manifest["figures"][n].get("cells", [])}
        entries = [e for e in entries if e["key"] in listed]
    entries = [e for e in entries if e["key"].split("/")[0] == task]
    folders = sorted({e["key"].rsplit("/", 1)[0] for e in entries})
    exact = [f for f in folders if f.split("/", 1)[1] == cell]
    matched = exact or [f for f in folders if _matches(f.split("/", 1)[1], cell)]
    if len(matched) != 1:
        what = "no archived cell" if not matched else "several archived cells"
        raise UserError(f"--against {against!r}: {what} match{'es' if not matched else ''} "
                        f"({', '.join(matched or folders) or 'the archive has none of ' + task})")
    chosen = [e for e in entries if e["key"].rsplit("/", 1)[0] == matched[0]]
    identities = {}
    for e in chosen:
        identities.setdefault(e["key"], set()).add(e["identity"])
    twice = [k for k, ids in identities.items() if len(ids) > 1]
    if twice:
        raise UserError(f"--against: {', '.join(twice)} archived under several identities (settings changed): "
                        f"compare against one of them by its own archive")
    runs = []
    for e in sorted(chosen, key=lambda e: e["seed"]):
        stored = archive.read_cell(e["id"], root)
        runs.append((e["key"], *read_rows(stored["progress_csv"], e["id"])))
    return matched[0], runs


def _matches(name: str, cell: str) -> bool:
    """``vi-fixed-lam0.95`` matches ``ppo-vi-fixed-lam0.95-paper`` (and ``ppo-vi-fixed-lam0.95`` itself)."""
    rest = name.split("-", 1)[1] if "-" in name else name
    return any(n == cell or n.startswith(cell + "-") for n in (name, rest))


def _grid(runs, column: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values (seeds x T))`` of the rows with a value (rows before the first finished episode
    have none): each run interpolated onto the steps of the shortest one, from the latest first row on."""
    valid = [(t[~np.isnan(v[column])], v[column][~np.isnan(v[column])]) for _, t, v in runs]
    valid = [(t, v) for t, v in valid if len(t)]
    if not valid:
        return np.zeros(0), np.zeros((0, 0))
    shortest = min(valid, key=lambda r: r[0][-1])[0]
    steps = shortest[shortest >= max(t[0] for t, _ in valid)]
    if len(steps) > MAX_POINTS:
        steps = steps[np.linspace(0, len(steps) - 1, MAX_POINTS).round().astype(int)]
    return steps, np.stack([np.interp(steps, t, v) for t, v in valid])


def iqm_ci(scores: np.ndarray, reps: int = REPS, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IQM over seeds (axis 0) with its 95 % bootstrap percentile CI, per column: ``(point, low, high)``.
    With one task this is rliable's stratified bootstrap; it is done here with a generator seeded by
    ``seed`` because rliable's ``get_interval_estimates`` (through arch) draws other resamples in every
    process whatever ``random_state`` it is given, so the same runs printed other CIs."""
    from scipy.stats import trim_mean

    scores = np.asarray(scores, dtype=float)
    if scores.ndim == 1:
        scores = scores[:, None]
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(scores), (reps, len(scores)))
    stats = trim_mean(scores[idx], 0.25, axis=1)
    return trim_mean(scores, 0.25, axis=0), np.percentile(stats, 2.5, axis=0), np.percentile(stats, 97.5, axis=0)


def _finals(runs) -> dict:
    out = {}
    for column in REQUIRED[1:]:
        last = np.array([v[column][~np.isnan(v[column])][-1] if (~np.isnan(v[column])).any() else np.nan
                         for _, _, v in runs])
        last = last[~np.isnan(last)]
        if not len(last):
            out[column] = (math.nan,) * 3
            continue
        point, low, high = iqm_ci(last)
        out[column] = (float(point[0]), float(low[0]), float(high[0]))
    out["seeds"], out["steps"] = len(runs), int(min(r[1][-1] for r in runs))
    return out


def compare(run_dirs, against: str, out: "str | Path", root=None, results=None, study=None,
            quick: bool = False) -> dict:
    """Plot the runs in ``run_dirs`` over the archived reference ``against``; returns the finals of both
    sides (``{"reference": ..., "runs": ...}``, each ``{column: (iqm, low, high)}``) and the figure's path
    (``results``, ``study``, ``quick``: where a study item's cells are read, :func:`archived_runs`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mine = user_runs(run_dirs)
    cell, reference = archived_runs(against, root, results, study, quick)
    name = cell if cell.startswith("study item") else f"archived {cell}"
    sides = [(f"{name} ({len(reference)} seed{'s' * (len(reference) > 1)})", reference, "tab:blue"),
             (f"your runs ({len(mine)})", mine, "tab:orange")]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, column, title in zip(axes, REQUIRED[1:], ("average return (last 100 episodes)", "success rate")):
        for label, runs, colour in sides:
            steps, values = _grid(runs, column)
            if not len(steps):
                continue
            point, low, high = iqm_ci(values)
            ax.plot(steps, point, color=colour, label=f"{label}, IQM")
            ax.fill_between(steps, low, high, color=colour, alpha=0.25, linewidth=0)
        ax.set(xlabel="environment steps", title=title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{', '.join(str(d) for d in run_dirs)} against {against} (IQM, 95 % bootstrap CI)", fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return {"reference": _finals(reference), "runs": _finals(mine), "cell": cell, "path": str(out)}


def _text(finals: dict) -> str:
    s, r = finals["success_rate"], finals["mean_return"]
    return (f"final success {s[0]:.2f} [{s[1]:.2f}, {s[2]:.2f}], return {r[0]:+.1f} [{r[1]:+.1f}, {r[2]:+.1f}] "
            f"({finals['seeds']} seed(s), {finals['steps']} steps)")


def add_compare_parser(subparsers) -> None:
    p = subparsers.add_parser("compare", help="overlay your runs on an archived cell's band (IQM, bootstrap CI)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="folders with a progress.csv (or with them below)")
    p.add_argument("--against", required=True, help="<figure>:<task folder>:<cell>, e.g. fig4:car:vi-fixed-lam0.95 "
                                                    "(archive:<task>:<cell>: any archived cell), or a study "
                                                    "item's arm ablations:<item>:<arm>, e.g. ablations:Cfull:vi-fixed")
    p.add_argument("--results", metavar="DIR", help="ablations:…: also read the finished study cells of DIR "
                                                    "(DIR/ablations/runs) that the archive lacks")
    p.add_argument("--study", metavar="FILE", help="ablations:…: the study file (default: baselines/ablations.toml)")
    p.add_argument("--quick", action="store_true", help="ablations:…: the study's cells at its quick budget "
                                                        "(`mbb-suite ablations --quick`)")
    p.add_argument("--out", default="compare.png", help="the figure (PNG)")
    p.add_argument("--root", help="archive folder (default: $MBB_ARCHIVE, else baselines/archive)")
    p.set_defaults(func=_run_compare)


def _run_compare(args) -> int:
    result = compare(args.runs, args.against, args.out, args.root, args.results, args.study, args.quick)
    reference = result["cell"] if result["cell"].startswith("study item") else f"archived {result['cell']}"
    print(f"{reference}: {_text(result['reference'])}")
    print(f"your runs: {_text(result['runs'])}")
    print(f"wrote {result['path']}")
    return 0
