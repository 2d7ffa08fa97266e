"""The ablation study: its file, its cells, its statistics and the whole pipeline at the quick budget."""

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from mbb_suite import cli
from mbb_suite.io.checks import UserError
from mbb_suite.experiments import ablations
from mbb_suite.experiments import ledger as ledger_lib
from mbb_suite.paths import data_dir
from mbb_suite.task import TaskError

STUDY = data_dir("baselines") / "ablations.toml"

SMALL = """
name = "small"
seeds = [0, 1, 2, 3, 4]
[groups.car]
timesteps = 1024
variants = ["baseline", "vi-fixed"]
[[items]]
name = "S"
group = "car"
kind = "start"
task = "car_v0"
[[items]]
name = "A"
group = "car"
kind = "add"
task = "car_v0"
set = ["action.low=[-0.8, -2.0]"]
[[items]]
name = "B"
group = "car"
kind = "add"
task = "car_v0"
set = ["action.low=[-0.9, -2.0]"]
"""


def test_the_shipped_study_reads_and_shares_cells(tmp_path):
    study = ablations.load_study(STUDY)
    groups = {i.group for i in study.items}
    assert groups == {"trap_goal", "car", "quadrotor", "td3_car"}
    assert all(c.algo == "td3" for c in ablations.cells(study, tmp_path, only=("D1",))["D1"]["baseline"])
    for item in study.items:
        if item.kind in ("add", "leave-one-out"):
            assert ablations.compared_with(study, item) is not None
    table = ablations.cells(study, tmp_path)
    assert all([s.seed for s in cfgs] == list(study.item(name).seeds or range(5))
               for name, per in table.items() for cfgs in per.values())
    assert len(table["Cfull"]["vi-fixed"]) == 10                           # a headline item: 10 seeds (D8)
    # the baseline of "- the reference's V^M" is the full item's baseline: one cell, trained once
    assert table["C-vm"]["baseline"][0].run_dir == table["Cfull"]["baseline"][0].run_dir
    assert table["C-vm"]["vi-fixed"][0].run_dir != table["Cfull"]["vi-fixed"][0].run_dir
    # clamping V^M changes the MBB arm only: Qv1-steps-clip trains its MPC-fixed arm, not its baseline
    assert table["Qv1-steps-clip"]["baseline"][0].run_dir == table["Qv1-steps"]["baseline"][0].run_dir
    assert table["Qv1-steps-clip"]["mpc-fixed"][0].run_dir != table["Qv1-steps"]["mpc-fixed"][0].run_dir
    assert table["T1"]["baseline"][0].total_timesteps == 102400 and table["C1"]["baseline"][0].total_timesteps == 300000
    # the A2C items differ only in hyper-parameter overrides (gamma): each has its own folder
    a2c, a2c_08 = table["T-a2c"]["vi-fixed"][0], table["T-a2c-0.8"]["vi-fixed"][0]
    assert a2c.hyperparameters["gamma"] == 0.99 and a2c_08.hyperparameters["gamma"] == 0.8
    assert a2c.run_dir != a2c_08.run_dir and "item-T-a2c" in str(a2c.run_dir)


def test_an_item_can_bring_its_own_vm(tmp_path):
    """``vm``: the MBB arm's artifact (relative to the study file), checked against the item's task; the
    item's MBB cells get their own folder, its baseline is shared."""
    shutil.copy(data_dir("baselines") / "vm_vi_car.pt", tmp_path / "own.pt")
    path = tmp_path / "study.toml"
    own_item = '[[items]]\nname = "C"\ngroup = "car"\nkind = "add"\ntask = "car_v0"\nvm = "own.pt"\n'
    path.write_text(SMALL + own_item)   # C: the start's settings, its own V^M
    study = ablations.load_study(path)
    assert study.item("C").vm == str(tmp_path / "own.pt") and study.item("S").vm is None
    table = ablations.cells(study, tmp_path / "results")
    own, start = table["C"]["vi-fixed"][0], table["S"]["vi-fixed"][0]
    assert own.run.vm == str(tmp_path / "own.pt") and start.run.vm is None and table["C"]["baseline"][0].run.vm is None
    assert own.run_dir != start.run_dir and "item-C" in str(own.run_dir)
    assert table["C"]["baseline"][0].run_dir == table["S"]["baseline"][0].run_dir
    assert own.vm_path == str(tmp_path / "own.pt") and own.vm_found_by == "--vm"
    assert own.identity == start.identity   # the same bytes: the same training

    path.write_text(SMALL + own_item.replace("own.pt", "missing.pt"))
    with pytest.raises(TaskError, match=r"vm.*no such V\^M artifact"):
        ablations.load_study(path)
    shutil.copy(data_dir("baselines") / "vm_vi_quadrotor.pt", tmp_path / "own.pt")   # another task's
    path.write_text(SMALL + own_item)
    with pytest.raises(TaskError, match=r"items\[3\] \(C\): field 'vm'.*value_hash"):
        ablations.load_study(path)


