"""Every paper target at the QUICK budget: PNG + CSV written, with the expected rows and finite numbers."""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from mbb_suite import cli
from mbb_suite.experiments import paper

ROOT = Path(__file__).resolve().parents[1]
PPO_VARIANTS = ["baseline", "vi-fixed", "vi-update", "mpc-fixed", "mpc-update"]


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """All targets once, QUICK, in-process (``--workers 1``), into one results root."""
    results = tmp_path_factory.mktemp("results")
    assert cli.main(["figure", "all", "--quick", "--results", str(results), "--workers", "1"]) == 0
    return results


def _rows(results, name):
    with (results / "figures" / f"{name}.csv").open() as fh:
        reader = csv.DictReader(fh)
        return reader.fieldnames, list(reader)


def _finite(row, keys):
    for k in keys:
        assert row[k] != "" and math.isfinite(float(row[k])), (k, row)


@pytest.mark.parametrize("name", paper.TARGETS)
def test_target_writes_png_csv_and_metadata(quick, name):
    png = quick / "figures" / f"{name}.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = json.loads((quick / "figures" / f"{name}.json").read_text())
    assert meta["quick"] is True and meta["cells"] and meta["wall_s"] >= 0
    fields, rows = _rows(quick, name)
    assert rows
    for row in rows:   # every number present is finite; empty cells only where a field does not apply
        for k, v in row.items():
            if v not in ("",) and re.fullmatch(r"[-+0-9.eE]+|nan|inf|-inf", v):
                assert math.isfinite(float(v)), (name, k, row)


@pytest.mark.parametrize("name,tasks,series", [
    ("fig2", ["car", "quadrotor"], PPO_VARIANTS),
    ("fig7", ["car", "quadrotor"], ["baseline", "vi-fixed"]),
])
def test_curve_targets_have_every_task_series_and_metric(quick, name, tasks, series):
    fields, rows = _rows(quick, name)
    assert fields == paper.CURVE_FIELDS
    metrics = {"mean_return", "success_rate"} if name == "fig2" else {"mean_return"}
    seen = {(r["task"], r["series"], r["metric"]) for r in rows}
    assert seen == {(t, s, m) for t in tasks for s in series for m in metrics}
    for r in rows:
        _finite(r, ["timesteps", "iqm", "ci_lo", "ci_hi", "seeds"])
        assert float(r["ci_lo"]) == float(r["iqm"]) == float(r["ci_hi"]) and r["seeds"] == "1"   # one seed in QUICK
    assert json.loads((quick / "figures" / f"{name}.json").read_text())["statistic"] == "IQM, 95% stratified-bootstrap CI"


def test_fig4_has_both_lambdas_for_mbb_and_baseline(quick):
    _, rows = _rows(quick, "fig4")
    seen = {(r["task"], r["series"]) for r in rows}
    assert seen == {(t, f"{v} λ={lam}") for t, v in (("car", "baseline"), ("car", "vi-fixed"),
                                                       ("quadrotor", "baseline"), ("quadrotor", "mpc-fixed"))
                    for lam in ("0.95", "0.85")}


def test_fig3_has_goal_and_trap_rates_and_trajectories(quick):
    _, rows = _rows(quick, "fig3")
    assert {(r["series"], r["metric"]) for r in rows} == {(v, m) for v in ("baseline", "vi-fixed")
                                                          for m in ("success_rate", "trap_rate")}
    assert all(0.0 <= float(r[k]) <= 1.0 for r in rows for k in ("iqm", "ci_lo", "ci_hi"))
    with (quick / "figures" / "fig3_trajectories.csv").open() as fh:
        episodes = list(csv.DictReader(fh))
    assert {e["outcome"] for e in episodes} <= {"goal", "collision", "tilt", "trap", "timeout"}
    # one episode of each finished seed's final policy per arm (QUICK: seed 0 only)
    assert [(e["variant"], e["run_seed"]) for e in episodes] == [("baseline", "0"), ("vi-fixed", "0")]


