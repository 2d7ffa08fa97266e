"""Arena families (docs/design.md D12): the generator, the ids and splits, the acceptance by the VI, the
Gymnasium ids, V^M per arena, the CLI and the picture."""

import copy
import json
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from mbb_suite import cli
from mbb_suite.task import families
from mbb_suite.vi import arenas

# A dense family whose boxes wall the goal off now and then: arenas 6 and 8 have no path.
DENSE = """
name = "dense"
extends = "car"
[generator]
version = 1
boxes = [6, 10]
size = [1.0, 3.0]
region.low = [-4.9, -4.9]
region.high = [4.9, 4.9]
clearance_start = 0.3
clearance_goal = 0.3
clearance_boxes = 0.0
max_tries = 20
[vi]
block_size = 512
[vi.actions]
size = [5, 5]
"""


@pytest.fixture(scope="module")
def dense(tmp_path_factory):
    path = tmp_path_factory.mktemp("families") / "dense.toml"
    path.write_text(DENSE)
    return path


def test_ids_and_splits_are_disjoint_and_arenas_differ():
    fam = families.load_family("car_arenas")
    assert families.SPLITS["train"] == (0, 2**20) and families.SPLITS["test"][0] == 2**20
    assert families.split_of(2**20 - 1) == "train" and families.split_of(2**20) == "test"
    train = [families.arena(fam, i) for i in range(4)]
    test = [families.arena(fam, 2**20 + i) for i in range(4)]
    hashes = {t.hash for t in train + test}
    assert len(hashes) == 8 and len({t.model_hash for t in train + test}) == 8
    base = fam.base_task
    for t in train + test:
        assert 5 <= len(t.obstacles) <= 9
        assert t.obs_dim == base.obs_dim and t.goal.radius == base.goal.radius
        np.testing.assert_array_equal(t.start_low, base.start_low)
        for b in t.obstacles:
            assert np.all(b.low >= -4.4) and np.all(b.high <= 4.4)
            assert 0.5 - 1e-3 <= (b.high - b.low).min() and (b.high - b.low).max() <= 1.1 + 1e-3
    # a pure function of the id: drawn again (after other ids), the same boxes
    again = families.arena(fam, 2)
    assert again.hash == train[2].hash


@pytest.mark.parametrize("family, ids, hashseed", [("car_arenas", [0, 7, 2**20 + 3], "123"),
                                                   ("quadrotor_arenas", [0, 5, 2**20 + 2], "7")])
def test_the_same_id_is_the_same_arena_in_another_process(family, ids, hashseed):
    fam = families.load_family(family)
    here = [families.arena(fam, i).hash for i in ids]
    code = (f"from mbb_suite.task import families as F; f = F.load_family({family!r}); "
            f"print(' '.join(F.arena(f, i).hash for i in {ids}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONHASHSEED": hashseed})
    assert out.stdout.split() == here


def test_placement_rejection_and_bad_family_files(tmp_path):
    path = tmp_path / "full.toml"
    path.write_text(DENSE.replace("boxes = [6, 10]", "boxes = [40, 40]").replace("clearance_boxes = 0.0",
                                                                                "clearance_boxes = 0.5"))
    assert not families.layout(path, 0).placed
    with pytest.raises(ValueError, match="placement"):
        families.arena(path, 0)
    bad = tmp_path / "bad.toml"
    bad.write_text(DENSE.replace("clearance_start = 0.3", "clearance_start = 0.1"))
    with pytest.raises(families.TaskError, match="clearance_start"):
        families.load_family(bad)
    bad.write_text(DENSE.replace("max_tries = 20", "max_tries = 20\ncolour = 1"))
    with pytest.raises(families.TaskError, match="generator.colour"):
        families.load_family(bad)


def test_no_path_arenas_are_rejected_and_counted(dense):
    catalogue = arenas.Catalogue(dense, "train")
    ids = catalogue.ids(7)
    assert ids == [0, 1, 2, 3, 4, 5, 7]
    assert catalogue.rejections(7) == {"placement": 0, "no path": 1}
    for i in range(9):
        v = arenas.verdict(dense, i)
        assert v.accepted == (v.start_value > arenas.ACCEPT_ABOVE) == (i not in (6, 8))
    # walled off, yet above the collision value (-400): the VI lets a cut-off start wait forever
    assert -400 < arenas.verdict(dense, 6).start_value <= 0
    env = arenas.arena_env(dense, "train", n_arenas=3)
    with pytest.raises(ValueError, match="no path"):
        env.reset(options={"arena": 6})
    obs, info = env.reset(options={"arena": 7})
    assert info["arena"] == 7


@pytest.mark.parametrize("split", ["train", "test"])
def test_check_env(split):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make("MBB/CarArena-v1", split=split, n_arenas=2)
    check_env(env.unwrapped)
    sb3_check_env(env.unwrapped, warn=True)
    ids = env.unwrapped.catalogue.ids(2)
    assert ids[0] == families.SPLITS[split][0]
    seen = set()
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        assert info["arena"] in ids and env.observation_space.contains(obs)
        seen.add(info["arena"])
        obs2, info2 = env.reset(seed=seed)
        assert info2["arena"] == info["arena"] and np.array_equal(obs, obs2)
    assert seen == set(ids)
    obs, _, _, _, info = env.step(env.action_space.sample())
    assert info["arena"] == env.unwrapped.arena
    env.close()


