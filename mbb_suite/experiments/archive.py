"""The stored evidence (``docs/design.md`` D13): an archive of finished cells, committed at ``baselines/archive/``.

Layout (``docs/archive.md``)::

    baselines/archive/manifest.json      every cell: id, key, identity, task, algo, variant, lam, seed,
                                         timesteps, protocol, engine, bytes, sha256; and a figures table
    baselines/archive/cells/<id>.npz     one finished cell, loadable with np.load(..., allow_pickle=False)

A cell's ``.npz`` holds ``identity`` and ``config`` (its ``config.json``, as one string), ``progress_csv_gz``
(its ``progress.csv`` gzip-compressed, as uint8), ``final`` (JSON: the last row's mean_return,
success_rate and trap_rate, the last eval_return and eval_success, the steps trained, the KL stops)
and ``weights/<name>``: the trained policy's tensors -- PPO: the policy's ``state_dict`` (the actor with
its ``log_std`` and the features extractor's normaliser buffers, the value head or ghost V^pi that
replays draw), without a frozen V^M (``*-fixed``: the artifact the config names, rebuilt with the
model); TD3: ``actor.*`` only (no critics). An arena family's cell (docs/design.md D12) also holds
``eval_arenas``: its ``eval_arenas.json`` (the arena experiment's held-out evaluation), byte for byte;
its manifest entry adds ``family`` and ``n_arenas``. Parameters are float32 as trained; the running normaliser's
sums stay float64 (so a rebuilt policy acts bit for bit as the trained one). No optimiser state and no
pickles. The bytes of a cell are a function of its content (fixed zip timestamps, gzip without
mtime), so adding the same cell again is a no-op and another content under the same id is refused.

The id is ``<task folder>__<cell>__seed<k>__<identity>``; the key is the cell's folder below its
results root (the ablation ledger's convention, ``car/ppo-vi-fixed-lam0.95-paper/seed0``). The root is
``root=`` / ``--root``, else ``$MBB_ARCHIVE``, else the shipped ``baselines/archive``.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import os
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from mbb_suite.io.atomic import atomic_path, write_text
from mbb_suite.io.checks import UserError

ARCHIVE_ENV = "MBB_ARCHIVE"
FORMAT = 1
MANIFEST = "manifest.json"
ENTRY_FIELDS = ("id", "key", "identity", "task", "algo", "variant", "lam", "seed", "timesteps", "protocol",
                "engine", "bytes", "sha256")
ARENA_FIELDS = ("family", "n_arenas")   # an arena family's cell only (None in `list --json` for a task's cell)
EVAL_FILE = "eval_arenas.json"          # mbb_suite.experiments.arenas.EVAL_FILE (not imported: no cycle)
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def archive_root(root: "str | Path | None" = None) -> Path:
    """``root``, else ``$MBB_ARCHIVE``, else the shipped ``baselines/archive``."""
    if root is not None:
        return Path(root)
    if os.environ.get(ARCHIVE_ENV, "").strip():
        return Path(os.environ[ARCHIVE_ENV]).expanduser()
    from mbb_suite.paths import data_dir

    return data_dir("baselines") / "archive"


def read_manifest(root: "str | Path | None" = None) -> dict:
    """The manifest (an empty one where the archive has none yet)."""
    path = archive_root(root) / MANIFEST
    if not path.exists():
        return {"format": FORMAT, "cells": [], "figures": {}}
    try:
        manifest = json.loads(path.read_text())
    except ValueError as exc:
        raise UserError(f"{path}: not JSON ({exc})") from None
    manifest.setdefault("cells", [])
    manifest.setdefault("figures", {})
    return manifest


def _write_manifest(root: Path, manifest: dict) -> None:
    manifest = {**manifest, "format": FORMAT, "cells": sorted(manifest["cells"], key=lambda e: e["id"])}
    write_text(root / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True) + "\n")


def set_figure(name: str, cells: "list[str]", rebuildable: bool, why: str = "",
               root: "str | Path | None" = None, items: "list[str] | None" = None,
               extra: "dict | None" = None) -> dict:
    """Record a figure in the manifest's ``figures`` table: the keys of its cells, whether it rebuilds
    from the archive and, if not, why (``verify`` then checks its cells are present); ``items``: the
    study items a study's table rebuilds (:mod:`mbb_suite.experiments.ablations_archived`); ``extra``:
    more fields of the entry (the arena experiment's ``experiment`` and ``settings``)."""
    root = archive_root(root)
    manifest = read_manifest(root)
    manifest["figures"][name] = {"cells": sorted(cells), "rebuildable": bool(rebuildable), "why": why,
                                 **({"items": sorted(items)} if items is not None else {}), **(extra or {})}
    _write_manifest(root, manifest)
    return manifest["figures"][name]


def list_cells(root: "str | Path | None" = None) -> list[dict]:
    """The manifest's entries, sorted by id."""
    return sorted(read_manifest(root)["cells"], key=lambda e: e["id"])


def lookup(key: str, identity: str, root: "str | Path | None" = None) -> "dict | None":
    """The entry of the cell with folder ``key`` (below its results root) and ``identity``, None if absent."""
    return next((e for e in list_cells(root) if e["key"] == key and e["identity"] == identity), None)


def cell_id(key: str, identity: str) -> str:
    return f"{key.replace('/', '__')}__{identity}"


def cell_path(cell: str, root: "str | Path | None" = None) -> Path:
    return archive_root(root) / "cells" / f"{cell}.npz"


# --- one cell's file ---------------------------------------------------------------------------------

def _npz_bytes(arrays: dict) -> bytes:
    """An ``.npz`` whose bytes depend on the arrays only (sorted names, fixed timestamps)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            info.compress_type, info.external_attr = zipfile.ZIP_DEFLATED, 0o644 << 16
            data = io.BytesIO()
            np.lib.format.write_array(data, np.asarray(arrays[name]), allow_pickle=False)
            zf.writestr(info, data.getvalue(), compresslevel=9)
    return buffer.getvalue()


def _final(rows: list[dict]) -> dict:
    def number(row, column):
        text = (row or {}).get(column, "")
        return None if text in ("", None, "nan") else float(text)

    last = rows[-1] if rows else {}
    evaluated = next((r for r in reversed(rows) if number(r, "eval_return") is not None), None)
    return {"timesteps": int(last["timesteps"]) if last else None, "mean_return": number(last, "mean_return"),
            "success_rate": number(last, "success_rate"), "trap_rate": number(last, "trap_rate"),
            "eval_return": number(evaluated, "eval_return"), "eval_success": number(evaluated, "eval_success"),
            "eval_timesteps": int(evaluated["timesteps"]) if evaluated else None}


def _frozen_vm(config: dict) -> bool:
    """A PPO arm whose V^M never trains (``*-fixed``): the artifact the config names, rebuilt with the model."""
    return config["run"].get("variant", "baseline").endswith("-fixed")


def _weights(model, config: dict) -> dict:
    """The tensors a rebuilt model needs (module docstring), as numpy arrays."""
    state = model.policy.state_dict()
    if config["run"].get("algo", "ppo") == "td3":
        keep = {k: v for k, v in state.items() if k.startswith("actor.")}
    else:
        keep = {k: v for k, v in state.items() if not (_frozen_vm(config) and k.startswith("value_model."))}
    return {k: v.detach().cpu().numpy().copy() for k, v in keep.items()}


def evaluation_problem(folder: "str | Path", config: dict) -> "str | None":
    """Why an arena family's finished cell in ``folder`` cannot be archived yet (None: it can, or it is a
    task's cell): its held-out evaluation (``eval_arenas.json``) is missing, unreadable or of another
    identity or number of train arenas."""
    arenas = config.get("arenas")
    if not arenas:
        return None
    path = Path(folder) / EVAL_FILE
    hint = "evaluate it with `mbb-suite arenas-experiment` (the same settings) first"
    if not path.is_file():
        return f"not evaluated (no {EVAL_FILE}): {hint}"
    try:
        ev = json.loads(path.read_text())
    except ValueError:
        return f"{EVAL_FILE} is not JSON: {hint}"
    identity = config.get("identity") or ""
    if ev.get("identity") != identity or ev.get("n_train_arenas") != arenas.get("n_arenas"):
        return (f"{EVAL_FILE} is of identity {ev.get('identity')} and {ev.get('n_train_arenas')} train arenas, the "
                f"cell {identity} and {arenas.get('n_arenas')}: {hint}")
    if not all(isinstance(ev.get(split), dict) and "success_rate" in ev[split] for split in ("test", "train")):
        return f"{EVAL_FILE} lacks the test or train results: {hint}"
    return None


def _load_model(folder: Path, config: dict):
    from mbb_suite.rl import MBBPPO, MBBTD3

    cls = MBBTD3 if config["run"].get("algo", "ppo") == "td3" else MBBPPO
    return cls.load(folder / "model.zip", device="cpu")


def cell_bytes(folder: "str | Path", key: str) -> tuple[dict, bytes]:
    """``(manifest entry without bytes/sha256, file bytes)`` of the finished cell in ``folder``."""
    from mbb_suite.experiments.curves import read_progress
    from mbb_suite.experiments.spec import recorded_identity_of

    folder = Path(folder)
    config_text = (folder / "config.json").read_text()
    config = json.loads(config_text)
    identity = config.get("identity") or recorded_identity_of(config)
    if recorded_identity_of(config) != identity:
        raise UserError(f"{folder}: config.json records identity {identity}, its fields digest to "
                        f"{recorded_identity_of(config)}")
    problem = evaluation_problem(folder, config)
    if problem:
        raise UserError(problem)
    progress = (folder / "progress.csv").read_bytes()
    rows = read_progress(folder / "progress.csv")
    model = _load_model(folder, config)
    final = {**_final(rows), "num_timesteps": int(model.num_timesteps), "done": (folder / "DONE").read_text(),
             "kl_stops": ([int(k) for k in model.epochs_stopped] if getattr(model, "kl_stop", None) is not None
                          else None)}
    arenas = config.get("arenas")
    evaluation = (folder / EVAL_FILE).read_text() if arenas else None
    if evaluation is not None:   # the held-out evaluation's success rates, beside the training's
        ev = json.loads(evaluation)
        final.update({f"{split}_success_rate": ev[split]["success_rate"] for split in ("test", "train")})
    arrays = {"format": np.array(FORMAT), "identity": np.array(identity), "config": np.array(config_text),
              "final": np.array(json.dumps(final, sort_keys=True)),
              "progress_csv_gz": np.frombuffer(gzip.compress(progress, compresslevel=9, mtime=0), dtype=np.uint8)}
    arrays.update({f"weights/{k}": v for k, v in _weights(model, config).items()})
    if evaluation is not None:
        arrays["eval_arenas"] = np.array(evaluation)
    run = config["run"]
    algo = run.get("algo", "ppo")
    entry = {"id": cell_id(key, identity), "key": key, "identity": identity,
             "task": (config.get("folder") or {}).get("task", key.split("/")[0]), "algo": algo,
             "variant": run.get("variant", "baseline"), "lam": float(run.get("lam", 1.0)) if algo == "ppo" else None,
             "seed": int(run.get("seed", 0)), "timesteps": int(config.get("total_timesteps", 0)),
             "protocol": (config.get("protocol") or {}).get("name", run.get("protocol", "fair")),
             "engine": config.get("engine", run.get("engine", "sb3"))}
    if arenas:
        entry.update(family=arenas.get("family"), n_arenas=int(arenas["n_arenas"]))
    return entry, _npz_bytes(arrays)


def _key_of(folder: Path, config: dict) -> str:
    """The cell's folder below its results root: ``<task folder>/<cell>/seed<k>`` from config.json."""
    names = config.get("folder") or {}
    if names.get("task") and names.get("cell"):
        return f"{names['task']}/{names['cell']}/seed{int(config['run'].get('seed', 0))}"
    return "/".join(folder.resolve().parts[-3:])


def find_cells(results_dirs) -> tuple[list[Path], list[Path], list[str]]:
    """``(finished, unfinished, problems)``: every cell folder (a ``config.json`` of a training run) below
    each folder of ``results_dirs``."""
    finished, unfinished, problems = [], [], []
    for root in results_dirs:
        root = Path(root)
        if not root.is_dir():
            problems.append(f"{root}: no such folder")
            continue
        for path in sorted(root.rglob("config.json")):
            try:
                config = json.loads(path.read_text())
            except (OSError, ValueError):
                problems.append(f"{path}: unreadable config.json")
                continue
            if not isinstance(config, dict) or "run" not in config:
                continue   # not a training cell (another tool's config)
            (finished if (path.parent / "DONE").exists() and (path.parent / "model.zip").exists()
             and evaluation_problem(path.parent, config) is None else unfinished).append(path.parent)
    return finished, unfinished, problems


def _unfinished_reason(folder: Path) -> str:
    if (folder / "DONE").exists() and (folder / "model.zip").exists():
        try:
            return evaluation_problem(folder, json.loads((folder / "config.json").read_text())) or "unfinished"
        except (OSError, ValueError):
            pass
    return "unfinished (no DONE or model.zip)"


def add(results_dirs, root: "str | Path | None" = None, skip_unfinished: bool = False) -> dict:
    """Archive every finished cell below ``results_dirs``. Refuses (``UserError``, nothing written) an
    unfinished cell (no ``DONE``, or an arena family's cell without its held-out evaluation;
    ``skip_unfinished``: listed as skipped instead) and a cell whose id is
    archived with other bytes, naming them; the same cell again is a no-op. Cell files are written
    atomically, the manifest last. Returns ``{"added": [ids], "same": [ids], "skipped": [folders]}``."""
    root = archive_root(root)
    manifest = read_manifest(root)
    known = {e["id"]: e for e in manifest["cells"]}
    finished, unfinished, problems = find_cells(results_dirs)
    if unfinished and not skip_unfinished:
        problems += [f"{f}: {_unfinished_reason(f)}" for f in unfinished]
    new, same, seen = {}, [], {}
    for folder in finished:
        config = json.loads((folder / "config.json").read_text())
        try:
            entry, data = cell_bytes(folder, _key_of(folder, config))
        except (UserError, OSError, ValueError) as exc:
            problems.append(f"{folder}: {exc}")
            continue
        entry.update(bytes=len(data), sha256=hashlib.sha256(data).hexdigest())
        cid = entry["id"]
        if cid in seen and seen[cid][0]["sha256"] != entry["sha256"]:
            problems.append(f"{folder}: {cid} also found in {seen[cid][1]} with other content")
        seen[cid] = (entry, folder)
        if cid in known and known[cid]["sha256"] != entry["sha256"]:
            problems.append(f"{folder}: {cid} is archived with other content (sha256 {known[cid]['sha256'][:12]}, "
                            f"this cell {entry['sha256'][:12]}): the archive never overwrites a cell")
        elif cid in known:
            same.append(cid)
        else:
            new[cid] = (entry, data)
    if problems:
        raise UserError("archive add refused, nothing written: " + "; ".join(problems))
    for cid, (entry, data) in sorted(new.items()):
        with atomic_path(cell_path(cid, root), fsync=True) as tmp:
            tmp.write_bytes(data)
    if new or not (root / MANIFEST).exists():
        manifest["cells"] = [*manifest["cells"], *(entry for entry, _ in new.values())]
        _write_manifest(root, manifest)
    return {"added": sorted(new), "same": sorted(set(same)), "skipped": [str(f) for f in unfinished]}


def read_cell(cell: str, root: "str | Path | None" = None) -> dict:
    """One archived cell, its checksum checked against the manifest: ``entry``, ``config`` (dict),
    ``config_text``, ``progress_csv`` (text), ``final`` (dict), ``weights`` ({name: array}) and
    ``eval_arenas`` (an arena family's cell: its ``eval_arenas.json`` text; else None)."""
    entry = next((e for e in list_cells(root) if e["id"] == cell), None)
    if entry is None:
        raise UserError(f"archive {archive_root(root)}: no cell {cell!r} (`mbb-suite archive list` shows them)")
    data = cell_path(cell, root).read_bytes()
    if hashlib.sha256(data).hexdigest() != entry["sha256"]:
        raise UserError(f"{cell_path(cell, root)}: sha256 differs from the manifest's (`mbb-suite archive verify`)")
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    config_text = str(arrays["config"])
    return {"entry": entry, "config": json.loads(config_text), "config_text": config_text,
            "progress_csv": gzip.decompress(arrays["progress_csv_gz"].tobytes()).decode(),
            "final": json.loads(str(arrays["final"])), "identity": str(arrays["identity"]),
            "eval_arenas": str(arrays["eval_arenas"]) if "eval_arenas" in arrays else None,
            "weights": {k[len("weights/"):]: v for k, v in arrays.items() if k.startswith("weights/")}}


def verify(root: "str | Path | None" = None) -> list[str]:
    """Problems of the archive (empty: none): every file's bytes and sha256 against the manifest, every
    cell's identity recomputed from its stored config against the manifest's and the id's, no file
    outside the manifest, every figure's cells present; an arena family's cell: its manifest ``family`` and
    ``n_arenas`` those of its config, its stored evaluation of its identity and train arenas."""
    from mbb_suite.experiments.spec import recorded_identity_of

    root = archive_root(root)
    problems = []
    try:
        manifest = read_manifest(root)
    except UserError as exc:
        return [str(exc)]
    entries = manifest["cells"]
    for entry in entries:
        missing = [f for f in ENTRY_FIELDS if f not in entry]
        if missing:
            problems.append(f"manifest entry {entry.get('id')}: missing {', '.join(missing)}")
            continue
        path, cid = cell_path(entry["id"], root), entry["id"]
        if not path.is_file():
            problems.append(f"{cid}: file {path} missing")
            continue
        data = path.read_bytes()
        if len(data) != entry["bytes"] or hashlib.sha256(data).hexdigest() != entry["sha256"]:
            problems.append(f"{cid}: {path.name} has {len(data)} bytes, sha256 {hashlib.sha256(data).hexdigest()[:12]}"
                            f"; the manifest says {entry['bytes']} bytes, sha256 {entry['sha256'][:12]}")
            continue
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                stored, config = str(npz["identity"]), json.loads(str(npz["config"]))
                evaluation = json.loads(str(npz["eval_arenas"])) if "eval_arenas" in npz.files else None
        except Exception as exc:  # noqa: BLE001  (a file with the right checksum but broken content)
            problems.append(f"{cid}: unreadable ({type(exc).__name__}: {exc})")
            continue
        recomputed = recorded_identity_of(config)
        if not (recomputed == stored == entry["identity"] and cid.endswith(f"__{recomputed}")):
            problems.append(f"{cid}: identity recomputed from its config {recomputed}, stored {stored}, "
                            f"manifest {entry['identity']}")
        if cid != cell_id(entry["key"], entry["identity"]):
            problems.append(f"{cid}: id does not match key {entry['key']} and identity {entry['identity']}")
        arenas = config.get("arenas")
        if arenas or any(entry.get(f) is not None for f in ARENA_FIELDS):
            arenas = arenas or {}
            if (entry.get("family"), entry.get("n_arenas")) != (arenas.get("family"), arenas.get("n_arenas")):
                problems.append(f"{cid}: manifest family {entry.get('family')} n_arenas {entry.get('n_arenas')}, its "
                                f"config {arenas.get('family')} {arenas.get('n_arenas')}")
            if evaluation is None:
                problems.append(f"{cid}: an arena family's cell without its held-out evaluation ({EVAL_FILE})")
            elif (evaluation.get("identity"), evaluation.get("n_train_arenas")) != (stored, arenas.get("n_arenas")):
                problems.append(f"{cid}: its stored evaluation is of identity {evaluation.get('identity')} and "
                                f"{evaluation.get('n_train_arenas')} train arenas")
    listed = {e.get("id") for e in entries}
    for path in sorted((root / "cells").glob("*.npz")) if (root / "cells").is_dir() else []:
        if path.stem not in listed:
            problems.append(f"{path.name}: not in the manifest")
    keys = {e.get("key") for e in entries}
    for name, figure in sorted(manifest["figures"].items()):
        for key in figure.get("cells", []):
            if key not in keys:
                problems.append(f"figure {name}: cell {key} not archived")
    return problems


def materialise(cell: str, dest: "str | Path", root: "str | Path | None" = None) -> Path:
    """Write the archived cell as a run folder ``dest`` (``config.json``, ``progress.csv``, ``DONE`` and a
    ``model.zip`` rebuilt by ``build_model`` from the config with the stored weights; an arena family's
    cell also its ``eval_arenas.json``), so that ``mbb-suite replay --run DEST``, ``mbb-suite eval --policy
    DEST`` and the arena experiment's report work on it. Refuses a ``dest`` that holds another run."""
    import torch

    from mbb_suite.experiments.cell import build_model, make_env
    from mbb_suite.experiments.runner import save_model
    from mbb_suite.experiments.spec import from_config

    stored = read_cell(cell, root)
    dest = Path(dest)
    if (dest / "config.json").exists():
        old = json.loads((dest / "config.json").read_text()).get("identity")
        if old != stored["identity"]:
            raise UserError(f"{dest} holds another run (identity {old}): materialise into another folder")
    spec = from_config(stored["config"], out=dest.parent)
    env = make_env(spec)
    try:
        model = build_model(spec, env)
        tensors = {k: torch.from_numpy(np.array(v)) for k, v in stored["weights"].items()}
        missing, unexpected = model.policy.load_state_dict(tensors, strict=False)
        allowed = ("value_model.",) + (("actor_target.", "critic.", "critic_target.") if spec.algo == "td3" else ())
        wrong = [k for k in missing if not k.startswith(allowed)] + list(unexpected)
        if wrong:
            raise UserError(f"{cell}: stored weights do not fit the model built from its config "
                            f"({', '.join(wrong[:5])})")
        if spec.algo == "td3":
            model.policy.actor_target.load_state_dict(model.policy.actor.state_dict())
        model.num_timesteps = int(stored["final"].get("num_timesteps") or spec.total_timesteps)
        if stored["final"].get("kl_stops") is not None:
            model.epochs_stopped = list(stored["final"]["kl_stops"])
        dest.mkdir(parents=True, exist_ok=True)
        write_text(dest / "config.json", stored["config_text"])
        write_text(dest / "progress.csv", stored["progress_csv"])
        save_model(model, dest / "model.zip")
        if stored["eval_arenas"] is not None:
            write_text(dest / EVAL_FILE, stored["eval_arenas"])
        write_text(dest / "DONE", stored["final"].get("done") or f"{model.num_timesteps}\n")
    finally:
        env.close()
    return dest


@contextmanager
def materialised(cell: str, root: "str | Path | None" = None):
    """A temporary run folder of the archived cell (:func:`materialise`), removed afterwards."""
    with tempfile.TemporaryDirectory(prefix="mbb-archive-") as tmp:
        yield materialise(cell, Path(tmp) / "run", root)
