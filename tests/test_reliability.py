"""Reliability: arguments refused up front, user errors as one line, signals, dead parents, cell locks,
resume checks, checkpoint fallback, progress lines and nothing written outside the output folders."""

import csv
import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from mbb_suite import cli
from mbb_suite.io.checks import UserError
from mbb_suite.io.locks import FileLock, LockedError
from mbb_suite.io.signals import STOP, Interrupted
from mbb_suite.experiments import curves, runner
from mbb_suite.experiments.sweep import SweepInterrupted, load_sweep, run_sweep

ROOT = Path(__file__).resolve().parents[1]
QUICK = {"n_steps": 256, "batch_size": 64, "n_epochs": 1}
HEAVY = ("torch", "stable_baselines3", "casadi", "rerun", "matplotlib", "numba")


def _cfg(tmp_path, **kw):
    base = dict(task="car", algo="ppo", variant="baseline", seed=0, timesteps=1024, out=str(tmp_path / "results"),
                eval_every=512, eval_episodes=1, checkpoint_every=256, overrides=QUICK)
    base.update(kw)
    return runner.RunConfig(**base)


def _rows(run_dir):
    with (run_dir / "progress.csv").open() as fh:
        return list(csv.DictReader(fh))


def _kill_after(monkeypatch, steps=600):
    """Make the next training raise KeyboardInterrupt at its first progress row after ``steps``."""
    original = runner._Progress._write_row

    def dies(self, t):
        if t > steps:
            raise KeyboardInterrupt("killed")
        original(self, t)

    monkeypatch.setattr(runner._Progress, "_write_row", dies)
    return original


def _wait_for(predicate, timeout=120.0, what="condition"):
    end = time.time() + timeout
    while time.time() < end:
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what() if callable(what) else what}")


def _has_rows(path):
    return path.exists() and len(path.read_text().strip().splitlines()) >= 2


