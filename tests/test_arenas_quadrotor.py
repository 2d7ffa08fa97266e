"""The quadrotor arena family (docs/design.md D12, docs/tasks.md "Arena families"): ``MBB/QuadrotorArena-v1``,
its generator, splits, acceptance by the VI and V^M cache.

Kept cheap (a few seconds of CPU): the shipped family's VI grid takes tens of seconds per arena, so the
tests that need a VI run on a coarse copy of the shipped family file with a 7 x 3 x 7 x 3 x 5 x 5 grid and 3 x 3
actions. It keeps the shipped family's name and generator, so its arena ``i`` has the same boxes as the
shipped family's (only its V^M, and so perhaps its verdict, differs); ``gym.make`` takes it through the
id's ``family`` keyword. The greedy VI policy's success on the shipped grid is the slow test at the end.
"""

import json
import os

import gymnasium as gym
import numpy as np
import pytest

from mbb_suite import cli
from mbb_suite.paths import TASKS
from mbb_suite.task import families
from mbb_suite.vi import arenas

SHIPPED = TASKS / "families" / "quadrotor_arenas.toml"


def _coarse_text() -> str:
    """The shipped family file with its [vi] grid, thrust grid and greedy grid made coarse."""
    text = SHIPPED.read_text()
    for old, new in (("size = [11, 7, 11, 7, 9, 9]", "size = [7, 3, 7, 3, 5, 5]"),
                     ("[vi.actions]\nsize = [4, 4]", "[vi.actions]\nsize = [3, 3]\n[vi.policy]\naction_size = [5, 5]")):
        assert old in text, f"{SHIPPED} no longer holds {old!r}: update this test's coarse copy"
        text = text.replace(old, new)
    return text


@pytest.fixture(scope="module")
def coarse(tmp_path_factory):
    """The shipped family with a coarse VI grid (same name and generator: the same boxes per id)."""
    path = tmp_path_factory.mktemp("families") / "quadrotor_arenas.toml"
    path.write_text(_coarse_text())
    return path


def test_layouts_keep_the_generator_rules_and_splits_are_disjoint():
    fam = families.load_family("quadrotor_arenas")
    g, base = fam.generator, fam.base_task
    assert fam.robot == "quadrotor" and base.state_dim == 6
    pos = list(base.robot.position_index)
    start_low, start_high = base.start_low[pos], base.start_high[pos]
    hashes = set()
    for i in [*range(6), *range(2**20, 2**20 + 6)]:
        drawn = families.layout(fam, i)
        assert drawn.placed
        task = families.arena(fam, i)
        hashes.add(task.hash)
        assert g.boxes[0] <= len(task.obstacles) <= g.boxes[1]
        assert [b.name for b in task.model.obstacles] == [b.name for b in task.obstacles]
        assert task.obs_dim == base.obs_dim and task.goal.radius == base.goal.radius
        for k, b in enumerate(task.obstacles):
            assert np.all(b.low >= base.arena_low - 1e-9) and np.all(b.high <= base.arena_high + 1e-9)
            # a side nearer the arena's than clearance_walls was grown to touch it: no narrow corridors
            gaps = np.concatenate([b.low - base.arena_low, base.arena_high - b.high])
            assert np.all((gaps < 1e-9) | (gaps >= g.clearance_walls - 1e-3))
            assert families._box_gap(b.low, b.high, start_low, start_high) >= g.clearance_start
            for other in task.obstacles[:k]:
                assert families._box_gap(b.low, b.high, other.low, other.high) >= g.clearance_boxes
    assert len(hashes) == 12          # train ids and test ids draw different arenas
    assert families.arena(fam, 3).hash == families.arena(fam, 3).hash


# the same id, the same arena in another process: tests/test_arenas.py (parametrized over both families)