def test_fig3_trajectories_cover_every_finished_seed(quick, tmp_path):
    import shutil

    from mbb_suite import task as task_lib
    from mbb_suite.experiments.paper.fig3_trap_goal import _trajectories

    (cell,) = (quick / "runs" / "trap_goal").glob("ppo-baseline-*")
    copy = tmp_path / cell.name
    shutil.copytree(cell / "seed0", copy / "seed0")
    shutil.copytree(cell / "seed0", copy / "seed2")
    shutil.copytree(cell / "seed0", copy / "seed1")
    (copy / "seed1" / "DONE").unlink()                     # unfinished: left out
    runs = _trajectories(copy, task_lib.load("trap_goal"), episodes=2, seed=5)
    assert [(s, ep.index, ep.seed) for s, ep in runs] == [(0, 0, 5), (0, 1, 6), (2, 0, 5), (2, 1, 6)]


def test_arena_draws_the_trap_dashed():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mbb_suite import task as task_lib
    from mbb_suite.experiments.figures import arena_axes

    for name, dashed in (("trap_goal", 1), ("quadrotor", 0)):
        fig, ax = plt.subplots()
        arena_axes(ax, task_lib.load(name))
        assert sum(p.get_linestyle() == "--" for p in ax.patches) == dashed, name
        plt.close(fig)


def test_table1_has_every_variant_and_task_with_iqm_inside_its_interval(quick):
    fields, rows = _rows(quick, "table1")
    assert fields == paper.TABLE_FIELDS
    assert {(r["task"], r["variant"]) for r in rows} == {(t, v) for t in ("car", "quadrotor", "all")
                                                         for v in PPO_VARIANTS}
    for r in rows:
        _finite(r, ["success_iqm", "success_iqm_low", "success_iqm_high"])
        assert float(r["success_iqm_low"]) <= float(r["success_iqm"]) <= float(r["success_iqm_high"])
        if r["task"] != "all":
            _finite(r, ["return_mean", "return_std", "success_mean", "return_iqm"])
    assert "| car | baseline | 1 |" in (quick / "figures" / "table1.md").read_text()


def _drawn(monkeypatch, quick, name, budget=None):
    """The figure that ``name`` draws from the quick fixture's finished cells (no training)."""
    from mbb_suite.experiments import figures, runner
    from mbb_suite.experiments.paper import Budget

    monkeypatch.setattr(runner, "build_model", lambda *a, **k: pytest.fail("a finished cell was retrained"))
    saved = []
    real = figures.save_figure
    monkeypatch.setattr(figures, "save_figure", lambda fig, out: saved.append(fig) or real(fig, out))
    paper.make_target(name, quick, budget or Budget(quick=True), workers=1)
    return saved[-1]


def test_fig2_draws_small_multiples_with_the_baseline_as_a_grey_reference(quick, monkeypatch):
    from mbb_suite.experiments.paper.common import REFERENCE

    fig = _drawn(monkeypatch, quick, "fig2")
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == 2 * 2 * 4          # (car, quadrotor) x (return, success) rows, one panel per MBB variant
    for ax in axes:
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert labels[0] == "baseline (1 seed)" and len(labels) == 2 and labels[1].endswith("(1 seed)")
        assert ax.get_lines()[0].get_color() == REFERENCE and ax.get_xlabel() == "environment steps"
    assert [ax.get_legend().get_texts()[1].get_text() for ax in axes[:4]] == [
        f"{v} (1 seed)" for v in PPO_VARIANTS[1:]]
    _, rows = _rows(quick, "fig2")   # the baseline's rows once per task and metric, not once per panel
    assert len([r for r in rows if r["series"] == "baseline"]) == len([r for r in rows if r["series"] == "vi-fixed"])


def test_table1_of_one_task_leaves_out_the_all_panel(quick, monkeypatch):
    from mbb_suite.experiments.paper import Budget

    fig = _drawn(monkeypatch, quick, "table1", Budget(quick=True, tasks=("car",)))
    assert [ax.get_title() for ax in fig.axes] == ["car"]
    assert {r["task"] for r in _rows(quick, "table1_car")[1]} == {"car"}   # nor its rows repeat it
    fig = _drawn(monkeypatch, quick, "table1")
    assert [ax.get_title() for ax in fig.axes] == ["car", "quadrotor", "all"]


