"""Cells trained by the seed-batched engine (``--engine batched``): the folders an SB3 cell writes, a
learner independent of its batch, the SB3 path's rows, resuming, sweeps and identities."""

import csv
import json

import pytest
import torch

from mbb_suite.experiments import batched, runner
from mbb_suite.experiments.spec import RunConfig, resolve
from mbb_suite.io.checks import UserError
from mbb_suite.io.signals import STOP, Interrupted

QUICK = {"n_steps": 128, "batch_size": 64, "n_epochs": 2}


def _cfg(out, seed=0, **kw):
    base = dict(task="car", variant="vi-fixed", lam=0.95, seed=seed, timesteps=384, out=str(out), eval_every=256,
                eval_episodes=1, checkpoint_every=128, overrides=dict(QUICK), engine="batched")
    return RunConfig(**{**base, **kw})


def _rows(run_dir):
    with (run_dir / "progress.csv").open() as fh:
        return [{k: v for k, v in r.items() if k != "wall_time"} for r in csv.DictReader(fh)]


def _weights(run_dir):
    from mbb_suite.rl import MBBPPO

    return MBBPPO.load(run_dir / "model.zip", device="cpu").policy.state_dict()


def test_a_batch_writes_every_learners_cell_folder(tmp_path):
    from stable_baselines3 import PPO

    specs = [resolve(_cfg(tmp_path, seed)) for seed in (0, 1)]
    done = batched.train_batch(specs, progress="none")
    assert [trained for _, trained in done] == [True, True]
    for spec in specs:
        d = spec.run_dir
        assert d.parent.name == "ppo-vi-fixed-lam0.95-batched"
        for name in ("config.json", "progress.csv", "model.zip", "DONE"):
            assert (d / name).is_file()
        assert not (d / "checkpoint.zip").exists()
        config = json.loads((d / "config.json").read_text())
        assert config["engine"] == "batched" and config["identity"] == spec.identity
        rows = _rows(d)
        assert list(rows[0]) == [f for f in runner.PROGRESS_FIELDS if f != "wall_time"]
        assert [int(r["timesteps"]) for r in rows] == [128, 256, 384] and rows[1]["eval_return"] != ""
        PPO.load(d / "model.zip", device="cpu").predict(torch.zeros(11).numpy(), deterministic=True)
    assert _rows(specs[0].run_dir) != _rows(specs[1].run_dir)   # two seeds, two learners
    again = batched.train_batch(specs, progress="none")        # finished learners are never retrained
    assert [trained for _, trained in again] == [False, False]


def test_a_learner_does_not_depend_on_its_batch(tmp_path):
    alone = resolve(_cfg(tmp_path / "alone", 0))
    batch = [resolve(_cfg(tmp_path / "three", seed)) for seed in (0, 1, 2)]
    batched.train_batch([alone], progress="none")
    batched.train_batch(batch, progress="none")
    assert _rows(alone.run_dir) == _rows(batch[0].run_dir)
    a, b = _weights(alone.run_dir), _weights(batch[0].run_dir)
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("variant", ["baseline", "vi-fixed"])
def test_a_batched_cell_follows_the_sb3_cell_of_its_seed(tmp_path, variant):
    """The same episodes and events as the SB3 cell (the update's arithmetic differs by ~1e-7)."""
    sb3 = runner.train(_cfg(tmp_path, variant=variant, engine="sb3"), progress="none")
    (mine, _), = batched.train_batch([resolve(_cfg(tmp_path, variant=variant))], progress="none")
    for a, b in zip(_rows(sb3), _rows(mine), strict=True):
        assert a["timesteps"] == b["timesteps"] and a["episodes"] == b["episodes"]
        for key in ("mean_return", "success_rate", "collision_rate", "eval_return"):
            assert (a[key] == b[key]) or abs(float(a[key]) - float(b[key])) <= 1e-4 * max(1.0, abs(float(a[key])))


