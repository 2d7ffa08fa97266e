"""Task variants end to end: ``--set`` overrides in runs and commands, the resolved task recorded,
the initial policy spread from the task file, the shipped V^M found by value hash."""

import json

import numpy as np
import pytest
import torch

from mbb_suite import cli, envs, task as task_lib, value
from mbb_suite.experiments import runner
from mbb_suite.paths import data_dir

QUICK = {"n_steps": 256, "batch_size": 64, "n_epochs": 1}


def test_initial_policy_std_is_the_task_files_in_physical_units():
    for name in ("car", "quadrotor", "trap_goal", "car_v0", "quadrotor_v0"):
        task = task_lib.load(name)
        spec = runner.resolve(runner.RunConfig(task=name, overrides=QUICK))
        model = runner.build_model(spec, envs.make(task))
        box_std = torch.exp(model.policy.log_std).detach().numpy()
        np.testing.assert_allclose(box_std * 0.5 * (task.action_high - task.action_low), task.action_init_std,
                                   rtol=1e-6, err_msg=name)
    # an overridden range keeps the physical spread
    wide = task_lib.load("quadrotor", ["action.low=[5, 5]", "action.high=[11, 11]", "action.init_std=[0.5, 0.3]"])
    model = runner.build_model(runner.resolve(runner.RunConfig(task="quadrotor", task_set=wide.overrides,
                                                               overrides=QUICK)), envs.make(wide))
    np.testing.assert_allclose(torch.exp(model.policy.log_std).detach().numpy() * 3.0, [0.5, 0.3], rtol=1e-6)


def test_a_run_of_a_variant_records_its_resolved_task(tmp_path):
    cfg = runner.RunConfig(task="car", task_set=("timing.max_steps=50",), timesteps=256, out=str(tmp_path),
                           eval_every=256, eval_episodes=1, overrides=QUICK)
    run_dir = runner.train(cfg)
    variant = task_lib.load("car", ["timing.max_steps=50"])
    assert run_dir.parent.parent.name == f"car-set-{variant.hash[:8]}"   # never mixed with the plain task
    config = json.loads((run_dir / "config.json").read_text())
    assert config["task_overrides"] == ["timing.max_steps=50"]
    rebuilt = task_lib.loads(config["task_toml"])
    assert rebuilt.hash == config["task_hash"] == variant.hash and rebuilt.max_steps == 50


def test_default_vm_is_found_by_value_hash():
    car = value.default_artifact(task_lib.load("car"), "vi")
    assert car == data_dir("baselines") / "vm_vi_car.pt"
    assert value.default_artifact(task_lib.load("car_v0"), "vi") == car        # same V^M task
    assert value.default_artifact(task_lib.load("car", ["robot.response_time=0.02"]), "vi") == car
    td3 = value.default_artifact(task_lib.load("car"), "vi", gamma=0.99)
    assert td3.name == "vm_vi_car_gamma0.99.pt"
    q0 = value.default_artifact(task_lib.load("quadrotor_v0"), "mpc")
    assert q0.name == "vm_mpc_quadrotor_v0.pt"
    changed = task_lib.load("car", ["goal.radius=0.8"])      # no shipped V^M: the name's file refuses it
    with pytest.raises(ValueError, match="'value_hash'"):
        value.load(value.default_artifact(changed, "vi"), task=changed)


def test_set_reaches_every_task_command(tmp_path, capsys):
    out = tmp_path / "r.png"
    assert cli.main(["render", "--task", "quadrotor", "--set", "robot.mass=1.25", "--out", str(out)]) == 0
    assert out.stat().st_size > 1000
    parser = cli.build_parser()
    for command in ("render", "scene", "vi", "mpc", "fit", "train", "eval", "replay"):
        args = parser.parse_args([command, "--task", "car", "--set", "robot.base=wheels"]
                                 + {"render": ["--out", "x.png"]}.get(command, []))
        assert args.set == ["robot.base=wheels"], command
    assert cli.main(["scene", "--task", "car", "--set", "robot.bass=wheels"]) == 2      # a user error: one line
    err = capsys.readouterr().err
    assert err.startswith("error:") and "robot.bass" in err and err.count("\n") == 1
    with pytest.raises(task_lib.TaskError, match=r"robot\.bass"):
        cli.main(["--debug", "scene", "--task", "car", "--set", "robot.bass=wheels"])


def test_sweep_files_list_task_variants(tmp_path):
    from mbb_suite.experiments.sweep import load_sweep

    path = tmp_path / "s.toml"
    path.write_text('name = "v"\ntasks = ["car", {task = "car", set = ["timing.max_steps=50"]}]\nalgos = ["ppo"]\n'
                    'variants = ["baseline"]\nseeds = [0]\ntimesteps = 256\n')
    cells = load_sweep(path).cells(out=str(tmp_path))
    assert [c.task_set for c in cells] == [(), ("timing.max_steps=50",)]
    assert cells[0].run_dir() != cells[1].run_dir() and cells[1].resolve().task.max_steps == 50
    path.write_text('name = "v"\ntasks = [{task = "car", set = ["timing.max_steps"]}]\nalgos = ["ppo"]\n'
                    'variants = ["baseline"]\nseeds = [0]\n')
    with pytest.raises(task_lib.TaskError, match=r"'tasks\[0\]\.set'.*key=value"):
        load_sweep(path)
