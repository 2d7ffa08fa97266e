"""Learning curves: mean +- std over seeds, written as PNG + CSV."""

import csv

import numpy as np

from mbb_suite.experiments.curves import load_cell, plot_cells
from mbb_suite.experiments.runner import PROGRESS_FIELDS


def _fake_cell(root, name, returns_by_seed):
    for seed, returns in enumerate(returns_by_seed):
        d = root / name / f"seed{seed}"
        d.mkdir(parents=True)
        with (d / "progress.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, PROGRESS_FIELDS)
            w.writeheader()
            for i, r in enumerate(returns):
                w.writerow({"timesteps": 1024 * (i + 1), "episodes": i, "mean_return": r, "success_rate": 0.0})
    return root / name


def test_curves_average_over_seeds_and_truncate_to_the_shortest(tmp_path):
    cell = _fake_cell(tmp_path, "ppo-vi-fixed-lam1", [[-400, -300, 0, 100], [-400, -100, 200]])
    steps, values, seeds = load_cell(cell)
    assert list(steps) == [1024, 2048, 3072] and seeds == ["seed0", "seed1"]
    np.testing.assert_array_equal(values.mean(axis=0), [-400, -200, 100])
    other = _fake_cell(tmp_path, "ppo-baseline-lam1", [[-400, -400, -400]])
    out = plot_cells({"VI-fixed": cell, "baseline": other}, tmp_path / "fig" / "curve.png")
    assert out.stat().st_size > 1000
    with out.with_suffix(".csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 and {r["cell"] for r in rows} == {"VI-fixed", "baseline"}
    vi = [r for r in rows if r["cell"] == "VI-fixed"]
    assert float(vi[1]["mean"]) == -200 and float(vi[1]["std"]) == 100 and vi[1]["seeds"] == "2"


def test_a_long_title_is_wrapped_to_the_axes(tmp_path, monkeypatch):
    from mbb_suite.experiments import figures

    saved = []
    real = figures.save_figure
    monkeypatch.setattr(figures, "save_figure", lambda fig, out: saved.append(fig) or real(fig, out))
    cell = _fake_cell(tmp_path, "ppo-baseline-lam1", [[-400, -400]])
    title = "Quadrotor-v1, paper protocol, PPO lambda 0.95, 300K x 5 seeds (Qfull): a title longer than the axes"
    plot_cells({"baseline": cell}, tmp_path / "curve.png", title=title)
    lines = saved[0].axes[0].get_title().splitlines()
    assert len(lines) == 2 and " ".join(lines) == title and max(map(len, lines)) <= 6.4 * 0.8 * 14 * 0.9
