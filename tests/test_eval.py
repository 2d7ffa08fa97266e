"""``mbb-suite eval``: seeded episodes of any policy, counted by event."""

import json

import numpy as np
import pytest

from mbb_suite import cli, envs
from mbb_suite.experiments import runner
from mbb_suite.experiments.evaluate import evaluate_policy
from mbb_suite.experiments.policies import ModelPolicy, make_policy


def test_eval_json_output(capsys):
    assert cli.main(["eval", "--task", "car", "--policy", "random", "--episodes", "2", "--seed", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"episodes", "success_rate", "mean_return", "events"}
    assert out["episodes"] == 2 and sum(out["events"].values()) == 2


def test_eval_is_seeded_and_counts_events():
    a = evaluate_policy("quadrotor", "random", episodes=4, seed=7, progress=False)
    b = evaluate_policy("quadrotor", "random", episodes=4, seed=7, progress=False)
    assert a["returns"] == b["returns"] and a["outcomes"] == b["outcomes"]
    assert sum(a["events"].values()) == 4
    assert a["mean_return"] == pytest.approx(np.mean(a["returns"]))
    for outcome, ret in zip(a["outcomes"], a["returns"]):
        assert ret == envs.make("quadrotor").task.rewards[outcome]


def test_vi_greedy_reaches_the_car_goal():
    result = evaluate_policy("car", "vi-greedy", episodes=5, seed=0, progress=False)
    assert result["success_rate"] >= 0.8 and result["events"]["collision"] == 0


def test_trained_model_is_a_policy(tmp_path):
    cfg = runner.RunConfig(task="car", timesteps=256, out=str(tmp_path), eval_every=10**9, eval_episodes=1,
                           checkpoint_every=10**9, overrides={"n_steps": 256, "batch_size": 64, "n_epochs": 1})
    run_dir = runner.train(cfg)
    policy = make_policy(str(run_dir), envs.make("car"))
    assert isinstance(policy, ModelPolicy)
    obs, _ = envs.make("car").reset(seed=0)
    np.testing.assert_array_equal(policy(obs), policy(obs))   # deterministic
    result = evaluate_policy("car", str(run_dir / "model.zip"), episodes=1, progress=False)
    assert result["episodes"] == 1


def test_unknown_policy_is_reported():
    with pytest.raises(ValueError, match="unknown policy 'greedy'.*model.zip"):
        make_policy("greedy", envs.make("car"))
