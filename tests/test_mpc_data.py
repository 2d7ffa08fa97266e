"""The MPC value dataset (``mbb-suite mpc``, docs/methods.md): labels, free-space starts, the
process-pool generator (shapes, rendered rays, recorded failures) and resume after an interruption."""

import json

import numpy as np
import pytest

from mbb_suite import envs
from mbb_suite import task as task_lib
from mbb_suite.mpc import data
from mbb_suite.mpc.config import MPCConfig
from mbb_suite.mpc.solver import box_distance, obstacle_boxes
from mbb_suite.value.fit import mpc_dataset

GAMMA = 0.998


def _reference_return(rewards, terminal, gamma):
    """Independent: truncate after the first terminal state, then V_j = sum_k gamma^k r_{j+k}."""
    rewards, terminal = np.asarray(rewards, float), np.asarray(terminal, bool)
    end = int(np.flatnonzero(terminal)[0]) + 1 if terminal.any() else len(rewards)
    r = rewards[:end]
    return np.array([sum(gamma ** k * r[j + k] for k in range(end - j)) for j in range(end)])


# --- labels ---------------------------------------------------------------------------------------
def test_events_follow_d5_priority():
    quad = task_lib.load("quadrotor")
    s = np.zeros((4, 6))
    s[:, [0, 2]] = [[4.0, 9.0], [4.8, 9.0], [4.0, 9.0], [0.0, 6.0]]
    s[2, 4] = 1.45                                # tilted inside the goal box -> tilt
    s[1, 4] = 1.45                                # in the goal box, tilted and outside the shrunk arena -> collision
    assert data.state_events(quad, s).tolist() == ["goal", "collision", "tilt", "none"]
    car = task_lib.load("car")
    cs = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.55, 0.0, 0.0], [4.8, 0.0, 0.0], [3.5, 3.5, 1.92],
                   [3.5, 3.5, 0.0]])
    # cube1 is [-0.35, 0.35]^2, robot radius 0.177: x = 0.5 overlaps, 0.55 is clear.
    assert data.state_events(car, cs).tolist() == ["collision", "collision", "none", "collision", "goal", "none"]


@pytest.mark.parametrize("end_state, end_reward", [([3.5, 3.5, 1.92], 1000.0), ([0.0, 0.0, 0.0], -400.0)])
def test_labels_equal_discounted_return_truncated_at_terminal(end_state, end_reward):
    car = task_lib.load("car")
    free = [[-3.0, -4.0, 0.0], [-2.0, -3.0, 1.0], [1.0, -1.0, 0.5], [2.5, 2.0, 1.0]]
    after = [[3.0, 2.0, 0.0], [0.0, 0.0, 0.0], [3.5, 3.5, 1.92]]     # past the terminal state: cut off
    states = np.array(free + [end_state] + after)
    labels, events = data.label_trajectory(car, states, GAMMA)
    rewards = [0, 0, 0, 0, end_reward, 0, -400, 1000]
    terminal = [False] * 4 + [True, False, True, True]
    want = _reference_return(rewards, terminal, GAMMA)
    assert len(labels) == 5 and events.tolist() == ["none"] * 4 + [data.state_events(car, states[4:5])[0]]
    np.testing.assert_allclose(labels, want, rtol=1e-12)
    np.testing.assert_allclose(labels[0], GAMMA ** 4 * end_reward)


def test_labels_without_terminal_are_zero_and_start_terminal_is_one_row():
    car = task_lib.load("car")
    labels, events = data.label_trajectory(car, np.array([[-3.0, -4.0, 0.0], [-2.0, -3.0, 1.0]]), GAMMA)
    np.testing.assert_array_equal(labels, [0.0, 0.0])
    labels, events = data.label_trajectory(car, np.array([[0.0, 0.0, 0.0], [-2.0, -3.0, 1.0]]), GAMMA)
    np.testing.assert_array_equal(labels, [-400.0])
    assert events.tolist() == ["collision"]


def test_free_starts_are_mpc_feasible_nonterminal_and_seeded():
    for name in ("car", "quadrotor"):
        t = task_lib.load(name).reduced()             # starts are free in the reduced model's world
        cfg = MPCConfig.from_task(t)
        s = data.sample_starts(t, 300, 5)
        np.testing.assert_array_equal(s, data.sample_starts(t, 300, 5))
        assert (data.state_events(t, s) == "none").all()
        assert (box_distance(t.position(s), obstacle_boxes(t, cfg)) >= cfg.d_min).all()
        low, high = data._sampling_box(t, cfg)
        assert (s >= low).all() and (s <= high).all()
    car = task_lib.load("car")
    s = data.sample_starts(car, 300, 5)
    assert s[:, 0].max() - s[:, 0].min() > 8 and s[:, 2].max() - s[:, 2].min() > 5   # the whole arena
    start = data.sample_starts(car, 10, 5, region="start")
    assert (start >= car.start_low).all() and (start <= car.start_high).all()


# --- the generator --------------------------------------------------------------------------------
# 3 starts in the env's start box that problem (15) solves (H = 80 steps of 0.05 s reach only ~8 m, so
# far free starts -- even some of the start box facing away -- are infeasible and slow), plus one
# 0.2 m from cube1: clear of it by the robot radius 0.177 but closer than the MPC's d_min = 0.277, so
# problem (15) is infeasible there.
FEASIBLE = [[-0.6, -3.27, 1.89], [-0.1, -3.4, 1.6], [0.06, -3.1, 1.6]]
BAND = [0.55, 0.0, 1.0]


def _starts():
    return np.array(FEASIBLE + [BAND])