def test_fig5_legend_draws_each_pairs_colour_and_line_style(quick, monkeypatch):
    fig = _drawn(monkeypatch, quick, "fig5")
    legend = fig.axes[0].get_legend()
    entries = {t.get_text(): (h.get_color(), h.get_linestyle()) for t, h in zip(legend.get_texts(), legend.legend_handles)}
    assert entries == {"mbb EST vs baseline GT": ("#1f77b4", "-"), "baseline EST vs baseline GT": ("#d62728", "-"),
                       "mbb EST vs mbb GT": ("#1f77b4", "--"), "baseline EST vs mbb GT": ("#d62728", "--")}


def test_fig5_has_four_pairs_per_policy_iteration_and_sample_size(quick):
    fields, rows = _rows(quick, "fig5")
    assert fields == paper.FIG5_FIELDS
    keys = {(r["policy"], r["iteration"], r["log2_n"], r["pair"]) for r in rows}
    assert keys == {(p, str(i), str(x), pair) for p in ("trap", "goal") for i in (1, 2, 3) for x in (7, 8, 9, 10)
                    for pair in paper.PAIRS}
    for r in rows:
        _finite(r, ["cosine", "train_goal_rate", "train_trap_rate", "n"])
        assert -1.0 - 1e-9 <= float(r["cosine"]) <= 1.0 + 1e-9
    # with every sample, an estimate is its own ground truth
    full = [r for r in rows if r["log2_n"] == "10" and r["pair"] in ("mbb_est_vs_mbb_gt", "baseline_est_vs_baseline_gt")]
    assert full and all(float(r["cosine"]) == pytest.approx(1.0, abs=1e-6) for r in full)
    meta = json.loads((quick / "figures" / "fig5.json").read_text())
    assert meta["chosen_runs"]["trap"]["run"] != meta["chosen_runs"]["goal"]["run"]


