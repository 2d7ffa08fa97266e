"""The v1 full systems against their models: the velocity car against the Dubins car (appendix
Eq. 16) and its first-order response, the 1.52 kg quadrotor against appendix Eq. (10) with its own
parameters, its mass and its hover thrust."""

import numpy as np
import pytest

from mbb_suite import envs, models, task as task_lib


def _physical(task, a):
    return task.action_low + 0.5 * (np.asarray(a) + 1.0) * (task.action_high - task.action_low)


def _action(task, physical):
    mid, half = 0.5 * (task.action_high + task.action_low), 0.5 * (task.action_high - task.action_low)
    return (np.asarray(physical, dtype=float) - mid) / half


# --- the velocity car ------------------------------------------------------------------------------

def _body_speeds(env, lag: float = 0.0):
    """(forward, lateral, yaw rate) of the velocity car's chassis from its joint velocities, in the
    body frame ``lag`` seconds of yaw ago (0: now)."""
    vx, vy, omega = env.data.qvel
    theta = env.data.qpos[2] - lag * omega
    c, s = np.cos(theta), np.sin(theta)
    return c * vx + s * vy, -s * vx + c * vy, omega


def test_car_v1_is_the_velocity_base():
    env = envs.make("car")
    t = env.task
    assert t.options == {"base": "velocity", "response_time": 0.01}
    m = env.model
    assert m.opt.timestep == t.physics_timestep == 0.01 and env._frame_skip == 5
    assert m.opt.integrator == 3   # implicitfast
    assert m.nq == 3 and m.nu == 3 and m.ngeom > 0
    np.testing.assert_array_equal(m.actuator_ctrlrange[[0, 2]], [[-0.8, 2.0], [-2.0, 2.0]])


@pytest.mark.parametrize("tau", [0.01, 0.05])
def test_car_v1_speed_is_a_first_order_lag_of_response_time(tau):
    """From rest, a constant forward command: MuJoCo's implicit step makes the servo
    v_{n+1} = (v_n + (h / tau) v_cmd) / (1 + h / tau) exactly (kv = m / tau), so the speed after one
    control step is v_cmd (1 - (1 + h / tau)^-frame_skip): 97 % for the task's tau = 0.01 s."""
    env = envs.make(task_lib.load("car", [f"robot.response_time={tau}"]))
    t = env.task
    h = t.physics_timestep
    env.reset(options={"state": [-3.0, -3.0, 0.3]})
    speeds = []
    for _ in range(3):
        env.step(np.array([1.0, _action(t, [0.0, 0.0])[1]]))      # v = 2 m/s, omega = 0
        speeds.append(_body_speeds(env))
    expected = [2.0 * (1 - (1 + h / tau) ** -(t.frame_skip * (k + 1))) for k in range(3)]
    np.testing.assert_allclose([s[0] for s in speeds], expected, rtol=1e-9)
    np.testing.assert_allclose([s[1:] for s in speeds], 0.0, atol=1e-12)
    if tau == 0.01:
        assert 0.96 * 2.0 < speeds[0][0] < 0.975 * 2.0


def test_car_v1_turns_without_overshoot_or_slip():
    """The fastest turn (v = 2 m/s, omega = 2 rad/s) from rest: both reach 96 % of the command within
    one control step and never overshoot. The velocity is set in the body frame at the start of each
    physics step (the yaw turns by omega h = 0.02 rad during it); in that frame the sideways slip stays
    below 5 mm/s (the lateral damper, tau / 10: omega v tau / 10 = 4 mm/s)."""
    env = envs.make("car")
    h = env.task.physics_timestep
    env.reset(options={"state": [-3.0, -3.0, 0.0]})
    rows, slip = [], []
    for _ in range(10):
        env.step(np.array([1.0, 1.0]))
        rows.append(_body_speeds(env))
        slip.append(_body_speeds(env, lag=h)[1])
    rows = np.array(rows)
    assert rows[0, 0] > 0.96 * 2.0 and rows[0, 2] > 0.96 * 2.0
    assert rows[:, 0].max() <= 2.0 + 1e-9 and rows[:, 2].max() <= 2.0 + 1e-9
    assert np.abs(slip).max() < 0.005, slip
    # seen in the frame at the end of the step, the velocity trails the heading by about omega h
    np.testing.assert_allclose(np.arctan2(-rows[-1, 1], rows[-1, 0]), 2.0 * h, atol=0.003)


def _dubins_errors(n: int, seed: int):
    """Position and heading errors after 1 s of piecewise-constant random commands (4 x 0.25 s) from
    random collision-free starts: MuJoCo v1 car vs the Dubins car driven by the same commands (RK4)."""
    env = envs.make("car")
    t = env.task
    model = models.DubinsCar()
    rng = np.random.default_rng(seed)
    position, heading = [], []
    while len(position) < n:
        start = rng.uniform([-4.2, -4.2, -np.pi], [4.2, 4.2, np.pi])
        if t.in_obstacle(start[:2], margin=0.6):
            continue
        actions = np.repeat(rng.uniform(-1, 1, (4, 2)), 5, axis=0)
        env.reset(options={"state": start})
        s, terminated = start.copy(), False
        for a in actions:
            for _ in range(10):
                s = models.rk4_step(model, s, _physical(t, a), t.dt / 10)
            _, _, terminated, _, info = env.step(a)
            if terminated:
                break
        if terminated:          # drove into something: draw again
            continue
        position.append(np.linalg.norm(info["state"][:2] - s[:2]))
        heading.append(abs(task_lib.wrap_angle(info["state"][2] - s[2])))
    return np.array(position), np.array(heading)