def test_reset_options_pick_an_arena_and_a_state():
    env = gym.make("MBB/CarArena-v1", split="test", n_arenas=2)
    i = 2**20 + 1
    state = [-0.2, -3.3, 1.0]
    space = env.unwrapped.observation_space
    obs, info = env.reset(seed=0, options={"arena": i, "state": state})
    assert info["arena"] == i and env.unwrapped.task.name == f"car_arenas-{i}"
    np.testing.assert_allclose(obs[:3], state, atol=1e-6)
    # the rays see this arena's boxes: the same pose in another arena sees other ranges
    other, _ = env.reset(options={"arena": 2**20, "state": state})
    assert not np.allclose(obs[3:], other[3:])
    assert env.unwrapped.observation_space is space      # the base task's space, whatever the arena
    with pytest.raises(ValueError, match="not an id of the 'test' split"):
        env.reset(options={"arena": 3})
    obs, info = env.reset(seed=1)            # a refused reset leaves the env usable
    env.step(env.action_space.sample())
    copied = copy.deepcopy(env.unwrapped)
    assert copied.arena == env.unwrapped.arena
    a = np.array([0.3, -0.2], dtype=np.float32)
    for _ in range(5):
        o1, *_ = env.unwrapped.step(a)
        o2, *_ = copied.step(a)
        assert np.array_equal(o1, o2)


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def test_rss_stays_flat_over_1500_resets_across_arenas():
    env = gym.make("MBB/CarArena-v1", split="train", n_arenas=4).unwrapped
    switches = 0
    for k in range(1500):
        if k == 100:
            start = _rss_mb()
        before = env.arena
        env.reset(seed=k)
        env.step(np.zeros(2, dtype=np.float32))
        switches += env.arena != before
    growth = _rss_mb() - start
    print(f"RSS growth over 1,400 resets ({switches} arena switches): {growth:.1f} MB")
    assert switches > 900 and growth < 50


def test_arena_value_reads_the_arena_of_each_row():
    import torch

    from mbb_suite.value import ValueFunction
    from mbb_suite.value.arenas import ArenaValue

    vm = ArenaValue("car_arenas")
    assert isinstance(vm, ValueFunction)
    env = gym.make("MBB/CarArena-v1", split="train", n_arenas=2).unwrapped
    o0, _ = env.reset(options={"arena": 0})
    o1, _ = env.reset(options={"arena": 1})
    obs = np.stack([o0, o1, o0])
    want = [arenas.solve_arena(arenas.arena_task("car_arenas", i)).value(o[None, :3])[0] for i, o in
            ((0, o0), (1, o1), (0, o0))]
    # the rows' arenas from where the env returned them (the observation tags), or given
    np.testing.assert_allclose(vm.predict(obs), want)
    np.testing.assert_allclose(vm.predict(obs, arenas=[0, 1, 0]), want)
    np.testing.assert_allclose(vm(torch.as_tensor(obs)).squeeze(-1).numpy(), np.float32(want), rtol=1e-6)
    np.testing.assert_allclose(vm.predict(obs[:1], arenas=[1]),
                               arenas.solve_arena(arenas.arena_task("car_arenas", 1)).value(o0[None, :3]))
    with pytest.raises(ValueError, match="2 arena ids for a batch of 3"):
        vm.predict(obs, arenas=[0, 1])
    with pytest.raises(ValueError, match="row 1 of 2.*not returned by an arena env"):
        vm.predict(np.stack([o0, o0 + 0.01]))
    # an observation returned in two arenas (the same exact state, rays alike): ambiguous, refused
    from mbb_suite.envs.arenas import observation_tags

    odd = o0 + 0.5
    observation_tags("car_arenas").record(odd, 0)
    observation_tags("car_arenas").record(odd, 1)
    with pytest.raises(ValueError, match="returned in two different arenas"):
        vm.predict(odd[None])


def test_cli_json_reports_vi_seconds_and_greedy_success(capsys):
    assert cli.main(["arenas", "--family", "car_arenas", "--split", "test", "--n", "3", "--episodes", "1",
                     "--json", "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    rows, summary = report["arenas"], report["summary"]
    assert [r["id"] for r in rows] == [2**20, 2**20 + 1, 2**20 + 2]
    assert all(r["start_value"] > 0 and r["boxes"] >= 5 and len(r["hash"]) == 64 for r in rows)
    assert summary["rejections"] == {"placement": 0, "no path": 0}
    print(f"car VI seconds per arena: {[round(r['vi_seconds'], 3) for r in rows]} "
          f"(the first includes loading numba's kernels)")
    # `vi --family F --split S --n N` precomputes the same arenas (cached now: nothing solved again)
    assert cli.main(["vi", "--family", "car_arenas", "--split", "test", "--n", "3"]) == 0
    assert "3 arenas" in capsys.readouterr().out
    assert cli.main(["vi", "--family", "car_arenas", "--split", "test"]) == 2   # --n missing
    assert "--split and --n" in capsys.readouterr().err


@pytest.mark.slow
def test_greedy_vi_policy_reaches_the_goal_on_test_arenas(capsys):
    assert cli.main(["arenas", "--family", "car_arenas", "--split", "test", "--n", "20", "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)["summary"]
    with capsys.disabled():
        print(f"greedy VI success on 20 test arenas: {summary['greedy_success']:.0%}, VI "
              f"{summary['vi_seconds_median']:.2f} s median, {summary['vi_seconds_max']:.2f} s max (the first arena's "
              f"includes compiling numba's kernels into this session's cache)")
    assert summary["greedy_success"] >= 0.8


def test_render_draws_a_grid_of_arenas(tmp_path):
    out = tmp_path / "arenas.png"
    assert cli.main(["render", "--family", "car_arenas", "--split", "test", "--grid", "1x2", "--out", str(out),
                     "--width", "96"]) == 0
    import matplotlib.image

    image = matplotlib.image.imread(out)
    assert image.shape[0] > 100 and image.shape[1] > 150