def test_bad_generator_fields_are_named(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(SHIPPED.read_text().replace("clearance_start = 1.5", "clearance_start = 0.5"))
    with pytest.raises(families.TaskError, match="clearance_start.*collision margin 0.55"):
        families.load_family(bad)
    bad.write_text(SHIPPED.read_text().replace("clearance_walls = 1.5", "clearance_walls = -1.0"))
    with pytest.raises(families.TaskError, match="clearance_walls"):
        families.load_family(bad)
    with pytest.raises(ValueError, match="is a quadrotor family; this id takes car families"):
        gym.make("MBB/CarArena-v1", family="quadrotor_arenas")


def test_check_env_and_arena_options(coarse):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    assert gym.spec("MBB/QuadrotorArena-v1").kwargs["family"] == "quadrotor_arenas"
    env = gym.make("MBB/QuadrotorArena-v1", family=coarse, split="test", n_arenas=2)
    raw = env.unwrapped
    check_env(raw)
    sb3_check_env(raw, warn=True)
    base = gym.make("MBB/Quadrotor-v1").unwrapped
    assert raw.observation_space == base.observation_space and raw.action_space == base.action_space
    ids = raw.catalogue.ids(2)
    assert all(families.split_of(i) == "test" for i in ids)
    seen = set()
    for seed in range(8):
        obs, info = env.reset(seed=seed)
        assert info["arena"] in ids and raw.observation_space.contains(obs)
        seen.add(info["arena"])
    assert seen == set(ids)
    state = [-3.0, 0.0, 2.0, 0.0, 0.05, 0.0]
    obs, info = env.reset(options={"arena": ids[1], "state": state})
    assert info["arena"] == ids[1] and raw.task.name == f"quadrotor_arenas-{ids[1]}"
    np.testing.assert_allclose(obs[:6], state, atol=1e-6)
    other, _ = env.reset(options={"arena": ids[0], "state": state})      # the rays see the current arena
    assert not np.allclose(obs[6:], other[6:])
    obs, _, _, _, info = env.step(env.action_space.sample())
    assert info["arena"] == ids[0]
    with pytest.raises(ValueError, match="not an id of the 'test' split"):
        env.reset(options={"arena": 3})
    env.close()


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def test_rss_stays_flat_over_arena_switches(coarse):
    env = gym.make("MBB/QuadrotorArena-v1", family=coarse, split="train", n_arenas=3).unwrapped
    env.catalogue.ids(3)
    switches = 0
    for k in range(300):
        if k == 100:
            start = _rss_mb()
        before = env.arena
        env.reset(seed=k)
        env.step(env.action_space.sample())
        switches += env.arena != before
    growth = _rss_mb() - start
    print(f"RSS growth over 200 resets ({switches} arena switches): {growth:.1f} MB")
    assert switches > 150 and growth < 30


def test_accepted_arenas_have_a_path_and_v_m_is_cached_by_model_hash(coarse, capsys):
    catalogue = arenas.Catalogue(coarse, "train")
    ids = catalogue.ids(3)
    counts = catalogue.rejections(3)
    assert sum(counts.values()) == ids[-1] + 1 - 3            # every id before the third accepted one is counted
    for i in range(ids[-1] + 1):
        v = arenas.verdict(coarse, i)
        assert v.accepted == (i in ids) == (v.reason == "ok")
        if v.reason != "placement":
            assert v.accepted == (v.start_value > arenas.ACCEPT_ABOVE)
    # the V^M of an arena is solved once: in memory, then from <data>/arenas by its model hash
    task = arenas.arena_task(coarse, ids[0])
    first = arenas.solve_arena(task)
    assert arenas.solve_arena(task) is first
    key = arenas.cache_key(task)
    assert (arenas.cache_dir() / f"vi_{key}.npz").is_file()
    arenas._SOLUTIONS.pop(key)
    again = arenas.solve_arena(task)
    assert again is not first and np.array_equal(again.values, first.values)
    assert again.metadata["model_hash"] == task.model_hash
    assert arenas.cache_key(arenas.arena_task(coarse, ids[1])) != key
    # ArenaValue values each row in its own arena, the arena read from where the env returned the row
    from mbb_suite.value.arenas import ArenaValue

    env = arenas.arena_env(coarse, "train", 3)
    o0, _ = env.reset(seed=0, options={"arena": ids[0]})
    o1, _ = env.reset(seed=0, options={"arena": ids[1]})
    vm = ArenaValue(coarse)
    want = [arenas.solve_arena(arenas.arena_task(coarse, i)).value(o[None, :6])[0] for i, o in ((ids[0], o0), (ids[1], o1))]
    np.testing.assert_allclose(vm.predict(np.stack([o0, o1])), want)
    # the CLI: the rows, the rejections, the greedy episodes; vi --family writes an arena's artifact
    assert cli.main(["arenas", "--family", str(coarse), "--split", "train", "--n", "2", "--episodes", "1",
                     "--json", "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in report["arenas"]] == ids[:2] and report["summary"]["rejections"] == \
        catalogue.rejections(2)
    assert all(0.0 <= r["greedy_success"] <= 1.0 for r in report["arenas"])
    out = arenas.cache_dir().parent / "vi_arena.npz"
    assert cli.main(["vi", "--family", str(coarse), "--arena", str(ids[0]), "--out", str(out), "--quiet"]) == 0
    from mbb_suite.vi import load

    np.testing.assert_array_equal(load(out, task, arenas.DEFAULT_GAMMA).values, first.values)
    assert cli.main(["vi", "--family", str(coarse)]) == 2
    assert "needs --arena" in capsys.readouterr().err


def test_render_draws_quadrotor_arenas(coarse, tmp_path):
    out = tmp_path / "arenas.png"
    assert cli.main(["render", "--family", str(coarse), "--split", "test", "--grid", "1x2", "--out", str(out),
                     "--width", "64"]) == 0
    import matplotlib.image

    assert matplotlib.image.imread(out).shape[1] > 100


@pytest.mark.slow
def test_greedy_vi_policy_reaches_the_goal_on_test_arenas(capsys):
    """The shipped grid's fidelity (docs/tasks.md): the greedy VI policy in MuJoCo on 10 test arenas."""
    assert cli.main(["arenas", "--family", "quadrotor_arenas", "--split", "test", "--n", "10", "--episodes", "3",
                     "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)["summary"]
    with capsys.disabled():
        print(f"quadrotor_arenas: greedy VI success on 10 test arenas {summary['greedy_success']:.0%}, VI "
              f"{summary['vi_seconds_median']:.1f} s median, rejections {summary['rejections']}")
    assert summary["greedy_success"] >= 0.6
