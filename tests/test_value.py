"""V^M behind one interface: grid and MLP forms, metadata checks, the shipped car artifact's quality."""

import numpy as np
import pytest
import torch

from mbb_suite import task as task_lib, value, vi
from mbb_suite.paths import TASKS, data_dir
from mbb_suite.value.fit import vi_dataset

VI_CAR = data_dir("baselines") / "vi_car.npz"
VM_CAR = data_dir("baselines") / "vm_vi_car.pt"


def test_grid_value_interpolates_the_vi_solution_and_ignores_rays():
    vm = value.load(VI_CAR, task="car", gamma=0.998)
    result = vi.load(VI_CAR, "car", 0.998)
    rng = np.random.default_rng(0)
    obs = np.concatenate([rng.uniform([-4, -4, -np.pi], [4, 4, np.pi], (64, 3)), rng.uniform(0, 10, (64, 8))], 1)
    np.testing.assert_allclose(vm.predict(obs), result.value(obs[:, :3]), rtol=1e-5, atol=1e-3)
    other = obs.copy()
    other[:, 3:] = 0.5
    np.testing.assert_array_equal(vm.predict(obs), vm.predict(other))
    assert vm(torch.zeros(5, 11)).shape == (5, 1) and vm.metadata["form"] == "grid"


def test_shipped_mlp_vm_generalises_to_fresh_states():
    """The D7(b) gate on the shipped artifact: R^2 >= 0.9 on states it never saw (new seed),
    their rays rendered in MuJoCo now, labelled by the VI solution."""
    vm = value.load(VM_CAR, task="car", gamma=0.998)
    obs, labels, _ = vi_dataset(VI_CAR, "car", 4000, seed=12345, gamma=0.998, progress=False)
    pred = vm.predict(obs)
    r2 = 1 - np.mean((pred - labels) ** 2) / np.var(labels)
    assert r2 >= 0.9, r2
    assert vm.metadata["fit"]["test_r2"] >= 0.9 and vm.metadata["source"] == "vi"


def test_metadata_mismatch_names_the_field(tmp_path):
    with pytest.raises(ValueError, match="field 'value_hash'.*built for task 'car'"):
        value.load(VM_CAR, task="quadrotor")
    with pytest.raises(ValueError, match="field 'gamma'"):
        value.load(VM_CAR, task="car", gamma=0.99)
    with pytest.raises(ValueError, match="field 'gamma'"):
        value.load(VI_CAR, task="car", gamma=0.99)
    changed = tmp_path / "car.toml"
    changed.write_text((TASKS / "car.toml").read_text().replace("goal = 1000.0", "goal = 900.0"))
    with pytest.raises(ValueError, match="field 'value_hash'"):
        value.load(VM_CAR, task=task_lib.load(changed))
    with pytest.raises(ValueError, match="field 'model_hash'"):
        value.load(VI_CAR, task=task_lib.load(changed))
    with pytest.raises(FileNotFoundError, match="mbb-suite vi"):
        value.load(tmp_path / "missing.pt")
    junk = tmp_path / "junk.json"
    junk.write_text("{}")
    with pytest.raises(ValueError, match="unknown V\\^M artifact type"):
        value.load(junk)


def test_solver_tables_do_not_change_the_task_hash(tmp_path):
    changed = tmp_path / "car.toml"
    changed.write_text((TASKS / "car.toml").read_text().replace("tolerance = 0.5", "tolerance = 0.25"))
    assert task_lib.load(changed).hash == task_lib.load("car").hash
    assert task_lib.load(changed).extra["vi"]["tolerance"] == 0.25


def test_fit_recovers_a_smooth_function_and_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (3000, 11)).astype(np.float32)
    labels = 300 * np.sin(2 * obs[:, 0]) + 200 * obs[:, 1] * obs[:, 2] + 50 * obs[:, 5]
    model, metrics = value.fit_mlp(obs, labels, epochs=60, progress=False)
    assert metrics["test_r2"] > 0.97 and metrics["n_test"] == 600
    car = task_lib.load("car")
    meta = {"task": "car", "value_hash": car.value_hash, "task_toml": car.source, "gamma": 0.998, "dt": 0.05,
            "source": "vi"}
    path = value.save_mlp(tmp_path / "vm.pt", model, meta)
    loaded = value.load(path, task="car", gamma=0.998)
    np.testing.assert_allclose(loaded.predict(obs[:50]), model.predict(obs[:50]), rtol=1e-6)
    with pytest.raises(TypeError, match=r"\.predict\(obs\)"):
        loaded(obs[:5])                                        # numpy in: says what to pass
    with pytest.raises(ValueError, match="needs 'source'"):
        value.save_mlp(tmp_path / "bad.pt", model, {k: v for k, v in meta.items() if k != "source"})


