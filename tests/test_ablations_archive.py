"""The ablation study read from the archive (``ablations --from-archive``, ``compare --against
ablations:ITEM:ARM``; ``mbb_suite.experiments.ablations_archived``).

The small study's start item S is trained once at the quick budget (car_v0, baseline and VI-fixed, one
seed, 512 steps) and archived into a temporary archive; A and B are never trained, so they must be
reported missing by name, never made up."""

import pytest

from mbb_suite import cli
from mbb_suite.experiments import ablations, archive
from mbb_suite.experiments import ablations_archived as study_archive
from mbb_suite.experiments.compare import archived_runs, compare, figure_entries
from mbb_suite.io.checks import UserError

from test_ablations import SMALL


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("study")
    (tmp / "study.toml").write_text(SMALL)
    study = ablations.load_study(tmp / "study.toml")
    results = tmp / "results"
    statuses = ablations.run(study, results, quick=True, only=("S",), workers=1, progress=False)
    assert all(s["status"] != "failed" for s in statuses), statuses
    ablations.report(study, results, quick=True)
    root = tmp / "archive"
    archive.add([ablations.cells_root(results, quick=True)], root)
    return {"tmp": tmp, "study": study, "results": results, "root": root}


def test_the_table_rebuilt_from_the_archive_has_the_same_bytes(trained, tmp_path, capsys):
    study, root = trained["study"], trained["root"]
    rebuilt = tmp_path / "rebuilt"
    result = study_archive.rebuild(study, rebuilt, root=root, quick=True)
    assert result["items"] == ["S"] and sorted(result["missing"]) == ["A", "B"]
    assert all(len(cells) == 2 for cells in result["missing"].values())   # 1 seed x 2 arms, none archived
    for suffix in (".csv", ".md"):
        trained_file = trained["results"] / "figures" / f"ablations_quick{suffix}"
        assert (rebuilt / "figures" / f"ablations_quick{suffix}").read_bytes() == trained_file.read_bytes()
    assert "A (2 of 2 cells)" in study_archive.describe(result)

    # the CLI: the missing items named, nothing trained
    args = ["ablations", "--study", str(trained["tmp"] / "study.toml"), "--quick", "--from-archive",
            "--archive", str(root), "--results", str(tmp_path / "cli")]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "from the archive: 1 item(s): S" in out and "missing" in out and "A (2 of 2" in out and "B (2 of 2" in out
    assert not list((tmp_path / "cli").rglob("*.pt"))


def test_from_archive_refuses_what_it_cannot_read(trained, tmp_path, capsys):
    study, root = trained["study"], trained["root"]
    with pytest.raises(UserError, match=r"no item has all its sb3 cells.*missing: A, B"):
        study_archive.rebuild(study, tmp_path / "x", root=root, quick=True, only=("A", "B"))
    with pytest.raises(UserError, match="no item has all its batched cells.*the archive holds every sb3 cell of S"):
        study_archive.rebuild(study, tmp_path / "y", "batched", root=root, quick=True)
    base = ["ablations", "--study", str(trained["tmp"] / "study.toml"), "--quick", "--results", str(tmp_path / "z")]
    assert cli.main(base + ["--from-archive", "--report"]) == 2
    assert "not with --report" in capsys.readouterr().err
    assert cli.main(base + ["--archive", str(root)]) == 2
    assert "only with --from-archive" in capsys.readouterr().err


