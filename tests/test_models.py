"""Reduced models: one implementation for numpy and CasADi, and how close MuJoCo is to them."""

import casadi as ca
import numpy as np
import pytest

from mbb_suite import task as task_lib
from mbb_suite import envs, models


def test_numpy_and_casadi_agree():
    rng = np.random.default_rng(0)
    for name, dim in (("car", 3), ("quadrotor", 6)):
        model = models.from_task(name)
        s_sym, a_sym = ca.SX.sym("s", dim), ca.SX.sym("a", 2)
        f = ca.Function("f", [s_sym, a_sym], [model(s_sym, a_sym), models.rk4_step(model, s_sym, a_sym, 0.05)])
        for _ in range(5):
            s, a = rng.normal(size=dim), rng.uniform(5, 11, 2)
            rhs, nxt = (np.array(v).ravel() for v in f(s, a))
            np.testing.assert_allclose(rhs, model(s, a), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(nxt, models.rk4_step(model, s, a, 0.05), rtol=1e-12, atol=1e-12)


def test_batched_numpy_matches_rowwise():
    model = models.from_task("quadrotor")
    rng = np.random.default_rng(1)
    s, a = rng.normal(size=(4, 3, 6)), rng.uniform(5, 11, (4, 3, 2))
    batched = models.euler_step(model, s, a, 0.05)
    assert batched.shape == (4, 3, 6)
    np.testing.assert_allclose(batched[2, 1], models.euler_step(model, s[2, 1], a[2, 1], 0.05))


def test_dubins_rk4_matches_the_exact_arc():
    model, v, w, t = models.DubinsCar(), 1.5, 0.8, 1.0
    s = np.array([0.3, -0.2, 0.4])
    for _ in range(20):
        s = models.rk4_step(model, s, np.array([v, w]), t / 20)
    th0 = 0.4
    exact = [0.3 + v / w * (np.sin(th0 + w * t) - np.sin(th0)), -0.2 - v / w * (np.cos(th0 + w * t) - np.cos(th0)),
             th0 + w * t]
    np.testing.assert_allclose(s, exact, atol=1e-7)


def test_quadrotor_hovers_at_half_weight_per_motor():
    quad = models.from_task("quadrotor")
    hover = 0.5 * quad.mass * quad.gravity
    np.testing.assert_allclose(quad(np.array([1.0, 0, 2.0, 0, 0, 0]), np.array([hover, hover])), 0, atol=1e-12)
    # F1 > F2 pitches toward +x (positive phi) and pushes +x once tilted.
    rhs = quad(np.array([0, 0, 2.0, 0, 0.2, 0]), np.array([hover + 1, hover - 1]))
    assert rhs[5] > 0 and rhs[1] > 0


def _open_loop_error(task_name, start, actions):
    env, model = envs.make(task_name), models.from_task(task_name)
    t = env.task
    env.reset(options={"state": start})
    s = np.array(start, dtype=float)
    for a in actions:
        physical = t.action_low + 0.5 * (a + 1) * (t.action_high - t.action_low)
        for _ in range(t.frame_skip):
            s = models.rk4_step(model, s, physical, t.physics_timestep)
        _, _, terminated, _, info = env.step(a)
        assert not terminated, f"open-loop test left the free space: {info}"
    return np.linalg.norm(t.position(info["state"]) - t.position(s))


def test_mujoco_quadrotor_tracks_eq10_tightly():
    """The v0 quadrotor MJCF implements Eq. (10) with the appendix parameters (the v0 full system is
    the reduced model): 1 s of random thrusts drifts < 2 cm from the model."""
    rng = np.random.default_rng(0)
    errors = []
    for start in ([0.0, 0.5, 3.0, 0.2, 0.1, 0.0], [-3.0, 0.0, 7.0, 0.0, -0.2, 0.3], [2.0, -0.5, 3.0, 0.0, 0.0, 0.0]):
        actions = rng.uniform(-0.6, 0.6, (20, 2))
        errors.append(_open_loop_error("quadrotor_v0", start, actions))
    assert max(errors) < 0.02, errors


def test_mujoco_car_stays_near_the_dubins_model():
    """The wheeled v0 car lags its commands (torque-limited wheels, tyre slip), so the bound is looser:
    after 1 s of piecewise-constant random (v, omega) commands the position error is below 0.5 m,
    0.3 m on average (measured: mean 0.20 m, max 0.37 m over 24 sequences)."""
    rng = np.random.default_rng(0)
    starts = [[-3.5, -3.5, 0.8], [-1.0, -1.0, 0.0], [-3.0, 3.0, -1.0], [3.0, -3.0, 2.0]]
    errors = [_open_loop_error("car_v0", starts[k % 4], np.repeat(rng.uniform(-1, 1, (4, 2)), 5, axis=0))
              for k in range(12)]
    assert max(errors) < 0.5 and np.mean(errors) < 0.3, errors
    # ... and it is a real approximation, not a copy: some error remains.
    assert np.mean(errors) > 0.01


def test_models_read_task_parameters(tmp_path):
    from mbb_suite.paths import TASKS

    text = (TASKS / "quadrotor.toml").read_text().replace("mass = 1.52 ", "mass = 2.5 ")
    path = tmp_path / "heavy.toml"
    path.write_text(text)
    assert models.from_task(str(path)).mass == 1.25                 # the reduced model keeps [model]
    assert models.from_task(str(path), matched=True).mass == 2.5    # the matched one follows [robot]
    assert envs.make(str(path)).model.body_mass[1] == pytest.approx(2.5)
    assert models.from_task(task_lib.load("quadrotor", ["model.mass=1.4"])).mass == 1.4
