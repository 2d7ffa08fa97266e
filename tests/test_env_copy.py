"""Every registered ``MBB/*`` env survives ``copy.deepcopy`` and ``pickle`` mid-episode, through
``gym.make`` (wrappers included), and the copy continues the original's trajectory bitwise under the
same actions: observations, rewards, ends and events, the RNG and the MuJoCo state."""

import copy
import pickle

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from mbb_suite import envs

IDS = sorted(envs.ENV_IDS.values())
STEPS = 25


def _actions(seed, n=200):
    return np.random.default_rng(seed).uniform(-1.2, 1.2, size=(n, 2)).astype(np.float32)


def _run(env, actions):
    """(obs, reward, terminated, truncated, event) per step until the episode ends, then a reset's obs."""
    out = []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated, truncated, info["event"], info["state"]))
        if terminated or truncated:
            obs, _ = env.reset()        # the next start comes from the carried RNG
            out.append((obs, None, None, None, "reset", None))
            break
    return out


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x[0].dtype == y[0].dtype and x[0].tobytes() == y[0].tobytes()   # bitwise
        assert x[1:5] == y[1:5]
        if x[5] is not None:
            assert x[5].tobytes() == y[5].tobytes()


def _mj_state(env):
    u = env.unwrapped
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    out = np.empty(mujoco.mj_stateSize(u.model, spec))
    mujoco.mj_getState(u.model, u.data, out, spec)
    return out


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_copy_continues_the_trajectory(env_id, how):
    env = gym.make(env_id)
    env.reset(seed=3)
    actions = _actions(7)
    for a in actions[:STEPS]:
        _, _, terminated, _, _ = env.step(a)
        if terminated:
            env.reset()
    clone = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
    assert type(clone) is type(env) and type(clone.unwrapped) is type(env.unwrapped)
    assert clone.unwrapped.spec == env.unwrapped.spec
    assert _mj_state(clone).tobytes() == _mj_state(env).tobytes()
    assert clone.unwrapped.np_random.bit_generator.state == env.unwrapped.np_random.bit_generator.state
    assert clone.unwrapped.model is not env.unwrapped.model and clone.unwrapped.data is not env.unwrapped.data
    rest = actions[STEPS:]
    _assert_same(_run(env, rest), _run(clone, rest))
    # the two are independent: stepping one leaves the other where it was
    before = _mj_state(clone)
    env.step(actions[0])
    assert _mj_state(clone).tobytes() == before.tobytes()
    env.close()
    clone.close()


@pytest.mark.parametrize("name", ["car", "quadrotor"])
def test_copy_carries_the_sensor_noise_rng_and_its_episode_end(name):
    """With ray noise the RNG drives every observation; a copy made just before the end of an episode
    ends it the same way (the step count is carried) and starts the same next episode."""
    from mbb_suite import task as task_lib

    task = task_lib.load(name, ["sensor.noise_std=0.05"])
    env = gym.make(envs.ENV_IDS[name], task=task)
    env.reset(seed=11)
    unwrapped = env.unwrapped
    unwrapped._steps = unwrapped.task.max_steps - 3          # near the step limit
    clone = pickle.loads(pickle.dumps(env))
    actions = np.zeros((10, 2), dtype=np.float32)
    a, b = _run(env, actions), _run(clone, actions)
    _assert_same(a, b)
    assert a[-1][4] == "reset" and len(a) <= 5


def test_copy_before_the_first_reset_and_after_a_render():
    env = gym.make("MBB/Car-v1", render_mode="rgb_array", width=64, height=48)
    fresh = copy.deepcopy(env)
    with pytest.raises(gym.error.ResetNeeded):   # OrderEnforcing's state is carried too
        fresh.step(np.zeros(2, dtype=np.float32))
    env.reset(seed=0)
    frame = env.render()
    clone = pickle.loads(pickle.dumps(env))
    assert clone.render().tobytes() == frame.tobytes()
    assert clone.unwrapped._width == 64 and clone.unwrapped.render_mode == "rgb_array"
    env.close()
    clone.close()


def test_attributes_set_from_outside_are_carried():
    env = envs.make("quadrotor")
    env.reset(seed=1)
    env.my_label = {"run": 3}
    clone = copy.deepcopy(env)
    assert clone.my_label == {"run": 3} and clone.my_label is not env.my_label
    assert clone.task.hash == env.task.hash and clone.task.source == env.task.source
