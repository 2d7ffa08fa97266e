"""Ray sweeps on nodes that need not share the driver's disk (``mbb-suite sweep --backend ray``).

The driver (:func:`mbb_suite.experiments.sweep.run_cells`) sends each job with :func:`ray_job`: its
specs with absolute folders, each cell's folder as the driver has it (a started cell's checkpoint and
progress: resuming works from any node) and its V^M's bytes (once per file, in the object store). A
task (:func:`run_cell_ray`) on the driver's node that sees the driver's results folders (same device
and inode) trains in place; anywhere else it trains in a temporary folder, reading the V^M from a
byte-identical copy where it cannot read the spec's path (:func:`vm_copy`; the sha256 the identity
counts is checked, and ``CellSpec.vm_file`` points at the copy), and sends the cells' files back
whatever the end (done, failed, stopped with a checkpoint). :func:`write_back` writes them into the
driver's folders under each cell's lock, file by file atomically and ``DONE`` last, so a sweep's
"done" means the files are on the driver. Ray itself is imported only inside the functions.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

from mbb_suite.experiments.spec import CellSpec
from mbb_suite.io.atomic import atomic_path
from mbb_suite.io.checks import UserError
from mbb_suite.io.locks import FileLock, LockedError


def job_specs(job: dict) -> list:
    return list(job["specs"]) if "specs" in job else [job["spec"]]


def with_specs(job: dict, specs: list) -> dict:
    return {**job, "specs": specs} if "specs" in job else {**job, "spec": specs[0]}


def batch_job(specs: list) -> dict:
    """A job training ``specs`` (cells of one arm) as one batch (``--engine batched``)."""
    return {"label": f"{specs[0].run_dir.parent} seeds {','.join(str(s.seed) for s in specs)}",
            "specs": specs, "batch": [str(s.run_dir) for s in specs]}


def split_finished(job: dict) -> "tuple[dict | None, dict | None]":
    """``(the job's cells finished in this machine's folder, the others)`` as two jobs (None: no such
    cells); a job without a spec (it fails at once) counts as finished: it runs here."""
    if "specs" not in job and job.get("spec") is None:
        return job, None
    specs = job_specs(job)
    done = [s for s in specs if (s.run_dir / "DONE").exists()]
    todo = [s for s in specs if not (s.run_dir / "DONE").exists()]
    if "specs" not in job:
        return (job, None) if done else (None, job)
    return (batch_job(done) if done else None), (batch_job(todo) if todo else None)


def cell_names(folder: Path) -> list[str]:
    """A cell folder's files (relative paths), without its lock and leftover temporary files."""
    if not folder.is_dir():
        return []
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                  if p.is_file() and p.name != "lock" and not (p.name.startswith(".") and p.name.endswith(".tmp")))


def cell_files(folder: Path) -> dict:
    """A cell folder's files as ``{relative path: bytes}`` (:func:`cell_names`)."""
    return {name: (folder / name).read_bytes() for name in cell_names(folder)}


def write_cell_files(folder: Path, files: dict) -> None:
    """Make ``folder`` hold ``files`` (its lock aside): each file written atomically, the files the cell no
    longer has removed, ``DONE`` last, so that a write stopped halfway leaves an unfinished cell (the
    next run resumes or restarts it), never a finished one with missing files."""
    for name in files:
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise ValueError(f"refusing to write {name!r} outside {folder}")
    folder.mkdir(parents=True, exist_ok=True)
    for name in sorted(set(files) - {"DONE"}):
        with atomic_path(folder / name) as tmp:
            tmp.write_bytes(files[name])
    for name in set(cell_names(folder)) - set(files):
        (folder / name).unlink()
    if "DONE" in files:
        with atomic_path(folder / "DONE", fsync=True) as tmp:
            tmp.write_bytes(files["DONE"])


def ray_job(job: dict, node: str, vm_refs: dict) -> dict:
    """The job a Ray task gets: its specs with absolute folders, and ``ship``: this node's id, the
    identity (device, inode) of each results folder (a task that sees the same one on this node trains
    in place), each cell's folder as it is here (files, for resuming anywhere) and a reference to each
    V^M file's bytes in the object store (put once per file). ``{"error": ...}`` where another process
    holds a cell's folder."""
    import ray

    specs = [replace(s, run_dir=s.run_dir.absolute()) for s in job_specs(job)]
    roots, cells = {}, []
    for spec in specs:
        if (spec.run_dir / "lock").exists():
            try:   # fail now, as a local worker would, rather than train a copy that cannot be written back
                with FileLock(spec.run_dir / "lock", what=str(spec.run_dir)):
                    pass
            except LockedError as exc:
                return {"error": f"{type(exc).__name__}: {exc}"}
        root = Path(spec.run.out).absolute()
        root.mkdir(parents=True, exist_ok=True)
        stat = root.stat()
        roots[str(root)] = (stat.st_dev, stat.st_ino)
        cells.append({"dir": str(spec.run_dir), "files": cell_files(spec.run_dir)})
        if spec.vm_path is not None and spec.vm_path not in vm_refs:
            vm_refs[spec.vm_path] = ray.put(Path(spec.vm_path).read_bytes())
    vm = {s.vm_path: vm_refs[s.vm_path] for s in specs if s.vm_path is not None}
    return {**with_specs(job, specs), "ship": {"node": node, "roots": roots, "cells": cells, "vm": vm}}


