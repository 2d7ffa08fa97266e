"""Learning curves: the IQM over seeds with a 95 % stratified-bootstrap CI band (or mean +- std), written as PNG + CSV."""

import csv

import numpy as np
import pytest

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
    out = plot_cells({"VI-fixed": cell, "baseline": other}, tmp_path / "fig" / "curve.png", statistic="mean")
    assert out.stat().st_size > 1000
    with out.with_suffix(".csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 and {r["cell"] for r in rows} == {"VI-fixed", "baseline"}
    vi = [r for r in rows if r["cell"] == "VI-fixed"]
    assert float(vi[1]["mean"]) == -200 and float(vi[1]["std"]) == 100 and vi[1]["seeds"] == "2"


def test_curves_default_to_the_iqm_with_a_bootstrap_ci(tmp_path):
    """The default: IQM over seeds and its 95 % percentile-bootstrap CI at each x (CSV iqm, ci_lo, ci_hi), the
    same each time it is drawn; the legend counts the seeds ("1 seed", "5 seeds"); thin per-seed lines."""
    import matplotlib.pyplot as plt
    from scipy import stats

    from mbb_suite.experiments import figures

    values = [[-400, -300, 0, 100], [-400, -100, 200, 300], [-400, 0, 300, 900], [-400, -400, -400, -400],
              [-400, 100, 500, 1000]]
    cell = _fake_cell(tmp_path, "ppo-vi-fixed-lam1", values)
    one = _fake_cell(tmp_path, "ppo-baseline-lam1", [[-400, -400, -400, -400]])
    saved = []
    real = figures.save_figure
    try:
        figures.save_figure = lambda fig, out: saved.append(fig) or real(fig, out)
        out = plot_cells({"VI-fixed": cell, "baseline": one}, tmp_path / "curve.png")
    finally:
        figures.save_figure = real
    with out.with_suffix(".csv").open() as fh:
        reader = csv.DictReader(fh)
        assert reader.fieldnames == ["cell", "timesteps", "iqm", "ci_lo", "ci_hi", "seeds"]
        rows = list(reader)
    vi = [r for r in rows if r["cell"] == "VI-fixed"]
    np.testing.assert_allclose([float(r["iqm"]) for r in vi], stats.trim_mean(np.array(values, float), 0.25, axis=0))
    for r in rows:
        assert float(r["ci_lo"]) <= float(r["iqm"]) <= float(r["ci_hi"])
    assert vi[2]["seeds"] == "5" and float(vi[2]["ci_lo"]) < float(vi[2]["ci_hi"])
    base = [r for r in rows if r["cell"] == "baseline"]
    assert all(r["ci_lo"] == r["iqm"] == r["ci_hi"] for r in base)   # one seed: the band is the line
    ax = saved[0].axes[0]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["VI-fixed (5 seeds)", "baseline (1 seed)"]
    assert len(ax.get_lines()) == 2 + 5          # two IQM lines, five thin seed lines
    assert ax.get_xlabel() == "environment steps"
    again = tmp_path / "again.png"
    plot_cells({"VI-fixed": cell, "baseline": one}, again)
    assert again.with_suffix(".csv").read_text() == out.with_suffix(".csv").read_text()   # seeded
    plt.close("all")


def test_iqm_band_is_rliables_stratified_bootstrap_and_clips_to_the_metric_range():
    import warnings

    from rliable import library as rly
    from rliable import metrics

    from mbb_suite.experiments.curves import iqm_band

    rng = np.random.default_rng(0)
    values = rng.uniform(size=(7, 3))
    centre, lo, hi = iqm_band(values, reps=20000)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for t in (0, 2):   # the first and the last column (rliable: ~17 s per call at 20,000 resamples)
            point, interval = rly.get_interval_estimates({"a": values[:, [t]]},
                                                         lambda x: np.array([metrics.aggregate_iqm(x)]),
                                                         reps=20000, random_state=np.random.RandomState(0))
            assert centre[t] == pytest.approx(point["a"][0])
            assert lo[t] == pytest.approx(interval["a"][0, 0], abs=0.03)
            assert hi[t] == pytest.approx(interval["a"][1, 0], abs=0.03)
    # a band that would leave [0, 1] is clipped to it; the IQM is not moved
    rates = np.array([[0.0, 1.0], [0.0, 1.0], [0.0, 0.9], [0.3, 0.2]])
    c, a, b = iqm_band(rates - 0.05, limits=(0.0, 1.0))
    assert (a >= 0).all() and (b <= 1).all() and c[0] == pytest.approx(-0.05)


def test_metric_range_reads_rates_and_the_tasks_return_range(tmp_path):
    import json

    from mbb_suite import task as task_lib
    from mbb_suite.experiments.curves import metric_range
    from mbb_suite.value import return_range

    assert metric_range("success_rate") == metric_range("trap_rate") == (0.0, 1.0)
    assert metric_range("mean_return", task="car") == return_range("car") == (-400.0, 1000.0)
    assert metric_range("mean_return") is None and metric_range("episodes") is None
    cell = _fake_cell(tmp_path, "ppo-baseline-lam1", [[-400, 0]])
    source = task_lib.load("quadrotor").source
    (cell / "seed0" / "config.json").write_text(json.dumps({"task_toml": source}))
    assert metric_range("mean_return", cell, task="car") == return_range("quadrotor")   # the cell's own task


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