def test_a_stopped_batch_resumes(tmp_path, monkeypatch):
    specs = [resolve(_cfg(tmp_path, seed)) for seed in (0, 1)]
    calls = {"n": 0}
    original = batched._append

    def stop_after_two_rows(path, fields, row):
        original(path, fields, row)
        calls["n"] += 1
        if calls["n"] == 4:   # both learners' second row: stop at the next iteration boundary
            STOP.set()

    monkeypatch.setattr(batched, "_append", stop_after_two_rows)
    try:
        with pytest.raises(Interrupted, match="checkpointed"):
            batched.train_batch(specs, progress="none")
    finally:
        STOP.clear()
    for spec in specs:
        assert (spec.run_dir / "checkpoint.zip").exists() and not (spec.run_dir / "DONE").exists()
    monkeypatch.setattr(batched, "_append", original)
    done = batched.train_batch(specs, progress="none")
    assert [t for _, t in done] == [True, True]
    assert [int(r["timesteps"]) for r in _rows(specs[0].run_dir)] == [128, 256, 384]


def test_the_engine_is_part_of_the_identity_and_a_batch_is_one_arm(tmp_path):
    sb3, mine = resolve(_cfg(tmp_path, engine="sb3")), resolve(_cfg(tmp_path))
    assert sb3.identity != mine.identity and sb3.run_dir != mine.run_dir
    assert sb3.cell == "ppo-vi-fixed-lam0.95" and mine.cell == "ppo-vi-fixed-lam0.95-batched"
    with pytest.raises(UserError, match="differ in variant"):
        batched.check_batch([mine, resolve(_cfg(tmp_path, seed=1, variant="baseline"))])
    td3 = resolve(_cfg(tmp_path, algo="td3", lam=1.0, overrides={}))
    batched.check_batch([td3])   # TD3 arms are batched too (rl.batched.td3)
    with pytest.raises(UserError, match="differ in"):
        batched.check_batch([td3, resolve(_cfg(tmp_path, seed=1))])
    with pytest.raises(UserError, match="gradient_probe"):
        batched.check_batch([resolve(_cfg(tmp_path, gradient_probe=True))])


def test_a_sweep_trains_an_arms_seeds_as_one_batch(tmp_path, capsys):
    from mbb_suite.experiments.sweep import run_cells

    cells = [_cfg(tmp_path, seed) for seed in (0, 1, 2)] + [_cfg(tmp_path, 0, engine="sb3")]
    statuses = run_cells(cells, "t", backend="inline", batch=2)
    assert sorted(s["status"] for s in statuses) == ["done"] * 4 and len(statuses) == 4
    out = capsys.readouterr().out
    assert "seeds 0,1" in out and "seeds 2" in out   # two batches of the batched arm (at most 2 seeds)
    assert {s["status"] for s in run_cells(cells, "t", backend="inline", batch=2)} == {"skipped"}