def test_compare_against_a_study_item(trained, tmp_path, capsys):
    study_path, root, results = trained["tmp"] / "study.toml", trained["root"], trained["results"]
    mine = ablations.cells_root(results, quick=True)
    args = ["compare", str(mine), "--study", str(study_path), "--root", str(root), "--out", str(tmp_path / "c.png"),
            "--quick"]
    assert cli.main(args + ["--against", "ablations:S:vi-fixed"]) == 0
    out = capsys.readouterr().out
    assert "study item S vi-fixed (sb3; 1 archived): final success" in out and (tmp_path / "c.png").is_file()
    # not archived, but finished in a results folder: --results reads it
    empty = tmp_path / "empty"
    with pytest.raises(UserError, match=r"no cell of item S's baseline arm.*--results DIR"):
        compare([mine], "ablations:S:baseline", tmp_path / "d.png", empty, study=study_path, quick=True)
    label, runs = archived_runs("ablations:S:baseline", empty, results, study_path, quick=True)
    assert label.startswith("study item S baseline (sb3; 1 from ") and len(runs) == 1
    with pytest.raises(UserError, match=r"no cell of item A's vi-fixed arm"):
        archived_runs("ablations:A:vi-fixed", root, results, study_path, quick=True)
    with pytest.raises(UserError, match=r"has no item 'Z' \(has: S, A, B\)"):
        archived_runs("ablations:Z:vi-fixed", root, study=study_path)
    with pytest.raises(UserError, match=r"item S has no arm 'mpc-fixed' \(its arms: baseline, vi-fixed\)"):
        archived_runs("ablations:S:mpc-fixed", root, study=study_path)
    with pytest.raises(UserError, match="no cell of item S's vi-fixed arm"):   # the batched engine's only
        archived_runs("ablations_batched:S:vi-fixed", root, study=study_path, quick=True)
    with pytest.raises(UserError, match="only with --against ablations"):
        archived_runs("archive:car_v0:vi-fixed", root, results)


def test_a_figure_names_its_stem_and_its_variants():
    figures = {"docs/img/paper_v1/fig4": {}, "docs/img/paper_v1/fig4_batched": {},
               "docs/img/paper_v1/fig4_car_batched": {}, "docs/img/paper_v1/fig40": {}, "docs/img/paper_v1/fig2_car": {}}
    assert figure_entries("fig4", figures) == ["docs/img/paper_v1/fig4", "docs/img/paper_v1/fig4_batched",
                                               "docs/img/paper_v1/fig4_car_batched"]
    assert figure_entries("fig4_batched", figures) == ["docs/img/paper_v1/fig4_batched"]
    assert figure_entries("docs/img/paper_v1/fig2_car", figures) == ["docs/img/paper_v1/fig2_car"]
    assert figure_entries("fig7", figures) == []


def test_the_study_is_registered_with_its_items(trained):
    study, root = trained["study"], trained["root"]
    entry = study_archive.register(study, "sb3", root, quick=True)
    assert entry["items"] == ["S"] and entry["rebuildable"] and len(entry["cells"]) == 2
    assert archive.read_manifest(root)["figures"]["ablations_quick"] == entry
    assert archive.verify(root) == []


def test_the_committed_batched_table_rebuilds_from_the_shipped_archive(tmp_path):
    """docs/img/ablations/ablations_batched.csv is the shipped archive's: Tfull's rows (its bootstrap
    stream is its own, so the other items do not change them) rebuilt byte for byte."""
    from mbb_suite.paths import data_dir

    committed = data_dir("baselines").parent / "docs" / "img" / "ablations" / "ablations_batched.csv"
    if not committed.is_file():
        pytest.skip("no docs/ in this installation")
    result = study_archive.rebuild(study_archive.study_file(), tmp_path, "batched", only=("Tfull",))
    assert result["items"] == ["Tfull"] and not result["missing"]
    lines = (tmp_path / "figures" / "ablations_batched.csv").read_text().splitlines()
    shipped = committed.read_text().splitlines()
    assert lines[0] == shipped[0] and len(lines) == 3
    assert all(line in shipped for line in lines[1:])


def test_compare_cis_are_seeded():
    """compare's printed final CIs are the same in every run (rliable's, through arch, were not)."""
    import numpy as np
    from scipy.stats import trim_mean

    from mbb_suite.experiments.compare import iqm_ci

    x = np.random.default_rng(3).normal(size=(7, 2))
    a, b = iqm_ci(x), iqm_ci(x.copy())
    assert all(np.array_equal(u, v) for u, v in zip(a, b))
    assert np.allclose(a[0], trim_mean(x, 0.25, axis=0)) and (a[1] <= a[0]).all() and (a[0] <= a[2]).all()
