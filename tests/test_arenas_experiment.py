"""The arena-family experiment (issue 26 item 4): a family's cells resolve and train through the one cell
machinery; the MBB arm's value of each step is the V^M of that step's arena (SB3 and the batched engine);
``make arenas QUICK=1`` writes a consistent figure, CSV and JSON and is resumable (one quick run for the
module); its cells archive with their evaluations and the figure rebuilds from the archive, the same CSV bytes."""

import csv
import json
import subprocess
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor

from mbb_suite import cli
from mbb_suite.experiments.cell import build_model
from mbb_suite.experiments.spec import RunConfig, from_config, resolve
from mbb_suite.io.checks import UserError
from mbb_suite.vi.arenas import arena_env, arena_task, solve_arena

ROOT = Path(__file__).resolve().parent.parent
SMALL = {"n_steps": 128, "batch_size": 64, "n_epochs": 1}


class StepLog(gym.Wrapper):
    """Records every observation the env returns with the arena it was returned in (from ``info``)."""

    def __init__(self, env):
        super().__init__(env)
        self.log = []

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.log.append(("reset", obs.copy(), info["arena"], False))
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.log.append(("step", obs.copy(), info["arena"], terminated or truncated))
        return obs, reward, terminated, truncated, info

    def used(self):
        """``(observation, arena)`` of every step in order: the observation the policy acted on."""
        out, pending = [], None
        for kind, obs, arena, done in self.log:
            if kind == "reset":
                pending = (obs, arena)
            else:
                out.append(pending)
                pending = None if done else (obs, arena)
        return out


def _vm_of_arena(steps) -> np.ndarray:
    """V^M of each ``(observation, arena)``: that arena's own grid, looked up without ArenaValue."""
    return np.array([solve_arena(arena_task("car_arenas", a)).value(np.asarray(o[None, :3], dtype=float))[0]
                     for o, a in steps], dtype=np.float32)


def _spec(seed=0, n=4, variant="vi-fixed", engine="batched", out="results"):
    return resolve(RunConfig(task="car_arenas", n_arenas=n, variant=variant, lam=0.95, seed=seed, timesteps=512,
                             out=out, protocol="paper", engine=engine, overrides=dict(SMALL)))


def test_a_family_cell_resolves_with_its_arenas_in_folder_config_and_identity(tmp_path):
    spec = _spec(out=str(tmp_path))
    assert spec.run_dir == tmp_path / "car_arenas-n4" / "ppo-vi-fixed-lam0.95-paper-batched" / "seed0"
    assert spec.vm_kind == "arena-grid" and spec.vm_sha256 == spec.family.hash and spec.n_arenas == 4
    assert spec.options["vm_source"] == "suite" and spec.env_id == "MBB/Car-v1"
    config = spec.to_config()
    assert config["arenas"] == {"family": "car_arenas", "family_file": str(spec.family.path),
                                "family_hash": spec.family.hash, "split": "train", "n_arenas": 4}
    assert from_config(json.loads(json.dumps(config, default=str))).identity == spec.identity
    assert len({_spec(n=n).identity for n in (1, 4, 10)}) == 3          # the arenas are part of the identity
    base = _spec(variant="baseline")
    assert base.vm_path is None and base.run_dir.parent.name == "ppo-baseline-lam0.95-paper-batched"
    # the plain task's cell is unchanged by the family machinery
    assert resolve(RunConfig(task="car", lam=0.95, timesteps=512)).family is None


@pytest.mark.parametrize("changes, field", [
    ({"variant": "mpc-fixed"}, "--variant"), ({"variant": "vi-update"}, "--variant"), ({"algo": "td3"}, "--algo"),
    ({"n_arenas": 0}, "--n-arenas"), ({"task_set": ("robot.mass=1.3",)}, "--set"), ({"vm": "x.pt"}, "--vm"),
])
def test_bad_family_cells_are_refused_naming_the_field(changes, field):
    with pytest.raises(UserError, match=field):
        RunConfig(**{"task": "car_arenas", "n_arenas": 4, "variant": "vi-fixed", **changes})


def test_a_task_that_is_not_a_family_is_refused_naming_task():
    with pytest.raises(UserError, match="--task 'car' with --n-arenas"):
        resolve(RunConfig(task="car", n_arenas=4, variant="vi-fixed"))


