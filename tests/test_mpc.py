"""MPC (appendix problem (15)): task-file validation, open-loop plans, warm starts, failure reporting,
closed-loop MPCPolicy in the MuJoCo envs, and the ``mbb-suite mpc`` data command.

The closed-loop checks (car >= 90 %, quadrotors and Trap-Goal >= 80 % of 20 episodes, and a 5-episode
version of each) take several minutes on a small machine (the v1 quadrotor's 5 episodes alone ~100 s): they
are marked ``slow`` and run with ``make test-slow`` (``pytest -m slow``). By default each v1 task's expert
runs one episode (seed 0) and must reach the goal without a collision or a tilt: the same policy, solver and
checks on every solve, at ``make test``'s time budget (docs/methods.md).
"""

import argparse
import math

import numpy as np
import pytest

from mbb_suite import envs, models, mpc
from mbb_suite import task as task_lib

SLOW = pytest.mark.slow
TOL = 1e-5


def _center_start(name):
    t = task_lib.load(name)
    return t, 0.5 * (t.start_low + t.start_high)


# --- task files -----------------------------------------------------------------------------------
def test_config_reads_the_appendix_numbers():
    car = mpc.MPCConfig.from_task("car")
    assert (car.horizon, car.growth, car.d_min) == (80, 1.1, 0.277)
    np.testing.assert_array_equal(car.position_weight, [10, 10])
    np.testing.assert_array_equal(car.state_high[:2], [4.723, 4.723])
    assert np.isinf(car.state_high[2])
    quad = mpc.MPCConfig.from_task("quadrotor")
    assert (quad.horizon, quad.d_min, quad.obstacle_margin) == (140, 0.1, 0.5)
    np.testing.assert_array_equal(quad.position_weight, [1e4, 1e4])
    np.testing.assert_array_equal(quad.reference, [4, 9])
    # The MPC boxes are appendix Eq. (19).
    boxes = mpc.obstacle_boxes(task_lib.load("quadrotor").reduced(), quad)   # Eq. (19): the model's boxes
    eq19 = np.array([[3.25, -0.75, -3.75, 6.25], [1.25, 1.25, -7.5, 9.5], [-1.75, 5.75, -3.75, 6.25],
                     [0.75, 0.75, 0.5, 2.5]])
    b = np.stack([-boxes[:, 0, 0], boxes[:, 1, 0], -boxes[:, 0, 1], boxes[:, 1, 1]], axis=1)
    np.testing.assert_allclose(b, eq19)


@pytest.mark.parametrize("old, new, field", [
    ("\nhorizon = 80 ", "\nhorizon = 80\nbogus = 1 ", "mpc.bogus"),
    ("\nx = [-4.723, 4.723]", "\nw = [0.0, 1.0]", "mpc.state_bounds.w"),
    ("\nreplan_every = 1", "\nreplan_every = 0", "mpc.policy.replan_every"),
    ("\nd_min = 0.277", "\nd_min = \"far\"", "mpc.d_min"),
])
def test_bad_mpc_table_names_file_and_field(tmp_path, old, new, field):
    text = task_lib.load("car").path.read_text()
    assert text.count(old) == 1, old
    path = tmp_path / "car_bad.toml"
    path.write_text(text.replace(old, new))
    with pytest.raises(task_lib.TaskError, match=field.replace(".", r"\.")) as err:
        mpc.MPCConfig.from_task(task_lib.load(path))
    assert str(path) in str(err.value)


# --- open loop ------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["car", "quadrotor"])
def test_open_loop_plan_satisfies_problem_15(name):
    t, s0 = _center_start(name)
    t = t.reduced()                        # problem (15) is posed on the reduced model
    solver = mpc.get_solver(name)
    cfg = solver.config
    r = solver.solve(s0)
    assert r.success, r.status
    H = cfg.horizon
    assert r.states.shape == (H + 1, t.state_dim) and r.actions.shape == (H, 2)
    np.testing.assert_allclose(r.states[0], s0, atol=TOL)
    # Euler dynamics with T_s = dt.
    model = models.from_task(t)
    np.testing.assert_allclose(r.states[1:], models.euler_step(model, r.states[:-1], r.actions, t.dt), atol=1e-6)
    # Delta, S~, obstacles (true Euclidean distance to the MPC boxes), Gamma_3.
    assert np.all(r.actions >= t.action_low - TOL) and np.all(r.actions <= t.action_high + TOL)
    assert np.all(r.states >= cfg.state_low - TOL) and np.all(r.states <= cfg.state_high + TOL)
    clearance = solver.plan_clearance(r)
    assert clearance.shape == (H + 1, len(t.obstacles))
    assert clearance.min() >= cfg.d_min - TOL
    assert solver.in_terminal_set(r.states[-1], tol=TOL)
    # The duals certify the distance: lambda >= 0, ||A^T lambda|| <= 1.
    lam = r.lambdas
    assert lam.min() >= -TOL
    assert np.max(np.hypot(lam[..., 1] - lam[..., 0], lam[..., 3] - lam[..., 2])) <= 1 + TOL
    assert r.max_violation < 1e-5


