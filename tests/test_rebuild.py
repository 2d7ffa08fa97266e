"""Figures rebuilt from the archive without training: the same CSV bytes as the figure drawn from the cells."""

import pytest

from mbb_suite.experiments import archive
from mbb_suite.experiments.paper import archived as rebuild
from mbb_suite.experiments.paper import Budget, make_target
from mbb_suite.io.checks import UserError


def test_a_figure_rebuilt_from_the_archive_has_the_same_csv(tmp_path, capsys):
    budget = Budget(quick=True, tasks=("car",))
    trained = tmp_path / "trained"
    png = make_target("fig4", trained, budget, workers=1)
    root = tmp_path / "archive"
    with pytest.raises(UserError, match="not in the archive"):
        rebuild.rebuild("fig4", budget, tmp_path / "early", make_target, root)
    archive.add([trained / "runs"], root)
    capsys.readouterr()
    again = rebuild.rebuild("fig4", budget, tmp_path / "rebuilt", make_target, root)
    out = capsys.readouterr().out
    assert again.name == png.name
    assert again.with_suffix(".csv").read_bytes() == png.with_suffix(".csv").read_bytes()
    assert not list((tmp_path / "rebuilt").rglob("model.zip"))   # curves need rows only: nothing rebuilt or trained
    assert all("nothing trained" in line for line in out.splitlines() if "finished earlier" in line)
    with pytest.raises(UserError, match="not rebuildable"):
        rebuild.materialise_target("fig5", budget, tmp_path / "x", root)
    # registered with its budget, `figure all --from-archive` (make figures FROM=archive) draws it at that
    # budget whatever budget the command line gives, with the same CSV bytes
    entry = rebuild.register("fig4", budget, root, stem="docs/img/paper_v1/fig4_car")
    assert entry["rebuildable"] and entry["target"] == "fig4" and entry["budget"]["tasks"] == ["car"]
    assert rebuild.registered_targets(root) == {"docs/img/paper_v1/fig4_car": ("fig4", budget)}
    from mbb_suite import cli

    assert cli.main(["figure", "all", "--from-archive", "--archive", str(root), "--results", str(tmp_path / "all")]) == 0
    assert "docs/img/paper_v1/fig4_car: wrote" in capsys.readouterr().out
    assert (tmp_path / "all" / "figures" / png.with_suffix(".csv").name).read_bytes() == png.with_suffix(".csv").read_bytes()