def test_batched_engine_values_each_step_with_its_arenas_vm(tmp_path):
    """The batched engine computes V^M after the rollout for all steps and learners at once: each value
    is the V^M of the arena that step's observation came from."""
    from mbb_suite.rl.batched import BatchedPPO

    specs = [_spec(seed=s, out=str(tmp_path)) for s in (0, 1)]
    envs = [StepLog(arena_env("car_arenas", "train", 4)) for _ in specs]
    engine = BatchedPPO.from_sb3([build_model(s, Monitor(e)) for s, e in zip(specs, envs)])
    seen = set()
    for _ in range(3):   # the paper protocol's forced reset draws a new arena at every rollout
        rollout = engine.collect()
        for k, env in enumerate(envs):
            steps = env.used()[-engine.n_steps:]
            assert all(np.array_equal(o, rollout.observations[k, t]) for t, (o, _) in enumerate(steps))
            np.testing.assert_array_equal(rollout.values[k], _vm_of_arena(steps))
            seen |= {a for _, a in steps}
        engine.train_on(rollout)
    assert len(seen) >= 2


def test_sb3_values_each_step_with_its_arenas_vm(tmp_path):
    """SB3 stores V^M(obs) per step during the rollout: the V^M of that step's arena."""
    spec = _spec(engine="sb3", out=str(tmp_path))
    env = StepLog(arena_env("car_arenas", "train", 4))
    model = build_model(spec, Monitor(env))
    batches = []

    class Capture(BaseCallback):
        def _on_step(self):
            return True

        def _on_rollout_end(self):
            buffer = self.model.rollout_buffer
            batches.append((buffer.observations[:, 0].copy(), buffer.values[:, 0].copy()))

    model.learn(3 * 128, callback=Capture())
    steps = env.used()
    assert len(batches) == 3 and len(steps) == 3 * 128
    for r, (obs, values) in enumerate(batches):
        part = steps[r * 128:(r + 1) * 128]
        assert all(np.array_equal(o, obs[t]) for t, (o, _) in enumerate(part))
        np.testing.assert_allclose(values, _vm_of_arena(part), rtol=1e-6)
    assert len({a for _, a in steps}) >= 2


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """``make arenas QUICK=1`` once for the module: ``{"results", "argv"}`` (the command line make runs)."""
    results = tmp_path_factory.mktemp("arenas") / "res"
    dry = subprocess.run(["make", "-n", "-C", str(ROOT), "arenas", "QUICK=1", f"RESULTS={results}", "WORKERS=1"],
                         capture_output=True, text=True, timeout=60)
    line = next(ln for ln in dry.stdout.replace("\\\n", " ").splitlines() if "arenas-experiment" in ln)
    argv = line.split("mbb-suite", 1)[1].split()
    assert argv[:4] == ["arenas-experiment", "--results", str(results), "--quick"] and "--workers" in argv
    assert cli.main(argv) == 0
    return {"results": results, "argv": argv}