def test_fit_rejects_bad_data():
    with pytest.raises(ValueError, match="finite"):
        value.fit_mlp(np.full((10, 3), np.nan), np.zeros(10), epochs=1, progress=False)
    with pytest.raises(ValueError, match="labels"):
        value.fit_mlp(np.zeros((10, 3)), np.zeros(9), epochs=1, progress=False)


def test_rendered_observations_match_the_env():
    states = value.sample_free_states("car", np.array([-4.5, -4.5, -3.0]), np.array([4.5, 4.5, 3.0]), 50, seed=3)
    t = task_lib.load("car")
    assert not t.in_obstacle(t.position(states), margin=t.params["radius"]).any()
    obs, kept = value.render_observations("car", states, progress=False)
    from mbb_suite import envs

    env = envs.make("car")
    for i in (0, 17, 49):
        if i in kept:
            expected, _ = env.reset(options={"state": states[i]})
            np.testing.assert_array_equal(obs[list(kept).index(i)], expected)


class _Scaled(value.ValueFunction):
    """``scale * base + offset``: a candidate whose ordering of states is known exactly."""

    def __init__(self, base, scale, offset=0.0):
        super().__init__()
        self.base, self.scale, self.offset, self.metadata = base, scale, offset, {}

    def forward(self, obs):
        return self.scale * self.base(obs) + self.offset


def test_successor_ranking_sees_order_not_scale():
    grid = value.load(VI_CAR, task="car", gamma=0.998)
    task = task_lib.load("car")
    states = value.sample_free_states(task, np.array([-3.0, -3.0, -np.pi]), np.array([3.0, 3.0, np.pi]), 6, seed=0)
    same = value.successor_ranking(_Scaled(grid, 3.0, offset=-50.0), grid, task, states, action_levels=3, steps=3)
    assert same["spearman_median"] == pytest.approx(1.0) and same["best_action_agreement"] == 1.0
    assert same["spread_ratio"] == pytest.approx(3.0, rel=1e-4) and same["states"] == 6
    flipped = value.successor_ranking(_Scaled(grid, -1.0), grid, task, states, action_levels=3, steps=3)
    assert flipped["spearman_median"] == pytest.approx(-1.0) and flipped["best_action_agreement"] == 0.0
    with pytest.raises(ValueError, match="action_levels"):
        value.successor_ranking(grid, grid, task, states, action_levels=1)


def test_artifacts_load_alone_for_any_variant_that_keeps_the_value_hash(tmp_path):
    """An artifact records its resolved task: ``value.load(path)`` needs nothing else, and it is
    valid for every variant that changes only the full system (v0 car, a heavier quadrotor)."""
    for path in sorted(data_dir("baselines").glob("vm_*.pt")) + [VI_CAR]:
        vm = value.load(path)
        assert vm.task.value_hash == vm.metadata["value_hash"], path
    vm = value.load(VM_CAR, task="car_v0", gamma=0.998)
    assert vm.task.name == "car"
    custom = task_lib.load("car", ["robot.base=wheels", "timing.max_steps=200"])
    value.load(VM_CAR, task=custom)
    value.load(VI_CAR, task=custom)
    # an artifact fit on a variant loads back without task= and knows its variant
    obs = np.random.default_rng(0).uniform(-1, 1, (500, 11)).astype(np.float32)
    model, _ = value.fit_mlp(obs, obs[:, 0] * 100, epochs=2, progress=False)
    moved = task_lib.load("car", ["obstacles[0].low=[-0.5, -0.5]"])
    path = value.save_mlp(tmp_path / "vm.pt", model, {"task": moved.name, "value_hash": moved.value_hash,
                                                      "task_toml": moved.source, "gamma": 0.998, "dt": 0.05,
                                                      "source": "vi"})
    assert value.load(path).task.obstacles[0].low.tolist() == [-0.5, -0.5]
    with pytest.raises(ValueError, match="'value_hash'"):
        value.load(path, task="car")
