"""Invariants every task must satisfy (dm_control suite_test style), run over all three tasks."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import mbb_suite
from mbb_suite import envs, task as task_lib
from mbb_suite.paths import TASKS


def _rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    trace = [obs]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        trace.append(obs)
        if terminated:
            break
    return np.array(trace), info


def test_registered_ids_and_module_prefix():
    for name, env_id in envs.ENV_IDS.items():
        env = gym.make(env_id)
        assert env.unwrapped.task.name == name
        env.close()
    env = gym.make("mbb_suite:MBB/Car-v0")
    assert isinstance(env.unwrapped, envs.CarEnv)


def test_custom_task_file(tmp_path):
    text = (TASKS / "car.toml").read_text().replace("collision = -400.0", "collision = -7.0")
    path = tmp_path / "my_car.toml"
    path.write_text(text)
    env = gym.make("MBB/Car-v0", task=str(path)).unwrapped
    env.reset(options={"state": [-1.0, 0.0, 0.0]})
    for _ in range(40):
        _, reward, terminated, _, info = env.step(np.array([1.0, 0.0]))
        if terminated:
            break
    assert info["event"] == "collision" and reward == -7.0


def test_gymnasium_and_sb3_checkers(task_name):
    env = envs.make(task_name)
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(envs.make(task_name), warn=True)


def test_spaces(task_name):
    env = envs.make(task_name)
    t = env.task
    assert env.action_space == gym.spaces.Box(-1, 1, (2,), np.float32)
    assert env.observation_space.shape == (t.state_dim + 8,) and env.observation_space.dtype == np.float32
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert info["state"].dtype == np.float64 and info["state"].shape == (t.state_dim,)
    assert info["event"] == "none" and info["is_success"] is False
    np.testing.assert_allclose(obs[: t.state_dim], info["state"], atol=1e-5)


def test_same_seed_same_trajectory(task_name):
    actions = np.random.default_rng(3).uniform(-1, 1, (60, 2))
    a, info_a = _rollout(envs.make(task_name), 11, actions)
    b, info_b = _rollout(envs.make(task_name), 11, actions)
    np.testing.assert_array_equal(a, b)
    assert info_a["event"] == info_b["event"]


def test_initial_state_random_across_seeds_within_start_region(task_name):
    env = envs.make(task_name)
    states = np.array([env.reset(seed=s)[1]["state"] for s in range(8)])
    t = env.task
    assert len({tuple(s) for s in states}) == 8
    assert np.all(states >= t.start_low - 1e-12) and np.all(states <= t.start_high + 1e-12)
    varying = t.start_high > t.start_low
    assert np.all(states[:, varying].std(axis=0) > 0)


def test_observations_do_not_share_memory(task_name):
    env = envs.make(task_name)
    obs0, info0 = env.reset(seed=0)
    obs1, _, _, _, info1 = env.step(env.action_space.sample())
    obs2, _, _, _, info2 = env.step(env.action_space.sample())
    arrays = [obs0, obs1, obs2, info0["state"], info1["state"], info2["state"]]
    for i, x in enumerate(arrays):
        for y in arrays[i + 1:]:
            assert not np.shares_memory(x, y)
    before = obs1.copy()
    env.step(env.action_space.sample())
    np.testing.assert_array_equal(obs1, before)


# --- range rays against independently computed distances -----------------------------------------

def _ray_box_2d(origin, direction, low, high):
    """Entry distance of a ray into an axis-aligned box (slab method), inf if it misses."""
    t_near, t_far = -np.inf, np.inf
    for k in range(2):
        if abs(direction[k]) < 1e-12:
            if not low[k] <= origin[k] <= high[k]:
                return np.inf
            continue
        t1, t2 = (low[k] - origin[k]) / direction[k], (high[k] - origin[k]) / direction[k]
        t_near, t_far = max(t_near, min(t1, t2)), min(t_far, max(t1, t2))
    return t_near if t_near <= t_far and t_near >= 0 else np.inf


def _expected_ranges(t: task_lib.Task, position, angles_world, plane_dir):
    lo, hi, w = t.arena_low, t.arena_high, t.wall_thickness
    boxes = [(b.low, b.high) for b in t.obstacles] + [
        ((lo[0] - w, lo[1] - w), (lo[0], hi[1] + w)), ((hi[0], lo[1] - w), (hi[0] + w, hi[1] + w)),
        ((lo[0] - w, lo[1] - w), (hi[0] + w, lo[1])), ((lo[0] - w, hi[1]), (hi[0] + w, hi[1] + w)),
    ]
    out = []
    for angle in angles_world:
        d = plane_dir(angle)
        out.append(min(min(_ray_box_2d(position, d, np.array(l), np.array(h)) for l, h in boxes), t.max_range))
    return np.array(out)


CAR_POSES = [[-3.5, -3.5, 0.7], [0.0, -3.3, 1.57], [2.0, 2.5, -2.0], [-4.0, 4.0, 3.1], [1.0, 0.0, 0.0]]
QUAD_POSES = [[3.75, 0.0, 2.0, 0.0, 0.0, 0.0], [-4.0, 1.0, 1.0, 0.0, 0.5, 0.0], [0.0, 0.0, 6.5, 0.0, -0.9, 0.0],
              [1.5, 0.0, 3.0, 0.0, 1.2, 0.0], [-3.0, 0.0, 8.5, 0.0, -0.3, 0.0]]


@pytest.mark.parametrize("pose", CAR_POSES)
def test_car_rays_match_analytic_distances(pose):
    env = envs.make("car")
    obs, _ = env.reset(options={"state": pose})
    angles = pose[2] + env.task.ray_angles
    expected = _expected_ranges(env.task, np.array(pose[:2]), angles, lambda a: np.array([np.cos(a), np.sin(a)]))
    np.testing.assert_allclose(obs[3:], expected, atol=1e-4)


@pytest.mark.parametrize("task_name", ["quadrotor", "trap_goal"])
@pytest.mark.parametrize("pose", QUAD_POSES)
def test_quadrotor_rays_match_analytic_distances(task_name, pose):
    env = envs.make(task_name)
    t = env.task
    position = np.array([pose[0], pose[2]])
    if t.in_obstacle(position, margin=t.params["radius"]).any():
        pytest.skip("pose inside an obstacle of this task")
    obs, _ = env.reset(options={"state": pose})
    angles = pose[4] + t.ray_angles   # fan about body +z: world direction (sin, cos) in the x-z plane
    expected = _expected_ranges(t, position, angles, lambda a: np.array([np.sin(a), np.cos(a)]))
    np.testing.assert_allclose(obs[6:], expected, atol=1e-4)


# --- every event, reached by a scripted state and action -----------------------------------------

def _hover_action(env, state, z_target=None):
    """PD hover around the current (or a target) height; returns an action in [-1, 1]^2."""
    p, t = env.task.params, env.task
    _, vx, z, vz, phi, omega = state
    z_ref = z if z_target is None else z_target
    thrust = p["mass"] * (p["gravity"] + 4.0 * (z_ref - z) - 3.0 * vz) / np.cos(phi)
    diff = p["inertia"] * (-20.0 * phi - 6.0 * omega) / p["arm_length"]
    physical = np.array([0.5 * (thrust + diff), 0.5 * (thrust - diff)])
    mid, half = 0.5 * (t.action_high + t.action_low), 0.5 * (t.action_high - t.action_low)
    return np.clip((physical - mid) / half, -1, 1)


SCENARIOS = {
    # task, event, start state, policy(env, state) -> action
    ("car", "goal"): ([3.5, 2.35, np.deg2rad(110)], lambda env, s: np.array([0.5, 0.0])),
    ("car", "collision"): ([-1.0, 0.0, 0.0], lambda env, s: np.array([1.0, 0.0])),
    ("car", "timeout"): ([-3.0, -3.0, 0.0], lambda env, s: np.array([0.0, 0.0])),
    ("quadrotor", "goal"): ([4.0, 0.0, 7.0, 1.0, 0.0, 0.0], lambda env, s: _hover_action(env, s, 8.8)),
    ("quadrotor", "collision"): ([0.0, 0.0, 3.0, 0.0, 0.0, 0.0], lambda env, s: np.array([-1.0, -1.0])),
    ("quadrotor", "tilt"): ([-3.5, 0.0, 3.0, 0.0, 1.2, 2.0], lambda env, s: np.array([1.0, -1.0])),
    ("quadrotor", "timeout"): ([-3.5, 0.0, 3.0, 0.0, 0.0, 0.0], _hover_action),
    ("trap_goal", "goal"): ([4.0, 0.0, 7.0, 1.0, 0.0, 0.0], lambda env, s: _hover_action(env, s, 8.8)),
    ("trap_goal", "collision"): ([4.0, 0.0, 4.0, 0.0, 0.0, 0.0], lambda env, s: np.array([1.0, 1.0])),
    ("trap_goal", "tilt"): ([-3.5, 0.0, 3.0, 0.0, 1.2, 2.0], lambda env, s: np.array([1.0, -1.0])),
    ("trap_goal", "trap"): ([-2.5, 0.0, 2.0, 0.0, 0.0, 0.0], lambda env, s: np.array([-1.0, -1.0])),
    ("trap_goal", "timeout"): ([2.0, 0.0, 3.0, 0.0, 0.0, 0.0], _hover_action),
}


@pytest.mark.parametrize("task_name, event", sorted(SCENARIOS))
def test_event_is_reached_and_rewarded(task_name, event):
    start, policy = SCENARIOS[(task_name, event)]
    env = envs.make(task_name)
    _, info = env.reset(options={"state": start})
    rewards = []
    for step in range(env.task.max_steps):
        _, reward, terminated, truncated, info = env.step(policy(env, info["state"]))
        rewards.append(reward)
        assert not truncated
        if terminated:
            break
    assert info["event"] == event
    assert rewards[-1] == env.task.rewards[event] and all(r == 0 for r in rewards[:-1])
    assert info["is_success"] == (event == "goal")
    if event == "timeout":
        assert len(rewards) == env.task.max_steps
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))


def test_collision_comes_from_mujoco_contact():
    env = envs.make("car")
    env.reset(options={"state": [-1.0, 0.0, 0.0]})
    for _ in range(40):
        _, _, terminated, _, info = env.step(np.array([1.0, 0.0]))
        if terminated:
            break
    gap = -0.35 - info["state"][0] - env.task.params["radius"]   # chassis edge to the cube face
    assert info["event"] == "collision" and abs(gap) < 0.03


@pytest.mark.parametrize("theta", [0.0, 0.7, 2.5])
def test_car_collides_exactly_at_its_footprint_radius(theta):
    """Whatever the heading, the chassis touches a hazard when the footprint disc (the task's radius)
    does: 1 mm clear of a cube face, a cube corner or a wall is free, 1 mm into it is a collision."""
    env = envs.make("car")
    r, (lo, hi) = env.task.params["radius"], (env.task.obstacles[0].low, env.task.obstacles[0].high)
    wall = env.task.arena_low[0]
    diagonal = np.array([-1.0, -1.0]) / np.sqrt(2.0)
    for clearance in (0.001, -0.001):
        d = r + clearance
        for xy in ([lo[0] - d, 0.5 * (lo[1] + hi[1])], lo + d * diagonal, [wall + d, 0.0]):
            state = [*xy, theta]
            if clearance > 0:
                env.reset(options={"state": state})
            else:
                with pytest.raises(ValueError, match="collision"):
                    env.reset(options={"state": state})


# --- bad input ------------------------------------------------------------------------------------

@pytest.mark.parametrize("action", [[np.nan, 0.0], [0.0, np.inf], [0.0, 0.0, 0.0], [[0.0, 0.0]], 0.0])
def test_bad_actions_raise(task_name, action):
    env = envs.make(task_name)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array(action))


def test_out_of_range_actions_are_clipped(task_name):
    a, b = envs.make(task_name), envs.make(task_name)
    obs_a, _ = a.reset(seed=1)
    obs_b, _ = b.reset(seed=1)
    for _ in range(5):
        obs_a, *_ = a.step(np.array([7.0, -3.0]))
        obs_b, *_ = b.step(np.array([1.0, -1.0]))
    np.testing.assert_array_equal(obs_a, obs_b)


BAD_STATES = {
    "car": {"collision": [0.0, 0.0, 0.0], "outside": [5.5, 0.0, 0.0], "shape": [0.0, 0.0]},
    "quadrotor": {"collision": [-2.0, 0.0, 5.0, 0.0, 0.0, 0.0], "outside": [0.0, 0.0, 12.0, 0.0, 0.0, 0.0],
                  "shape": [0.0, 0.0, 0.0]},
    "trap_goal": {"collision": [4.0, 0.0, 6.0, 0.0, 0.0, 0.0], "outside": [-6.0, 0.0, 3.0, 0.0, 0.0, 0.0],
                  "shape": [0.0] * 7},
}


def test_bad_states_raise(task_name):
    env = envs.make(task_name)
    bad = BAD_STATES[task_name]
    with pytest.raises(ValueError, match="collision with obstacle_"):
        env.reset(options={"state": bad["collision"]})
    with pytest.raises(ValueError, match="outside the arena"):
        env.reset(options={"state": bad["outside"]})
    with pytest.raises(ValueError, match="shape"):
        env.reset(options={"state": bad["shape"]})
    with pytest.raises(ValueError, match="finite"):
        env.reset(options={"state": [np.nan] * env.task.state_dim})


def test_wrong_robot_for_task_raises():
    with pytest.raises(ValueError, match="robot kind 'quadrotor'"):
        envs.CarEnv(task="quadrotor")


def test_long_random_rollout_stays_finite(task_name):
    env = envs.make(task_name)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    events = set()
    for _ in range(2000):
        obs, reward, terminated, _, info = env.step(env.action_space.sample())
        assert np.isfinite(obs).all() and np.isfinite(reward)
        if terminated:
            events.add(info["event"])
            obs, _ = env.reset()
    assert events  # episodes do end


def test_reset_state_is_exact(task_name):
    env = envs.make(task_name)
    state = env.reset(seed=4)[1]["state"]
    obs, info = env.reset(options={"state": state})
    np.testing.assert_allclose(info["state"], state, atol=1e-12)


def test_rgb_render_headless(task_name):
    env = gym.make(envs.ENV_IDS[task_name], render_mode="rgb_array", width=160, height=120)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    assert frame.std() > 10  # a picture, not a blank
    env.close()


def test_noise_is_seeded_and_optional(tmp_path):
    text = (TASKS / "car.toml").read_text().replace("noise_std = 0.0", "noise_std = 0.05")
    path = tmp_path / "noisy.toml"
    path.write_text(text)
    clean = envs.make("car").reset(options={"state": [-3.0, -3.0, 0.0]})[0]
    noisy_a = envs.make(str(path)).reset(seed=5, options={"state": [-3.0, -3.0, 0.0]})[0]
    noisy_b = envs.make(str(path)).reset(seed=5, options={"state": [-3.0, -3.0, 0.0]})[0]
    np.testing.assert_array_equal(noisy_a, noisy_b)
    diff = noisy_a[3:] - clean[3:]
    assert 0.005 < np.abs(diff).mean() < 0.2


def test_car_arena_lower_than_the_chassis_raises(tmp_path):
    path = tmp_path / "flat.toml"
    path.write_text((TASKS / "car.toml").read_text().replace("height = 0.8 ", "height = 0.05 "))
    with pytest.raises(ValueError, match="arena.height = 0.05 m is below the car's chassis"):
        envs.make(str(path))