def sees_driver_disk(ship: dict) -> bool:
    """Whether this task runs on the driver's node and sees its results folders (same device and inode)."""
    import ray

    if ray.get_runtime_context().get_node_id() != ship["node"]:
        return False
    for root, identity in ship["roots"].items():
        try:
            stat = os.stat(root)
        except OSError:
            return False
        if (stat.st_dev, stat.st_ino) != tuple(identity):
            return False
    return True


def vm_copy(spec: CellSpec, ship: dict, folder: Path) -> "str | None":
    """Where this node reads the cell's V^M: None (``vm_path`` itself) where that file here has the
    spec's sha256, else a copy of the bytes the driver sent, checked against the sha256 the identity
    counts (so the cell keeps its identity)."""
    import hashlib

    import ray

    if spec.vm_path is None:
        return None
    try:
        if hashlib.sha256(Path(spec.vm_path).read_bytes()).hexdigest() == spec.vm_sha256:
            return None
    except OSError:
        pass
    data = ray.get(ship["vm"][spec.vm_path])
    if hashlib.sha256(data).hexdigest() != spec.vm_sha256:
        raise UserError(f"the V^M {spec.vm_path} sent by the driver has sha256 {hashlib.sha256(data).hexdigest()}, "
                        f"the cell was resolved with {spec.vm_sha256}: it changed during the sweep")
    copy = folder / "vm" / spec.vm_sha256[:16] / Path(spec.vm_path).name
    copy.parent.mkdir(parents=True, exist_ok=True)
    copy.write_bytes(data)
    return str(copy)


def run_cell_ray(job: dict, progress: str, run_cell) -> dict:
    """A Ray task running ``run_cell(job, progress)`` (the sweep's): ``{"result": the job's status,
    "files": each cell's files, or None}``, or ``{"error": ...}`` when the cells could not be set up
    here (the driver reports them failed). On the driver's
    node, seeing its results folder, the cells train in place (``files`` None); elsewhere they train in a
    temporary folder holding what the driver sent (a resumed cell's checkpoint and progress), and its
    files go back, whatever the end (done, interrupted with a checkpoint, failed)."""
    import shutil
    import socket
    import tempfile

    ship = job["ship"]
    if sees_driver_disk(ship):
        return {"result": relabel(run_cell(job, progress), job), "files": None}
    tmp = Path(tempfile.mkdtemp(prefix="mbb-cell-"))
    try:
        specs, local = job_specs(job), []
        try:
            for spec, cell in zip(specs, ship["cells"]):
                run_dir = tmp / spec.task_folder / spec.cell / f"seed{spec.seed}"
                write_cell_files(run_dir, cell["files"])
                local.append(replace(spec, run_dir=run_dir, vm_file=vm_copy(spec, ship, tmp)))
        except Exception as exc:  # noqa: BLE001  (reported as the cells' failure)
            return {"error": f"{type(exc).__name__}: {exc}"}
        result = run_cell(with_specs(job, local), progress)
        paths = [(str(s.run_dir), cell["dir"]) for s, cell in zip(local, ship["cells"])]
        for one in result["batch"] if "batch" in result else [result]:   # the driver's folders in messages
            for key in ("error", "traceback"):
                for here, there in paths:
                    if key in one:
                        one[key] = one[key].replace(here, there)
        return {"result": relabel(result, job), "files": [cell_files(s.run_dir) for s in local], "node": socket.gethostname()}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def relabel(result: dict, job: dict) -> dict:
    """A batch's statuses named by the job's labels (the folders as the sweep named them)."""
    for one, label in zip(result.get("batch", []), job.get("batch", [])):
        one["cell"] = label
    return result


def write_back(job: dict, reply: dict) -> dict:
    """The job's status, once the cells' files a task sent back are in this machine's folders (under
    each folder's lock; a folder another process finished meanwhile is kept as it is); a cell whose files
    could not be written is reported failed."""
    result = reply["result"]
    if reply["files"] is None:
        return result
    entries = result["batch"] if "batch" in result else [result]
    for i, (cell, files) in enumerate(zip(job["ship"]["cells"], reply["files"])):
        if files == cell["files"]:   # nothing changed (the cell failed before writing anything)
            continue
        folder = Path(cell["dir"])
        try:
            with FileLock(folder / "lock", what=str(folder)):
                if (folder / "DONE").exists():
                    entries[i].update(status="skipped", note=f"{folder} was finished by another process meanwhile: "
                                                              f"kept it, dropped the copy trained on {reply.get('node')}")
                else:
                    write_cell_files(folder, files)
        except Exception as exc:  # noqa: BLE001  (reported as the cell's failure)
            entries[i].update(status="failed", error=f"trained on {reply.get('node')}, but not written back to "
                                                     f"{folder}: {type(exc).__name__}: {exc}")
    return result