def test_train_cli_takes_a_seed_range(tmp_path, capsys):
    from mbb_suite import cli

    assert cli.main(["train", "--task", "car", "--engine", "batched", "--seeds", "0-1", "--timesteps", "128",
                     "--out", str(tmp_path), "--eval-every", "128", "--eval-episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert out.count("wrote ") == 2 and (tmp_path / "car" / "ppo-baseline-lam1-batched" / "seed1" / "DONE").exists()
    with pytest.raises(UserError, match="--seeds"):
        runner.parse_seeds("0-x")


def test_snapshots_and_recordings_at_the_sb3_paths_iterations(tmp_path):
    pytest.importorskip("rerun")
    spec = resolve(_cfg(tmp_path, replay_every=2, replay_episodes=1, snapshot_iterations=(1,)))
    assert spec.wants_ghost
    batched.train_batch([spec], progress="none")
    d = spec.run_dir
    assert (d / "snapshots" / "iter001.zip").is_file()
    assert sorted(p.name for p in (d / "replay").glob("iter*.npz")) == ["iter000.npz", "iter002.npz", "iter003.npz"]


TD3_QUICK = {"learning_starts": 1800, "batch_size": 16}


def _td3_cfg(out, seed=0, **kw):
    return _cfg(out, seed, **{"algo": "td3", "lam": 1.0, "timesteps": 2000, "eval_every": 1000,
                              "checkpoint_every": 1000, "overrides": dict(TD3_QUICK), **kw})


def test_batched_td3_cells_write_the_sb3_folders_and_follow_the_sb3_cell(tmp_path):
    """TD3 through the batched engine: the SB3 runner's rows (every 1000 steps, evaluations), a loadable
    model.zip, DONE, no checkpoint left; the first row (the warm-up) that of the SB3 cell of its seed.
    (Later rows drift apart: TD3 updates at every step with Adam's eps = 1e-8, and the ~1e-9 weight
    differences of the stacked kernels grow into other actions within a few hundred updates.)"""
    from mbb_suite.rl import MBBTD3

    specs = [resolve(_td3_cfg(tmp_path, seed)) for seed in (0, 1)]
    assert specs[0].run_dir.parent.name.endswith("-batched") and specs[0].algo == "td3"
    batched.train_batch(specs, progress="none")
    d = specs[0].run_dir
    for name in ("config.json", "progress.csv", "model.zip", "DONE"):
        assert (d / name).is_file()
    assert not (d / "checkpoint.zip").exists() and not (d / batched.REPLAY_STATE).exists()
    rows = _rows(d)
    assert [int(r["timesteps"]) for r in rows] == [1000, 2000] and all(r["eval_return"] != "" for r in rows)
    model = MBBTD3.load(d / "model.zip", device="cpu")
    assert model.num_timesteps == 2000 and model._n_updates == 2000 - TD3_QUICK["learning_starts"]
    a, b = _rows(runner.train(_td3_cfg(tmp_path, 0, engine="sb3"), progress="none"))[0], rows[0]
    assert a["timesteps"] == b["timesteps"] and a["episodes"] == b["episodes"]
    for key in ("mean_return", "success_rate", "eval_return"):
        assert (a[key] == b[key]) or abs(float(a[key]) - float(b[key])) <= 1e-3 * max(1.0, abs(float(a[key])))


def test_a_stopped_td3_batch_resumes_with_its_replay_buffer(tmp_path, monkeypatch):
    """Stopped after its checkpoint at 1000 steps, a TD3 batch resumes there with each learner's buffer
    and streams (replay.npz), and ends with the rows and weights of an uninterrupted batch."""
    from mbb_suite.rl import MBBTD3

    whole = [resolve(_td3_cfg(tmp_path / "whole", seed)) for seed in (0, 1)]
    batched.train_batch(whole, progress="none")
    specs = [resolve(_td3_cfg(tmp_path / "stopped", seed)) for seed in (0, 1)]
    original = batched._append
    calls = {"n": 0}

    def stop_after_the_first_rows(path, fields, row):
        original(path, fields, row)
        calls["n"] += 1
        if calls["n"] == 2:
            STOP.set()

    monkeypatch.setattr(batched, "_append", stop_after_the_first_rows)
    try:
        with pytest.raises(Interrupted, match="checkpointed"):
            batched.train_batch(specs, progress="none")
    finally:
        STOP.clear()
    assert all((s.run_dir / batched.REPLAY_STATE).exists() for s in specs)
    monkeypatch.setattr(batched, "_append", original)
    batched.train_batch(specs, progress="none")
    for a, b in zip(whole, specs):
        assert [r["timesteps"] for r in _rows(a.run_dir)] == [r["timesteps"] for r in _rows(b.run_dir)]
        wa = MBBTD3.load(a.run_dir / "model.zip", device="cpu").actor.state_dict()
        wb = MBBTD3.load(b.run_dir / "model.zip", device="cpu").actor.state_dict()
        # the resumed episode restarts from the seeded reset (as an SB3 TD3 resume): training goes on
        # from the same buffer and streams but not the same env state, so the weights differ a little
        assert max(float((wa[k] - wb[k]).abs().max()) for k in wa) < 0.5