# --- arguments ------------------------------------------------------------------------------------
@pytest.mark.parametrize("field, value, message", [
    ("lam", 1.5, "--lam must be in [0, 1], got 1.5"),
    ("lam", -1.0, "--lam must be in [0, 1], got -1"),
    ("timesteps", 0, "--timesteps must be >= 1, got 0"),
    ("timesteps", -5, "--timesteps must be >= 1, got -5"),
    ("seed", -1, "--seed must be in [0, 4294967295], got -1"),
    ("eval_every", 0, "--eval-every must be >= 1, got 0"),
    ("eval_episodes", 0, "--eval-episodes must be >= 1, got 0"),
    ("checkpoint_every", 0, "checkpoint_every must be >= 1, got 0"),
    ("algo", "a2c", "--algo must be one of ppo, td3, got 'a2c'"),
    ("variant", "vi-update", "--variant must be one of baseline, vi-fixed, mpc-fixed, got 'vi-update'"),
])
def test_run_config_refuses_out_of_range_settings(tmp_path, field, value, message):
    kw = {field: value}
    if field == "variant":
        kw["algo"] = "td3"
    with pytest.raises(UserError) as err:
        _cfg(tmp_path, **kw)
    assert str(err.value) == message
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize("argv, message", [
    (["train", "--task", "car", "--lam", "1.5"], "--lam must be in [0, 1], got 1.5"),
    (["train", "--task", "car", "--timesteps", "0"], "--timesteps must be >= 1, got 0"),
    (["train", "--task", "car", "--timesteps", "-5"], "--timesteps must be >= 1, got -5"),
    (["eval", "--task", "car", "--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["mpc", "--n", "0"], "--n must be >= 1, got 0"),
    (["mpc", "--workers", "0"], "--workers must be >= 1, got 0"),
    (["mpc", "--chunk-size", "0"], "--chunk-size must be >= 1, got 0"),
    (["vi", "--task", "car", "--gamma", "1.5"], "--gamma must be in (0, 1], got 1.5"),
    (["vi", "--task", "car", "--max-sweeps", "0"], "--max-sweeps must be >= 1, got 0"),
    (["fit", "--task", "car", "--n", "0"], "--n must be >= 2, got 0"),
    (["fit", "--task", "car", "--epochs", "0"], "--epochs must be >= 1, got 0"),
    (["fit", "--task", "car", "--gamma", "0"], "--gamma must be in (0, 1], got 0"),
    (["figure", "fig2", "--timesteps", "0"], "--timesteps must be >= 1, got 0"),
    (["figure", "fig2", "--seeds", "0"], "--seeds must be >= 1, got 0"),
    (["figure", "fig2", "--workers", "0"], "--workers must be >= 1, got 0"),
    (["demo", "--lam", "2"], "--lam must be in [0, 1], got 2"),
    (["render", "--out", "x.png", "--width", "0"], "--width must be in [1, 8192], got 0"),
    (["scene", "--task", "nope"], "unknown task 'nope'"),
    (["curves", "no/such/cell", "--out", "x.png"], "no/such/cell: no such cell folder"),
])
def test_user_errors_print_one_line_and_exit_2(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {message}") and err.count("\n") == 1 and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []   # refused before any work


def test_debug_shows_the_traceback(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UserError, match=r"--lam must be in \[0, 1\], got 1.5"):
        cli.main(["--debug", "train", "--task", "car", "--lam", "1.5"])


def test_sweep_cli_refuses_bad_files_and_workers(tmp_path, capsys):
    sweep = tmp_path / "s.toml"
    sweep.write_text('tasks = ["car"]\nalgos = ["ppo"]\nvariants = ["baseline"]\nlams = [1.5]\nseeds = [0]\n')
    assert cli.main(["sweep", str(sweep)]) == 2
    err = capsys.readouterr().err
    assert "field 'lams'" in err and "1.5" in err and err.count("\n") == 1
    sweep.write_text(sweep.read_text().replace("[1.5]", "[1.0]"))
    assert cli.main(["sweep", str(sweep), "--workers", "0"]) == 2
    assert capsys.readouterr().err == "error: --workers must be >= 1, got 0\n"


def test_help_imports_no_heavy_library_and_matches_the_commands():
    code = ("import sys; from mbb_suite import cli; cli.build_parser(load=set()); "
            f"print([m for m in {HEAVY!r} if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"
    out = subprocess.run([sys.executable, "-m", "mbb_suite.cli", "--help"], capture_output=True, text=True,
                         check=True, cwd=ROOT)
    assert "train" in out.stdout and "replay" in out.stdout and "--debug" in out.stdout

    def helps(parser):
        sub = next(a for a in parser._actions if a.dest == "command")
        return {a.dest: a.help for a in sub._choices_actions}

    assert helps(cli.build_parser(load=set())) == helps(cli.build_parser())


# --- signals ----------------------------------------------------------------------------------------
def test_a_signal_stops_a_cell_at_a_checkpoint_and_it_resumes(tmp_path, monkeypatch, capsys):
    cfg = _cfg(tmp_path)
    original = runner._Progress._write_row

    def signal_at_512(self, t):
        original(self, t)
        if t == 512:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(runner._Progress, "_write_row", signal_at_512)
    handler = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Interrupted, match="SIGTERM.*checkpoint at 512 steps"):
        runner.train(cfg)
    assert signal.getsignal(signal.SIGTERM) is handler and not STOP.is_set()
    run_dir = cfg.run_dir()
    assert (run_dir / "checkpoint.zip").exists() and not (run_dir / "DONE").exists()
    assert not (run_dir / "lock").exists()
    monkeypatch.setattr(runner._Progress, "_write_row", original)
    runner.train(cfg)
    assert "resuming at 512 steps from checkpoint.zip" in capsys.readouterr().out
    assert [int(r["timesteps"]) for r in _rows(run_dir)] == [256, 512, 768, 1024]


SWEEP = """
name = "stop"
tasks = ["car"]
algos = ["ppo"]
variants = ["baseline"]
lams = [1.0]
seeds = [0, 1, 2]
timesteps = 200000
eval_every = 100000
eval_episodes = 1
[overrides.ppo]
n_steps = 256
batch_size = 64
n_epochs = 1
"""


def test_a_signal_stops_a_sweep_running_cells_checkpoint_queued_never_start(tmp_path, monkeypatch):
    path = tmp_path / "stop.toml"
    path.write_text(SWEEP)
    out = tmp_path / "results"
    cell = out / "car" / "ppo-baseline-lam1"

    def stop_when_training():
        _wait_for(lambda: _has_rows(cell / "seed0" / "progress.csv"), what="the first cell's rows")
        os.kill(os.getpid(), signal.SIGINT)   # Ctrl-C

    thread = threading.Thread(target=stop_when_training, daemon=True)
    thread.start()
    with pytest.raises(SweepInterrupted) as err:
        run_sweep(load_sweep(path), workers=1, out=str(out), progress=False)
    thread.join()
    status = {r["cell"].split("/")[-1]: r["status"] for r in err.value.results}
    assert status == {"seed0": "interrupted", "seed1": "not started", "seed2": "not started"}
    assert "SIGINT" in str(err.value) and not STOP.is_set()
    assert (cell / "seed0" / "checkpoint.zip").exists() and not (cell / "seed0" / "lock").exists()
    assert not (cell / "seed1").exists() and not (cell / "seed2").exists()
    curves.read_progress(cell / "seed0" / "progress.csv")   # strictly increasing


def _proc_gone(pid):
    try:
        with open(f"/proc/{pid}/status") as fh:
            return any(line.split()[1] == "Z" for line in fh if line.startswith("State:"))   # a zombie
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sweep_workers_exit_when_the_parent_is_killed(tmp_path):
    path = tmp_path / "stop.toml"
    path.write_text(SWEEP.replace("seeds = [0, 1, 2]", "seeds = [0]"))
    out = tmp_path / "results"
    run = out / "car" / "ppo-baseline-lam1" / "seed0"
    code = ("import sys; from mbb_suite.experiments.sweep import load_sweep, run_sweep; "
            "run_sweep(load_sweep(sys.argv[1]), workers=1, out=sys.argv[2], progress=False)")
    parent = subprocess.Popen([sys.executable, "-c", code, str(path), str(out)], cwd=ROOT)
    try:
        _wait_for(lambda: _has_rows(run / "progress.csv"), what="the worker's rows")
        worker = json.loads((run / "lock").read_text())["pid"]
        assert worker != parent.pid
    finally:
        parent.kill()   # kill -9: no handler runs in the parent
        parent.wait()
    def state():
        try:
            status = Path(f"/proc/{worker}/status").read_text().splitlines()
            alive = [line for line in status if line.startswith(("State:", "PPid:", "SigBlk:", "SigCgt:", "SigIgn:"))]
        except FileNotFoundError:
            alive = "gone"
        return f"worker {worker}: {alive}; lock {(run / 'lock').exists()}; files {sorted(p.name for p in run.iterdir())}"

    _wait_for(lambda: _proc_gone(worker) and not (run / "lock").exists(), timeout=110,
              what=lambda: f"the worker to exit ({state()})")
    assert (run / "checkpoint.zip").exists()   # it saved its work on the way out
    with FileLock(run / "lock"):   # a rerun can take the cell
        pass


IDLE_POOL = """
import os, sys, threading, time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from mbb_suite.io.signals import init_worker_process
for _ in range(3):   # a parent with threads: its death signal comes once per thread
    threading.Thread(target=time.sleep, args=(600,), daemon=True).start()
pool = ProcessPoolExecutor(1, mp_context=get_context("spawn"), initializer=init_worker_process,
                           initargs=(os.getpid(), None))
print(pool.submit(os.getpid).result(), flush=True)   # the job is done: the worker waits for the next
time.sleep(600)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_an_idle_worker_exits_at_once_when_its_parent_is_killed():
    """The death signal first comes while a sibling thread of the dying parent stands in for it;
    the worker must still exit, at once, when the parent has gone (not after the 120 s fallback)."""
    parent = subprocess.Popen([sys.executable, "-c", IDLE_POOL], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        worker = int(parent.stdout.readline())
        assert not _proc_gone(worker)
    finally:
        parent.kill()
        parent.wait()
    _wait_for(lambda: _proc_gone(worker), timeout=20, what=f"the idle worker {worker} to exit")


def test_mpc_generate_stops_on_a_signal_and_resumes(tmp_path):
    from mbb_suite.mpc import data

    starts = np.array([[-0.6, -3.27, 1.89], [-0.1, -3.4, 1.6], [0.06, -3.1, 1.6]] * 3)
    out = tmp_path / "car.npz"
    parts = tmp_path / "car.npz.parts"

    def stop_after_a_chunk():
        _wait_for(lambda: any(parts.glob("chunk_*.npz")), what="a finished chunk")
        os.kill(os.getpid(), signal.SIGTERM)

    thread = threading.Thread(target=stop_after_a_chunk, daemon=True)
    thread.start()
    with pytest.raises(Interrupted, match="rerun the same command to resume"):
        data.generate("car", out, starts=starts, workers=2, chunk_size=1, progress=False)
    thread.join()
    kept = len(list(parts.glob("chunk_*.npz")))
    assert 1 <= kept < len(starts) and not out.exists() and not STOP.is_set()
    assert data.generate("car", out, starts=starts, workers=1, chunk_size=1, progress=False) == out
    with np.load(out) as z:
        assert len(z["starts"]) == len(starts)


# --- locks, resume checks, checkpoints ----------------------------------------------------------------
def test_a_locked_cell_is_refused_naming_the_holder_and_a_stale_lock_taken_over(tmp_path, capsys):
    cfg = _cfg(tmp_path, timesteps=256)
    run_dir = cfg.run_dir()
    with FileLock(run_dir / "lock"):
        with pytest.raises(LockedError, match=f"locked by pid {os.getpid()} on "):
            runner.train(cfg)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (run_dir / "lock").write_text(json.dumps({"pid": dead.pid, "host": "elsewhere", "since": "then"}))
    runner.train(cfg)
    assert f"took over the stale lock of pid {dead.pid} on elsewhere" in capsys.readouterr().out
    assert (run_dir / "DONE").exists() and not (run_dir / "lock").exists()


def test_resume_refuses_a_changed_task_or_vm(tmp_path, monkeypatch):
    # a task of its own name: its folder stays when its content changes (a file that keeps the registered
    # name "car" with other content trains into car-<hash>/ instead: test_provenance)
    task = tmp_path / "mycar.toml"
    task.write_text((ROOT / "tasks" / "car.toml").read_text().replace('name = "car"', 'name = "mycar"'))
    vm = tmp_path / "vm.pt"
    vm.write_bytes(Path(runner.resolve(runner.RunConfig(task="car", variant="vi-fixed")).vm_path).read_bytes())
    cfg = _cfg(tmp_path, task=str(task), variant="vi-fixed", vm=str(vm))
    original = _kill_after(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        runner.train(cfg)
    monkeypatch.setattr(runner._Progress, "_write_row", original)
    old = json.loads((cfg.run_dir() / "config.json").read_text())

    task.write_text(task.read_text().replace("max_steps = 300", "max_steps = 299"))
    new_hash = runner.task_lib.load(str(task)).hash
    with pytest.raises(UserError, match=f"task changed.*{old['task_hash']}.*{new_hash}"):
        runner.train(cfg)
    task.write_text(task.read_text().replace("max_steps = 299", "max_steps = 300"))

    vm.write_bytes(vm.read_bytes() + b"\0")
    with pytest.raises(UserError, match=f"V\\^M artifact changed.*{old['vm']['sha256']}.*{hashlib.sha256(vm.read_bytes()).hexdigest()}"):
        runner.train(cfg)
    assert json.loads((cfg.run_dir() / "config.json").read_text())["task_hash"] == old["task_hash"]


def test_a_truncated_checkpoint_falls_back_to_the_previous_one(tmp_path, monkeypatch, capsys):
    cfg = _cfg(tmp_path)
    original = _kill_after(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        runner.train(cfg)
    run_dir = cfg.run_dir()
    ckpt = run_dir / "checkpoint.zip"
    assert ckpt.exists() and (run_dir / "checkpoint.prev.zip").exists()
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    monkeypatch.setattr(runner._Progress, "_write_row", original)
    runner.train(cfg)
    out = capsys.readouterr().out
    assert "checkpoint.zip is unreadable" in out and "resuming at 256 steps from checkpoint.prev.zip" in out
    rows = _rows(run_dir)
    assert [int(r["timesteps"]) for r in rows] == [256, 512, 768, 1024]
    assert not ckpt.exists() and not (run_dir / "checkpoint.prev.zip").exists()


def test_no_readable_checkpoint_is_a_user_error(tmp_path, monkeypatch):
    cfg = _cfg(tmp_path)
    original = _kill_after(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        runner.train(cfg)
    monkeypatch.setattr(runner._Progress, "_write_row", original)
    for name in ("checkpoint.zip", "checkpoint.prev.zip"):
        (cfg.run_dir() / name).write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(UserError, match="no readable checkpoint"):
        runner.train(cfg)


def test_wall_time_accumulates_over_a_resume(tmp_path, monkeypatch):
    cfg = _cfg(tmp_path)
    original = _kill_after(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        runner.train(cfg)
    monkeypatch.setattr(runner._Progress, "_write_row", original)
    run_dir = cfg.run_dir()
    # as if the first session had run for an hour
    rows = _rows(run_dir)
    for r in rows:
        r["wall_time"] = str(3600.0 + float(r["wall_time"]))
    with (run_dir / "progress.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, runner.PROGRESS_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    runner.train(cfg)
    walls = [float(r["wall_time"]) for r in _rows(run_dir)]
    assert len(walls) == 4 and all(w >= 3600.0 for w in walls) and walls == sorted(walls)


def test_curves_refuse_a_progress_file_with_repeated_timesteps(tmp_path):
    seed = tmp_path / "cell" / "seed0"
    seed.mkdir(parents=True)
    path = seed / "progress.csv"
    path.write_text("timesteps,mean_return\n256,1\n512,2\n256,3\n768,4\n")
    with pytest.raises(ValueError, match=f"{path}: timesteps are not strictly increasing \\(line 4: 256 after 512\\)"):
        curves.load_cell(tmp_path / "cell")


# --- progress output ----------------------------------------------------------------------------------
def test_train_prints_one_plain_line_per_row_when_not_a_terminal(tmp_path, capsys):
    runner.train(_cfg(tmp_path))   # stdout is captured: not a terminal
    out = capsys.readouterr()
    lines = [line for line in out.out.splitlines() if line.startswith("car ppo-baseline-lam1 seed0: ")]
    assert len(lines) == 4 and "\r" not in out.out + out.err
    assert "256/1024 steps (25%)" in lines[0] and "1024/1024 steps (100%)" in lines[-1]
    for line in lines:
        assert "steps/s" in line and "return" in line and "success" in line and "ETA" in line
    assert "eval" in lines[1]


# --- footprint ------------------------------------------------------------------------------------------
def test_training_writes_nothing_outside_its_folder(tmp_path, monkeypatch):
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    monkeypatch.setenv("TMPDIR", str(scratch))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    runner.train(_cfg(tmp_path, timesteps=256, out=str(work / "results")))
    assert not [p.name for p in scratch.iterdir() if p.name.startswith("SB3-")]
    assert sorted(p.name for p in work.iterdir()) == ["results"]


def test_mujoco_warnings_do_not_write_a_log_file_in_the_working_directory(tmp_path, monkeypatch):
    import mujoco

    monkeypatch.chdir(tmp_path)
    assert cli.main(["tasks"]) == 0
    model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><body><freejoint/><geom size=".1"/>'
                                           '</body></worldbody></mujoco>')
    d = mujoco.MjData(model)
    d.qpos[0] = float("nan")
    mujoco.mj_checkPos(model, d)   # a MuJoCo warning
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_recordings_touch_no_rerun_config(tmp_path, monkeypatch):
    pytest.importorskip("rerun")
    from mbb_suite.viz import rerun as viz

    home = tmp_path / "home"
    home.mkdir()
    for var, sub in (("HOME", ""), ("XDG_CONFIG_HOME", ".config"), ("XDG_DATA_HOME", ".local/share"),
                     ("XDG_CACHE_HOME", ".cache")):
        monkeypatch.setenv(var, str(home / sub))
    viz.record_episodes("car", "random", episodes=1, out=tmp_path / "car.rrd", seed=0)
    assert (tmp_path / "car.rrd").exists() and list(home.rglob("*")) == []


def test_pyproject_license_is_an_spdx_string():
    import tomllib

    from setuptools.config.pyprojecttoml import apply_configuration
    from setuptools.dist import Distribution
    from setuptools.warnings import SetuptoolsDeprecationWarning

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert project["project"]["license"] == "MIT"
    with warnings.catch_warnings():
        warnings.simplefilter("error", SetuptoolsDeprecationWarning)
        apply_configuration(Distribution(), str(ROOT / "pyproject.toml"))
