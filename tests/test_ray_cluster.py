"""A Ray sweep on a two-node cluster whose worker node does not share the driver's results folder.

The head node (the driver's) holds no CPU, so every cell runs on the worker node, which lives in its
own mount namespace with a tmpfs over the results folder: nothing written there reaches the driver
except what the sweep sends back. Needs root (``unshare -m`` and ``mount``) and Ray; skipped otherwise.
The cluster is torn down by killing the processes this test started (never ``ray stop``, which would
stop every Ray on the machine)."""

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed")

SWEEP = """
name = "cluster"
tasks = ["car"]
algos = ["ppo"]
variants = ["baseline"]
lams = [1.0]
seeds = [0, 1]
timesteps = 256
eval_every = 128
eval_episodes = 1
[overrides.ppo]
n_steps = 128
batch_size = 64
n_epochs = 1
"""


def _ray_cli() -> "str | None":
    here = Path(sys.executable).parent / "ray"
    return str(here) if here.exists() else shutil.which("ray")


def _why_not() -> "str | None":
    """Why this machine cannot run the test (None: it can)."""
    if shutil.which("unshare") is None:
        return "no unshare command"
    if _ray_cli() is None:
        return "no ray command"
    probe = tempfile.mkdtemp(prefix="mbb-unshare-")
    try:
        r = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c",
                            f"mount -t tmpfs tmpfs {probe}"], capture_output=True, text=True, timeout=30)
    finally:
        os.rmdir(probe)
    return None if r.returncode == 0 else f"unshare -m + mount tmpfs not allowed here: {r.stderr.strip()}"


