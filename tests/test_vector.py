"""``mbb_suite.envs.vector.VectorEnv``: N envs stepped together give, bitwise, what N envs stepped one
by one give -- observations, rewards, terminations, truncations, infos, and the state every env and
wrapper is left in -- over hundreds of steps with resets, for every task; the batched PPO engine's
progress rows are the same with and without it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import ClipAction, TimeLimit, TransformReward
from stable_baselines3.common.monitor import Monitor

from mbb_suite import envs
from mbb_suite.envs.vector import VectorEnv

envs.register()
STEPS = 300


def _wrapped(task: str, k: int) -> gym.Env:
    """The wrapper chains the suite uses: the cell's Monitor, gym.make's, a TimeLimit inside a Monitor."""
    if k % 3 == 0:
        return Monitor(envs.make(task), info_keywords=("event",))
    if k % 3 == 1:
        return gym.make(envs.ENV_IDS[task])
    return Monitor(TimeLimit(envs.make(task), max_episode_steps=37), info_keywords=("event",))


def _same_info(ours: dict, theirs: dict) -> bool:
    if ours.keys() != theirs.keys():
        return False
    for key, value in theirs.items():
        if key == "episode":   # Monitor's wall-clock "t" is the only field that may differ
            if {k: v for k, v in ours[key].items() if k != "t"} != {k: v for k, v in value.items() if k != "t"}:
                return False
        elif isinstance(value, np.ndarray):
            if not (np.array_equal(ours[key], value) and ours[key].dtype == value.dtype):
                return False
        elif ours[key] != value or type(ours[key]) is not type(value):
            return False
    return True


@pytest.mark.parametrize("task", list(envs.ENV_IDS))
def test_vector_equals_envs_stepped_one_by_one(task):
    n = 5
    alone, together = [_wrapped(task, k) for k in range(n)], [_wrapped(task, k) for k in range(n)]
    for k in range(n):
        assert np.array_equal(alone[k].reset(seed=k)[0], together[k].reset(seed=k)[0])
    vec = VectorEnv(together)
    assert vec.batched
    rng = np.random.default_rng(0)
    ends = 0
    for t in range(STEPS):
        actions = rng.uniform(-1.3, 1.3, (n, 2)).astype(np.float32)   # some outside [-1, 1]: clipped
        obs, rewards, terminated, truncated, infos = vec.step(actions)
        assert obs.dtype == np.float32 and obs.shape == (n, alone[0].observation_space.shape[0])
        for k in range(n):
            o, r, te, tr, info = alone[k].step(actions[k])
            assert np.array_equal(obs[k], o), (t, k)
            assert rewards[k] == r and terminated[k] == te and truncated[k] == tr, (t, k)
            assert _same_info(infos[k], info), (t, k, infos[k], info)
            if te or tr:
                ends += 1
                options = {"keep_step_count": True} if ends % 4 == 0 else None   # the forced reset's option
                assert np.array_equal(alone[k].reset(options=options)[0], vec.reset(k, options=options)[0])
    assert ends >= n, "the test meant episodes to end"
    for a, b in zip(alone, together):
        assert np.array_equal(a.unwrapped.get_state(), b.unwrapped.get_state())
        assert a.unwrapped._steps == b.unwrapped._steps
        assert np.array_equal(a.unwrapped.np_random.random(3), b.unwrapped.np_random.random(3))
        if isinstance(a, Monitor):
            assert (a.get_episode_rewards(), a.get_episode_lengths(), a.get_total_steps()) == \
                   (b.get_episode_rewards(), b.get_episode_lengths(), b.get_total_steps())


def test_vector_refuses_before_stepping_any_env():
    together = [envs.make("car") for _ in range(3)]
    for k, env in enumerate(together):
        env.reset(seed=k)
    vec = VectorEnv(together)
    states = [env.get_state() for env in together]
    bad = np.zeros((3, 2), dtype=np.float32)
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        vec.step(bad)
    with pytest.raises(ValueError, match="shape"):
        vec.step(np.zeros((2, 2)))
    assert all(np.array_equal(s, env.get_state()) for s, env in zip(states, together))
    assert all(env._steps == 0 for env in together)
    fresh = envs.make("car")
    with pytest.raises(RuntimeError, match="reset"):
        VectorEnv([together[0], fresh]).step(np.zeros((2, 2)))


def test_vector_steps_other_envs_one_by_one():
    """A wrapper that changes actions, or one not known to pass them through: not batched, the same results."""
    for make in (lambda k: ClipAction(envs.make("car")), lambda k: TransformReward(envs.make("quadrotor"), lambda r: 2 * r)):
        alone, together = [make(k) for k in range(2)], [make(k) for k in range(2)]
        for k in range(2):
            alone[k].reset(seed=k)
            together[k].reset(seed=k)
        vec = VectorEnv(together)
        assert not vec.batched
        actions = np.full((2, 2), 0.3, dtype=np.float32)
        obs, rewards, *_ = vec.step(actions)
        for k in range(2):
            o, r, *_ = alone[k].step(actions[k])
            assert np.array_equal(obs[k], o) and rewards[k] == r


def test_engine_rows_do_not_change_with_the_vector():
    """The batched PPO engine's statistics (progress rows) and weights are the same whether its
    rollout steps the envs together or one by one."""
    import torch

    from mbb_suite.rl.batched import BatchedPPO
    from mbb_suite.rl.common import initial_log_std
    from mbb_suite import task as task_lib

    task = task_lib.load("car")

    def engine(batched: bool) -> BatchedPPO:
        seeds = [0, 1, 2]
        env_list = [Monitor(TimeLimit(envs.make(task), max_episode_steps=60), info_keywords=("event",)) for _ in seeds]
        e = BatchedPPO(env_list, seeds, n_steps=128, batch_size=64, n_epochs=2, initial_log_std=initial_log_std(task))
        e.vec.batched = batched
        for _ in range(2):
            e.iterate()
        return e

    ours, theirs = engine(True), engine(False)
    for k in range(3):
        assert ours.statistics(k) == theirs.statistics(k)
        assert all(torch.equal(ours.to_sb3(k)[name], t) for name, t in theirs.to_sb3(k).items())
    assert any(e["l"] == 60 for row in ours.statistics(0) for e in row["episodes"]), "meant to truncate some episodes"
