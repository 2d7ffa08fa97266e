"""Rerun recordings of episodes (mbb_suite.viz.rerun): written, read back, checked against a re-run."""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import mbb_suite  # noqa: F401  (registers the envs)
from mbb_suite import envs
from mbb_suite.envs import EVENTS
from mbb_suite.experiments import policies
from mbb_suite.viz import replay, rerun as viz

rr_chunk = pytest.importorskip("rerun.chunk")

POSITION_TOL = 1e-4   # the file stores float32


def read_rrd(path):
    """``static[entity] = {component: value}`` and ``temporal[entity] = [(step, {component: value}), ...]``."""
    reader = rr_chunk.RrdReader(path)
    assert len(reader.recordings()) == 1
    static, temporal = {}, defaultdict(list)
    for chunk in reader.stream():
        data = chunk.to_record_batch().to_pydict()
        components = [k for k in data if not k.startswith("rerun.") and k != viz.TIMELINE]
        if chunk.is_static:
            static.setdefault(chunk.entity_path, {}).update({k: data[k][-1] for k in components})
        else:
            assert chunk.timeline_names == [viz.TIMELINE], (chunk.entity_path, chunk.timeline_names)
            for i, step in enumerate(data[viz.TIMELINE]):
                temporal[chunk.entity_path].append((step, {k: data[k][i] for k in components}))
    for rows in temporal.values():
        rows.sort(key=lambda row: row[0])
    return static, dict(temporal)


def reference_run(task_name, seed, episodes):
    """Re-run the episodes independently: what record_episodes must have recorded."""
    env = envs.make(task_name)
    policy = policies.random_policy(env, seed)
    runs = []
    for k in range(episodes):
        obs, info = env.reset(seed=seed + k)
        states, rewards, events, actions = [info["state"]], [], [], []
        origins, distances = [env.ray_origin()], [env.ray_distances()]
        while True:
            action = policy(obs)
            obs, reward, terminated, truncated, info = env.step(action)
            actions.append(action), rewards.append(reward), events.append(info["event"])
            states.append(info["state"]), origins.append(env.ray_origin()), distances.append(env.ray_distances())
            if terminated or truncated:
                break
        runs.append(dict(states=np.array(states), rewards=np.array(rewards), events=events, actions=np.array(actions),
                         origins=np.array(origins), distances=np.array(distances)))
    return env.task, runs


def ray_directions(task, state):
    """The documented ray fans, written out independently of the env."""
    if task.robot.plane == "xy":
        a = state[2] + task.ray_angles
        return np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    a = state[4] + task.ray_angles
    return np.stack([np.sin(a), np.zeros_like(a), np.cos(a)], axis=1)


def plane(task, points):
    points = np.asarray(points)
    return points[..., [0, 1]] if task.robot.plane == "xy" else points[..., [0, 2]]


def on_arena_surface(task, p, tol=1e-3):
    """Whether plane point ``p`` lies on an obstacle's boundary or on the inner face of a wall."""
    for box in task.obstacles:
        inside = np.all(p >= box.low - tol) and np.all(p <= box.high + tol)
        if inside and np.min(np.concatenate([np.abs(p - box.low), np.abs(p - box.high)])) <= tol:
            return True
    inside = np.all(p >= task.arena_low - tol) and np.all(p <= task.arena_high + tol)
    return bool(inside and np.min(np.concatenate([np.abs(p - task.arena_low), np.abs(p - task.arena_high)])) <= tol)


def check_static_arena(task, static):
    obstacles = static["/arena/obstacles"]
    assert len(obstacles["Boxes3D:centers"]) == len(task.obstacles)
    assert len(obstacles["Boxes3D:half_sizes"]) == len(task.obstacles)
    assert obstacles["Boxes3D:labels"] == [box.name for box in task.obstacles]
    centers, halves = np.array(obstacles["Boxes3D:centers"]), np.array(obstacles["Boxes3D:half_sizes"])
    for box, c, h in zip(task.obstacles, centers, halves):
        np.testing.assert_allclose(plane(task, c), 0.5 * (box.low + box.high), atol=POSITION_TOL)
        np.testing.assert_allclose(plane(task, h), 0.5 * (box.high - box.low), atol=POSITION_TOL)
    assert len(static["/arena/walls"]["Boxes3D:centers"]) == 4
    assert "/arena/goal" in static
    assert ("/arena/trap" in static) == (task.trap is not None)
    assert any(entity.startswith("/robot/body/") for entity in static)


