"""Sweeps: every cell of the file runs on each backend; a failing cell is reported, not fatal."""

import pytest

from mbb_suite.experiments.sweep import load_sweep, run_sweep
from mbb_suite.task import TaskError

SWEEP = """
name = "tiny"
tasks = ["car"]
algos = ["ppo"]
variants = ["baseline", "vi-fixed"]
lams = [1.0]
seeds = [0]
timesteps = 256
eval_every = 256
eval_episodes = 1
[overrides.ppo]
n_steps = 256
n_epochs = 1
"""


def _write(tmp_path, text=SWEEP):
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_tiny_sweep_builds_the_results_tree(tmp_path, backend, monkeypatch):
    monkeypatch.setenv("RAY_DISABLE_USAGE_STATS", "1")
    broken = tmp_path / "broken.toml"
    broken.write_text('name = "broken"\n')
    # The broken task's cells fail (and are reported); the car's finish.
    sweep = load_sweep(_write(tmp_path, SWEEP.replace('tasks = ["car"]', f'tasks = ["car", "{broken}"]')))
    out = tmp_path / "results"
    results = run_sweep(sweep, backend=backend, workers=2, out=str(out), progress=False)
    status = {"/".join(r["cell"].split("/")[-3:-1]): r["status"] for r in results}
    assert status == {"car/ppo-baseline-lam1": "done", "car/ppo-vi-fixed-lam1": "done",
                      "broken/ppo-baseline-lam1": "failed", "broken/ppo-vi-fixed-lam1": "failed"}
    assert all("TaskError" in r["error"] and "broken.toml" in r["error"] for r in results if r["status"] == "failed")
    for cell in ("ppo-baseline-lam1", "ppo-vi-fixed-lam1"):
        run = out / "car" / cell / "seed0"
        assert (run / "DONE").exists() and (run / "model.zip").exists() and (run / "progress.csv").exists()
    again = run_sweep(sweep, backend=backend, workers=2, out=str(out), progress=False)
    assert sorted(r["status"] for r in again) == ["failed", "failed", "skipped", "skipped"]


def test_sweep_cells_cover_the_product(tmp_path):
    text = SWEEP.replace('algos = ["ppo"]', 'algos = ["ppo", "td3"]').replace("lams = [1.0]", "lams = [1.0, 0.95]")
    text = text.replace('variants = ["baseline", "vi-fixed"]', 'variants = ["baseline", "vi-update"]')
    cells = load_sweep(_write(tmp_path, text)).cells()
    names = sorted(c.resolve().cell for c in cells)
    assert names == ["ppo-baseline-lam0.95", "ppo-baseline-lam1", "ppo-vi-update-lam0.95", "ppo-vi-update-lam1",
                     "td3-baseline-lam-"]


@pytest.mark.parametrize("old, new, field", [
    ('algos = ["ppo"]', 'algos = ["a2c"]', "algos"),
    ("seeds = [0]", 'seeds = ["zero"]', "seeds"),
    ('name = "tiny"', 'name = "tiny"\nbudget = 3', "budget"),
    ("lams = [1.0]", "lams = [1.5]", "lams"),
    ("lams = [1.0]", "lams = [-1.0]", "lams"),
    ("lams = [1.0]", "lams = []", "lams"),
    ("seeds = [0]", "seeds = [-1]", "seeds"),
    ("seeds = [0]", "seeds = [true]", "seeds"),
    ("timesteps = 256", "timesteps = 0", "timesteps"),
    ("timesteps = 256", "timesteps = -5", "timesteps"),
    ("eval_every = 256", "eval_every = 0", "eval_every"),
    ("eval_episodes = 1", "eval_episodes = 0", "eval_episodes"),
])
def test_bad_sweep_file_names_the_field(tmp_path, old, new, field):
    with pytest.raises(TaskError, match=f"'{field}'"):
        load_sweep(_write(tmp_path, SWEEP.replace(old, new)))


def test_sweep_passes_snapshots_replays_and_probe_to_its_cells(tmp_path):
    text = SWEEP + ""
    text = text.replace("eval_episodes = 1", "eval_episodes = 1\nsnapshot_iterations = [20, 40]\nreplay_every = 5\n"
                                             "gradient_probe = true")
    (cell, second) = load_sweep(_write(tmp_path, text)).cells()
    assert cell.snapshot_iterations == (20, 40) and cell.replay_every == 5 and cell.gradient_probe


@pytest.mark.parametrize("line, field", [
    ("gradient_probe = 1", "gradient_probe"),
    ("snapshot_iterations = [-1]", "snapshot_iterations"),
    ("replay_every = -2", "replay_every"),
])
def test_bad_sweep_extras_name_the_field(tmp_path, line, field):
    with pytest.raises(TaskError, match=f"'{field}'"):
        load_sweep(_write(tmp_path, SWEEP.replace("eval_episodes = 1", f"eval_episodes = 1\n{line}")))


def test_a_sweep_built_in_python_refuses_a_bad_cell_before_running_any(tmp_path):
    from dataclasses import replace

    from mbb_suite.io.checks import UserError

    sweep = replace(load_sweep(_write(tmp_path)), lams=(1.5,))
    with pytest.raises(UserError, match=r"--lam must be in \[0, 1\], got 1.5"):
        run_sweep(sweep, backend="inline", out=str(tmp_path / "results"), progress=False)
    assert not (tmp_path / "results").exists()


def test_sweep_progress_is_one_line_per_cell(tmp_path, capsys):
    text = SWEEP.replace('variants = ["baseline", "vi-fixed"]', 'variants = ["baseline"]')
    results = run_sweep(load_sweep(_write(tmp_path, text)), backend="inline", out=str(tmp_path / "r"))
    out = capsys.readouterr().out
    assert [r["status"] for r in results] == ["done"]
    assert "[1/1] done" in out and "car ppo-baseline-lam1 seed0: 256/256 steps (100%)" in out


def test_a_sweep_selects_a_protocol_and_flips_one_option(tmp_path):
    from mbb_suite.io.checks import UserError

    def cells(top):   # top-level fields go before the [overrides.ppo] table
        text = SWEEP.replace("[overrides.ppo]", top + "\n[overrides.ppo]")
        return load_sweep(_write(tmp_path, text)).cells(out=str(tmp_path))

    flipped = cells('protocol = "paper"\nprotocol_options = { kl_stop = "none" }')
    assert all(c.protocol == "paper" and c.protocol_options == {"kl_stop": "none"} for c in flipped)
    assert all(c.resolve().cell.startswith(("ppo-baseline-lam1-paper-o", "ppo-vi-fixed-lam1-paper-o")) for c in flipped)
    assert {c.resolve().cell for c in cells('protocol = "paper"')} == {"ppo-baseline-lam1-paper", "ppo-vi-fixed-lam1-paper"}
    with pytest.raises((UserError, TaskError), match="kl_stp"):
        cells("protocol_options = { kl_stp = 1 }")