def test_make_arenas_quick_writes_a_consistent_figure_and_resumes(quick_run, capsys):
    results, argv = quick_run["results"], quick_run["argv"]
    figures = results / "figures"
    for suffix in ("png", "csv", "json"):
        assert (figures / f"arenas.{suffix}").stat().st_size > 0
    report = json.loads((figures / "arenas.json").read_text())
    assert report["train_arenas"] == [1, 2] and report["test_arenas"] == 3 and report["seeds"] == 1
    assert len(report["arena_ids"]["test"]) == 3 and min(report["arena_ids"]["test"]) >= 2**20
    assert len(report["cells"]) == 4
    with (figures / "arenas.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 2 * 2 * 2   # train arenas x variants x splits x metrics
    by_cell = {(c["variant"], c["n_train_arenas"]): c for c in report["cells"]}
    for row in rows:
        cell = by_cell[(row["variant"], int(row["n_train_arenas"]))]
        value = cell[f"{row['split']}_{'success' if row['metric'] == 'success' else 'return'}"]
        assert float(row["iqm"]) == pytest.approx(value, abs=1e-5)   # one seed: the IQM is its value
        assert float(row["ci_lo"]) <= float(row["iqm"]) <= float(row["ci_hi"])
    for cell in report["cells"]:
        run_dir = Path(cell["run_dir"])
        evaluation = json.loads((run_dir / "eval_arenas.json").read_text())
        assert evaluation["identity"] == cell["identity"] and (run_dir / "DONE").exists()
        assert evaluation["test"]["arenas"] == report["arena_ids"]["test"]
        assert set(evaluation["train"]["arenas"]) == set(report["arena_ids"]["train"][:cell["n_train_arenas"]])
        assert 0.0 <= evaluation["test"]["success_rate"] <= 1.0
    stamps = {c["run_dir"]: (Path(c["run_dir"]) / "eval_arenas.json").stat().st_mtime_ns for c in report["cells"]}
    capsys.readouterr()
    assert cli.main(argv) == 0   # resumable: nothing trained or evaluated again, the same numbers
    assert "finished earlier, skipped" in capsys.readouterr().out
    assert stamps == {c: (Path(c) / "eval_arenas.json").stat().st_mtime_ns for c in stamps}
    assert json.loads((figures / "arenas.json").read_text())["rows"] == report["rows"]


def test_arena_cells_archive_and_the_figure_rebuilds_from_the_archive(quick_run, tmp_path, monkeypatch, capsys):
    """``archive add`` takes the quick run's cells with their held-out evaluations; ``arenas-experiment
    --from-archive`` writes the same CSV bytes from the archive alone (stored evaluations, then again
    from the archived weights); ``figure all --from-archive`` rebuilds the registered arena figure."""
    import shutil

    from mbb_suite.experiments import archive, arenas_archived
    from mbb_suite.experiments.arenas import EVAL_FILE, Settings

    results, root = quick_run["results"], tmp_path / "archive"
    monkeypatch.setenv(archive.ARCHIVE_ENV, str(root))
    csv_bytes = (results / "figures" / "arenas.csv").read_bytes()
    report = json.loads((results / "figures" / "arenas.json").read_text())
    unevaluated = tmp_path / "unevaluated"
    shutil.copytree(Path(report["cells"][0]["run_dir"]), unevaluated / "cell")
    (unevaluated / "cell" / EVAL_FILE).unlink()
    with pytest.raises(UserError, match="not evaluated"):
        archive.add([unevaluated])
    with pytest.raises(UserError, match="not in the archive"):
        arenas_archived.rebuild(Settings.make(True, results=tmp_path / "early"), progress=False)
    assert len(archive.add([results / "arenas"])["added"]) == 4 and archive.verify() == []
    capsys.readouterr()
    assert cli.main(["archive", "list", "--json"]) == 0
    entries = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    by_key = {c["run_dir"].split("/arenas/", 1)[1]: c for c in report["cells"]}
    assert {(e["family"], e["n_arenas"], e["variant"]) for e in entries} == {
        ("car_arenas", n, v) for n in (1, 2) for v in ("baseline", "vi-fixed")}
    for e in entries:
        assert e["identity"] == by_key[e["key"]]["identity"] and e["task"] == f"car_arenas-n{e['n_arenas']}"
        stored = archive.read_cell(e["id"])
        assert stored["eval_arenas"] == (Path(by_key[e["key"]]["run_dir"]) / EVAL_FILE).read_text()
        assert stored["final"]["test_success_rate"] == by_key[e["key"]]["test_success"]
    # verify: the manifest's n_arenas is checked against the stored config
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["cells"][0]["n_arenas"] = 7
    (copy / "manifest.json").write_text(json.dumps(manifest))
    assert any("n_arenas 7" in p for p in archive.verify(copy))
    # the figure from the archive alone: the same CSV bytes, nothing trained, no model rebuilt
    out = tmp_path / "rebuilt"
    assert cli.main(["arenas-experiment", "--from-archive", "--quick", "--results", str(out)]) == 0
    assert (out / "figures" / "arenas.csv").read_bytes() == csv_bytes
    again = json.loads((out / "figures" / "arenas.json").read_text())
    assert again["arena_ids"] == report["arena_ids"] and again["rows"] == report["rows"]
    assert again["from_archive"]["evaluated_from_weights"] == 0 and not list(out.rglob("model.zip"))
    # evaluated again from the archived weights (the 1-arena arms: half the cost): the stored numbers
    # (deterministic policy, seeded starts)
    out = tmp_path / "reevaluated"
    assert cli.main(["arenas-experiment", "--from-archive", "--reevaluate", "--quick", "--train-arenas", "1",
                     "--results", str(out)]) == 0
    again = json.loads((out / "figures" / "arenas.json").read_text())
    assert again["reevaluated"] == {"cells": 2, "identical_to_stored": 2, "differ": []}
    assert again["rows"] == [r for r in report["rows"] if r["n_train_arenas"] == 1]
    assert len(list(out.rglob("model.zip"))) == 2
    # registered: `figure all --from-archive` (make figures FROM=archive) rebuilds it with its settings
    entry = arenas_archived.register(Settings.make(True))
    assert entry["rebuildable"] and entry["settings"]["quick"] and len(entry["cells"]) == 4
    assert archive.verify() == []
    arenas_archived.rebuild_registered("docs/img/arenas/arenas", tmp_path / "registered", progress=False)
    assert (tmp_path / "registered" / "figures" / "arenas.csv").read_bytes() == csv_bytes
    assert cli.main(["figure", "all", "--from-archive", "--results", str(tmp_path / "all")]) == 0
    assert (tmp_path / "all" / "figures" / "arenas.csv").read_bytes() == csv_bytes
