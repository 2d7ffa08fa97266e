"""A solved V^M grid (:class:`VIResult`: values, node events, sweep history, metadata; V^M at a state
by multilinear interpolation) and its ``.npz`` artifact format: the payload checksum, atomic writes,
verified reads (shared with the MPC dataset and the fitted V^M), :func:`save` and :func:`load` with
their task / γ / D6 checks."""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mbb_suite import task as task_lib
from mbb_suite.vi import _kernels
from mbb_suite.vi.grid import Grid
from mbb_suite.vi.settings import VISettings

FORMAT_VERSION = 1


@dataclass
class VIResult:
    """A solved (or loaded) V^M grid.

    ``values`` has the grid's shape; ``events`` the event code of every node (``EVENTS``);
    ``history`` one row per sweep: ``[max |ΔV|, mean |ΔV|, seconds]``; ``metadata`` a JSON-able dict
    (task, task_hash, gamma, dt, vi_dt, grid, settings, mode, version, residual, converged, ...).
    """

    grid: Grid
    values: np.ndarray
    events: np.ndarray
    history: np.ndarray
    metadata: dict

    @property
    def axes(self) -> list[np.ndarray]:
        return self.grid.axes

    @property
    def gamma(self) -> float:
        return float(self.metadata["gamma"])

    @property
    def settings(self) -> VISettings:
        s = dict(self.metadata["settings"])
        g = s.pop("grid")
        grid = Grid(tuple(g["low"]), tuple(g["high"]), tuple(g["size"]), tuple(g["periodic"]))
        s = {k: (tuple(v) if isinstance(v, list) else v) for k, v in s.items()}
        return VISettings(grid=grid, **s)

    def value(self, states: np.ndarray) -> np.ndarray:
        """V^M by multilinear interpolation at states or observations ``(..., >= D)``: the first D
        entries are the reduced state (the D7a grid form; the rays are ignored)."""
        s = np.asarray(states, dtype=float)
        lead = s.shape[:-1]
        s = s[..., : self.grid.ndim].reshape(-1, self.grid.ndim)
        shape, strides, periodic = self.grid.kernel_args()
        out = _kernels.interpolate(np.ascontiguousarray(self.values, dtype=float).ravel(), shape, strides,
                                   periodic, self.grid.coords(s))
        return out.reshape(lead)

    def save(self, path: "str | Path") -> Path:
        return save(self, path)


CHECKSUM_KEY = "payload_sha256"


def npz_sha256(arrays: dict) -> str:
    """sha256 of an ``.npz`` artifact's payload: every array except ``metadata``, in name order, each
    as its name, dtype, shape and C-order bytes."""
    h = hashlib.sha256()
    for name in sorted(k for k in arrays if k != "metadata"):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def read_npz(path: "str | Path") -> dict:
    """All arrays of an ``.npz`` artifact, read eagerly (``allow_pickle=False``). A truncated or
    otherwise unreadable file raises ``ValueError`` naming the path."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise
    except Exception as exc:   # what np.load raises on a damaged file: BadZipFile, EOFError, OSError, ValueError, ...
        raise ValueError(f"{path}: unreadable artifact (truncated or not an .npz file): "
                         f"{type(exc).__name__}: {exc}") from exc


def verify_checksum(path: "str | Path", metadata: dict, actual: str) -> None:
    """Refuse a payload whose sha256 differs from ``metadata["payload_sha256"]`` (``ValueError`` naming
    the file). An artifact without a checksum (written before checksums existed) is accepted with a
    ``UserWarning`` asking to re-save it."""
    want = metadata.get(CHECKSUM_KEY)
    if want is None:
        warnings.warn(f"{path}: artifact has no payload checksum ({CHECKSUM_KEY}; written before checksums "
                      f"existed): it is loaded unverified; re-save it to protect it", UserWarning, stacklevel=3)
        return
    if want != actual:
        raise ValueError(f"{path}: payload checksum mismatch: the file is corrupt or was edited "
                         f"(recorded {CHECKSUM_KEY} {str(want)[:12]}..., payload has {actual[:12]}...)")


def read_npz_artifact(path: "str | Path") -> tuple[dict, dict]:
    """``(arrays, metadata)`` of an ``.npz`` artifact (VI grid or MPC dataset) after verifying its
    payload checksum; ``ValueError`` naming the path for an unreadable, corrupt or metadata-less file."""
    path = Path(path)
    arrays = read_npz(path)
    if "metadata" not in arrays:
        raise ValueError(f"{path}: field 'metadata': missing from the artifact")
    try:
        metadata = json.loads(str(arrays["metadata"]))
    except ValueError as exc:
        raise ValueError(f"{path}: field 'metadata': not valid JSON ({exc})") from exc
    if not isinstance(metadata, dict):
        raise ValueError(f"{path}: field 'metadata': expected a JSON object")
    verify_checksum(path, metadata, npz_sha256(arrays))
    return arrays, metadata


def save_npz(path: "str | Path", arrays: dict, metadata: dict) -> Path:
    """Write ``arrays`` and the JSON ``metadata`` (plus ``payload_sha256`` of the arrays) to ``path``
    atomically: a temp file beside it, then ``os.replace``. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(v) for k, v in arrays.items() if k != "metadata"}
    metadata = dict(metadata, **{CHECKSUM_KEY: npz_sha256(arrays)})
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays, metadata=np.array(json.dumps(metadata, sort_keys=True)))
        os.chmod(tmp, 0o644)                  # mkstemp makes it 0600; an artifact is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save(result: VIResult, path: "str | Path") -> Path:
    """Write ``result`` to ``path`` (``.npz``) atomically, with the ``payload_sha256`` of its arrays in
    the metadata (:func:`load` verifies it)."""
    arrays = {f"axis_{d}": ax for d, ax in enumerate(result.axes)}
    arrays.update(values=np.asarray(result.values, dtype=np.float64), events=np.asarray(result.events, np.int8),
                  history=np.asarray(result.history, dtype=np.float64))
    return save_npz(path, arrays, result.metadata)