def test_fig5_refuses_a_budget_that_stops_before_fig3s_last_snapshot(tmp_path, capsys, monkeypatch):
    from mbb_suite.experiments.paper import Budget
    from mbb_suite.experiments.paper.fig5_gradients import check_snapshot_budget

    trained = []
    monkeypatch.setattr(paper.fig5_gradients, "run_sweeps", lambda *a, **k: trained.append(a))
    check_snapshot_budget(Budget())                          # 300K: past iteration 200
    check_snapshot_budget(Budget(timesteps=200 * 1024))
    assert cli.main(["figure", "fig5", "--timesteps", str(200 * 1024 - 1), "--results", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "iterations 60, 130, 200" in err and "before 200" in err and "204800" in err
    assert not trained and not (tmp_path / "runs").exists()   # refused before any training


def test_fig6_has_advantage_bins_and_a_variance_per_iteration(quick):
    fields, rows = _rows(quick, "fig6")
    assert fields == paper.FIG6_FIELDS
    a = [r for r in rows if r["panel"] == "a"]
    b = [r for r in rows if r["panel"] == "b"]
    assert {r["series"] for r in a} == {r["series"] for r in b} == {"mbb", "baseline"}
    for r in a:
        _finite(r, ["min", "q25", "median", "q75", "max"])
        assert float(r["min"]) <= float(r["q25"]) <= float(r["median"]) <= float(r["q75"]) <= float(r["max"])
    assert sorted(int(r["x"]) for r in b if r["series"] == "mbb") == [0, 1, 2, 3]   # 4 QUICK iterations
    assert all(float(r["value"]) > 0 for r in b)


def test_rerun_training_recordings_exist_for_runs_with_replays(quick):
    recordings = sorted((quick / "runs").glob("*/ppo-*/seed0/replay.rrd"))
    assert len(recordings) >= 10


def test_a_finished_target_reruns_without_training(quick, monkeypatch):
    from mbb_suite.experiments import runner

    monkeypatch.setattr(runner, "build_model", lambda *a, **k: pytest.fail("a finished cell was retrained"))
    assert cli.main(["figure", "table1", "--quick", "--results", str(quick), "--workers", "1"]) == 0


def test_a_figure_reads_its_budgets_seeds_only(quick, tmp_path, monkeypatch):
    """A seed folder another budget trained into a cell (e.g. seeds 5-9 of a 10-seed run) is not drawn
    into the figure of a smaller budget: the CSV is the same with it on disk."""
    from mbb_suite.experiments import runner

    monkeypatch.setattr(runner, "build_model", lambda *a, **k: pytest.fail("a finished cell was retrained"))
    results = tmp_path / "results"
    shutil.copytree(quick, results)
    before = (results / "figures" / "fig4.csv").read_bytes()
    for seed0 in [*results.glob("runs/*/ppo-*/seed0")]:
        extra = seed0.with_name("seed7")
        shutil.copytree(seed0, extra)
        progress = extra / "progress.csv"
        lines = progress.read_text().splitlines()
        header = lines[0].split(",")
        k = header.index("mean_return")
        rows = [line.split(",") for line in lines[1:]]
        for r in rows:
            r[k] = "123456.0"                     # a seed whose rows would show in any statistic
        progress.write_text("\n".join([lines[0], *(",".join(r) for r in rows)]) + "\n")
    assert cli.main(["figure", "fig4", "--quick", "--results", str(results), "--workers", "1"]) == 0
    assert (results / "figures" / "fig4.csv").read_bytes() == before   # (table1 and fig3 read the same seeds)


def test_another_budget_in_the_same_results_folder_is_refused(quick):
    with pytest.raises(RuntimeError, match="holds a run with"):
        paper.make_target("fig6", quick, paper.Budget(timesteps=1024, seeds=1), workers=1)


def test_iqm_intervals_match_a_trimmed_mean_and_bracket_it():
    rng = np.random.default_rng(0)
    scores = {"a": rng.normal(size=(12, 1)), "b": rng.normal(loc=2.0, size=(12, 1))}
    out = paper.iqm_intervals(scores, reps=500)
    for k, (point, low, high) in out.items():
        assert point == pytest.approx(stats.trim_mean(scores[k][:, 0], 0.25))
        assert low < point < high
    assert out["b"][1] > out["a"][2]   # separated by two standard deviations
    # the same scores give the same CI, in another call and beside other keys (rliable's did not)
    assert paper.iqm_intervals({"a": scores["a"]}, reps=500) == {"a": out["a"]}


def test_cosine_curves_of_identical_advantages_coincide_and_converge():
    rng = np.random.default_rng(1)
    g = rng.normal(size=(64, 5)) + np.array([3.0, 0, 0, 0, 0])
    curves = paper.cosine_curves({"mbb": g, "baseline": g.copy()}, minibatch=64)
    by = {(r["pair"], r["log2_n"]): r["cosine"] for r in curves}
    assert max(x for _, x in by) == 12          # 64 minibatches of 64 = 2^12 samples
    for x in range(7, 13):
        assert by[("mbb_est_vs_baseline_gt", x)] == pytest.approx(by[("baseline_est_vs_baseline_gt", x)])
    assert by[("mbb_est_vs_mbb_gt", 12)] == pytest.approx(1.0)
    assert by[("mbb_est_vs_mbb_gt", 7)] < by[("mbb_est_vs_mbb_gt", 11)]


def test_choose_runs_picks_the_goal_and_the_trap_run(tmp_path):
    from mbb_suite.experiments.sweep import load_sweep

    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(f'name = "s"\ntasks = ["trap_goal"]\nalgos = ["ppo"]\nvariants = ["baseline", "vi-fixed"]\n'
                          f'lams = [0.95]\nseeds = [0, 1]\nout = "{tmp_path}/runs"\n')
    sweep = load_sweep(sweep_file)
    rates = {("baseline", 0): (0.1, 0.8), ("baseline", 1): (0.2, 0.3), ("vi-fixed", 0): (0.7, 0.1),
             ("vi-fixed", 1): (0.4, 0.0)}
    for cfg in sweep.cells():
        d = cfg.run_dir()
        d.mkdir(parents=True)
        goal, trap = rates[(cfg.variant, cfg.seed)]
        d.joinpath("progress.csv").write_text("timesteps,success_rate,trap_rate\n"
                                              f"1024,0.0,0.0\n2048,{goal},{trap}\n4096,0.9,0.9\n")
    chosen = paper.choose_trap_and_goal_runs(sweep, iteration=2, n_steps=1024)
    assert chosen["goal"]["run"].parts[-2:] == ("ppo-vi-fixed-lam0.95", "seed0") and chosen["goal"]["qualified"]
    assert chosen["trap"]["run"].parts[-2:] == ("ppo-baseline-lam0.95", "seed0") and chosen["trap"]["qualified"]


@pytest.mark.parametrize("name", [*paper.TARGETS, "figures"])
def test_make_targets_call_the_figure_command(name, tmp_path):
    out = subprocess.run(["make", "-n", "-C", str(ROOT), name, "QUICK=1", f"RESULTS={tmp_path}"],
                         capture_output=True, text=True, check=True).stdout
    targets = paper.TARGETS if name == "figures" else (name,)
    for t in targets:
        assert re.search(rf"mbb-suite figure {t} --results {re.escape(str(tmp_path))} +--quick", out), out


def test_budget_label_counts_the_seeds_a_target_used():
    from mbb_suite.experiments.paper import Budget

    assert Budget().label_for(1) == "budget: 300K steps (paper) x 1 seed; v1 tasks, paper protocol"   # fig6: one run, as in the paper
    assert Budget(timesteps=307200).label_for(5) == "budget: 307K steps x 5 seeds; v1 tasks, paper protocol"
    assert Budget(seeds=3, protocol="fair", v0=True).label_for(5) == "budget: 300K steps (paper) x 3 seeds; v0 tasks, fair protocol"
    assert Budget(quick=True).label_for(1).startswith("QUICK")
    assert Budget(tasks=("car",)).label_for(5).endswith("paper protocol; only car")


def test_tasks_runs_only_those_panels_of_a_target(quick, monkeypatch):
    from mbb_suite.io.checks import UserError
    from mbb_suite.experiments import runner
    from mbb_suite.experiments.paper import Budget

    monkeypatch.setattr(runner, "build_model", lambda *a, **k: pytest.fail("a finished cell was retrained"))
    sweeps = paper.run_sweeps("fig4", Budget(quick=True, tasks=("car",)), quick, workers=1, progress=False)
    assert [s.tasks for s in sweeps] == [("car",)]                      # the quadrotor file is skipped
    (fig2,) = paper.run_sweeps("fig2", Budget(quick=True, tasks=("quadrotor",)), quick, workers=1, progress=False)
    assert fig2.tasks == ("quadrotor",)                                 # one of a file's tasks
    with pytest.raises(UserError, match="--tasks trap_goal: fig4 trains only car, quadrotor"):
        paper.run_sweeps("fig4", Budget(quick=True, tasks=("trap_goal",)), quick, workers=1)
    # drawing one panel writes NAME_TASKS.* and leaves the whole figure as it was
    whole = (quick / "figures" / "fig4.png").read_bytes()
    png = paper.make_target("fig4", quick, Budget(quick=True, tasks=("car",)), workers=1)
    assert png == quick / "figures" / "fig4_car.png" and png.with_suffix(".csv").exists()
    assert json.loads(png.with_suffix(".json").read_text())["target"] == "fig4"
    assert {r["task"] for r in csv.DictReader(png.with_suffix(".csv").open())} == {"car"}
    assert (quick / "figures" / "fig4.png").read_bytes() == whole


def test_an_option_trains_its_own_cells_into_its_own_figure(quick):
    """``--option forced_reset=fresh`` on fig4's car panel: other cells (the option in their config),
    NAME_TASKS_KEY-VALUE.* beside the protocol's own panel, which stays as it was."""
    from mbb_suite.experiments.paper import Budget

    panel = (quick / "figures" / "fig4_car.png")
    if not panel.exists():
        paper.make_target("fig4", quick, Budget(quick=True, tasks=("car",)), workers=1)
    before = panel.read_bytes()
    png = paper.make_target("fig4", quick, Budget(quick=True, tasks=("car",), options={"forced_reset": "fresh"}),
                            workers=1)
    assert png == quick / "figures" / "fig4_car_forced_reset-fresh.png"
    meta = json.loads(png.with_suffix(".json").read_text())
    assert meta["options"] == {"forced_reset": "fresh"} and "paper protocol with forced_reset = fresh" in meta["budget"]
    own = json.loads(panel.with_suffix(".json").read_text())["cells"]
    assert len(meta["cells"]) == len(own) and not set(meta["cells"]) & set(own)
    for cell in meta["cells"]:
        for config in Path(cell).glob("seed*/config.json"):
            assert json.loads(config.read_text())["protocol"]["options"] == {"forced_reset": "fresh"}
    assert panel.read_bytes() == before


def test_a_bad_option_is_refused_naming_it(capsys):
    from mbb_suite.io.checks import UserError
    from mbb_suite.experiments.paper import Budget

    with pytest.raises(UserError, match="forced_reset"):
        Budget(options={"forced_reset": 1})
    assert cli.main(["figure", "fig4", "--quick", "--option", "no_such_option=1"]) == 2
    assert "'no_such_option' is unknown" in capsys.readouterr().err
    assert Budget(options={"kl_stop": 0.5, "forced_reset": True}).stem("fig4") == "fig4_forced_reset-true_kl_stop-0.5"
    # a seed count asked for is part of the name (a 10-seed figure beside the 5-seed one), QUICK's 1 seed is not
    assert Budget(seeds=10, engine="batched").stem("fig3") == "fig3_batched_10seeds"
    assert Budget(seeds=1, quick=True).stem("fig3") == "fig3"


def test_tasks_filter_names_the_task_before_v0_and_the_cli_checks_it(capsys):
    from mbb_suite.experiments.paper import Budget
    from mbb_suite.experiments.paper.common import _sweeps
    from mbb_suite.experiments.sweep import load_sweep

    (fig2,) = [load_sweep(p) for p in _sweeps("fig2")]
    assert Budget(v0=True, tasks=("car",)).apply(fig2).tasks == ("car_v0",)
    assert Budget().apply(fig2).tasks == fig2.tasks
    assert cli.main(["figure", "fig4", "--tasks", ",", "--quick"]) == 2
    assert "--tasks ','" in capsys.readouterr().err


def test_make_passes_tasks_to_the_figure_command(tmp_path):
    out = subprocess.run(["make", "-n", "-C", str(ROOT), "fig4", "TASKS=car", f"RESULTS={tmp_path}"],
                         capture_output=True, text=True, check=True).stdout
    assert "--tasks car" in out
    out = subprocess.run(["make", "-n", "-C", str(ROOT), "fig4", "OPTIONS=forced_reset=fresh kl_stop=none",
                          f"RESULTS={tmp_path}"], capture_output=True, text=True, check=True).stdout
    assert "--option forced_reset=fresh --option kl_stop=none" in out


def test_a_figure_title_is_wrapped_to_the_figure_width(tmp_path):
    import time as _time

    from mbb_suite.experiments.paper import Budget
    from mbb_suite.experiments.paper.common import _finish, _subplots

    fig, _ = _subplots(1, 1, (6, 4.2))
    _finish(fig, "Fig. 4: MBB with the TD(λ) return", tmp_path, "one", Budget(tasks=("car",)), [], ["task"],
            _time.time(), [])
    lines = fig._suptitle.get_text().splitlines()
    assert len(lines) == 2 and lines[-1].endswith("only car") and max(map(len, lines)) <= 6 * 14