def test_bad_study_files_name_the_field(tmp_path):
    cases = [
        (SMALL.replace('kind = "start"', 'kind = "begin"'), "items[0].kind"),
        (SMALL.replace('group = "car"\nkind = "start"', 'group = "cars"\nkind = "start"'), "items[0].group"),
        (SMALL.replace('name = "B"', 'name = "A"'), "used twice"),
        (SMALL.replace('kind = "start"', 'kind = "add"'), "nothing to compare with"),
        (SMALL.replace('task = "car_v0"\n[[items]]\nname = "A"', 'task = "car_v0"\nprotocol = "papr"\n[[items]]\nname = "A"'),
         "unknown protocol"),
        (SMALL.replace('seeds = [0, 1, 2, 3, 4]', 'seeds = []'), "seeds"),
        (SMALL.replace('variants = ["baseline", "vi-fixed"]', 'variants = ["vi-fixed", "baseline"]'), "variants"),
    ]
    for text, word in cases:
        path = tmp_path / "study.toml"
        path.write_text(text)
        with pytest.raises(TaskError, match=word.replace("[", r"\[").replace("]", r"\]")):
            ablations.load_study(path)


def test_an_item_with_seeds_of_its_own(tmp_path):
    """A headline item trains more seeds than the study (D8: 10); ``--seeds N`` continues each item's seeds
    past the last with the next integers; a quick run takes each item's first."""
    path = tmp_path / "study.toml"
    path.write_text(SMALL.replace('name = "A"\n', 'name = "A"\nseeds = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]\n'))
    study = ablations.load_study(path)
    assert study.item("A").seeds == tuple(range(10)) and study.item("S").seeds is None

    def seeds(**kw):
        return {name: [s.seed for s in per["vi-fixed"]] for name, per in ablations.cells(study, tmp_path, **kw).items()}

    assert seeds() == {"S": [0, 1, 2, 3, 4], "A": list(range(10)), "B": [0, 1, 2, 3, 4]}
    assert seeds(seeds=3) == {"S": [0, 1, 2], "A": [0, 1, 2], "B": [0, 1, 2]}
    assert seeds(seeds=7)["S"] == list(range(7)) and seeds(seeds=7)["A"] == list(range(7))
    assert seeds(quick=True) == {"S": [0], "A": [0], "B": [0]}
    assert seeds(seeds=(2, 5)) == {"S": [2, 5], "A": [2, 5], "B": [2, 5]}
    # the CLI's --seeds is that N
    path.write_text(SMALL.replace("seeds = [0, 1, 2, 3, 4]", "seeds = [3, 5]"))
    assert [s.seed for s in ablations.cells(ablations.load_study(path), tmp_path, seeds=4)["S"]["baseline"]] == [3, 5, 6, 7]
    for text, word in ((SMALL.replace('name = "A"\n', 'name = "A"\nseeds = [1, 1]\n'), r"items\[1\].seeds.*listed twice"),
                       (SMALL.replace('name = "A"\n', 'name = "A"\nseeds = 10\n'), r"items\[1\].seeds.*list")):
        path.write_text(text)
        with pytest.raises(TaskError, match=word):
            ablations.load_study(path)