def test_warm_start_reduces_iterations():
    for name in ("car", "quadrotor"):
        t, s0 = _center_start(name)
        solver = mpc.get_solver(name)
        first = solver.solve(s0)
        nxt = first.states[1] + 1e-3
        cold = solver.solve(nxt)
        warm = solver.solve(nxt, warm=first)
        assert cold.success and warm.success and warm.warm and not cold.warm
        assert warm.iterations < cold.iterations, (name, warm.iterations, cold.iterations)


@pytest.mark.parametrize("name, state", [
    ("car", [0.0, 0.0, 0.0]),                         # inside cube1
    ("quadrotor", [3.0, 0.0, 5.0, 0.0, 0.0, 0.0]),    # inside the right obstacle
])
def test_infeasible_start_is_reported_not_raised(name, state):
    r = mpc.get_solver(name).solve(np.array(state))
    assert not r.success
    assert isinstance(r.status, str) and r.status and r.status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert r.states.shape[0] == r.horizon + 1 and r.attempts and r.attempts[-1] == r.status


def test_shrinking_horizon_problem_is_the_k_step_problem():
    t, s0 = _center_start("car")
    solver = mpc.get_solver("car")
    r = solver.solve(s0, horizon=75)   # 60 steps (6 m at 2 m/s) cannot reach the goal disc
    assert r.success and r.horizon == 75 and r.states.shape == (76, 3)
    assert solver.in_terminal_set(r.states[-1], tol=TOL)
    assert solver.plan_clearance(r).min() >= solver.config.d_min - TOL


# --- closed loop in MuJoCo ------------------------------------------------------------------------
def _closed_loop(name, seeds):
    env = envs.make(name)
    policy = mpc.MPCPolicy(name)
    events = []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        policy.reset()
        for _ in range(env.task.max_steps):
            action = policy(obs, info["state"])
            assert action.shape == (2,) and np.all(np.abs(action) <= 1)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        events.append(info["event"])
        assert policy.predicted_states is not None
        assert all(h.status for h in policy.history if h.solved)   # every solve has its IPOPT status
    env.close()
    return events


def _check(events, rate):
    assert "collision" not in events and "tilt" not in events, events
    assert events.count("goal") >= math.ceil(rate * len(events)), events


@pytest.mark.parametrize("name", ["car", "quadrotor", "trap_goal"])
def test_mpc_policy_reaches_the_goal_in_one_episode(name):
    """Each v1 task's expert (the car's plans with the matched model, v in [-0.8, 2.0]; the quadrotor's and
    Trap-Goal's with theirs, RK4 plans) in one episode: the goal, no collision, no tilt."""
    assert _closed_loop(name, range(1)) == ["goal"]


@SLOW
def test_mpc_policy_car_5_episodes():
    """The v1 car's expert plans with the matched model (the full system's v in [-0.8, 2.0])."""
    _check(_closed_loop("car", range(5)), 0.9)


@SLOW
def test_mpc_policy_car_v0_5_episodes():
    _check(_closed_loop("car_v0", range(5)), 0.9)


@SLOW
def test_mpc_policy_quadrotor_v0_5_episodes():
    """The appendix expert in the v0 quadrotor (the v0 full system is the reduced model)."""
    _check(_closed_loop("quadrotor_v0", range(5)), 0.8)


@SLOW
def test_mpc_policy_quadrotor_5_episodes():
    """The v1 quadrotor's matched expert (1.52 kg, thrust [7, 10] N, RK4 plans; 20/20 goals measured)."""
    _check(_closed_loop("quadrotor", range(5)), 0.8)


@SLOW
def test_mpc_policy_trap_goal_5_episodes():
    """Trap-Goal v1's matched expert (thrust [6.4, 9] N, RK4 plans; 20/20 goals measured)."""
    _check(_closed_loop("trap_goal", range(5)), 0.8)


@SLOW
def test_mpc_policy_car_20_episodes():
    _check(_closed_loop("car", range(20)), 0.9)


@SLOW
def test_mpc_policy_quadrotor_v0_20_episodes():
    _check(_closed_loop("quadrotor_v0", range(20)), 0.8)


@SLOW
def test_mpc_policy_quadrotor_20_episodes():
    _check(_closed_loop("quadrotor", range(20)), 0.8)


@SLOW
def test_mpc_policy_trap_goal_20_episodes():
    _check(_closed_loop("trap_goal", range(20)), 0.8)


