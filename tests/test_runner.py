"""The training runner: results tree, skip of finished cells, resume after a kill."""

import csv
import json

import pytest

from mbb_suite.experiments import runner

QUICK = {"n_steps": 256, "batch_size": 64, "n_epochs": 1}


def _cfg(tmp_path, **kw):
    base = dict(task="car", algo="ppo", variant="baseline", seed=0, timesteps=1024, out=str(tmp_path),
                eval_every=512, eval_episodes=1, checkpoint_every=256, overrides=QUICK)
    base.update(kw)
    return runner.RunConfig(**base)


def _rows(run_dir):
    with (run_dir / "progress.csv").open() as fh:
        return list(csv.DictReader(fh))


def test_cell_writes_results_tree_and_is_never_redone(tmp_path, capsys):
    cfg = _cfg(tmp_path)
    run_dir = runner.train(cfg)
    assert run_dir == tmp_path / "car" / "ppo-baseline-lam1" / "seed0"
    for name in ("config.json", "progress.csv", "model.zip", "DONE"):
        assert (run_dir / name).is_file()
    assert not (run_dir / "checkpoint.zip").exists()
    config = json.loads((run_dir / "config.json").read_text())
    assert config["hyperparameters"]["gamma"] == 0.998 and config["total_timesteps"] == 1024
    assert config["task_hash"] and config["run"]["variant"] == "baseline"
    rows = _rows(run_dir)
    assert [int(r["timesteps"]) for r in rows] == [256, 512, 768, 1024]
    assert rows[1]["eval_return"] != "" and rows[0]["eval_return"] == ""
    stamp = (run_dir / "model.zip").stat().st_mtime_ns
    runner.train(cfg)
    assert "finished earlier, skipped" in capsys.readouterr().out
    assert (run_dir / "model.zip").stat().st_mtime_ns == stamp


def test_killed_cell_resumes_from_its_checkpoint(tmp_path, monkeypatch, capsys):
    cfg = _cfg(tmp_path)
    original = runner._Progress._write_row

    def dies_after_600(self, t):
        if t > 600:
            raise KeyboardInterrupt("killed")
        original(self, t)

    monkeypatch.setattr(runner._Progress, "_write_row", dies_after_600)
    with pytest.raises(KeyboardInterrupt):
        runner.train(cfg)
    run_dir = cfg.run_dir()
    assert (run_dir / "checkpoint.zip").exists() and not (run_dir / "DONE").exists()
    monkeypatch.setattr(runner._Progress, "_write_row", original)
    runner.train(cfg)
    assert "resuming at 512 steps" in capsys.readouterr().out
    steps = [int(r["timesteps"]) for r in _rows(run_dir)]
    assert steps == [256, 512, 768, 1024]
    assert (run_dir / "DONE").read_text().strip() == "1024"


def test_missing_vm_artifact_is_reported(tmp_path):
    cfg = _cfg(tmp_path, variant="vi-fixed", vm=str(tmp_path / "nope.pt"))
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        runner.train(cfg)


def test_snapshots_replays_and_trap_columns(tmp_path):
    """Snapshots after the asked iterations, a training recording every N iterations, trap/collision rates."""
    rr_chunk = pytest.importorskip("rerun.chunk")
    from mbb_suite.rl import MBBPPO
    from mbb_suite.viz.training import replay_run

    cfg = _cfg(tmp_path, task="trap_goal", variant="vi-fixed", snapshot_iterations=(1, 3), replay_every=2,
               replay_episodes=1)
    run_dir = runner.train(cfg)
    assert sorted(p.name for p in (run_dir / "snapshots").iterdir()) == ["iter001.zip", "iter003.zip"]
    first, third = (MBBPPO.load(run_dir / "snapshots" / f"iter00{k}.zip", device="cpu") for k in (1, 3))
    assert (first.num_timesteps, third.num_timesteps) == (256, 768)
    rows = _rows(run_dir)
    assert all(0.0 <= float(r["trap_rate"]) <= 1.0 for r in rows if r["trap_rate"] not in ("", "nan"))
    # every 2 iterations, and the trained policy after the last one
    assert sorted(p.name for p in (run_dir / "replay").iterdir()) == ["iter000.npz", "iter002.npz", "iter004.npz"]

    def entities(path):
        found, timelines = {}, set()
        for chunk in rr_chunk.RrdReader(path).stream():
            if not chunk.is_static:
                found[chunk.entity_path] = found.get(chunk.entity_path, 0) + chunk.num_rows
                timelines.update(chunk.timeline_names)
        return found, timelines

    found, timelines = entities(run_dir / "replay.rrd")
    assert {"/robot", "/rays", "/values/vm", "/values/vpi", "/advantage", "/iteration"} <= set(found)
    assert timelines == {"step", "iteration"}
    assert found["/values/vm"] == found["/robot"] - 3   # 3 episodes: no value at their terminal frames

    summary = replay_run(run_dir, episodes=1, seed=3)
    assert summary["series"] == ["advantage", "values/vm", "values/vpi"] and summary["model"].endswith("model.zip")
    found, _ = entities(summary["path"])
    assert found["/advantage"] == summary["steps"][0]