def test_iqm_and_bootstrap():
    assert ablations.iqm([0.0, 1.0, 2.0, 3.0, 100.0]) == pytest.approx(2.0)   # the middle three
    rng = np.random.default_rng(0)
    lo, hi = ablations.bootstrap_ci(np.array([0.1, 0.2, 0.3, 0.4, 0.5]), rng)
    assert 0.1 <= lo < 0.3 < hi <= 0.5
    lo, hi = ablations.effect_ci(np.full(5, 0.9), np.full(5, 0.1), rng)
    assert lo == pytest.approx(0.8) and hi == pytest.approx(0.8)
    assert all(math.isnan(v) for v in ablations.bootstrap_ci(np.array([0.5]), rng))


def _fake_config(spec) -> dict:
    """The config.json that ``runner.train`` writes for ``spec`` (less the versions)."""
    return spec.to_config()


def _fake_cell(cfg, success, config=False):
    run_dir = cfg.run_dir
    run_dir.mkdir(parents=True)
    if config:
        (run_dir / "config.json").write_text(json.dumps(_fake_config(cfg), default=str))
    with (run_dir / "progress.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, ["timesteps", "episodes", "mean_return", "success_rate"])
        writer.writeheader()
        writer.writerow({"timesteps": 1024, "episodes": 3, "mean_return": -400.0, "success_rate": 0.0})
        for t in (2048, 3072):
            writer.writerow({"timesteps": t, "episodes": 3, "mean_return": 1000 * success - 400, "success_rate": success})
    (run_dir / "DONE").write_text("3072\n")


def test_report_reads_finished_cells_and_says_what_matters(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text(SMALL)
    study = ablations.load_study(path)
    table = ablations.cells(study, tmp_path)
    finals = {("S", "baseline"): [0.0] * 5, ("S", "vi-fixed"): [0.0, 0.0, 0.1, 0.0, 0.0],
              ("A", "baseline"): [0.0] * 5, ("A", "vi-fixed"): [0.9, 0.8, 0.95, 0.7, 0.85],
              ("B", "baseline"): [0.0, 0.1, 0.0, 0.0, 0.0], ("B", "vi-fixed"): [0.0, 0.1, 0.0, 0.0]}   # a seed missing
    for (item, arm), values in finals.items():
        for cfg, value in zip(table[item][arm], values):
            _fake_cell(cfg, value)
    rows = {(r["item"], r["arm"]): r for r in ablations.report(study, tmp_path)}
    assert rows[("A", "vi-fixed")]["effect"] == pytest.approx(0.85)           # IQM 0.85 - 0
    assert rows[("A", "vi-fixed")]["matters"] == "yes" and rows[("A", "vi-fixed")]["compare"] == "S"
    assert rows[("B", "vi-fixed")]["matters"] == "no"
    assert rows[("B", "vi-fixed")]["seeds"] == 4 and rows[("B", "vi-fixed")]["of"] == 5
    assert rows[("A", "vi-fixed")]["positive_from"] == "2K 2K 2K 2K 2K"      # the first row above 0
    assert rows[("S", "vi-fixed")]["positive_from"] == "— — — — —"            # never above 0
    text = (tmp_path / "figures" / "ablations.md").read_text()
    assert "| A |" in text and "4/5" in text and "| 2K 2K 2K 2K 2K |" in text
    assert (tmp_path / "figures" / "ablations.png").stat().st_size > 0
    with (tmp_path / "figures" / "ablations.csv").open() as fh:
        assert len(list(csv.DictReader(fh))) == 6
    # an item's CIs do not depend on the other items: the same with only A finished
    alone = {(r["item"], r["arm"]): r for r in ablations.report(study, tmp_path, only=["A"])}
    for key in ("success_lo", "success_hi", "return_lo", "return_hi", "effect_lo", "effect_hi"):
        assert alone[("A", "vi-fixed")][key] == rows[("A", "vi-fixed")][key], key


# one item of each kind: fair start (T0), a V^M option (C2), the paper protocol with its KL stop (Cfull, Qfull),
# without it (T-kl), TD3 (Dfull). `make test` trains these; the whole study's ~200 quick cells (about 2 min
# of both cores) train in `make test-slow`.
QUICK_ITEMS = ("T0", "T-kl", "C2", "Cfull", "Qfull", "Dfull")


def test_make_ablations_quick_runs_one_item_of_each_kind(tmp_path, capsys):
    _quick_study(tmp_path, capsys, QUICK_ITEMS)


@pytest.mark.slow
def test_make_ablations_quick_runs_the_whole_study(tmp_path, capsys):
    _quick_study(tmp_path, capsys, None)


def _quick_study(tmp_path, capsys, only):
    args = ["--items", ",".join(only)] if only else []
    assert cli.main(["ablations", "--quick", "--results", str(tmp_path), "--workers", "2", *args]) == 0
    out = capsys.readouterr().out
    assert "failed" not in out
    study = ablations.load_study(STUDY)
    with (tmp_path / "figures" / "ablations_quick.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {r["item"] for r in rows} == (set(only) if only else {i.name for i in study.items})
    assert all(r["seeds"] == "1" for r in rows)
    # the KL stop's firings are read from each run's model: a count for the PPO items with a KL stop,
    # nothing for the fair ones (no KL stop) and for TD3
    items = {i.name: i for i in study.items}
    for r in rows:
        item = items[r["item"]]
        has_stop = (study.groups[item.group].algo == "ppo" and item.protocol == "paper"
                    and item.options.get("kl_stop") != "none")
        assert (r["kl_cut_per_seed"].isdigit() if has_stop else r["kl_cut_per_seed"] == ""), (r["item"], r)
    assert "KL cuts" in (tmp_path / "figures" / "ablations_quick.md").read_text()
    # every finished seed is in the ledger under its run's recorded identity; without the cells the
    # report gives the same table from it (the identities of real config.json files match)
    ledger = ablations.read_ledger(tmp_path / "figures" / "ablations_quick_seeds.csv")
    unique = {str(c.run_dir) for per in ablations.cells(study, tmp_path, quick=True, only=only).values()
              for cfgs in per.values() for c in cfgs}
    assert len(ledger) == len(unique)
    shutil.rmtree(tmp_path / "ablations" / "quick")
    before = {(r["item"], r["arm"]): r for r in rows}
    after = {(r["item"], r["arm"]): {k: (str(v) if not isinstance(v, float) else f"{v:.4f}") for k, v in r.items()}
             for r in ablations.report(study, tmp_path, quick=True, only=only)}
    for key, row in before.items():
        for field in ("success_per_seed", "positive_from", "kl_cut_per_seed", "success_iqm", "return_iqm", "effect"):
            assert row[field] == after[key].get(field, ""), (key, field)
        assert after[key]["archived"] == "1"


NUMBERS = ("success_iqm", "success_lo", "success_hi", "return_iqm", "return_lo", "return_hi", "effect", "effect_lo",
           "effect_hi")


def _same_table(a: dict, b: dict, digits: "int | None" = None) -> None:
    """The same rows; ``digits``: b's numbers went through a csv written to that many decimals."""
    assert a.keys() == b.keys()
    for key in a:
        for field in ("success_per_seed", "trap_per_seed", "positive_from", "kl_cut_per_seed", "seeds", "matters"):
            assert a[key].get(field) == b[key].get(field), (key, field)
        for field in NUMBERS:
            if field in a[key]:
                tol = {} if digits is None else {"abs": 0.6 * 10.0 ** -digits}
                assert a[key][field] == pytest.approx(b[key][field], nan_ok=True, **tol), (key, field)


def _finished_s_and_a(tmp_path, config: bool):
    """The small study's items S and A, every seed finished (with a config.json: ``config``)."""
    path = tmp_path / "study.toml"
    path.write_text(SMALL)
    study = ablations.load_study(path)
    results = tmp_path / "results"
    table = ablations.cells(study, results, only=("S", "A"))
    finals = {("S", "baseline"): [0.0] * 5, ("S", "vi-fixed"): [0.0, 0.0, 0.1, 0.0, 0.0],
              ("A", "baseline"): [0.0, 0.2, 0.0, 0.0, 0.0], ("A", "vi-fixed"): [0.9, 0.8, 0.95, 0.7, 0.85]}
    for (item, arm), values in finals.items():
        for cfg, value in zip(table[item][arm], values):
            _fake_cell(cfg, value, config=config)
    return study, results, table


def test_the_ledger_keeps_finished_seeds_when_their_cells_are_gone(tmp_path):
    study, results, table = _finished_s_and_a(tmp_path, config=True)
    first = {(r["item"], r["arm"]): r for r in ablations.report(study, results)}
    ledger_path = results / "figures" / "ablations_seeds.csv"
    assert len(ablations.read_ledger(ledger_path)) == 20          # one row per finished seed
    assert all(r["archived"] == 0 for r in first.values())

    # the cells of S and of A's MBB arm are lost: the report reads them from the ledger, unchanged
    for cells in (table["S"]["baseline"], table["S"]["vi-fixed"], table["A"]["vi-fixed"]):
        shutil.rmtree(cells[0].run_dir.parent)                 # the cell's folder, every seed
    assert not table["A"]["vi-fixed"][0].run_dir.exists() and table["A"]["baseline"][0].run_dir.exists()
    again = {(r["item"], r["arm"]): r for r in ablations.report(study, results)}
    _same_table(first, again)
    assert again[("S", "baseline")]["archived"] == 5 and again[("A", "vi-fixed")]["archived"] == 5
    assert "5/5 (5 from a ledger)" in (results / "figures" / "ablations.md").read_text()
    assert len(ablations.read_ledger(ledger_path)) == 20          # rewritten: nothing lost

    # another machine, no cells at all: the shipped ledger alone gives the same table
    other = tmp_path / "elsewhere"
    alone = {(r["item"], r["arm"]): r for r in ablations.report(study, other, ledgers=[ledger_path])}
    _same_table(first, alone)
    assert len(ablations.read_ledger(other / "figures" / "ablations_seeds.csv")) == 20

    # a cell whose settings changed (here the budget) has another identity: its archived seeds are not used
    assert ablations.report(study, tmp_path / "third", timesteps=2048, ledgers=[ledger_path]) == []


def test_training_skips_the_cells_a_ledger_holds_unless_retrain(tmp_path, monkeypatch, capsys):
    from mbb_suite.experiments import sweep

    study, results, table = _finished_s_and_a(tmp_path, config=True)
    ablations.report(study, results)                                # writes the ledger: 20 seeds
    shutil.rmtree(results / "ablations")                              # every cell is gone
    trained = []
    monkeypatch.setattr(sweep, "run_cells", lambda cfgs, *a, **k: trained.append(cfgs) or [])
    ledger = ledger_lib.read_ledgers(ledger_lib.ledger_paths(results, False))
    assert len(ledger) == 20
    ablations.run(study, results, only=("S", "A"), ledger=ledger)
    assert trained[-1] == []                                          # the ledger is their record
    assert "20 cells are in a ledger: not trained again" in capsys.readouterr().out
    ablations.run(study, results, only=("S", "A"))
    assert len(trained[-1]) == 20
    ablations.run(study, results, only=("S", "A"), timesteps=2048, ledger=ledger)
    assert len(trained[-1]) == 20                                     # another budget: another identity

    # the CLI reads the results' own ledger and --ledger files; --retrain trains the recorded cells too
    shipped = tmp_path / "shipped_seeds.csv"
    shutil.move(results / "figures" / "ablations_seeds.csv", shipped)
    args = ["ablations", "--study", str(tmp_path / "study.toml"), "--results", str(results), "--items", "S,A"]
    assert cli.main(args + ["--ledger", str(shipped)]) == 0
    assert trained[-1] == []
    assert cli.main(args + ["--ledger", str(shipped), "--retrain"]) == 0
    assert len(trained[-1]) == 20


def test_an_earlier_table_stands_in_for_items_with_no_seed(tmp_path, capsys):
    study, results, table = _finished_s_and_a(tmp_path, config=False)   # no config.json: no ledger rows
    first = {(r["item"], r["arm"]): r for r in ablations.report(study, results)}
    earlier = tmp_path / "earlier.csv"
    shutil.copy(results / "figures" / "ablations.csv", earlier)
    assert ablations.read_ledger(results / "figures" / "ablations_seeds.csv") == {}

    # S's cells are lost and in no ledger: its rows come from the earlier table, and A (on disk) is still
    # compared with it
    shutil.rmtree(table["S"]["baseline"][0].run_dir.parent)
    shutil.rmtree(table["S"]["vi-fixed"][0].run_dir.parent)
    assert {r["item"] for r in ablations.report(study, results)} == {"A"}
    again = {(r["item"], r["arm"]): r for r in ablations.report(study, results, tables=[earlier])}
    _same_table(first, again, digits=4)
    assert again[("S", "vi-fixed")]["source"] == "table" and again[("A", "vi-fixed")]["source"] == "cells"
    assert again[("S", "vi-fixed")]["archived"] == 0 and again[("A", "vi-fixed")]["archived"] == 0
    assert again[("A", "vi-fixed")]["matters"] == "yes"
    assert "5/5 (earlier table)" in (results / "figures" / "ablations.md").read_text()
    with (results / "figures" / "ablations.csv").open() as fh:
        assert [(r["source"], r["archived"]) for r in csv.DictReader(fh)] == [("table", "0")] * 2 + [("cells", "0")] * 2

    # an item with seeds of its own in both arms never takes the table's rows, even fewer of them
    shutil.rmtree(table["A"]["vi-fixed"][4].run_dir)
    partial = {(r["item"], r["arm"]): r for r in ablations.report(study, results, tables=[earlier])}
    assert partial[("A", "vi-fixed")]["seeds"] == 4 and partial[("A", "vi-fixed")]["archived"] == 0
    # but with one arm that has none (its baseline retrained, its MBB arm not yet) both rows are the table's
    shutil.rmtree(table["A"]["vi-fixed"][0].run_dir.parent)
    assert len(table["A"]["baseline"]) == 5 and all((c.run_dir / "DONE").exists() for c in table["A"]["baseline"])
    one_arm = {(r["item"], r["arm"]): r for r in ablations.report(study, results, tables=[earlier])}
    assert {one_arm[("A", v)]["source"] for v in ("baseline", "vi-fixed")} == {"table"}
    _same_table({k: v for k, v in first.items() if k[0] == "A"}, {k: v for k, v in one_arm.items() if k[0] == "A"},
                digits=4)
    # without an earlier row for it, the arm that has seeds is reported alone
    alone = {(r["item"], r["arm"]): r for r in ablations.report(study, results)}
    assert alone[("A", "baseline")]["seeds"] == 5 and alone[("A", "vi-fixed")]["seeds"] == 0

    bad = tmp_path / "bad.csv"
    bad.write_text("item,arm\nS,baseline\n")
    with pytest.raises(UserError, match="missing column.*seeds"):
        ablations.read_table(bad)
    bad.write_text(earlier.read_text().replace(",5,5,", ",five,5,", 1))
    with pytest.raises(UserError, match="line 2"):
        ablations.read_table(bad)
    assert cli.main(["ablations", "--report", "--results", str(results), "--table", str(tmp_path / "none.csv")]) != 0
    assert "--table: no such file" in capsys.readouterr().err


def test_a_table_written_before_the_kl_cuts_were_counted_is_read(tmp_path):
    old = [f for f in ledger_lib.FIELDS if f not in ("kl_cut_per_seed", "archived", "source")]   # the Dec 2026 300K table
    path = tmp_path / "old.csv"
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, old)
        writer.writeheader()
        writer.writerow(dict(group="trap_goal", item="Tfull", kind="full", label="v1, paper", compare="", arm="baseline",
                             seeds=5, of=5, success_per_seed="0.98 0.00 0.00 0.00 0.99", success_iqm=0.3267,
                             success_lo=0.0, success_hi=0.9867, return_iqm=385.7, return_lo=87.7, return_hi=975.3,
                             trap_per_seed="0.00 1.00 0.98 0.99 0.00", positive_from="163K 209K 197K 155K 140K",
                             effect="", effect_lo="", effect_hi="", matters=""))
    row = ledger_lib.read_table(path)[("Tfull", "baseline")]
    assert row["kl_cut_per_seed"] == "" and row["success_iqm"] == pytest.approx(0.3267) and "effect" not in row
    # a column every table has is still required
    path.write_text(path.read_text().replace("success_iqm", "success_mean"))
    with pytest.raises(UserError, match="missing column.*success_iqm"):
        ledger_lib.read_table(path)


def test_a_bad_ledger_names_the_file_and_line(tmp_path, capsys):
    bad = tmp_path / "ledger.csv"
    bad.write_text("cell,identity,success\n")
    with pytest.raises(UserError, match="missing column.*return"):
        ablations.read_ledger(bad)
    bad.write_text(",".join(ledger_lib.LEDGER_FIELDS) + "\ncar/x/seed0,abc,0.5,-400,0,,\ncar/x/seed1,abc,half,1,0,,\n")
    with pytest.raises(UserError, match="line 3"):
        ablations.read_ledger(bad)
    with pytest.raises(UserError, match="no such file"):
        ablations.read_ledger(tmp_path / "missing.csv")
    assert cli.main(["ablations", "--report", "--results", str(tmp_path), "--ledger", str(tmp_path / "missing.csv")]) != 0
    assert "--ledger: no such file" in capsys.readouterr().err


def _committed_rows():
    """The rows of the committed report (docs/img/ablations/ablations.csv), as :func:`ablations.report` gives them."""
    rows = []
    with (Path(__file__).resolve().parents[1] / "docs" / "img" / "ablations" / "ablations.csv").open() as fh:
        for r in csv.DictReader(fh):
            if r["effect"] != "":
                r.update({k: float(r[k]) if r[k] != "" else math.nan for k in ("effect", "effect_lo", "effect_hi")})
            else:
                for k in ("effect", "effect_lo", "effect_hi"):
                    r.pop(k)
            rows.append(r)
    return rows


def test_the_forest_plot_has_a_row_per_item_and_every_text_inside_its_canvas(tmp_path):
    """Stacked panels, one per group, one row per item (its label at a readable size), the x axis -1..1 shared,
    the compared item's effect as a hollow marker; every text inside the figure, as laid out and as saved."""
    import matplotlib.pyplot as plt
    from matplotlib.text import Text

    from mbb_suite.experiments.ablations_table import forest_figure, plot

    study = ablations.load_study(STUDY)
    rows = _committed_rows()
    effect_rows = [r for r in rows if "effect" in r]
    fig = forest_figure(study, rows)
    renderer = fig.canvas.get_renderer()
    fig.canvas.draw()
    panels = [ax for ax in fig.axes if ax.axison]   # the legend's key has no axis
    groups = [g for g in study.groups.values() if any(r["group"] == g.name for r in effect_rows)]
    assert [ax.get_title(loc="left").split(":")[0] for ax in panels] == [g.label for g in groups]
    for ax, group in zip(panels, groups):
        mine = [r for r in effect_rows if r["group"] == group.name]
        labels = [t.get_text() for t in ax.get_yticklabels()]
        assert labels == [f"{r['item']}   {r['label']}" for r in mine]
        assert all(t.get_fontsize() >= 8 for t in ax.get_yticklabels())
        assert ax.get_xlim() == pytest.approx((-1.05, 1.05))
        hollow = [line for line in ax.get_lines() if line.get_markerfacecolor() in ("white", "w", (1, 1, 1, 1))]
        assert len(hollow) == sum(1 for r in mine if r["compare"])   # one per compared item
    box = fig.bbox
    texts = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]
    assert len(texts) > len(effect_rows) * 2
    extents = [t.get_window_extent(renderer) for t in texts]
    for t, e in zip(texts, extents):
        assert box.x0 - 1 <= e.x0 and e.x1 <= box.x1 + 1 and box.y0 - 1 <= e.y0 and e.y1 <= box.y1 + 1, t.get_text()
    plt.close(fig)
    # as saved (cropped to what it draws, at the figure's dpi): at least as large as the texts span
    out = plot(study, rows, tmp_path / "forest.png")
    height, width = plt.imread(out).shape[:2]
    assert width >= max(e.x1 for e in extents) - min(e.x0 for e in extents)
    assert height >= max(e.y1 for e in extents) - min(e.y0 for e in extents)