def test_policy_plans_with_the_matched_or_the_appendix_model():
    quad = task_lib.load("quadrotor")
    matched = mpc.MPCPolicy(quad)
    assert matched.model == "matched" and matched.solver.task.params["mass"] == 1.52
    # ... and its dynamics too (the planning model once took [model]'s 1.25 kg, l = 0.3, drag 0.25)
    m = matched.solver.model
    assert (m.mass, m.inertia, m.arm_length, m.drag_linear) == (1.52, 0.131, 0.4, 0.0)
    assert matched.solver.task.action_low.tolist() == [7.0, 7.0] and matched.solver.task.goal.is_disc
    cfg = mpc.MPCConfig.from_task(quad)
    assert matched.solver.horizon == cfg.policy.horizon == 100
    np.testing.assert_array_equal(matched.solver.config.state_high[[0, 2]], [4.3, 9.15])   # the policy's S~
    appendix = mpc.MPCPolicy(task_lib.load("quadrotor", ["mpc.policy.model=appendix"]))
    assert appendix.solver.task.params["mass"] == 1.25 and appendix.solver.task.action_low.tolist() == [5.0, 5.0]
    assert not appendix.solver.task.goal.is_disc
    # the data generator always solves the reduced model with the problem's own S~
    data_solver = mpc.get_solver(quad)
    assert data_solver.task.params["mass"] == 1.25 and data_solver.config.state_high[0] == 4.54
    assert data_solver.model.mass == 1.25 and data_solver.integrator == "euler"
    with pytest.raises(task_lib.TaskError, match=r"'mpc\.policy\.model'"):
        mpc.MPCConfig.from_task(task_lib.load("quadrotor", ["mpc.policy.model=exact"]))


def test_policy_integrator_option():
    """``[mpc.policy] integrator = "rk4"``: the policy's plans follow one RK4 step per T_s (close to the
    MuJoCo body), the data generator's problem (15) stays Euler."""
    quad = task_lib.load("quadrotor")
    assert mpc.MPCConfig.from_task(quad).policy.integrator == "rk4"
    assert mpc.MPCConfig.from_task("car").policy.integrator == "euler"      # the default
    policy = mpc.MPCPolicy(quad)
    solver = policy.solver
    assert solver.integrator == "rk4" and mpc.get_solver(quad).integrator == "euler"
    env = envs.make("quadrotor")
    _, info = env.reset(seed=0)
    r = solver.solve(info["state"])
    assert r.success, r.status
    np.testing.assert_allclose(r.states[1:], models.rk4_step(solver.model, r.states[:-1], r.actions, quad.dt),
                               atol=1e-6)
    # One-step prediction error against MuJoCo along the plan (Euler's is ~10x larger).
    err = []
    s = info["state"]
    for k in range(20):
        _, _, done, _, info = env.step(policy.to_normalized(r.actions[k]))
        err.append(np.abs(info["state"] - models.rk4_step(solver.model, s, r.actions[k], quad.dt)).max())
        s = info["state"]
        assert not done
    env.close()
    assert max(err) < 0.01, err
    with pytest.raises(task_lib.TaskError, match=r"'mpc\.policy\.integrator'"):
        mpc.MPCConfig.from_task(task_lib.load("quadrotor", ["mpc.policy.integrator=rk5"]))
    euler = mpc.MPCPolicy(task_lib.load("quadrotor", ["mpc.policy.integrator=euler"]))
    assert euler.solver.integrator == "euler"


def test_policy_reset_and_action_mapping():
    policy = mpc.MPCPolicy("quadrotor")
    t = policy.task
    np.testing.assert_allclose(policy.to_normalized(t.action_low), [-1, -1])
    np.testing.assert_allclose(policy.to_normalized(t.action_high), [1, 1])
    policy.reset()
    assert policy.predicted_states is None and policy.history == []


# --- data command ---------------------------------------------------------------------------------
def test_run_mpc_writes_npz(tmp_path):
    parser = argparse.ArgumentParser()
    mpc.add_mpc_parser(parser.add_subparsers())
    out = tmp_path / "sub" / "car.npz"
    args = parser.parse_args(["mpc", "--task", "car", "--n", "2", "--seed", "3", "--out", str(out)])
    assert args.func(args) == 0
    assert out.is_file() and not list(out.parent.glob("*.tmp"))
    data = np.load(out)
    assert data["states"].shape == (2, 81, 3) and data["actions"].shape == (2, 80, 2)
    assert data["statuses"].shape == (2,) and data["solve_times"].shape == (2,)
    np.testing.assert_allclose(data["starts"], mpc.sample_starts("car", 2, 3))
    assert str(data["task"]) == "car" and str(data["value_hash"]) == task_lib.load("car").value_hash
