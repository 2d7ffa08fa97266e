"""Invariants every task must satisfy (dm_control suite_test style), run over all six tasks (the v1
tasks car, quadrotor, trap_goal and their *_v0 variants); the collision rules and event orders."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import mbb_suite
from mbb_suite import envs, task as task_lib
from mbb_suite.paths import TASKS

from conftest import TASKS as TASK_NAMES

CAR_TASKS = [t for t in TASK_NAMES if t.startswith("car")]
QUAD_TASKS = [t for t in TASK_NAMES if not t.startswith("car")]
V0_TASKS = [t for t in TASK_NAMES if t.endswith("_v0")]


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
    assert envs.ENV_IDS == {"car": "MBB/Car-v1", "quadrotor": "MBB/Quadrotor-v1", "trap_goal": "MBB/TrapGoal-v1",
                            "car_v0": "MBB/Car-v0", "quadrotor_v0": "MBB/Quadrotor-v0",
                            "trap_goal_v0": "MBB/TrapGoal-v0"}
    for name, env_id in envs.ENV_IDS.items():
        env = gym.make(env_id)
        assert env.unwrapped.task.name == name
        env.close()
    for env_id, cls in (("mbb_suite:MBB/Car-v1", envs.CarEnv), ("mbb_suite:MBB/Car-v0", envs.CarEnv),
                        ("mbb_suite:MBB/TrapGoal-v1", envs.TrapGoalEnv)):
        assert type(gym.make(env_id).unwrapped) is cls
    # an id takes any task file of its robot
    assert gym.make("MBB/Car-v1", task="car_v0").unwrapped.task.options["base"] == "wheels"


def test_v1_and_v0_full_systems():
    """The ids build the systems their docstrings promise (scene assets and MuJoCo parameters)."""
    car, car_v0 = envs.make("car"), envs.make("car_v0")
    assert car.model.nq == 3 and car.model.nu == 3 and car.model.opt.timestep == 0.01   # slide x, y, yaw
    assert car_v0.model.nq == 9 and car_v0.model.nu == 2 and car_v0.model.opt.timestep == 0.0025  # free + wheels
    for name, mass, thrust in (("quadrotor", 1.52, [7.0, 10.0]), ("trap_goal", 1.52, [6.4, 9.0]),
                               ("quadrotor_v0", 1.25, [5.0, 11.0]), ("trap_goal_v0", 1.25, [5.0, 11.0])):
        m = envs.make(name).model
        assert m.body_subtreemass[1] == pytest.approx(mass)
        np.testing.assert_array_equal(m.actuator_ctrlrange, [thrust, thrust])


@pytest.mark.parametrize("name", ["car", "quadrotor", "trap_goal"])
def test_docstring_names_the_ids(name):
    """The class docstring is the spec of both versions."""
    doc = type(envs.make(name)).__doc__
    for task_name, env_id in envs.ENV_IDS.items():
        if task_name.startswith(name.split("_")[0]):
            assert env_id in doc


@pytest.mark.parametrize("env_id", ["MBB/Car-v1", "MBB/Car-v0"])
def test_custom_task_file(tmp_path, env_id):
    text = (TASKS / "car.toml").read_text().replace("collision = -400.0", "collision = -7.0")
    path = tmp_path / "my_car.toml"
    path.write_text(text)
    env = gym.make(env_id, task=str(path)).unwrapped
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


@pytest.mark.parametrize("task_name", CAR_TASKS)
@pytest.mark.parametrize("pose", CAR_POSES)
def test_car_rays_match_analytic_distances(task_name, pose):
    env = envs.make(task_name)
    obs, _ = env.reset(options={"state": pose})
    angles = pose[2] + env.task.ray_angles
    expected = _expected_ranges(env.task, np.array(pose[:2]), angles, lambda a: np.array([np.cos(a), np.sin(a)]))
    np.testing.assert_allclose(obs[3:], expected, atol=1e-4)


@pytest.mark.parametrize("task_name", QUAD_TASKS)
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

def _hover_action(env, state, z_target=None, phi_target=0.0):
    """PD hover around the current (or a target) height and pitch; returns an action in [-1, 1]^2."""
    p, t = env.task.params, env.task
    _, vx, z, vz, phi, omega = state
    z_ref = z if z_target is None else z_target
    thrust = p["mass"] * (p["gravity"] + 4.0 * (z_ref - z) - 3.0 * vz) / np.cos(phi)
    diff = p["inertia"] * (-20.0 * (phi - phi_target) - 6.0 * omega) / p["arm_length"]
    physical = np.array([0.5 * (thrust + diff), 0.5 * (thrust - diff)])
    mid, half = 0.5 * (t.action_high + t.action_low), 0.5 * (t.action_high - t.action_low)
    return np.clip((physical - mid) / half, -1, 1)


def _standstill(env, state):
    """The action of v = omega = 0 (v1's speed range is not symmetric: action 0 drives at 0.6 m/s)."""
    t = env.task
    return -(t.action_high + t.action_low) / (t.action_high - t.action_low)


_CAR = {
    "goal": ([3.5, 2.35, np.deg2rad(110)], lambda env, s: np.array([0.5, 0.0])),
    "collision": ([-1.0, 0.0, 0.0], lambda env, s: np.array([1.0, 0.0])),
    "timeout": ([-3.0, -3.0, 0.0], _standstill),
}
_QUAD_V0 = {
    "goal": ([4.0, 0.0, 7.0, 1.0, 0.0, 0.0], lambda env, s: _hover_action(env, s, 8.8)),
    "tilt": ([-3.5, 0.0, 3.0, 0.0, 1.2, 2.0], lambda env, s: np.array([1.0, -1.0])),
    "timeout": ([-3.5, 0.0, 3.0, 0.0, 0.0, 0.0], _hover_action),
}
# v1: thrust [7, 10] N can brake a 1.52 kg climb by only 0.6 m/s^2, and the goal wants pitch >= 0: climb
# slowly at a small pitch into the goal disc.
_QUAD_V1_GOAL = ([3.6, 0.0, 7.2, 0.5, 0.0, 0.0], lambda env, s: _hover_action(env, s, 8.5, 0.25))
_QUAD_COLLISION = ([0.0, 0.0, 3.0, 0.0, 0.0, 0.0], lambda env, s: np.array([-1.0, -1.0]))       # onto the pillar
_TRAP_EXTRA = {
    "collision": ([4.0, 0.0, 4.0, 0.0, 0.0, 0.0], lambda env, s: np.array([1.0, 1.0])),          # up into the shelf
    "trap": ([-2.5, 0.0, 2.0, 0.0, 0.0, 0.0], lambda env, s: np.array([-1.0, -1.0])),
    "timeout": ([2.0, 0.0, 3.0, 0.0, 0.0, 0.0], _hover_action),
}
SCENARIOS = {
    # task, event: start state, policy(env, state) -> action
    **{(t, e): v for t in CAR_TASKS for e, v in _CAR.items()},
    **{(t, e): v for t in ("quadrotor_v0", "trap_goal_v0") for e, v in _QUAD_V0.items()},
    **{(t, e): v for t in ("quadrotor", "trap_goal") for e, v in {**_QUAD_V0, "goal": _QUAD_V1_GOAL}.items()},
    **{(t, "collision"): _QUAD_COLLISION for t in ("quadrotor", "quadrotor_v0")},
    **{(t, e): v for t in ("trap_goal", "trap_goal_v0") for e, v in _TRAP_EXTRA.items()},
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


@pytest.mark.parametrize("task_name", CAR_TASKS)
def test_collision_comes_from_mujoco_contact(task_name):
    env = envs.make(task_name)
    env.reset(options={"state": [-1.0, 0.0, 0.0]})
    for _ in range(40):
        _, _, terminated, _, info = env.step(np.array([1.0, 0.0]))
        if terminated:
            break
    gap = -0.35 - info["state"][0] - env.task.params["radius"]   # chassis edge to the cube face
    assert info["event"] == "collision" and abs(gap) < 0.03


@pytest.mark.parametrize("task_name", CAR_TASKS)
@pytest.mark.parametrize("theta", [0.0, 0.7, 2.5])
def test_car_collides_exactly_at_its_footprint_radius(task_name, theta):
    """Whatever the heading, the chassis touches a hazard when the footprint disc (the task's radius)
    does: 1 mm clear of a cube face, a cube corner or a wall is free, 1 mm into it is a collision."""
    env = envs.make(task_name)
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


# Recorded with the env of commit c8dbaa4 (before the v1 systems): 60 seeded random steps of each v0 task.
V0_GOLDEN = {
    "car_v0": ([0.4140420258, -3.2872838974, 0.4943605661, 2.0852994919, 3.4270727634, 4.5124650002,
                4.6967511177, 3.0515515804, 9.2771167755, 8.2287664413, 8.5648241043], []),
    "quadrotor_v0": ([3.0903232098, -4.6543312073, 2.8676712513, 0.8735323548, -1.26463902, -0.4296585917,
                      3.8498623371, 3.2601418495, 8.1303329468, 8.0708713531, 4.8648514748, 9.6324882507,
                      1.5334219933, 1.3924090862], [(16, "collision", -400.0), (41, "collision", -400.0)]),
    "trap_goal_v0": ([-0.5347810388, -0.2396141142, 3.9256570339, 0.7044993639, 0.0539797805, 1.7620229721,
                      4.9169344902, 6.3014054298, 6.4315476418, 5.860265255, 5.9635214806, 6.8058037758,
                      7.1047253609, 5.0116782188], [(23, "tilt", -800.0), (53, "tilt", -800.0)]),
}


@pytest.mark.parametrize("task_name", sorted(V0_GOLDEN))
def test_v0_tasks_behave_as_before(task_name):
    env = envs.make(task_name)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    events = []
    for k in range(60):
        obs, reward, terminated, _, info = env.step(rng.uniform(-1, 1, 2))
        if terminated:
            events.append((k, info["event"], reward))
            obs, _ = env.reset(seed=k)
    expected_obs, expected_events = V0_GOLDEN[task_name]
    np.testing.assert_allclose(obs, expected_obs, atol=1e-5)
    assert events == expected_events


# --- collision rules ------------------------------------------------------------------------------

def _hover(env):
    """The action of thrust m g / 2 per motor (exact hover at phi = 0)."""
    t, p = env.task, env.task.params
    hover = 0.5 * p["mass"] * p["gravity"]
    return (hover - 0.5 * (t.action_high + t.action_low)) / (0.5 * (t.action_high - t.action_low))


def _one_step(env, state, action=None):
    """``(event, reward)`` of one step from ``state`` at rest (default action: hover)."""
    env.reset(options={"state": state})
    _, reward, terminated, _, info = env.step(_hover(env) if action is None else action)
    assert terminated == (info["event"] != "none")
    return info["event"], reward


# The reference's margins, written out (tasks/quadrotor.toml and trap_goal.toml): walls x = -+4.9 - -+0.5,
# ground z = 0 + 0.6, ceiling z = 9.75 - 0.5, obstacles grown by 0.55 m.
INFLATED_LIMITS = {"x_low": -4.4, "x_high": 4.4, "z_low": 0.6, "z_high": 9.25, "obstacle": 0.55}


def test_inflated_centre_settings_are_the_reference_rule():
    for name in ("quadrotor", "trap_goal"):
        rule = task_lib.load(name).collision
        assert rule.mode == "inflated-centre" and rule.obstacle_margin == INFLATED_LIMITS["obstacle"]
        t = task_lib.load(name)
        lim = (t.arena_low[0] + rule.arena_margin[0], t.arena_high[0] - rule.arena_margin[1],
               t.arena_low[1] + rule.arena_margin[2], t.arena_high[1] - rule.arena_margin[3])
        np.testing.assert_allclose(lim, [INFLATED_LIMITS[k] for k in ("x_low", "x_high", "z_low", "z_high")])
    for name in V0_TASKS:
        assert task_lib.load(name).collision.mode == "contact"


EPS = 1e-6


def _sides(limits=INFLATED_LIMITS):
    """(name, inside state, outside state) at each arena side: the walls, the ground and the ceiling."""
    return [
        ("wall_low", [limits["x_low"] - EPS, 0, 3.0, 0, 0, 0], [limits["x_low"] + EPS, 0, 3.0, 0, 0, 0]),
        ("wall_low_exact", [limits["x_low"], 0, 3.0, 0, 0, 0], None),   # closed set: exactly at the margin
        ("wall_high", [limits["x_high"] + EPS, 0, 3.0, 0, 0, 0], [limits["x_high"] - EPS, 0, 3.0, 0, 0, 0]),
        ("wall_high_exact", [limits["x_high"], 0, 3.0, 0, 0, 0], None),
        ("ground", [-3.5, 0, limits["z_low"] - EPS, 0, 0, 0], [-3.5, 0, limits["z_low"] + EPS, 0, 0, 0]),
        ("ceiling", [-3.5, 0, limits["z_high"] + EPS, 0, 0, 0], [-3.5, 0, limits["z_high"] - EPS, 0, 0, 0]),
    ]


@pytest.mark.parametrize("task_name", ["quadrotor", "trap_goal"])
def test_inflated_centre_fires_exactly_at_the_arena_margins(task_name):
    """1 um inside a side's margin (or exactly on it) collides after a hovering step; 1 um outside
    does not. The robot's half-span 0.46 m is inside every margin: no MuJoCo contact is involved."""
    env = envs.make(task_name)
    for name, inside, outside in _sides():
        if task_name == "trap_goal" and name == "ground":
            inside[0] = outside[0] = 2.5             # clear of the trap (x <= 0) at z ~ 0.6
        assert _one_step(env, inside) == ("collision", -400.0), name
        assert env.data.ncon == 0, name
        if outside is not None:
            assert _one_step(env, outside)[0] == "none", name


@pytest.mark.parametrize("task_name", ["quadrotor", "trap_goal"])
def test_inflated_centre_fires_exactly_at_the_obstacle_margin(task_name):
    """Every obstacle grown by 0.55 m (as ``task.in_obstacle``): 1 um inside each face and the square
    corner collides, 1 um outside does not."""
    env = envs.make(task_name)
    t, m = env.task, INFLATED_LIMITS["obstacle"]
    for box in t.obstacles:
        (lx, lz), (hx, hz) = box.low - m, box.high + m
        cx, cz = 0.5 * (box.low + box.high)
        probes = [((lx, cz), (-1, 0)), ((hx, cz), (1, 0)), ((cx, lz), (0, -1)), ((cx, hz), (0, 1)),
                  ((lx, lz), (-1, -1))]
        for (px, pz), (dx, dz) in probes:
            for sign, expected in ((-1, "collision"), (1, "none")):
                x, z = px + sign * EPS * dx, pz + sign * EPS * dz
                if not (t.arena_low[0] + 0.5 < x < t.arena_high[0] - 0.5 and 0.6 < z < t.arena_high[1] - 0.5):
                    continue                              # this face lies in the arena margin
                others = [b for b in t.obstacles if b is not box]
                if any(b.contains(np.array([x, z]), m) for b in others) or \
                        (t.trap is not None and t.trap.contains(np.array([x, z]), 0.0)) or \
                        t.goal.contains(np.array([x, z]), 0.0):
                    continue
                assert t.in_obstacle(np.array([x, z]), m) == (expected == "collision")
                assert _one_step(env, [x, 0, z, 0, 0, 0])[0] == expected, (box.name, px, pz, sign)
            if dx and t.arena_low[0] + 0.5 < px < t.arena_high[0] - 0.5 and dz == 0:
                # exactly on a side face (hovering keeps x exact): the grown box is a closed set
                assert _one_step(env, [px, 0, pz, 0, 0, 0])[0] == "collision", (box.name, px)


@pytest.mark.parametrize("task_name", ["quadrotor", "trap_goal"])
def test_inflated_centre_still_counts_a_contact(task_name):
    """With the margins set to 0 the centre rule never fires before the robot touches: a contact of
    a rotor with the wall during the step is the collision (the step stops there, centre still clear)."""
    env = envs.make(task_lib.load(task_name, ["collision.obstacle_margin=0.0", "collision.arena_margin=[0, 0, 0, 0]"]))
    assert env.task.collision.mode == "inflated-centre"
    event, reward = _one_step(env, [4.9 - 0.47, 0, 3.0, 0, 0, 0])
    assert event == "none"
    env.reset(options={"state": [4.9 - 0.47, 2.0, 3.0, 0, 0, 0]})      # 1 cm from the wall at 2 m/s
    _, reward, terminated, _, info = env.step(_hover(env))
    assert info["event"] == "collision" and reward == -400.0 and terminated
    # the step stopped at the touch (a full step would reach x = 4.53), the centre 0.45 m from the wall
    assert 4.9 - 0.47 < info["state"][0] < 4.9 - 0.44


def test_inflated_centre_matches_the_rule_on_random_flights():
    """On random v1 flights a step is a collision exactly when its final centre is within the margins
    (the rule, computed here from the reference's numbers; the half-span 0.46 m means a contact always
    comes with it)."""
    lim = INFLATED_LIMITS
    for name in ("quadrotor", "trap_goal"):
        env = envs.make(name)
        t = env.task
        env.action_space.seed(1)
        env.reset(seed=1)
        collisions = 0
        for _ in range(1500):
            _, _, terminated, _, info = env.step(env.action_space.sample())
            x, z = info["state"][0], info["state"][2]
            rule = bool(x <= lim["x_low"] or x >= lim["x_high"] or z <= lim["z_low"] or z >= lim["z_high"]
                        or t.in_obstacle(np.array([x, z]), lim["obstacle"]))
            if info["event"] in ("none", "collision"):
                assert (info["event"] == "collision") == rule, info
            collisions += info["event"] == "collision"
            if terminated:
                env.reset()
        assert collisions >= 5


# --- event resolution ------------------------------------------------------------------------------

def _trap_goal(resolution, *overrides):
    return envs.make(task_lib.load("trap_goal", [f"events.resolution={resolution}", *overrides]))


# state (at rest, hovering one step) -> event under "assignment" and under "exclusive", on the v1 Trap-Goal
# geometry: collision by the ground/wall/ceiling margins, trap x <= 0 and z <= 1, goal disc r = 1 at (4, 9).
ORDER_CASES = {
    "trap + ground margin": ([-2.5, 0, 0.55, 0, 0, 0], (), "trap", "collision"),
    "trap + wall margin": ([-4.42, 0, 0.8, 0, 0, 0], (), "trap", "collision"),
    "goal + ceiling margin": ([4.0, 0, 9.3, 0, 0.2, 0], (), "goal", "collision"),
    "goal + wall margin": ([4.42, 0, 8.5, 0, 0.2, 0], (), "goal", "collision"),
    "tilt + collision": ([-3.0, 0, 0.55, 0, 1.45, 0], (), "tilt", "collision"),
    "tilt + goal": ([4.0, 0, 8.6, 0, 1.45, 0], ("goal.angle_tolerance=3.0",), "tilt", "tilt"),
    "limit + goal": ([4.0, 0, 8.6, 0, 0.2, 0], ("timing.max_steps=1",), "timeout", "goal"),
    "limit + trap + collision": ([-2.5, 0, 0.55, 0, 0, 0], ("timing.max_steps=1",), "timeout", "collision"),
    "limit + tilt": ([-3.0, 0, 3.0, 0, 1.45, 0], ("timing.max_steps=1",), "timeout", "tilt"),
    "limit alone": ([-3.0, 0, 3.0, 0, 0, 0], ("timing.max_steps=1",), "timeout", "timeout"),
}


@pytest.mark.parametrize("case", sorted(ORDER_CASES))
@pytest.mark.parametrize("resolution", ["assignment", "exclusive"])
def test_event_resolution_order(case, resolution):
    """assignment (the reference Trap-Goal): collision < goal / trap < tilt < step limit, the last
    assignment wins; exclusive: collision, tilt, goal, trap, timeout, the first wins. The reward is
    the winning event's."""
    state, overrides, assigned, exclusive = ORDER_CASES[case]
    env = _trap_goal(resolution, *overrides)
    expected = assigned if resolution == "assignment" else exclusive
    assert _one_step(env, state) == (expected, env.task.rewards[expected])


def test_trap_goal_v1_pays_the_reference_rewards():
    """The shipped v1 task: a step both trap and collision pays +100, the step limit pays -1000 over a
    goal; the v0 variants resolve exclusively."""
    t = task_lib.load("trap_goal")
    assert t.event_resolution == "assignment"
    assert t.rewards == {"goal": 1000.0, "collision": -400.0, "tilt": -800.0, "trap": 100.0, "timeout": -1000.0}
    env = envs.make("trap_goal")
    assert _one_step(env, [-2.5, 0, 0.55, 0, 0, 0]) == ("trap", 100.0)
    for name in ["car", "quadrotor", *V0_TASKS]:
        assert task_lib.load(name).event_resolution == "exclusive"


def test_trap_goal_v0_contact_in_the_trap_is_a_collision():
    """v0 (exclusive, contact): falling onto the ground inside the trap region is a collision (-400)."""
    env = envs.make("trap_goal_v0")
    env.reset(options={"state": [-2.5, 0.0, 0.1, -2.0, 0.0, 0.0]})
    _, reward, terminated, _, info = env.step(np.array([-1.0, -1.0]))
    assert info["event"] == "collision" and reward == -400.0 and terminated
    assert env.task.trap.contains(info["state"][[0, 2]], info["state"][4])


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


_BAD_QUAD = {"collision": [-2.0, 0.0, 5.0, 0.0, 0.0, 0.0], "outside": [0.0, 0.0, 12.0, 0.0, 0.0, 0.0],
             "shape": [0.0, 0.0, 0.0]}
_BAD_TRAP = {"collision": [4.0, 0.0, 6.0, 0.0, 0.0, 0.0], "outside": [-6.0, 0.0, 3.0, 0.0, 0.0, 0.0],
             "shape": [0.0] * 7}
BAD_STATES = {
    **{t: {"collision": [0.0, 0.0, 0.0], "outside": [5.5, 0.0, 0.0], "shape": [0.0, 0.0]} for t in CAR_TASKS},
    "quadrotor": _BAD_QUAD, "quadrotor_v0": _BAD_QUAD, "trap_goal": _BAD_TRAP, "trap_goal_v0": _BAD_TRAP,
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


# --- reset edge cases: angle wrapping, declared bounds, no tunnelling, the env checker after a refusal ---
def _free_pose(task_name):
    return {"car": [-3.0, 0.0, 0.0], "quad": [3.75, 0.0, 2.0, 0.0, 0.0, 0.0],
            "trap": [0.0, 0.0, 4.0, 0.0, 0.0, 0.0]}[task_name.split("_")[0][:4]]


def test_reset_wraps_the_angle_and_is_at_that_pose(task_name):
    env = envs.make(task_name)
    state = np.array(_free_pose(task_name), dtype=float)
    a = env.task.robot.angle_index
    state[a] = 100.0
    wrapped = state.copy()
    wrapped[a] = 100.0 - 32 * np.pi
    assert -np.pi < wrapped[a] <= np.pi
    obs, info = env.reset(options={"state": state})
    np.testing.assert_allclose(info["state"], wrapped, atol=1e-9)
    np.testing.assert_allclose(env.get_state(), wrapped, atol=1e-9)
    np.testing.assert_allclose(obs[: len(state)], wrapped, atol=1e-6)
    obs_direct, _ = envs.make(task_name).reset(options={"state": wrapped})
    np.testing.assert_allclose(obs, obs_direct, atol=1e-5)            # same rays: really at that pose
    state[a] = -np.pi                                                 # the boundary maps to +pi
    assert env.reset(options={"state": state})[1]["state"][a] == np.pi


def test_reset_outside_the_declared_bounds_names_field_and_bound(task_name):
    env = envs.make(task_name)
    low, high = env.observation_space.low, env.observation_space.high
    assert np.isfinite(low).all() and np.isfinite(high).all()
    names = env.task.robot.state_names
    if env.task.robot.name == "quadrotor":
        assert envs.QuadrotorEnv.MAX_SPEED == 10.0 and envs.QuadrotorEnv.MAX_RATE == 20.0
        np.testing.assert_array_equal(high[[1, 3, 5]], [10, 10, 20])
        np.testing.assert_array_equal(low[[1, 3, 5]], [-10, -10, -20])
        cases = [(1, 1000.0, r"options\['state'\] vx = 1000 is outside \[-10, 10\]"),
                 (3, -10.5, r"vz = -10.5 is outside \[-10, 10\]"), (5, 21.0, r"omega = 21 is outside \[-20, 20\]"),
                 (2, 12.0, r"z = 12 is outside \[0, 9.75\].*outside the arena")]
    else:
        cases = [(0, 5.5, r"options\['state'\] x = 5.5 is outside \[-4.9, 4.9\]"), (1, -7.0, r"y = -7 is outside")]
    for i, value, message in cases:
        state = np.array(_free_pose(task_name), dtype=float)
        state[i] = value
        with pytest.raises(ValueError, match=message):
            env.reset(options={"state": state})
        assert names[i] in message or names[i] == "z"
    state = np.array(_free_pose(task_name), dtype=float)
    if env.task.robot.name == "quadrotor":
        state[[1, 3, 5]] = [10.0, -10.0, 20.0]                        # the bounds themselves are allowed
    obs, _ = env.reset(options={"state": state})
    assert env.observation_space.contains(obs)


def _approaches(task, gap):
    """(start state, axis, sign, face) pairs: the robot's centre ``gap`` from a face of a wall or an
    obstacle, moving at the declared top speed toward it along a coordinate axis."""
    u_idx, v_idx = task.robot.position_index
    lo_a, hi_a = task.arena_low, task.arena_high
    targets = [((lo_a[0], None), 0, -1), ((hi_a[0], None), 0, +1), ((None, lo_a[1]), 1, -1), ((None, hi_a[1]), 1, +1)]
    out = []
    mid = 0.5 * (lo_a + hi_a)
    for (fu, fv), axis, sign in targets:   # walls (quadrotor: ground and ceiling too)
        p = mid.copy()
        p[axis] = (fu if axis == 0 else fv) - sign * gap
        out.append((p, axis, sign, (fu if axis == 0 else fv), None))
    for b in task.obstacles:               # every side of every obstacle
        centre = 0.5 * (b.low + b.high)
        for axis in (0, 1):
            for sign, face in ((+1, b.low[axis]), (-1, b.high[axis])):
                p = centre.copy()
                p[axis] = face - sign * gap
                out.append((p, axis, sign, face, b))
    return out


def _run_into(env, p, axis, sign, speed):
    task = env.task
    state = np.zeros(task.state_dim)
    u_idx, v_idx = task.robot.position_index
    state[u_idx], state[v_idx] = p
    if task.robot.name == "quadrotor":
        state[[1, 3][axis]] = sign * speed
        action = np.zeros(2, np.float32)
    else:
        state[task.robot.angle_index] = (0.0 if sign > 0 else np.pi) if axis == 0 else sign * np.pi / 2
        action = np.array([1.0, 0.0], np.float32)                  # full forward speed, no turn
    try:
        env.reset(options={"state": state})
    except ValueError:                                              # in contact / outside: not a test case
        return None
    path = [env.get_state()[[u_idx, v_idx]]]
    for _ in range(40):
        _, _, terminated, _, info = env.step(action)
        path.append(info["state"][[u_idx, v_idx]])
        if terminated:
            return info["event"], np.array(path)
    return "none", np.array(path)


@pytest.mark.parametrize("gap", [0.5, "radius+0.5"])
def test_no_tunnelling_at_the_top_speed(task_name, gap):
    """At the largest speed the bounds allow (quadrotor 10 m/s; car its top speed, 2 m/s) a robot 0.5 m
    from a wall, the ground, the ceiling or an obstacle face ends in a collision, never beyond it."""
    env = envs.make(task_name)
    task = env.task
    radius = task.params["radius"]
    gap = radius + 0.5 if gap == "radius+0.5" else gap
    speed = envs.QuadrotorEnv.MAX_SPEED if task.robot.name == "quadrotor" else float(task.action_high[0])
    tested = 0
    for p, axis, sign, face, box in _approaches(task, gap):
        if task.trap is not None and task.trap.contains(p[None], np.zeros(1))[0]:
            continue                                                # the trap's reward may override
        result = _run_into(env, p, axis, sign, speed)
        if result is None:
            continue
        event, path = result
        tested += 1
        where = f"{task_name}: from {p.tolist()} along axis {axis} toward {face}"
        assert event == "collision", f"{where}: ended with {event!r}"
        # Contact is tested after every physics substep: the centre may end at most one substep's travel
        # past the face (inside the hazard), never through it.
        depth = np.max(sign * (path[:, axis] - face))
        assert depth <= speed * task.physics_timestep + 1e-3, f"{where}: {depth:.3f} m past the face: {path.tolist()}"
        thickness = (box.high[axis] - box.low[axis]) if box is not None else 0.2   # the walls are 0.2 m boxes
        assert depth < thickness, where
    assert tested >= 8, f"{task_name}: only {tested} approaches could start"


def test_gym_make_env_resets_and_steps_after_a_refused_first_reset(task_name):
    """gymnasium's PassiveEnvChecker marks its reset check done before calling the env; the env re-arms
    it when that first reset raises, so the next reset and steps run normally (checker still on)."""
    bad = np.array(_free_pose(task_name), dtype=float)
    bad[0] = 1000.0
    for first in (bad, BAD_STATES[task_name]["collision"]):
        env = gym.make(envs.ENV_IDS[task_name])
        with pytest.raises(ValueError):
            env.reset(options={"state": first})
        with pytest.raises(ValueError):                             # twice in a row as well
            env.reset(options={"state": first})
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        for _ in range(3):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            if terminated:
                env.reset()
        checker = env
        while not isinstance(checker, gym.wrappers.PassiveEnvChecker):
            checker = checker.env
        assert checker.checked_reset and checker.checked_step        # the checker did run, on the good reset
        env.close()
