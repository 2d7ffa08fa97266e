"""The archive of finished cells (``mbb_suite.experiments.archive``), ``compare`` and ``video`` (D13).

Two tiny real cells (car, PPO baseline and VI-fixed, 256 steps) are trained once, archived into a
temporary archive (``$MBB_ARCHIVE``: nothing is written into the repository), and read back.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from mbb_suite import cli
from mbb_suite.experiments import archive
from mbb_suite.io.checks import UserError

TINY = {"n_steps": 128, "batch_size": 64, "n_epochs": 1}


@pytest.fixture(scope="module")
def cells(tmp_path_factory):
    from mbb_suite.experiments.runner import RunConfig, train

    tmp = tmp_path_factory.mktemp("archive")
    results = tmp / "results"
    dirs = {variant: train(RunConfig(task="car", variant=variant, timesteps=256, overrides=TINY, eval_every=128,
                                     eval_episodes=1, out=str(results)), progress="none")
            for variant in ("baseline", "vi-fixed")}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(archive.ARCHIVE_ENV, str(tmp / "archive"))
        report = archive.add([results])
        yield {"tmp": tmp, "results": results, "dirs": dirs, "root": tmp / "archive", "report": report}


def _ids(cells):
    return {e["variant"]: e["id"] for e in archive.list_cells()}


def test_add_lists_every_cell_once_and_verifies(cells, capsys):
    assert len(cells["report"]["added"]) == 2
    again = archive.add([cells["results"]])
    assert again["added"] == [] and sorted(again["same"]) == sorted(cells["report"]["added"])
    entries = archive.list_cells()
    assert {e["key"] for e in entries} == {"car/ppo-baseline-lam1/seed0", "car/ppo-vi-fixed-lam1/seed0"}
    for e in entries:
        assert e["id"] == f"{e['key'].replace('/', '__')}__{e['identity']}"
        assert archive.lookup(e["key"], e["identity"]) == e
        assert e["bytes"] <= 100_000, f"{e['id']}: {e['bytes']} bytes"   # a PPO cell: at most 100 KB
        with np.load(archive.cell_path(e["id"]), allow_pickle=False) as npz:   # no pickles
            final = json.loads(str(npz["final"]))
            assert npz["progress_csv_gz"].dtype == np.uint8
            assert "weights/log_std" in npz.files
            assert not any(k.startswith("weights/value_model.") for k in npz.files)   # the frozen V^M: rebuilt
            assert all(npz[k].dtype in (np.float32, np.float64) for k in npz.files if k.startswith("weights/"))
        assert final["timesteps"] == 256 and final["eval_return"] is not None
    assert archive.lookup("car/ppo-baseline-lam1/seed0", "0" * 16) is None
    assert archive.verify() == []
    assert cli.main(["archive", "list", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert {r["variant"] for r in rows} == {"baseline", "vi-fixed"}
    assert all({"id", "task", "algo", "variant", "lam", "seed", "timesteps", "protocol", "engine"} <= set(r)
               for r in rows)
    assert cli.main(["archive", "list"]) == 0 and " bytes" in capsys.readouterr().out
    assert cli.main(["archive", "verify"]) == 0


def test_add_refuses_unfinished_cells_and_other_content(cells, tmp_path):
    before = (cells["root"] / "manifest.json").read_bytes()
    running = tmp_path / "running" / "car" / "ppo-baseline-lam1" / "seed0"
    shutil.copytree(cells["dirs"]["baseline"], running)
    (running / "DONE").unlink()
    with pytest.raises(UserError, match="unfinished"):
        archive.add([tmp_path / "running"])
    assert archive.add([tmp_path / "running"], skip_unfinished=True)["skipped"] == [str(running)]
    changed = tmp_path / "changed" / "car" / "ppo-baseline-lam1" / "seed0"
    shutil.copytree(cells["dirs"]["baseline"], changed)
    lines = (changed / "progress.csv").read_text().splitlines()
    lines[-1] = lines[-1].rsplit(",", 1)[0] + ",999.0"   # another wall_time: other bytes, the same identity
    (changed / "progress.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(UserError, match="other content") as refused:
        archive.add([tmp_path / "changed"])
    assert str(changed) in str(refused.value)
    assert (cells["root"] / "manifest.json").read_bytes() == before   # nothing written


def test_verify_finds_a_corrupt_byte_a_wrong_identity_and_missing_figure_cells(cells, tmp_path, capsys):
    root = tmp_path / "copy"
    shutil.copytree(cells["root"], root)
    assert archive.verify(root) == []
    path = next((root / "cells").glob("*.npz"))
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    problems = archive.verify(root)
    assert len(problems) == 1 and path.stem in problems[0] and "sha256" in problems[0]
    assert cli.main(["archive", "verify", "--root", str(root)]) == 1
    assert "problem:" in capsys.readouterr().out
    shutil.copy(archive.cell_path(path.stem, cells["root"]), path)   # repaired
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["cells"][0]["identity"] = "0" * 16
    manifest["figures"] = {"fig4": {"cells": ["car/ppo-vi-fixed-lam0.95-paper/seed0"], "rebuildable": False,
                                    "why": "test"}}
    (root / "manifest.json").write_text(json.dumps(manifest))
    problems = archive.verify(root)
    assert any("identity recomputed" in p for p in problems)
    assert any("figure fig4" in p and "not archived" in p for p in problems)


def test_materialised_cell_acts_as_the_trained_one(cells, tmp_path):
    from mbb_suite import envs
    from mbb_suite.rl import MBBPPO

    env = envs.make("car")
    obs = np.stack([env.reset(seed=k)[0] for k in range(6)]).astype(np.float32)
    env.close()
    for variant, cid in _ids(cells).items():
        original = cells["dirs"][variant]
        dest = archive.materialise(cid, tmp_path / variant)
        for name in ("config.json", "progress.csv", "DONE"):
            assert (dest / name).read_text() == (original / name).read_text()
        a = MBBPPO.load(original / "model.zip", device="cpu")
        b = MBBPPO.load(dest / "model.zip", device="cpu")
        assert np.array_equal(a.predict(obs, deterministic=True)[0], b.predict(obs, deterministic=True)[0])
        assert b.num_timesteps == a.num_timesteps
        archive.materialise(cid, dest)   # the same cell again: rewritten
    with pytest.raises(UserError, match="another run"):
        archive.materialise(_ids(cells)["baseline"], tmp_path / "vi-fixed")


def test_compare_draws_both_bands_and_prints_both_finals(cells, tmp_path, capsys):
    out = tmp_path / "cmp.png"
    assert cli.main(["compare", str(cells["dirs"]["baseline"].parent), "--against", "archive:car:vi-fixed",
                     "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.stat().st_size > 0 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "archived car/ppo-vi-fixed-lam1: final success" in text and "your runs: final success" in text
    # a CleanRL-style run: only the three required columns
    own = tmp_path / "own"
    own.mkdir()
    (own / "progress.csv").write_text("timesteps,mean_return,success_rate\n128,-300,0.0\n256,-200,0.5\n")
    from mbb_suite.experiments.compare import compare

    result = compare([own], "archive:car:ppo-baseline-lam1", tmp_path / "own.png")
    assert result["runs"]["success_rate"][0] == 0.5 and result["reference"]["seeds"] == 1
    for against, message in (("ablations:Cfull:vi-fixed", "no cell of item Cfull's vi-fixed arm"),
                             ("fig4:car:vi-fixed", "figures table"),
                             ("archive:car:ppo", "several"), ("archive:car:td3", "no archived cell")):
        with pytest.raises(UserError, match=message):
            compare([own], against, tmp_path / "x.png")


def test_video_and_replay_of_an_archived_cell(cells, tmp_path, capsys):
    from PIL import Image

    from mbb_suite.viz.video import record_video

    cid = _ids(cells)["vi-fixed"]
    gif = tmp_path / "ep.gif"
    assert cli.main(["video", "--archive", cid, "--out", str(gif), "--width", "64", "--height", "64",
                     "--every", "8"]) == 0
    with Image.open(gif) as image:
        assert image.n_frames > 1
    mp4 = record_video(cells["dirs"]["baseline"], tmp_path / "ep.mp4", width=64, height=64, every=8)
    assert mp4["frames"] > 1 and (tmp_path / "ep.mp4").stat().st_size > 0
    rrd = tmp_path / "ep.rrd"
    assert cli.main(["replay", "--archive", cid, "--out", str(rrd)]) == 0
    assert rrd.stat().st_size > 0 and "values/vm" in capsys.readouterr().out


def test_a_strip_of_frames_of_an_archived_cell(cells, tmp_path, capsys):
    import numpy as np
    from PIL import Image

    from mbb_suite.viz.video import strip_image

    cid = _ids(cells)["vi-fixed"]
    png = tmp_path / "strip.png"
    assert cli.main(["video", "--archive", cid, "--strip", "4", "--width", "32", "--height", "24",
                     "--out", str(png)]) == 0
    with Image.open(png) as image:
        assert image.size == (4 * 32 + 3 * 2, 24) and image.mode == "RGB"
    assert "(4 frames)" in capsys.readouterr().out
    for args, message in ((["--strip", "4", "--out", str(tmp_path / "s.gif")], "--strip writes a .png"),
                          (["--strip", "1", "--out", str(png)], "--strip"), (["--out", str(png)], ".gif or .mp4")):
        assert cli.main(["video", "--archive", cid, "--width", "32", "--height", "24", *args]) == 2
        assert message in capsys.readouterr().err
    # evenly spaced from the first frame to the last; fewer frames than asked: all of them
    frames = [np.full((2, 3, 3), k, dtype=np.uint8) for k in range(10)]
    strip = strip_image(frames, 3)   # frames 0, 4 (4.5 rounded to even), 9, 3 pixels wide, 2-pixel gaps
    assert strip.shape == (2, 3 * 3 + 2 * 2, 3) and strip[0, ::5, 0].tolist() == [0, 4, 9]
    assert strip[0, [3, 4, 8, 9], 0].tolist() == [255] * 4
    assert strip_image(frames[:2], 6).shape == (2, 2 * 3 + 2, 3)


def test_every_archived_file_ships_with_an_installed_package():
    """pyproject's data-files put every file of baselines/archive/ under <prefix>/share/mbb-suite/ at the
    same place (where mbb_suite.paths.data_dir finds it in a non-editable install)."""
    import fnmatch
    import tomllib

    from mbb_suite.paths import data_dir

    repo = data_dir("baselines").parent
    if not (repo / "pyproject.toml").is_file():
        pytest.skip("an installed package: no pyproject.toml")
    rules = tomllib.loads((repo / "pyproject.toml").read_text())["tool"]["setuptools"]["data-files"]
    files = sorted(p for p in (repo / "baselines" / "archive").rglob("*") if p.is_file())
    assert any(p.suffix == ".npz" for p in files) and any(p.name == "manifest.json" for p in files)
    for path in files:
        rel = path.relative_to(repo).as_posix()
        dest = f"share/mbb-suite/{path.parent.relative_to(repo).as_posix()}"
        assert any(fnmatch.fnmatch(rel, pattern) for pattern in rules.get(dest, [])), f"{rel} does not ship to {dest}"