def test_car_v1_tracks_the_dubins_model():
    """The velocity base is the Dubins car with a 10 ms lag: after 1 s of random commands the mean
    position error is far below the 0.1 m the suite promises (measured: mean 0.009 m, max 0.020 m,
    heading 0.012 rad over 40 runs); the lag leaves a real, small error."""
    position, heading = _dubins_errors(40, seed=0)
    assert position.mean() < 0.015 and position.max() < 0.03, position
    assert heading.mean() < 0.02, heading
    assert position.mean() > 0.002        # the response time is in the model, not a teleport


# --- the 1.52 kg quadrotor -------------------------------------------------------------------------

V1_QUADROTOR = {"mass": 1.52, "inertia": 0.131, "arm_length": 0.4, "drag_linear": 0.0, "drag_angular": 0.0,
                "gravity": 9.81}


@pytest.mark.parametrize("name", ["quadrotor", "trap_goal"])
def test_quadrotor_v1_weighs_1_52_kg_and_hovers_at_7_45_N(name):
    env = envs.make(name)
    t, m = env.task, env.model
    assert {k: t.params[k] for k in V1_QUADROTOR} == V1_QUADROTOR
    assert m.body_subtreemass[1] == pytest.approx(1.52, abs=1e-12)
    assert m.body_inertia[1][1] == pytest.approx(0.131, abs=1e-12)
    hover = 0.5 * 1.52 * 9.81
    assert hover == pytest.approx(7.4556) and t.action_low[0] < hover < t.action_high[0]
    start = [-2.0, 0.0, 3.0, 0.0, 0.0, 0.0]
    env.reset(options={"state": start})
    for _ in range(20):                                   # 1 s
        _, _, terminated, _, info = env.step(_action(t, [hover, hover]))
        assert not terminated
    np.testing.assert_allclose(env.data.ctrl, [hover, hover], rtol=1e-12)
    np.testing.assert_allclose(info["state"], start, atol=1e-9)
    # ... and it is the hover thrust: 1 % less sinks by g t^2 / 200 = 4.9 cm in the same second
    env.reset(options={"state": start})
    for _ in range(20):
        _, _, _, _, info = env.step(_action(t, [0.99 * hover, 0.99 * hover]))
    assert 0.045 < start[2] - info["state"][2] < 0.053


def test_quadrotor_v1_geometry_follows_the_arm():
    """Thrust sites, rotors and motors at +-0.4 m, frame half-length 0.4 m: half-span 0.46 = radius."""
    import mujoco

    env = envs.make("quadrotor")
    m = env.model
    pos = lambda kind, name: m.geom_pos[mujoco.mj_name2id(m, kind, name)] if kind == mujoco.mjtObj.mjOBJ_GEOM \
        else m.site_pos[mujoco.mj_name2id(m, kind, name)]   # noqa: E731
    for i, sign in ((1, -1.0), (2, 1.0)):
        assert pos(mujoco.mjtObj.mjOBJ_SITE, f"thrust{i}")[0] == sign * 0.4
        assert pos(mujoco.mjtObj.mjOBJ_GEOM, f"rotor{i}")[0] == sign * 0.4
        assert pos(mujoco.mjtObj.mjOBJ_GEOM, f"motor{i}")[0] == sign * 0.4
    frame = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "frame")
    rotor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "rotor2")
    assert m.geom_size[frame][0] == 0.4
    assert m.geom_pos[rotor][0] + m.geom_size[rotor][0] == pytest.approx(env.task.params["radius"])
    np.testing.assert_array_equal(m.dof_damping, 0.0)     # no drag


@pytest.mark.parametrize("name", ["quadrotor", "trap_goal"])
def test_quadrotor_v1_follows_eq10(name):
    """0.75 s of random thrusts from three states: MuJoCo (semi-implicit Euler at 5 ms) stays within
    1 cm and 4 mrad of appendix Eq. (10) with the v1 parameters (the matched reduced model) integrated
    by RK4 at the physics step (measured: at most 5.0 mm and 1.7 mrad)."""
    env = envs.make(name)
    t = env.task
    model = models.from_task(t, matched=True)
    assert (model.mass, model.inertia, model.arm_length, model.drag_linear, model.drag_angular) == \
        (1.52, 0.131, 0.4, 0.0, 0.0)
    rng = np.random.default_rng(1)
    worst_position, worst_angle = 0.0, 0.0
    for start in ([-3.0, 0.5, 3.0, 0.2, 0.1, 0.0], [-2.0, 0.0, 7.0, 0.0, -0.2, 0.3], [2.0, -0.3, 3.0, 0.0, 0.0, 0.0]):
        env.reset(options={"state": start})
        s = np.array(start, dtype=float)
        for a in rng.uniform(-0.5, 0.5, (15, 2)):
            for _ in range(t.frame_skip):
                s = models.rk4_step(model, s, _physical(t, a), t.physics_timestep)
            _, _, terminated, _, info = env.step(a)
            assert not terminated, info
        worst_position = max(worst_position, np.linalg.norm(t.position(info["state"]) - t.position(s)))
        worst_angle = max(worst_angle, abs(info["state"][4] - s[4]))
    assert worst_position < 0.01 and worst_angle < 0.004, (worst_position, worst_angle)
