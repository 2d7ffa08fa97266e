"""The dm_control suite interface (mbb_suite.suite): dm_env's contract (EnvironmentTestMixin) for the
v1 tasks, the same trajectories as the Gymnasium env, dm_env's reward and discount conventions, and
its place in the layers."""

import ast
import copy
import pickle
from pathlib import Path

import dm_env
import gymnasium as gym
import numpy as np
import pytest
from absl.testing import absltest
from dm_control.rl import control
from dm_control.suite import base
from dm_env import test_utils

import mbb_suite
from mbb_suite import envs, suite, task as task_lib


def _actions(seed, n):
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 2))


class _Contract(test_utils.EnvironmentTestMixin):
    """The mixin's tests with actions that reach episode ends (collisions, timeouts) and resets."""

    task_name = "car"

    def make_object_under_test(self):
        return suite.load(self.task_name, task_kwargs={"random": 0})

    def make_action_sequence(self):
        rng = np.random.default_rng(1)
        for _ in range(400):
            yield rng.uniform(-1.0, 1.0, size=2)


class CarContractTest(_Contract, absltest.TestCase):
    task_name = "car"


class QuadrotorContractTest(_Contract, absltest.TestCase):
    task_name = "quadrotor"


class TrapGoalContractTest(_Contract, absltest.TestCase):
    task_name = "trap_goal"


def test_load_builds_dm_control_pieces():
    env = suite.load("car")
    assert isinstance(env, control.Environment) and isinstance(env, dm_env.Environment)
    assert isinstance(env.physics, suite.Physics) and isinstance(env.task, base.Task)
    # the physics holds the Gymnasium env's own MuJoCo model and data
    assert env.physics.model.ptr is env.physics.env.model and env.physics.data.ptr is env.physics.env.data
    assert env.control_timestep() == pytest.approx(env.physics.env.task.dt)
    assert list(env.observation_spec()) == ["state", "rays"]
    assert env.observation_spec()["rays"].shape == (8,)
    spec = env.action_spec()
    assert spec.shape == (2,) and (spec.minimum == -1).all() and (spec.maximum == 1).all()
    assert suite.TASKS == ("car", "quadrotor", "trap_goal")
    assert set(suite.TASKS) <= set(suite.ALL_TASKS) and set(suite.ALL_TASKS) == set(task_lib.available())


def test_load_takes_paths_overrides_and_refuses_other_steps(tmp_path):
    from mbb_suite.paths import TASKS

    assert suite.load(str(TASKS / "quadrotor.toml")).physics.env.task.name == "quadrotor"
    heavy = suite.load("quadrotor", ["robot.mass=1.25"])
    assert heavy.physics.model.body_subtreemass[1] == pytest.approx(1.25)
    with pytest.raises(task_lib.TaskError):
        suite.load("no_such_task")
    with pytest.raises(ValueError, match="n_sub_steps"):
        suite.load("car", environment_kwargs={"n_sub_steps": 2})
    flat = suite.load("car", environment_kwargs={"flat_observation": True})
    assert flat.reset().observation["observations"].shape == (11,)


def _gym_trajectory(name, seed, actions, episodes, initial_state=None):
    env = gym.make(envs.ENV_IDS[name])
    options = None if initial_state is None else {"state": initial_state}
    obs, _ = env.reset(seed=seed, options=options)
    out, ends, it = [("first", obs, None, None)], 0, iter(actions)
    while ends < episodes:
        obs, reward, terminated, truncated, info = env.step(next(it).astype(np.float32))
        assert not truncated
        if terminated:
            out.append((info["event"], obs, reward, "end"))
            ends += 1
            if ends < episodes:
                obs, _ = env.reset(options=options)
                out.append(("first", obs, None, None))
        else:
            out.append(("none", obs, reward, None))
    return out


def _suite_trajectory(name, seed, actions, episodes, initial_state=None):
    env = suite.load(name, task_kwargs={"random": seed, "initial_state": initial_state})
    ts = env.reset()
    out, ends, it = [("first", np.concatenate([ts.observation["state"], ts.observation["rays"]]), None, None)], 0, iter(actions)
    discounts = []
    while ends < episodes:
        ts = env.step(next(it).astype(np.float32).astype(np.float64))
        obs = np.concatenate([ts.observation["state"], ts.observation["rays"]])
        if ts.last():
            out.append((env.task.last_event, obs, ts.reward, "end"))
            discounts.append((env.task.last_event, ts.discount))
            ends += 1
            if ends < episodes:
                ts = env.step(np.zeros(2))        # dm_env: the step after LAST resets
                assert ts.first()
                out.append(("first", np.concatenate([ts.observation["state"], ts.observation["rays"]]), None, None))
        else:
            assert ts.discount == 1.0 and env.task.last_event == "none"
            out.append(("none", obs, ts.reward, None))
    return out, discounts