def check_episode(task, temporal, run, offset, episode):
    """Frames ``offset .. offset + T`` hold episode ``episode`` as re-run independently in ``run``."""
    n = len(run["rewards"])
    frames = [(s, row) for s, row in temporal["/robot"] if offset <= s <= offset + n]
    assert [s for s, _ in frames] == list(range(offset, offset + n + 1))
    states = run["states"]
    translation = np.array([row["Transform3D:translation"][0] for _, row in frames])
    quaternion = np.array([row["Transform3D:quaternion"][0] for _, row in frames])
    np.testing.assert_allclose(plane(task, translation), task.position(states), atol=POSITION_TOL)
    off_axis = translation[:, 2] if task.robot.plane == "xy" else translation[:, 1]
    np.testing.assert_allclose(off_axis, 0.0, atol=POSITION_TOL)
    rotation = Rotation.from_quat(quaternion)   # scalar-last, as rerun stores it
    if task.robot.plane == "xy":   # body +x is the heading
        expected = np.stack([np.cos(states[:, 2]), np.sin(states[:, 2]), np.zeros(n + 1)], axis=1)
        np.testing.assert_allclose(rotation.apply([1.0, 0.0, 0.0]), expected, atol=1e-5)
    else:                          # body +z tilts toward +x for phi > 0
        expected = np.stack([np.sin(states[:, 4]), np.zeros(n + 1), np.cos(states[:, 4])], axis=1)
        np.testing.assert_allclose(rotation.apply([0.0, 0.0, 1.0]), expected, atol=1e-5)

    rays = [row for s, row in temporal["/rays"] if offset <= s <= offset + n]
    hits = [row for s, row in temporal["/rays/hits"] if offset <= s <= offset + n]
    assert len(rays) == len(hits) == n + 1
    for t in (0, n // 2, n):
        direction = ray_directions(task, states[t])
        ends = run["origins"][t] + run["distances"][t][:, None] * direction
        strips = np.array(rays[t]["LineStrips3D:strips"])
        assert strips.shape == (len(task.ray_angles), 2, 3)
        np.testing.assert_allclose(strips[:, 0], np.broadcast_to(run["origins"][t], (8, 3)), atol=POSITION_TOL)
        np.testing.assert_allclose(strips[:, 1], ends, atol=POSITION_TOL)
        hit = run["distances"][t] < task.max_range
        points = np.array(hits[t]["Points3D:positions"]).reshape(-1, 3)
        np.testing.assert_allclose(points, ends[hit], atol=POSITION_TOL)
        assert all(on_arena_surface(task, p) for p in plane(task, points)), (t, points)

    rewards = [(s, row) for s, row in temporal["/reward"] if offset <= s <= offset + n]
    assert [s for s, _ in rewards] == list(range(offset + 1, offset + n + 1))
    np.testing.assert_allclose([row["Scalars:scalars"][0] for _, row in rewards], run["rewards"])
    codes = [row["Scalars:scalars"][0] for s, row in temporal["/event"] if offset <= s <= offset + n]
    assert codes == [float(EVENTS.index(e)) for e in run["events"]]
    assert codes[-1] != 0 and all(c == 0 for c in codes[:-1])
    actions = [row["Scalars:scalars"] for s, row in temporal["/action"] if offset <= s <= offset + n]
    np.testing.assert_allclose(actions, run["actions"], atol=1e-6)
    assert {row["Scalars:scalars"][0] for s, row in temporal["/episode"] if offset <= s <= offset + n} == {episode}
    log = [(s, row["TextLog:text"][0]) for s, row in temporal["/events"] if offset <= s <= offset + n]
    assert len(log) == 1 and log[0][0] == offset + n and run["events"][-1] in log[0][1]


def test_car_episode_round_trip(tmp_path):
    out = tmp_path / "nested" / "dir" / "car.rrd"
    summary = viz.record_episodes("car", "random", episodes=1, out=out, seed=0)
    task, (run,) = reference_run("car", seed=0, episodes=1)
    n = len(run["rewards"])

    assert summary["path"] == str(out) and out.is_file()
    assert sorted(p.name for p in out.parent.iterdir()) == ["car.rrd"]   # no temporary file left
    assert summary["episodes"] == 1 and summary["steps"] == [n] and summary["total_steps"] == n
    assert summary["frames"] == n + 1
    assert summary["events"] == [run["events"][-1]]
    assert summary["returns"] == [pytest.approx(float(run["rewards"].sum()))]

    static, temporal = read_rrd(out)
    check_static_arena(task, static)
    assert len(task.obstacles) == 6
    for entity in ("/robot", "/rays", "/rays/hits", "/reward", "/event", "/action", "/episode", "/trajectory",
                   "/events"):
        assert entity in temporal, entity
    assert "/mpc/predicted" not in temporal
    assert len(temporal["/robot"]) == n + 1          # the reset frame and one frame per step
    assert len(temporal["/reward"]) == n == summary["total_steps"]
    check_episode(task, temporal, run, offset=0, episode=0)
    path = np.array(temporal["/trajectory"][0][1]["LineStrips3D:strips"][0])
    np.testing.assert_allclose(plane(task, path), task.position(run["states"]), atol=POSITION_TOL)


def test_quadrotor_two_episodes_with_predicted_paths(tmp_path):
    task, runs = reference_run("quadrotor", seed=5, episodes=2)
    lengths = [len(run["rewards"]) for run in runs]
    rng = np.random.default_rng(0)
    predicted = [rng.uniform(0.0, 5.0, size=(n, 4, 3)) for n in lengths]
    out = tmp_path / "quad.rrd"
    summary = viz.record_episodes("quadrotor", "random", episodes=2, out=out, seed=5, predicted_paths=predicted)

    assert summary["steps"] == lengths and summary["seeds"] == [5, 6]
    assert summary["events"] == [run["events"][-1] for run in runs]
    assert summary["frames"] == sum(lengths) + 2
    static, temporal = read_rrd(out)
    check_static_arena(task, static)
    # One global step timeline: episode 1 starts right after episode 0's last frame.
    assert [s for s, _ in temporal["/robot"]] == list(range(summary["frames"]))
    assert len(temporal["/reward"]) == sum(lengths)
    offset = 0
    for k, run in enumerate(runs):
        check_episode(task, temporal, run, offset=offset, episode=k)
        rows = [(s, row) for s, row in temporal["/mpc/predicted"] if offset <= s <= offset + lengths[k]]
        assert [s for s, _ in rows] == list(range(offset, offset + lengths[k]))
        np.testing.assert_allclose([row["LineStrips3D:strips"][0] for _, row in rows], predicted[k], atol=1e-5)
        offset += lengths[k] + 1
    assert len(temporal["/trajectory"]) == 2


def test_replay_cli(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="mbb-suite")
    replay.add_replay_parser(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "runs" / "trap_goal.rrd"
    args = parser.parse_args(["replay", "--task", "trap_goal", "--policy", "random", "--episodes", "2",
                              "--seed", "3", "--out", str(out)])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert f"rerun {out}" in printed and out.is_file()
    task, runs = reference_run("trap_goal", seed=3, episodes=2)
    static, temporal = read_rrd(out)
    check_static_arena(task, static)
    assert len(temporal["/robot"]) == sum(len(run["rewards"]) + 1 for run in runs)
    with pytest.raises(SystemExit):
        parser.parse_args(["replay", "--task", "car", "--episodes", "0"])
    bad = parser.parse_args(["replay", "--task", "car", "--policy", "no_such_policy", "--out", str(tmp_path / "x.rrd")])
    with pytest.raises(ValueError, match="unknown policy 'no_such_policy'"):
        bad.func(bad)
    capsys.readouterr()


def test_random_policy_is_seeded():
    env = envs.make("car")
    obs, _ = env.reset(seed=0)
    a, b, c = (policies.random_policy(env, s) for s in (1, 1, 2))
    first, second, other = (np.array([p(obs) for _ in range(5)]) for p in (a, b, c))
    np.testing.assert_array_equal(first, second)
    assert not np.allclose(first, other)
    assert first.shape == (5, 2) and np.all(np.abs(first) <= 1.0)
    assert "random" in policies.FACTORIES


def test_failures_leave_no_file(tmp_path, monkeypatch):
    out = tmp_path / "car.rrd"
    out.write_bytes(b"previous")
    with pytest.raises(ValueError, match="unknown policy"):
        viz.record_episodes("car", "no_such_policy", 1, out)
    with pytest.raises(ValueError, match="one entry per episode"):
        viz.record_episodes("quadrotor", "random", 1, out, predicted_paths=[None, None])
    with pytest.raises(ValueError, match=r"\(N, K, 3\)"):
        viz.record_episodes("quadrotor", "random", 1, out, predicted_paths=[np.zeros((3, 3))])

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(viz, "_log_episode", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        viz.record_episodes("quadrotor", "random", 1, out)
    # A failed write neither clobbers the old file nor leaves its temporary file behind.
    assert out.read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir()] == ["car.rrd"]


def test_rays_out_of_range_have_no_hit_point(tmp_path):
    # A short-range copy of Trap-Goal: most rays see nothing, and those must not get hit points.
    from mbb_suite.paths import TASKS

    text = (TASKS / "trap_goal.toml").read_text()
    assert "max_range = 30.0" in text
    task_file = tmp_path / "short_range.toml"
    task_file.write_text(text.replace("max_range = 30.0", "max_range = 2.5"))
    out = tmp_path / "short.rrd"
    summary = viz.record_episodes(task_file, "random", episodes=1, out=out, seed=1)
    task, (run,) = reference_run(task_file, seed=1, episodes=1)
    assert summary["steps"] == [len(run["rewards"])]
    static, temporal = read_rrd(out)
    counts = [len(row["Points3D:positions"]) for _, row in temporal["/rays/hits"]]
    assert counts == list((run["distances"] < task.max_range).sum(axis=1))
    assert min(counts) < len(task.ray_angles)
    check_episode(task, temporal, run, offset=0, episode=0)


class _Planner:
    """A planning policy: drives straight and exposes a (shrinking) plan, like the MPC expert."""

    def __init__(self):
        self.predicted_states, self.calls = None, 0

    def reset(self):
        self.calls = 0

    def __call__(self, obs):
        k = max(2, 6 - self.calls)            # plans shrink, so the recorder must pad them
        x, y, theta = obs[:3]
        self.predicted_states = np.array([[x + 0.1 * i, y + 0.05 * i, theta] for i in range(k)])
        self.calls += 1
        return np.array([0.5, 0.0], dtype=np.float32)


def test_planning_policy_plans_are_drawn(tmp_path):
    planner = _Planner()
    out = tmp_path / "plan.rrd"
    summary = viz.record_episodes("car", planner, episodes=1, out=out, seed=0)
    _, temporal = read_rrd(out)
    rows = temporal["/mpc/predicted"]
    assert [s for s, _ in rows] == list(range(summary["steps"][0]))
    first = np.asarray(rows[0][1]["LineStrips3D:strips"][0])
    assert first.shape == (6, 3)
    last = np.asarray(rows[-1][1]["LineStrips3D:strips"][0])
    np.testing.assert_allclose(last[1], last[-1], atol=1e-6)        # padded with its last point
    np.testing.assert_allclose(last[1, :2] - last[0, :2], [0.1, 0.05], atol=1e-4)
