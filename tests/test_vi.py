"""Value iteration (mbb_suite.vi): settings, terminal nodes, convergence, periodic interpolation,
artifacts, CLI, and the real gate: the greedy policy on V^M drives the MuJoCo car to the goal."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from mbb_suite import envs, models
from mbb_suite import task as task_lib
from mbb_suite import vi
from mbb_suite.paths import TASKS
from mbb_suite.task import TaskError

GAMMA = 0.998


@pytest.fixture(scope="module")
def car():
    return task_lib.load("car")


@pytest.fixture(scope="module")
def car_vi(car):
    result = vi.solve(car, gamma=GAMMA, progress=False)
    assert result.metadata["converged"], result.metadata
    return result


def _task_copy(tmp_path: Path, name: str, old: str, new: str) -> Path:
    """A copy of ``tasks/<name>.toml`` with one exact text replacement."""
    text = (TASKS / f"{name}.toml").read_text()
    assert old in text, old
    path = tmp_path / f"{name}.toml"
    path.write_text(text.replace(old, new, 1))
    return path


# --- settings -----------------------------------------------------------------------------------

def test_every_task_has_valid_vi_settings():
    for name in task_lib.available():
        s = vi.read_settings(name)
        t = task_lib.load(name).reduced()          # the VI's actions span the reduced model's Delta
        assert s.grid.ndim == t.state_dim
        assert s.action_grid().shape == (s.action_size[0] * s.action_size[1], 2)
        assert np.all(s.action_grid() >= t.action_low) and np.all(s.action_grid() <= t.action_high)
    car = vi.read_settings("car")
    assert car.grid.periodic == (False, False, True)      # theta wraps
    quad = vi.read_settings("quadrotor")
    assert not any(quad.grid.periodic)                      # pitch grid on [-pi/2, pi/2], no wrap


@pytest.mark.parametrize("old,new,field", [
    ("max_sweeps = 500", "max_sweeps = 500\nsweeps = 3", "vi.sweeps"),                  # unknown key
    ("tolerance = 0.5 ", "tolerance = \"small\" ", "vi.tolerance"),                      # wrong type
    ("size = [25, 25, 9]", "size = [25, 25]", "vi.grid.size"),                           # wrong length
    ("periodic = [false, false, true]", "periodic = [0, 0, 1]", "vi.grid.periodic"),     # not booleans
    ("mode = \"boltzmann\"", "mode = \"softmax\"", "vi.mode"),                             # bad choice
    ("[vi.actions]              # 9 x 9 grid over the model's action range (v, omega in [-2, 2])\nsize = [9, 9]",
     "[vi.actions]\nsize = [9, 9]\nhigh = [3.0, 2.0]", "vi.actions.high"),                # beyond the task range
])
def test_bad_vi_settings_name_file_and_field(tmp_path, old, new, field):
    path = _task_copy(tmp_path, "car", old, new)
    with pytest.raises(TaskError) as err:
        vi.read_settings(path)
    assert str(path) in str(err.value)
    assert f"'{field}'" in str(err.value)


# --- solution -----------------------------------------------------------------------------------

def test_terminal_nodes_hold_their_event_values(car, car_vi):
    settings = car_vi.settings
    points = car_vi.grid.points()
    values, events = car_vi.values.ravel(), car_vi.events.ravel()
    # Independent event test of the nodes (D5 order: collision before goal).
    pos, theta = points[:, :2], points[:, 2]
    collision = car.in_obstacle(pos, settings.margin) | car.outside_arena(pos, settings.margin)
    goal = (~collision & (np.hypot(pos[:, 0] - 3.5, pos[:, 1] - 3.5) <= 1.0)
            & (np.abs(task_lib.wrap_angle(theta - np.deg2rad(110))) <= 0.75))
    assert collision.sum() > 0 and goal.sum() > 0
    np.testing.assert_array_equal(events == vi.COLLISION, collision)
    np.testing.assert_array_equal(events == vi.GOAL, goal)
    np.testing.assert_array_equal(values[collision], car.rewards["collision"])
    np.testing.assert_array_equal(values[goal], car.rewards["goal"])
    free = events == vi.NONE
    assert np.all(values[free] > car.rewards["collision"]) and np.all(values[free] < car.rewards["goal"])
    # Interpolated at a node inside cube 1 and at the goal node nearest to (3.5, 3.5, 100 deg).
    assert car_vi.value(np.array([0.0, 0.0, 0.0])) == pytest.approx(-400.0)
    g = points[goal][np.argmin(np.hypot(*(points[goal][:, :2] - 3.5).T))]
    assert car_vi.value(g) == pytest.approx(1000.0)


def test_discount_is_per_env_step(car, car_vi):
    """D6: an event reached after a sub-step of h seconds is worth gamma^(h / dt) R at most."""
    s = car_vi.settings
    free = car_vi.events == vi.NONE
    first = GAMMA ** (s.dt / s.substeps / car.dt)
    assert car_vi.values[free].max() <= first * 1000.0 + 1e-9
    assert car_vi.metadata["discount_per_backup"] == pytest.approx(GAMMA ** (s.dt / car.dt))
    assert car_vi.metadata["gamma"] == GAMMA and car_vi.metadata["dt"] == car.dt


def test_bellman_residual_below_tolerance(car, car_vi):
    tol = car_vi.settings.tolerance
    assert car_vi.metadata["residual"] < tol
    assert vi.bellman_residual(car_vi, car) < tol
    assert car_vi.history.shape == (car_vi.metadata["sweeps"], 3)
    assert car_vi.history[-1, 0] < tol < car_vi.history[0, 0]


def test_backup_matches_an_independent_scipy_backup(car, car_vi):
    """One more Boltzmann backup of the saved V, with scipy's interpolator on a theta grid padded by
    the wrap-around node, differs from V by less than the tolerance (and agrees with the kernel)."""
    s = car_vi.settings
    grid = car_vi.grid
    x, y, th = grid.axes
    padded = np.concatenate([car_vi.values, car_vi.values[:, :, :1]], axis=2)
    interp = RegularGridInterpolator((x, y, np.append(th, th[0] + 2 * np.pi)), padded)
    points = grid.points()
    free = car_vi.events.ravel() == vi.NONE
    states = points[free]
    actions = s.action_grid()
    model = models.from_task(car)
    # s' by explicit Euler sub-steps; events tested after every sub-step.
    nxt = np.repeat(states[:, None, :], len(actions), axis=1)
    q = np.full(nxt.shape[:2], np.nan)
    h = s.dt / s.substeps
    for j in range(1, s.substeps + 1):
        nxt = nxt + h * model(nxt, np.broadcast_to(actions, nxt.shape[:2] + (2,)))
        pos = nxt[..., :2]
        coll = car.in_obstacle(pos, s.margin) | car.outside_arena(pos, s.margin)
        goal = car.goal.contains(pos, nxt[..., 2])
        value = np.where(coll, -400.0, np.where(goal, 1000.0, np.nan)) * GAMMA ** (j * h / car.dt)
        q = np.where(np.isnan(q), value, q)
    query = np.stack([np.clip(nxt[..., 0], x[0], x[-1]), np.clip(nxt[..., 1], y[0], y[-1]),
                      np.mod(nxt[..., 2] - th[0], 2 * np.pi) + th[0]], axis=-1)
    q = np.where(np.isnan(q), GAMMA ** (s.dt / car.dt) * interp(query.reshape(-1, 3)).reshape(q.shape), q)
    p = np.exp((q - q.max(axis=1, keepdims=True)) / 100.0)
    backed = (p * q).sum(axis=1) / p.sum(axis=1)
    assert np.abs(backed - car_vi.values.ravel()[free]).max() < s.tolerance


def test_boltzmann_value_is_below_max_value(car, car_vi):
    hard = vi.solve(car, gamma=GAMMA, settings=car_vi.settings.replace(mode="max"), progress=False)
    assert hard.metadata["converged"] and hard.metadata["mode"] == "max"
    free = car_vi.events == vi.NONE
    assert np.all(car_vi.values[free] <= hard.values[free] + car_vi.settings.tolerance * 10)
    assert hard.values[free].mean() > car_vi.values[free].mean() + 50


# --- periodic interpolation ---------------------------------------------------------------------

def test_theta_interpolation_is_periodic_and_continuous(car_vi):
    rng = np.random.default_rng(0)
    xy = rng.uniform(-4.5, 4.5, size=(200, 2))
    eps = 1e-9
    below = car_vi.value(np.column_stack([xy, np.full(200, np.pi - eps)]))
    above = car_vi.value(np.column_stack([xy, np.full(200, -np.pi + eps)]))
    np.testing.assert_allclose(below, above, atol=1e-4)
    # V is 2 pi periodic in theta.
    theta = rng.uniform(-np.pi, np.pi, 200)
    np.testing.assert_allclose(car_vi.value(np.column_stack([xy, theta])),
                               car_vi.value(np.column_stack([xy, theta + 2 * np.pi])), atol=1e-9)
    # Between the last node (pi - h) and -pi the value is the linear blend of those two nodes (a clamp
    # or a fill value would fail here).
    grid = vi.Grid((0.0, 0.0, -np.pi), (1.0, 1.0, np.pi), (2, 2, 8), (False, False, True))
    field = np.cos(grid.points()[:, 2]).reshape(grid.size)
    synthetic = vi.VIResult(grid, field, np.zeros(grid.size, np.int8), np.zeros((0, 3)), {})
    h = 2 * np.pi / 8
    last = np.pi - h
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        theta = last + frac * h
        expected = (1 - frac) * np.cos(last) + frac * np.cos(-np.pi)
        assert synthetic.value(np.array([0.5, 0.5, theta])) == pytest.approx(expected, abs=1e-12)
        assert synthetic.value(np.array([0.5, 0.5, theta - 2 * np.pi])) == pytest.approx(expected, abs=1e-12)


def test_ordinary_axis_clamps_to_the_grid_edge():
    grid = vi.Grid((0.0, 0.0), (1.0, 1.0), (3, 3), (False, False))
    field = np.arange(9.0).reshape(3, 3)
    r = vi.VIResult(grid, field, np.zeros((3, 3), np.int8), np.zeros((0, 3)), {})
    # field[i, j] = 3 i + j is bilinear in the grid coordinates (i, j) = 2 (x, y)
    assert r.value(np.array([0.25, 0.75])) == pytest.approx(3 * 0.5 + 1.5)
    assert r.value(np.array([-5.0, 7.0])) == pytest.approx(field[0, 2])       # clamped to the corner
    assert r.value(np.array([9.0, 0.5])) == pytest.approx(field[2, 1])        # clamped to the x edge


# --- artifacts ----------------------------------------------------------------------------------

def test_artifact_roundtrip_and_mismatches(tmp_path, car, car_vi):
    path = vi.save(car_vi, tmp_path / "vi_car.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["vi_car.npz"]      # no temp file left behind
    loaded = vi.load(path, car, GAMMA)
    np.testing.assert_array_equal(loaded.values, car_vi.values)
    np.testing.assert_array_equal(loaded.events, car_vi.events)
    for d in range(3):
        np.testing.assert_array_equal(loaded.axes[d], car_vi.axes[d])
    meta = loaded.metadata
    assert meta["task"] == "car" and meta["model_hash"] == car.model_hash and meta["gamma"] == GAMMA
    assert task_lib.loads(meta["task_toml"]).hash == car.hash
    assert meta["dt"] == car.dt and meta["vi_dt"] == car_vi.settings.dt and meta["mode"] == "boltzmann"
    assert meta["grid"]["size"] == [25, 25, 9] and "version" in meta and meta["converged"]
    assert loaded.settings == car_vi.settings

    with pytest.raises(ValueError, match="'gamma'"):
        vi.load(path, car, 0.99)
    changed = task_lib.load(_task_copy(tmp_path, "car", "goal = 1000.0", "goal = 999.0"))
    with pytest.raises(ValueError, match="'model_hash'"):
        vi.load(path, changed, GAMMA)
    with pytest.raises(ValueError, match="'model_hash'.*'car'"):
        vi.load(path, "quadrotor", GAMMA)
    with pytest.raises(ValueError, match="'model_hash'"):
        vi.greedy_policy(loaded, changed)
    vi.load(path, "car_v0", GAMMA)                 # the v0 car has the same reduced model and sets


def test_cli_writes_a_loadable_artifact(tmp_path, car):
    parser = argparse.ArgumentParser(prog="mbb-suite")
    vi.add_vi_parser(parser.add_subparsers(dest="command"))
    out = tmp_path / "car.npz"
    args = parser.parse_args(["vi", "--task", "car", "--grid", "21,21,8", "--gamma", "0.99", "--out", str(out),
                              "--quiet"])
    assert args.func is vi.run_vi
    assert vi.run_vi(args) == 0
    loaded = vi.load(out, car, 0.99)
    assert loaded.values.shape == (21, 21, 8) and loaded.metadata["converged"]
    with pytest.raises(SystemExit):
        parser.parse_args(["vi", "--task", "car", "--grid", "21,x,8"])


def test_six_dimensional_grid_runs(tmp_path):
    """A tiny quadrotor grid: all six axes, terminal nodes held, values bounded."""
    task = task_lib.load("trap_goal")
    r = vi.solve(task, gamma=0.99, grid_size=(5, 3, 11, 3, 5, 3), max_sweeps=4, progress=False)
    assert r.values.shape == (5, 3, 11, 3, 5, 3) and r.metadata["sweeps"] <= 4
    ev, v = r.events, r.values
    for code, key in ((vi.COLLISION, "collision"), (vi.TILT, "tilt"), (vi.TRAP, "trap")):
        assert (ev == code).any(), key
        np.testing.assert_array_equal(v[ev == code], task.rewards[key])
    free = ev == vi.NONE
    assert np.all(np.isfinite(v[free])) and np.all(v[free] >= -800) and np.all(v[free] <= 1000)
    policy = vi.greedy_policy(r, task)
    a = policy(np.array([0.0, 0.0, 4.0, 0.0, 0.0, 0.0] + [1.0] * 8, dtype=np.float32))
    assert a.shape == (2,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)


# --- the gate: V^M guides the MuJoCo car ----------------------------------------------------------

def test_greedy_policy_on_vm_reaches_the_goal_in_mujoco(car, car_vi):
    policy = vi.greedy_policy(car_vi, car)
    env = envs.make("car")
    events = []
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        for _ in range(car.max_steps):
            action = policy(obs)
            assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)
            obs, reward, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        events.append(info["event"])
    env.close()
    assert events.count("goal") >= 16, events


def test_progress_in_a_log_is_one_line_per_sweep(capsys):
    """Not a terminal (pytest's capture): no carriage-return stream, one plain line per sweep."""
    result = vi.solve("car", grid_size=(11, 11, 8), max_sweeps=5)
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = [line for line in err.splitlines() if line.startswith("vi car")]
    assert len(lines) == result.metadata["sweeps"] and lines[-1].split(": ")[1].startswith(f"{len(lines)}/5 sweeps")