@pytest.mark.parametrize("name", ["car", "quadrotor", "trap_goal", "car_v0", "trap_goal_v0"])
def test_same_trajectory_as_gymnasium(name):
    actions = _actions(5, 2000)
    ref = _gym_trajectory(name, 4, actions, episodes=4)
    got, discounts = _suite_trajectory(name, 4, actions, episodes=4)
    assert len(got) == len(ref)
    for (e1, o1, r1, end1), (e2, o2, r2, end2) in zip(ref, got):
        assert (e1, r1, end1) == (e2, r2, end2)
        assert o1.dtype == o2.dtype == np.float32 and o1.tobytes() == o2.tobytes()
    for event, discount in discounts:
        assert discount == (1.0 if event == "timeout" else 0.0)


def test_discounts_timeout_is_a_truncation_and_terminal_events_end_with_zero():
    # the car standing still (v = 0: action -1/7 of the way) until the step limit: timeout, discount 1
    env = suite.load("car", task_kwargs={"initial_state": [-3.0, -3.0, 0.0]})
    env.reset()
    stop = np.array([2 * 0.8 / 2.8 - 1.0, 0.0])
    steps = 0
    while not (ts := env.step(stop)).last():
        steps += 1
    assert steps + 1 == env.physics.env.task.max_steps
    assert env.task.last_event == "timeout" and ts.discount == 1.0 and ts.reward == -400.0
    # full speed into the wall: collision, discount 0
    env = suite.load("car", task_kwargs={"initial_state": [-4.0, 0.0, np.pi]})
    env.reset()
    while not (ts := env.step(np.array([1.0, 0.0]))).last():
        pass
    assert env.task.last_event == "collision" and ts.discount == 0.0 and ts.reward == -400.0
    # 0.2 m from the goal disc, facing into it at 0.6 m/s: the goal, discount 0
    env = suite.load("car", task_kwargs={"initial_state": [3.5, 2.3, np.pi / 2]})
    env.reset()
    while not (ts := env.step(np.zeros(2))).last():
        pass
    assert env.task.last_event == "goal" and ts.discount == 0.0 and ts.reward == 1000.0


def test_same_trajectory_from_an_initial_state():
    actions = _actions(9, 400)
    state = [1.0, 0.0, 5.0, 0.0, 0.2, 0.0]
    ref = _gym_trajectory("quadrotor", 0, actions, episodes=2, initial_state=state)
    got, _ = _suite_trajectory("quadrotor", 123, actions, episodes=2, initial_state=state)
    assert [(e, r, end) for e, _, r, end in ref] == [(e, r, end) for e, _, r, end in got]
    assert all(a[1].tobytes() == b[1].tobytes() for a, b in zip(ref, got))


def test_physics_step_without_an_action_is_plain_mujoco():
    env = suite.load("quadrotor", task_kwargs={"random": 0})
    env.reset()
    t0 = env.physics.time()
    env.physics.step()
    assert env.physics.time() == pytest.approx(t0 + env.physics.timestep())
    clone = env.physics.copy()
    assert clone.env is not env.physics.env and clone.data.ptr is clone.env.data
    assert clone.data.qpos.tobytes() == env.physics.data.qpos.tobytes()


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copied_suite_env_continues_the_same_trajectory(how):
    env = suite.load("trap_goal", ["sensor.noise_std=0.05"], task_kwargs={"random": 2})
    env.reset()
    actions = _actions(3, 300)
    for a in actions[:20]:
        env.step(a)
    clone = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
    assert clone.physics.env.np_random is clone.task.np_random      # still one generator
    for a in actions[20:]:                                          # across episode ends and resets
        ts1, ts2 = env.step(a), clone.step(a)
        assert (ts1.step_type, ts1.reward, ts1.discount) == (ts2.step_type, ts2.reward, ts2.discount)
        assert all(ts1.observation[k].tobytes() == ts2.observation[k].tobytes() for k in ("state", "rays"))


def test_suite_sits_at_the_envs_layer():
    """suite.py imports only task, scene, envs (and the base layers); nothing below it imports it."""
    root = Path(mbb_suite.__file__).parent
    allowed = {"task", "scene", "envs", "paths", "io", "_io"}
    own = {n.module or "" for n in ast.walk(ast.parse((root / "suite.py").read_text()))
           if isinstance(n, ast.ImportFrom)}
    own |= {a.name for n in ast.walk(ast.parse((root / "suite.py").read_text())) if isinstance(n, ast.Import)
            for a in n.names}
    layers = {m.split(".")[1] for m in own if m.startswith("mbb_suite.")}
    layers |= {a.name for n in ast.walk(ast.parse((root / "suite.py").read_text()))
               if isinstance(n, ast.ImportFrom) and n.module == "mbb_suite" for a in n.names}
    assert layers <= allowed
    lower = ("task", "scene", "envs", "paths", "io", "_io", "models", "__init__.py")
    importers = []
    for path in root.rglob("*.py"):
        rel = path.relative_to(root)
        if rel.parts[0].removesuffix(".py") not in lower and rel.parts[0] != "__init__.py":
            continue
        text = path.read_text()
        if "mbb_suite.suite" in text or "import suite" in text:
            importers.append(str(rel))
    assert importers == []


def test_view_without_a_display_says_why_and_what_to_do(monkeypatch, capsys):
    from mbb_suite import cli

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert cli.main(["view", "--task", "trap_goal", "--set", "robot.mass=1.5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: mbb-suite view needs a display")
    assert "DISPLAY" in err and "mbb-suite replay --task trap_goal --out trap_goal.rrd" in err