def test_a_run_replays_on_the_task_it_trained_on(tmp_path):
    """``replay --run`` reads the task from the run's config.json: with its ``--set`` overrides, and
    after the task file has moved; a task that is not the recorded one (hash) is refused."""
    from mbb_suite.task import TaskError
    from mbb_suite.viz.training import recorded_task, replay_run

    run_dir = runner.train(_cfg(tmp_path, timesteps=256, task_set=("timing.max_steps=7",)))
    config = json.loads((run_dir / "config.json").read_text())
    task_file = config["task_file"]
    config["task_file"] = str(tmp_path / "moved" / "car.toml")          # the checkout it trained in is gone
    (run_dir / "config.json").write_text(json.dumps(config))
    summary = replay_run(run_dir, episodes=3, seed=0)
    assert max(summary["steps"]) <= 7 and "timeout" in summary["events"]   # car episodes run to 300 steps otherwise
    best = replay_run(run_dir, episodes=1, seed=0, best_of=3)   # the demo's: one episode, the best of 3, labelled
    assert len(best["events"]) == 1 and best["returns"][0] == max(summary["returns"])
    assert best["chosen"] == "the best of 3 evaluation episodes"
    # a run recorded before the resolved TOML was: the task file with the recorded overrides
    older = {k: v for k, v in config.items() if k != "task_toml"} | {"task_file": task_file}
    assert recorded_task(older, run_dir).hash == config["task_hash"]
    with pytest.raises(TaskError, match="task_hash"):
        recorded_task(older | {"task_overrides": []}, run_dir)


def test_a_results_folder_holds_one_budget(tmp_path):
    runner.train(_cfg(tmp_path, timesteps=512))
    with pytest.raises(ValueError, match="holds a run with 512 steps"):
        runner.train(_cfg(tmp_path, timesteps=1024))
    with pytest.raises(ValueError, match="overrides"):
        runner.train(_cfg(tmp_path, timesteps=512, overrides={**QUICK, "n_epochs": 2}))


def test_an_n_timesteps_override_is_the_budget_everywhere(tmp_path):
    """The budget is one number: the one trained, recorded, checked and put in the cell's identity."""
    from mbb_suite.experiments import cell

    cfg = _cfg(tmp_path, timesteps=None, overrides={**QUICK, "n_timesteps": 512})
    assert cell.resolve(cfg).total_timesteps == 512
    run_dir = runner.train(cfg)
    config = json.loads((run_dir / "config.json").read_text())
    assert config["total_timesteps"] == 512 and int((run_dir / "DONE").read_text()) == 512
    assert [int(r["timesteps"]) for r in _rows(run_dir)][-1] == 512
    assert cell.recorded_identity(run_dir) == cell.resolve(cfg).identity
    runner.train(cfg)   # the same budget: skipped, not refused
    with pytest.raises(ValueError, match="holds a run with 512 steps"):
        runner.train(_cfg(tmp_path, timesteps=None, overrides={**QUICK, "n_timesteps": 1024}))


def test_td3_cell_stopped_by_a_signal_resumes_where_it_stopped(tmp_path, monkeypatch, capsys):
    import os
    import signal

    from mbb_suite.io.signals import Interrupted

    cfg = _cfg(tmp_path, algo="td3", timesteps=2000, eval_every=10**6, checkpoint_every=500,
               overrides={"learning_starts": 1500, "batch_size": 64, "buffer_size": 5000})
    original = runner._Progress._write_row

    def signal_at_1000(self, t):
        original(self, t)
        if t == 1000:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(runner._Progress, "_write_row", signal_at_1000)
    with pytest.raises(Interrupted, match="checkpoint at 1001 steps"):   # TD3 saves the step it stopped at
        runner.train(cfg)
    monkeypatch.setattr(runner._Progress, "_write_row", original)
    run_dir = runner.train(cfg)
    assert "resuming at 1001 steps from checkpoint.zip" in capsys.readouterr().out
    assert [int(r["timesteps"]) for r in _rows(run_dir)] == [1000, 2000]


def test_a_finished_cell_whose_task_changed_is_kept_with_a_note(tmp_path, capsys):
    from pathlib import Path

    # a task of its own name keeps its folder when its content changes (with the registered name "car"
    # another content is another cell, car-<hash>/: test_provenance)
    task = tmp_path / "mycar.toml"
    task.write_text((Path(__file__).resolve().parents[1] / "tasks" / "car.toml").read_text()
                    .replace('name = "car"', 'name = "mycar"'))
    cfg = _cfg(tmp_path, task=str(task), timesteps=256, out=str(tmp_path / "results"))
    run_dir = runner.train(cfg)
    task.write_text(task.read_text().replace("max_steps = 300", "max_steps = 299"))
    runner.train(cfg)
    out = capsys.readouterr().out
    assert "finished earlier, skipped: reused that cell" in out and "(note: trained with task_hash" in out
    assert "delete" in out
    assert (run_dir / "DONE").exists()


def test_evaluations_and_recordings_change_no_training_step(tmp_path):
    """A figure's cell (evaluated, recorded, with its ghost V^pi) trains as the ablation study's cell of
    the same settings (none of them), so either may stand in for the other."""
    import torch
    from stable_baselines3 import PPO

    plain = runner.train(_cfg(tmp_path / "a", variant="vi-fixed", protocol="paper", eval_every=10**6,
                              ghost_critic=False, checkpoint_every=10**6))
    watched = runner.train(_cfg(tmp_path / "b", variant="vi-fixed", protocol="paper", eval_every=256,
                                eval_episodes=2, ghost_critic=True, replay_every=2))
    assert _rows(watched)[0]["eval_return"] != "" and _rows(plain)[0]["eval_return"] == ""
    assert [r["mean_return"] for r in _rows(plain)] == [r["mean_return"] for r in _rows(watched)]
    a, b = (PPO.load(d / "model.zip", device="cpu").policy.state_dict() for d in (plain, watched))
    for name, tensor in a.items():
        assert torch.equal(tensor, b[name]), name