WHY_NOT = _why_not()
pytestmark = pytest.mark.skipif(WHY_NOT is not None, reason=f"needs root and Ray for a private mount: {WHY_NOT}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _kill(proc: subprocess.Popen) -> None:
    """Stop a ``ray start --block`` (its own session) and its process group."""
    for sig, wait in ((signal.SIGTERM, 5), (signal.SIGKILL, 10)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(wait)
            return
        except subprocess.TimeoutExpired:
            continue


def _kill_leftovers(marks: list[str]) -> None:
    """Kill what is left of this test's cluster: processes whose command line names its port or temp dir."""
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if int(pid) != os.getpid() and any(mark in cmdline for mark in marks):
            try:
                os.kill(int(pid), signal.SIGKILL)
            except OSError:
                pass


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """``(address, results)``: a head node with no CPU, and a one-CPU worker node that has a private tmpfs
    over ``results``; torn down after the module's tests."""
    tmp_path = tmp_path_factory.mktemp("cluster")
    results = tmp_path / "results"
    results.mkdir()
    port = _free_port()
    address = f"127.0.0.1:{port}"
    temp = tempfile.mkdtemp(prefix="mbbray", dir="/tmp")   # short: Ray's socket paths must stay < 108 chars
    env = {**os.environ, "RAY_DISABLE_USAGE_STATS": "1"}
    cli, procs = _ray_cli(), []
    try:
        procs.append(subprocess.Popen(
            [cli, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=0",
             "--include-dashboard=false", f"--temp-dir={temp}", "--disable-usage-stats", "--block"],
            env=env, start_new_session=True, stdout=open(tmp_path / "head.log", "w"), stderr=subprocess.STDOUT))
        deadline = time.monotonic() + 60
        while subprocess.run([cli, "status", f"--address={address}"], env=env, capture_output=True).returncode:
            assert procs[0].poll() is None and time.monotonic() < deadline, (tmp_path / "head.log").read_text()
            time.sleep(0.5)
        procs.append(subprocess.Popen(
            ["unshare", "-m", "--propagation", "private", "sh", "-c",
             f"mount -t tmpfs tmpfs {results} && exec {cli} start --address={address} --node-ip-address=127.0.0.1 "
             f"--num-cpus=1 --disable-usage-stats --block"],
            env=env, start_new_session=True, stdout=open(tmp_path / "worker.log", "w"), stderr=subprocess.STDOUT))
        ray.init(address=address, log_to_driver=False)
        while sum(n["Alive"] for n in ray.nodes()) < 2:
            assert procs[1].poll() is None and time.monotonic() < deadline, (tmp_path / "worker.log").read_text()
            time.sleep(0.5)
        yield address, results
    finally:
        ray.shutdown()
        for proc in reversed(procs):   # the worker first: its raylet would wait for the head
            _kill(proc)
        _kill_leftovers([address, temp])
        shutil.rmtree(temp, ignore_errors=True)


def _interrupted_cell(sweep, results, monkeypatch):
    """Seed 1 of the sweep trained here up to a checkpoint at 128 steps, as a killed run leaves it."""
    from mbb_suite.experiments import runner

    cfg = [c for c in sweep.cells() if c.seed == 1][0]
    cfg.checkpoint_every = 128
    original = runner._Progress._write_row

    def dies_after_128(self, t):
        if t > 128:
            raise KeyboardInterrupt("killed")
        original(self, t)

    monkeypatch.setattr(runner._Progress, "_write_row", dies_after_128)
    with pytest.raises(KeyboardInterrupt):
        runner.train(cfg)
    monkeypatch.setattr(runner._Progress, "_write_row", original)
    run = cfg.run_dir()
    assert (run / "checkpoint.zip").exists() and not (run / "DONE").exists()
    return run


def test_a_sweep_on_a_worker_without_the_drivers_disk_brings_every_cell_back(cluster, tmp_path, monkeypatch):
    from mbb_suite.experiments.sweep import load_sweep, run_sweep

    address, results = cluster
    monkeypatch.setenv("RAY_DISABLE_USAGE_STATS", "1")

    @ray.remote(num_cpus=1)
    def where(path):
        return os.path.exists(path), ray.get_runtime_context().get_node_id()

    (results / "driver-only").write_text("x")
    seen, node = ray.get(where.remote(str(results / "driver-only")))
    assert not seen and node != ray.get_runtime_context().get_node_id(), "the worker node shares the results folder"
    (results / "driver-only").unlink()

    path = tmp_path / "cluster.toml"
    path.write_text(SWEEP.replace('name = "cluster"', f'name = "cluster"\nout = "{results}"'))
    sweep = load_sweep(path)
    partial = _interrupted_cell(sweep, results, monkeypatch)   # resumed on the worker from the driver's copy
    first_row = (partial / "progress.csv").read_text().splitlines()[1]
    first = run_sweep(sweep, "ray", address=address, progress=False)
    assert [r["status"] for r in first] == ["done", "done"], first
    for seed in (0, 1):
        run = results / "car" / "ppo-baseline-lam1" / f"seed{seed}"
        assert (run / "DONE").read_text() == "256\n"
        assert (run / "model.zip").stat().st_size > 0 and len((run / "progress.csv").read_text().splitlines()) == 3
        assert not (run / "lock").exists() and not (run / "checkpoint.zip").exists()
    assert (partial / "progress.csv").read_text().splitlines()[1] == first_row   # resumed, not restarted
    again = run_sweep(sweep, "ray", address=address, progress=False)   # finished here: nothing is sent
    assert [r["status"] for r in again] == ["skipped", "skipped"], again


def test_a_worker_that_cannot_read_the_vm_gets_its_bytes(cluster):
    """The V^M travels with the job: the worker trains with a byte-identical copy (same sha256, same identity)."""
    from dataclasses import replace

    from mbb_suite.experiments.spec import RunConfig, resolve
    from mbb_suite.experiments.cluster import vm_copy
    from mbb_suite.paths import data_dir

    _, results = cluster
    hidden = results / "vm_vi_car.pt"   # in the folder the worker does not see
    shutil.copy(data_dir("baselines") / "vm_vi_car.pt", hidden)
    spec = resolve(RunConfig(task="car", variant="vi-fixed", vm=str(hidden), out=str(results)))
    ship = {"vm": {spec.vm_path: ray.put(hidden.read_bytes())}}

    @ray.remote(num_cpus=1)
    def on_the_worker(spec, ship):
        import hashlib

        from mbb_suite.experiments.cell import load_vm

        folder = Path(tempfile.mkdtemp(prefix="mbb-vm-"))
        try:
            copy = vm_copy(spec, ship, folder)
            vm = load_vm(replace(spec, vm_file=copy))
            return (os.path.exists(spec.vm_path), copy and hashlib.sha256(Path(copy).read_bytes()).hexdigest(),
                    vm is not None)
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    seen, sha, loaded = ray.get(on_the_worker.remote(spec, ship))
    assert not seen and sha == spec.vm_sha256 and loaded