def _load(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_dataset_shapes_rays_failures_and_resume(tmp_path, monkeypatch):
    starts = _starts()
    full = data.generate("car", tmp_path / "full" / "car.npz", starts=starts, gamma=GAMMA, workers=2,
                         chunk_size=2, progress=False)
    assert full is not None and not (tmp_path / "full" / "car.npz.parts").exists()
    d = _load(full)
    meta = json.loads(str(d["metadata"]))
    H = 80
    assert d["states"].shape == (4, H + 1, 3) and d["actions"].shape == (4, H, 2)
    assert d["statuses"].shape == d["success"].shape == d["events"].shape == (4,)
    R = len(d["labels"])
    assert d["observations"].shape == (R, 11) and d["trajectory"].shape == d["step"].shape == (R,)
    np.testing.assert_array_equal(d["starts"], starts)
    np.testing.assert_allclose(d["states"][:3, 0], starts[:3], atol=1e-9)   # s_0 = s_initial when solved

    # The band start fails, with IPOPT's status, and its rows are left out (feasible-only default).
    assert not d["success"][3] and d["statuses"][3] not in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert d["success"][:3].all() and (d["events"][:3] == "goal").all()
    assert meta["counts"]["failed_by_status"] == {str(d["statuses"][3]): 1}
    assert meta["counts"]["solved"] == 3 and meta["feasible_only"] is True
    assert set(d["trajectory"].tolist()) == {0, 1, 2} and d["included"].tolist() == [True, True, True, False]
    for key in ("task", "value_hash", "model_hash", "task_toml", "gamma", "dt", "horizon", "n", "seed", "solver",
                "counts", "version"):
        assert key in meta
    assert meta["source"] == "mpc" and meta["gamma"] == GAMMA and meta["horizon"] == H

    # Rows: states[trajectory, step], labels as label_trajectory, rays as env.reset renders them.
    for i in range(3):
        rows = d["trajectory"] == i
        labels, _ = data.label_trajectory("car", d["states"][i], GAMMA)
        assert rows.sum() + (d["dropped_trajectory"] == i).sum() == len(labels) == d["lengths"][i]
        np.testing.assert_allclose(d["labels"][rows], labels[d["step"][rows]])
        assert d["labels"][rows][-1] == 1000.0 and d["labels"][rows][0] > 0
    np.testing.assert_allclose(d["observations"][:, :3], d["states"][d["trajectory"], d["step"]], rtol=1e-6)
    env = envs.make("car")
    for row in (0, R // 2, R - 1):
        obs, _ = env.reset(options={"state": d["states"][d["trajectory"][row], d["step"][row]]})
        np.testing.assert_array_equal(d["observations"][row], obs)
    obs, labels, meta2 = mpc_dataset(full, "car", GAMMA)            # the `mbb-suite fit --source mpc` contract
    assert len(obs) == len(labels) == R and meta2["task"] == "car"

    # Interrupted after one chunk, then resumed (other settings refused): identical to the full run.
    out = tmp_path / "resumed" / "car.npz"
    assert data.generate("car", out, starts=starts, gamma=GAMMA, workers=2, chunk_size=2,
                         progress=False, max_chunks=1) is None
    assert not out.exists() and len(list((tmp_path / "resumed" / "car.npz.parts").glob("chunk_*.npz"))) == 1
    with pytest.raises(ValueError, match="gamma"):
        data.generate("car", out, starts=starts, gamma=0.99, workers=2, chunk_size=2, progress=False)
    calls = []
    real = data._solve_chunk
    monkeypatch.setattr(data, "_solve_chunk", lambda index, s, g: calls.append(index.tolist()) or real(index, s, g))
    assert data.generate("car", out, starts=starts, gamma=GAMMA, workers=1, chunk_size=2, progress=False) == out
    assert calls == [[2, 3]]                                          # only the unfinished chunk
    r = _load(out)
    assert r.keys() == d.keys()
    for key in d:
        if key in ("metadata", "solve_times"):                        # run info, wall-clock
            continue
        np.testing.assert_array_equal(r[key], d[key], err_msg=key)
    m = json.loads(str(r["metadata"]))
    for key in ("counts", "solver", "gamma", "value_hash", "n", "horizon"):
        assert m[key] == meta[key], key


def test_infeasible_trajectories_kept_with_no_feasible_only(tmp_path):
    out = data.generate("car", tmp_path / "band.npz", starts=np.array([BAND]), gamma=GAMMA, workers=1,
                        feasible_only=False, progress=False)
    d = _load(out)
    meta = json.loads(str(d["metadata"]))
    assert not d["success"][0] and d["included"][0] and meta["feasible_only"] is False
    assert meta["counts"]["trajectories_included"] == 1
    assert meta["counts"]["rows"] + meta["counts"]["rays_dropped"] == d["lengths"][0] == meta["counts"]["rows_labelled"]
    labels, _ = data.label_trajectory("car", d["states"][0], GAMMA)
    np.testing.assert_allclose(d["labels"], labels[d["step"]])


def test_labels_use_the_reduced_models_collision_geometry():
    """The v1 quadrotor is 0.46 m wide, the appendix frame 0.36 m: the MPC's S~ allows |x| <= 4.54, and
    its labels must not call those states collisions."""
    quad = task_lib.load("quadrotor")
    state = np.array([[4.5, 0.0, 3.0, 0.0, 0.0, 0.0]])
    assert data.state_events(quad, state).tolist() == ["none"]
    assert data.state_events(quad, np.array([[4.6, 0.0, 3.0, 0.0, 0.0, 0.0]])).tolist() == ["collision"]
