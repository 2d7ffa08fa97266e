"""``mbb-suite replay --family``: one policy across several arenas of a family in one Rerun recording
(issue 26 item 5). The recording is read back: episode k's scene holds arena k's boxes, from its first
tick on, and nothing static (never the base task's boxes); bad flag combinations exit 2 naming the flag."""

from __future__ import annotations

import json
import re
from collections import defaultdict

import numpy as np
import pytest

from mbb_suite import cli
from mbb_suite.task import families
from mbb_suite.vi.arenas import Catalogue
from mbb_suite.viz import arena_replay
from mbb_suite.viz.rerun import TIMELINE

rr_chunk = pytest.importorskip("rerun.chunk")

LINE = re.compile(r"episode (\d+): arena (\d+) \((\d+) boxes, seed (\d+)\): (\w+) after (\d+) steps, return (\S+)")


def read_rrd(path):
    """``static[entity]`` (components) and ``temporal[entity] = [(step, components), ...]`` of a recording."""
    static, temporal = {}, defaultdict(list)
    for chunk in rr_chunk.RrdReader(path).stream():
        data = chunk.to_record_batch().to_pydict()
        components = [k for k in data if not k.startswith("rerun.") and k != TIMELINE]
        if chunk.is_static:
            static.setdefault(chunk.entity_path, {}).update({k: data[k][-1] for k in components})
        else:
            for i, step in enumerate(data[TIMELINE]):
                temporal[chunk.entity_path].append((step, {k: data[k][i] for k in components}))
    return static, {k: sorted(v, key=lambda row: row[0]) for k, v in temporal.items()}


def _episodes(printed: str) -> list[tuple]:
    return [(int(k), int(i), int(b), ev, int(steps)) for k, i, b, _, ev, steps, _ in LINE.findall(printed)]


@pytest.mark.parametrize("policy", ["random", "vi-greedy"])
def test_one_policy_across_two_test_arenas_draws_each_arenas_boxes(policy, tmp_path, capsys):
    out = tmp_path / f"{policy}.rrd"
    assert cli.main(["replay", "--family", "car_arenas", "--arenas", "2", "--policy", policy, "--seed", "0",
                     "--out", str(out)]) == 0
    episodes = _episodes(capsys.readouterr().out)
    fam = families.load_family("car_arenas")
    want = Catalogue(fam, "test").ids(2)
    assert [i for _, i, *_ in episodes] == want and all(i >= families.SPLITS["test"][0] for i in want)
    assert out.is_file() and out.stat().st_size > 20_000
    if policy == "vi-greedy":   # the greedy policy on each arena's own V^M reaches that arena's goal
        assert [ev for *_, ev, _ in episodes] == ["goal", "goal"]

    static, temporal = read_rrd(out)
    assert not any(entity.startswith("/arena") for entity in static)       # no arena outlives its episode
    assert any(entity.startswith("/robot/body/") for entity in static)
    logged = temporal["/arena/obstacles"]
    offset = 0
    assert len(logged) == len(episodes)
    for (k, i, boxes, _, steps), (tick, row) in zip(episodes, logged):
        task = families.arena(fam, i)
        assert tick == offset and boxes == len(task.obstacles) == len(row["Boxes3D:centers"])
        assert row["Boxes3D:labels"] == [box.name for box in task.obstacles]
        centers, halves = np.array(row["Boxes3D:centers"]), np.array(row["Boxes3D:half_sizes"])
        np.testing.assert_allclose(centers[:, :2], [0.5 * (b.low + b.high) for b in task.obstacles], atol=1e-4)
        np.testing.assert_allclose(halves[:, :2], [0.5 * (b.high - b.low) for b in task.obstacles], atol=1e-4)
        assert not any(np.allclose(centers[:, :2], 0.5 * (b.low + b.high)) for b in fam.base_task.obstacles)
        assert [t for t, _ in temporal["/trajectory"]][k] == offset            # the path of episode k, with it
        assert len([t for t, _ in temporal["/robot"] if offset <= t <= offset + steps]) == steps + 1
        offset += steps + 1
    assert [t for t, _ in temporal["/arena/walls"]] == [t for t, _ in logged]
    texts = [row["TextLog:text"][0] for _, row in temporal["/events"]]
    assert [f"car_arenas-{i}" in text for text, i in zip(texts, want)] == [True, True]
    assert "/values/vm" in temporal


@pytest.mark.parametrize("argv, flag", [
    (["--family", "car_arenas", "--task", "car"], "--family"),
    (["--arenas", "2", "--task", "car"], "--arenas"),
    (["--arenas", "2"], "--arenas"),
    (["--arena-ids", "1048576"], "--arena-ids"),
    (["--family", "no_such_family"], "--family"),
    (["--family", "car_arenas", "--arena-ids", "5"], "--arena-ids"),                 # a train id, test split
    (["--family", "car_arenas", "--split", "train", "--arena-ids", "1048576"], "--arena-ids"),
    (["--family", "car_arenas", "--arenas", "2", "--arena-ids", "1048576"], "--arenas"),
    (["--family", "car_arenas", "--episodes", "2"], "--episodes"),
    (["--family", "car_arenas", "--policy", "no_such_policy"], "--policy"),
])
def test_bad_combinations_exit_2_naming_the_flag(argv, flag, tmp_path, capsys):
    out = tmp_path / "x.rrd"
    assert cli.main(["replay", *argv, "--out", str(out)]) == 2
    printed = capsys.readouterr()
    assert f"error: {flag}" in printed.out + printed.err and not out.exists()


def test_a_trained_arena_cell_replays_across_test_arenas(tmp_path, capsys):
    """An arena cell folder (config.json with ``arenas``) works as ``--run``; ``--arenas`` picks the test arenas."""
    from stable_baselines3.common.monitor import Monitor

    from mbb_suite.experiments.cell import build_model
    from mbb_suite.experiments.spec import RunConfig, resolve
    from mbb_suite.vi.arenas import arena_env

    spec = resolve(RunConfig(task="car_arenas", n_arenas=1, variant="baseline", lam=0.95, seed=0, timesteps=128,
                             out=str(tmp_path), engine="sb3", overrides={"n_steps": 64, "batch_size": 64}))
    run = spec.run_dir
    run.mkdir(parents=True)
    build_model(spec, Monitor(arena_env("car_arenas", "train", 1))).save(run / "model.zip")
    (run / "config.json").write_text(json.dumps(spec.to_config(), default=str))
    assert arena_replay.is_arena_run(run) and arena_replay.run_family(run).name == "car_arenas"
    assert cli.main(["replay", "--run", str(run), "--arena-ids", "1048577"]) == 0
    episodes = _episodes(capsys.readouterr().out)
    assert [i for _, i, *_ in episodes] == [1048577]
    static, temporal = read_rrd(run / "replay_arenas.rrd")
    assert "/values/vpi" in temporal and "/values/vm" in temporal      # the baseline's critic, the arena's V^M
    assert cli.main(["replay", "--run", str(run), "--family", "car_arenas"]) == 2
    capsys.readouterr()