def check_discount(metadata: dict, source: str, gamma: float | None, discount_override: bool = False) -> None:
    """D6 guard: an artifact marked ``discount_override`` (its V^M discounts ``discount_per_backup`` per
    ``vi_dt`` backup, not ``gamma`` per env step) is refused when the caller gives a ``gamma``, unless the
    caller also says ``discount_override=True`` (``ValueError`` naming ``discount_per_backup``)."""
    if gamma is None or discount_override or not metadata.get("discount_override"):
        return
    per, vi_dt = metadata.get("discount_per_backup"), metadata.get("vi_dt")
    per = f"{per:g}" if isinstance(per, (int, float)) else repr(per)
    vi_dt = f"{vi_dt:g}" if isinstance(vi_dt, (int, float)) else repr(vi_dt)
    raise ValueError(f"{source}: field 'discount_per_backup': artifact discounts {per} per {vi_dt} s backup, "
                     f"not gamma per step (D6 overridden); pass discount_override=True to use it")


def _check(metadata: dict, task: task_lib.Task, gamma: float | None, source: str,
           discount_override: bool = False) -> None:
    """A VI grid is valid for every task with its model hash (reduced model and its sets, arena,
    rewards, tilt, dt): e.g. ``car`` and ``car_v0`` share one; a changed goal or model refuses it.
    With a ``gamma``, an artifact whose discount overrides D6 needs ``discount_override=True``
    (:func:`check_discount`)."""
    if metadata.get("model_hash") != task.model_hash:
        raise ValueError(f"{source}: field 'model_hash': artifact was solved for task {metadata.get('task')!r} "
                         f"with model hash {metadata.get('model_hash')!r}, but {task.label} has "
                         f"{task.model_hash!r} (its reduced model, goal, obstacles or rewards differ: "
                         f"re-run `mbb-suite vi --task {task.name}`)")
    check_discount(metadata, source, gamma, discount_override)
    if gamma is not None and not math.isclose(float(metadata.get("gamma", math.nan)), float(gamma),
                                              rel_tol=0.0, abs_tol=1e-12):
        raise ValueError(f"{source}: field 'gamma': artifact has gamma={metadata.get('gamma')!r}, caller expects "
                         f"gamma={gamma!r} (D6: V^M must use the RL discount)")


def load(path: "str | Path", task: "str | Path | task_lib.Task", gamma: float | None, *,
         discount_override: bool = False) -> VIResult:
    """Load an artifact and check it against ``task`` (its model hash) and ``gamma``.

    Raises ``ValueError`` naming the field (``model_hash``, ``gamma``, or a missing array)
    when the artifact does not match, and naming the file when it is unreadable (truncated) or its
    payload checksum does not match (corrupt or edited); an artifact without a checksum loads with a
    warning (:func:`verify_checksum`). ``gamma=None`` skips the γ check (for inspection only).
    An artifact with ``discount_override: true`` (``[vi] discount_per_backup``, the imported reference
    grid) is refused when ``gamma`` is given (field ``discount_per_backup``) unless
    ``discount_override=True``.
    """
    path = Path(path)
    task = task_lib.load(task)
    data, metadata = read_npz_artifact(path)
    files = set(data)
    for key in ("values", "events", "history"):
        if key not in files:
            raise ValueError(f"{path}: field '{key}': missing from the artifact")
    values, events, history = data["values"], data["events"], data["history"]
    axes = [data[f"axis_{d}"] for d in range(values.ndim) if f"axis_{d}" in files]
    _check(metadata, task, gamma, str(path), discount_override)
    g = metadata["grid"]
    grid = Grid(tuple(g["low"]), tuple(g["high"]), tuple(g["size"]), tuple(g["periodic"]))
    if tuple(values.shape) != grid.size or len(axes) != grid.ndim:
        raise ValueError(f"{path}: field 'values': shape {values.shape} does not match grid {grid.size}")
    for d, ax in enumerate(axes):
        if not np.allclose(ax, grid.axes[d]):
            raise ValueError(f"{path}: field 'axis_{d}': does not match the grid in the metadata")
    return VIResult(grid, values, events, history, metadata)
