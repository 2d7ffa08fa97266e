"""The command line: demo output, rendering and scene export."""

import matplotlib.image
import mujoco
import pytest

from mbb_suite import cli


def test_demo_trains_both_arms_and_writes_curve_pictures_and_recordings(tmp_path, capsys):
    assert cli.main(["demo", "--out", str(tmp_path), "--timesteps", "2048"]) == 0
    out = capsys.readouterr().out
    for name in ("car", "quadrotor", "trap_goal"):
        assert matplotlib.image.imread(tmp_path / f"{name}.png").shape[:2] == (480, 480)
    assert (tmp_path / "car_curve.png").exists() and (tmp_path / "car_curve.csv").read_text().count("\n") > 2
    for path in ("car_vi_greedy.rrd", "car_vi-fixed.rrd", "results/car/ppo-vi-fixed-lam0.95-fair-oe83c93/seed0/replay.rrd",
                 "results/car/ppo-baseline-lam0.95/seed0/replay.rrd"):
        assert (tmp_path / path).stat().st_size > 10_000, path
    assert "car VI-greedy episode: goal" in out and str(tmp_path / "car_vi-fixed.rrd") in out
    assert "baseline  last 100 episodes: average return" in out and "vi-fixed  last 100 episodes" in out
    assert "success" in out


def test_replay_of_a_training_run(tmp_path, capsys):
    from mbb_suite.experiments import runner

    run = runner.train(runner.RunConfig(task="car", variant="vi-fixed", timesteps=256, out=str(tmp_path), ghost_critic=True,
                                        eval_every=256, eval_episodes=1, overrides={"n_steps": 256, "n_epochs": 1}))
    assert cli.main(["replay", "--run", str(run), "--episodes", "1"]) == 0
    assert (run / "replay_final.rrd").stat().st_size > 10_000
    assert "series: advantage, values/vm, values/vpi" in capsys.readouterr().out
    assert cli.main(["replay", "--run", str(run), "--task", "car"]) == 2   # one of --task / --run


def test_scene_export_compiles(tmp_path):
    xml = tmp_path / "car.xml"
    assert cli.main(["scene", "--task", "car_v0", "--out", str(xml)]) == 0
    model = mujoco.MjModel.from_xml_path(str(xml))
    assert model.nu == 2 and any(model.geom(i).name == "obstacle_cube1" for i in range(model.ngeom))
    # --set builds the variant: the top box of the quadrotor moved
    assert cli.main(["scene", "--task", "quadrotor", "--set", "obstacles[1].low=[0.5, 8.0]", "--out", str(xml)]) == 0
    model = mujoco.MjModel.from_xml_path(str(xml))
    box = model.geom("obstacle_top")
    assert box.pos[0] - box.size[0] == pytest.approx(0.5)


def test_tasks_lists_every_env(capsys):
    assert cli.main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert "MBB/Car-v0" in out and "MBB/Quadrotor-v0" in out and "MBB/TrapGoal-v0" in out


def test_help_lists_every_command_and_exits_0(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for name in ("tasks", "vi", "mpc", "fit", "train", "eval", "preflight", "sweep", "curves", "figure", "replay"):
        assert name in out
    assert "--debug" in out


def test_a_command_stopped_by_a_signal_exits_130(monkeypatch, capsys):
    from mbb_suite.io.signals import Interrupted

    def stopped(args):
        raise Interrupted("results/car/ppo-baseline-lam1/seed0: stopped (SIGTERM), checkpoint at 512 steps")

    monkeypatch.setattr(cli, "_cmd_tasks", stopped)
    assert cli.main(["tasks"]) == 130
    assert capsys.readouterr().err == ("interrupted: results/car/ppo-baseline-lam1/seed0: stopped (SIGTERM), "
                                       "checkpoint at 512 steps\n")


def test_a_bug_is_not_a_user_error(monkeypatch):
    def bug(args):
        raise KeyError("a bug")

    monkeypatch.setattr(cli, "_cmd_tasks", bug)
    with pytest.raises(KeyError):
        cli.main(["tasks"])


def test_a_missing_artifact_is_a_user_error(tmp_path, capsys):
    assert cli.main(["eval", "--task", "car", "--policy", str(tmp_path / "nope.zip"), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "nope.zip" in err and err.count("\n") == 1
