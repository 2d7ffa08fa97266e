"""V^M, the model-based value function, behind one interface (docs/design.md D6-D7).

``load(path, task=None, gamma=None)`` returns a :class:`ValueFunction`: a torch module mapping a batch
of *full* observations ``(N, obs_dim)`` to ``(N, 1)`` values in env reward units, also callable on
numpy arrays through :meth:`ValueFunction.predict`, with its ``metadata``. Two forms:

* :class:`GridValue` -- multilinear interpolation of a VI grid (``mbb-suite vi``, ``.npz``) on the
  low-dimensional part of the observation; the rays are ignored. Not trainable.
* :class:`MLPValue` artifacts (``mbb-suite fit``, ``.pt``) -- the paper's 64-64 tanh network on the
  standardised full observation, trained on VI samples or labelled MPC states whose rays were
  rendered in MuJoCo at that pose.

Every artifact records the resolved task it was built for (``metadata["task_toml"]``), so
``load(path)`` alone works for any task, custom or overridden. Given ``task`` (name, path or Task) or
``gamma``, a mismatch raises ``ValueError`` naming the field: a grid is valid for every task with the
same ``model_hash`` (reduced model and its sets, arena, rewards, dt), an MLP for every task with the
same ``value_hash`` (that plus the scene its rays see), so ``car`` and ``car_v0`` share artifacts.

D6 guard: an artifact whose V^M is not discounted ``gamma`` per env step records
``discount_override: true`` with its ``discount_per_backup`` and ``vi_dt`` (the imported reference car
V^M, :mod:`mbb_suite.value.reference`; a VI with ``[vi] discount_per_backup``). ``load`` with a
``gamma`` refuses it (``ValueError`` naming ``discount_per_backup``) unless ``discount_override=True``;
without ``gamma`` it loads.

Integrity: every artifact records ``metadata["payload_sha256"]``, the sha256 of its payload -- for a
``.pt`` the state_dict tensors (names in sorted order, each with its dtype, shape and bytes) plus
``obs_dim`` and ``hidden`` (:func:`mlp_sha256`); for an ``.npz`` every array but ``metadata``
(:func:`mbb_suite.vi.npz_sha256`). :func:`save_mlp`, :func:`mbb_suite.vi.save` and
``mbb_suite.mpc.data.save_dataset`` write it; :func:`load` and :func:`read_metadata` verify it and
raise ``ValueError`` naming the file on a mismatch ("payload checksum mismatch: the file is corrupt or
was edited") and on a truncated or unreadable file. An artifact without a checksum (written before
checksums existed) is loaded with a ``UserWarning`` asking to re-save it.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import torch

from mbb_suite import task as task_lib
from mbb_suite.io.atomic import atomic_path
from mbb_suite.envs.observations import render_observations  # noqa: F401  (was defined here)
from mbb_suite.value.mlp import MLPValue, fit_mlp

__all__ = ["ValueFunction", "GridValue", "MLPValue", "ClippedValue", "return_range", "fit_mlp", "load", "default_artifact", "read_metadata", "save_mlp",
           "check_metadata", "mlp_sha256",
           "sample_free_states", "render_observations", "successor_ranking"]


class ValueFunction(torch.nn.Module):
    """Base: ``forward(obs) -> (N, 1)``; ``predict(obs: ndarray) -> (N,)``; ``metadata`` dict."""

    metadata: dict

    @torch.no_grad()
    def predict(self, obs: np.ndarray) -> np.ndarray:
        """Values ``(N,)`` (float64) of full observations ``(N, obs_dim)`` given as a numpy array."""
        obs = np.asarray(obs, dtype=np.float32)
        return self(torch.from_numpy(obs)).squeeze(-1).numpy().astype(np.float64)

    def __call__(self, obs):
        if not isinstance(obs, torch.Tensor):
            raise TypeError(f"a V^M module takes a torch.Tensor (N, obs_dim); for a {type(obs).__name__} "
                            f"call .predict(obs), which returns a numpy array (N,)")
        return super().__call__(obs)

    @property
    def task(self) -> task_lib.Task:
        """The resolved task this artifact was built for."""
        return task_lib.loads(self.metadata["task_toml"], f"<task of V^M {self.metadata.get('task')}>")


class GridValue(ValueFunction):
    """V^M by multilinear interpolation of a VI solution at ``obs[:, :state_dim]``."""

    def __init__(self, result, obs_dim: int):
        super().__init__()
        self.result, self.obs_dim = result, obs_dim
        self.state_dim = result.grid.ndim
        self.metadata = dict(result.metadata, form="grid")

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"expected observations of shape (N, {self.obs_dim}), got {tuple(obs.shape)}")
        states = obs[:, : self.state_dim].detach().cpu().numpy().astype(np.float64)
        return torch.as_tensor(self.result.value(states), dtype=obs.dtype).unsqueeze(-1)


class _MLPArtifact(ValueFunction):
    def __init__(self, model: MLPValue, metadata: dict):
        super().__init__()
        self.model, self.metadata = model, dict(metadata, form="mlp")

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.model(obs)


class ClippedValue(ValueFunction):
    """A V^M clamped to ``[low, high]`` (the ``vm_clip = "returns"`` protocol option: to
    :func:`return_range`). A network V^M can predict values no return reaches (the quadrotor's MPC
    network: up to ~1,390 against labels <= 1,000 on its top-box route); clamped, it has no such
    maximum for a policy to climb to. ``model`` is the wrapped network (for the policy's input
    standardisation); a fine-tuned (``update``) V^M trains through the clamp."""

    def __init__(self, inner: ValueFunction, low: float, high: float):
        if not low < high:
            raise ValueError(f"ClippedValue: low {low!r} must be below high {high!r}")
        super().__init__()
        self.inner, self.low, self.high = inner, float(low), float(high)
        self.metadata = dict(inner.metadata, clip=[self.low, self.high])

    @property
    def model(self):
        return self.inner.model   # AttributeError for a grid: it has no network

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.inner(obs).clamp(self.low, self.high)


def return_range(task) -> tuple[float, float]:
    """``(low, high)``: every discounted return an episode of ``task`` can have. A task pays its rewards
    once, at the event that ends the episode (0 on every other step), so a return is r gamma^k for one
    event reward r, between ``min(0, r)`` and ``max(0, r)``."""
    rewards = task_lib.load(task).rewards.values()
    return min(0.0, *rewards), max(0.0, *rewards)


def check_metadata(metadata: dict, source: str, task=None, gamma: float | None = None,
                   field: str = "value_hash", discount_override: bool = False) -> None:
    """Raise ``ValueError`` naming the field where an artifact disagrees with ``task`` / ``gamma``
    (``field``: ``value_hash`` for observation-based artifacts, ``model_hash`` for grids). Given a
    ``gamma``, an artifact marked ``discount_override`` is refused (field ``discount_per_backup``)
    unless ``discount_override=True``."""
    from mbb_suite.vi import check_discount

    if task is not None:
        task = task_lib.load(task)
        want = getattr(task, field)
        if metadata.get(field) != want:
            raise ValueError(f"{source}: field '{field}': artifact was built for task {metadata.get('task')!r} "
                             f"with {field} {metadata.get(field)!r}, but {task.label} has {want!r} (its reduced "
                             f"model, goal, obstacles, rewards or sensors differ: rebuild the artifact)")
    check_discount(metadata, source, gamma, discount_override)
    if gamma is not None and not math.isclose(float(metadata.get("gamma", math.nan)), float(gamma), abs_tol=1e-12):
        raise ValueError(f"{source}: field 'gamma': artifact has {metadata.get('gamma')!r}, expected {gamma!r} "
                         f"(V^M must be discounted like the RL objective, D6)")


MLP_FORMAT = "mbb-suite/mlp-value/1"


def mlp_sha256(state_dict: dict, obs_dim: int, hidden) -> str:
    """sha256 of an MLP artifact's payload: ``obs_dim``, ``hidden``, then every state_dict tensor in
    sorted name order as its name, dtype, shape and C-order bytes (CPU)."""
    h = hashlib.sha256()
    h.update(json.dumps({"obs_dim": int(obs_dim), "hidden": [int(n) for n in hidden]}, sort_keys=True).encode())
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(f"\0{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def save_mlp(path: "str | Path", model: MLPValue, metadata: dict) -> Path:
    """Save an MLP V^M with its metadata and payload checksum ``payload_sha256`` (atomic)."""
    from mbb_suite.vi import CHECKSUM_KEY

    for key in ("task", "value_hash", "task_toml", "gamma", "dt", "source"):
        if key not in metadata:
            raise ValueError(f"V^M metadata needs {key!r}")
    state_dict = model.state_dict()
    metadata = dict(json.loads(json.dumps(metadata)))
    metadata[CHECKSUM_KEY] = mlp_sha256(state_dict, model.obs_dim, model.hidden)
    payload = {"format": MLP_FORMAT, "obs_dim": model.obs_dim, "hidden": list(model.hidden),
               "state_dict": state_dict, "metadata": metadata}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def _read_pt(path: Path) -> dict:
    """The verified payload of a ``.pt`` MLP artifact: ``ValueError`` naming the file when it is
    unreadable (truncated, not a torch file), not an mbb-suite V^M, or fails its checksum."""
    from mbb_suite.vi import verify_checksum

    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:   # torch raises OSError, RuntimeError, EOFError, UnpicklingError, ... on damage
        raise ValueError(f"{path}: unreadable V^M artifact (truncated or not a torch file): "
                         f"{type(exc).__name__}: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != MLP_FORMAT:
        raise ValueError(f"{path}: field 'format': not an mbb-suite MLP V^M artifact")
    for key in ("obs_dim", "hidden", "state_dict", "metadata"):
        if key not in payload:
            raise ValueError(f"{path}: field {key!r}: missing from the artifact")
    try:
        actual = mlp_sha256(payload["state_dict"], payload["obs_dim"], payload["hidden"])
    except (TypeError, ValueError, AttributeError, RuntimeError) as exc:
        raise ValueError(f"{path}: field 'state_dict': malformed ({exc})") from exc
    verify_checksum(path, payload["metadata"], actual)
    return payload


def read_metadata(path: "str | Path") -> dict:
    """The metadata of a V^M artifact (``.npz`` grid or ``.pt`` MLP) without building it (the file is
    read and its checksum verified)."""
    path = Path(path)
    if path.suffix == ".npz":
        from mbb_suite import vi

        return vi.read_npz_artifact(path)[1]
    if path.suffix == ".pt":
        from mbb_suite.io.stamped import parsed

        return parsed(path, _pt_metadata)   # read and verified once per content stamp
    raise ValueError(f"{path}: unknown V^M artifact type {path.suffix!r} (expected .npz or .pt)")


def _pt_metadata(path: Path) -> dict:
    return _read_pt(path)["metadata"]




def _artifact_task(metadata: dict, path: Path, task) -> task_lib.Task:
    if task is not None:
        return task_lib.load(task)
    if "task_toml" not in metadata:
        raise ValueError(f"{path}: field 'task_toml': the artifact does not record its task; pass task=")
    return task_lib.loads(metadata["task_toml"], f"<task recorded in {path}>")


def load(path: "str | Path", task=None, gamma: float | None = None, *,
         discount_override: bool = False) -> ValueFunction:
    """Load a V^M artifact (``.npz`` VI grid or ``.pt`` MLP) and check it against ``task``/``gamma``
    (``task=None``: the task the artifact records). ``discount_override=True`` accepts, with a
    ``gamma``, an artifact that discounts per backup instead of by ``gamma`` (D6 overridden: the
    imported reference car V^M); without it such an artifact is refused whenever ``gamma`` is given."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"V^M artifact {path} not found (build it with `mbb-suite vi` / `mbb-suite fit`)")
    if path.suffix == ".npz":
        from mbb_suite import vi

        metadata = read_metadata(path)
        check_metadata(metadata, str(path), task, gamma, field="model_hash", discount_override=discount_override)
        loaded = _artifact_task(metadata, path, task)
        return GridValue(vi.load(path, loaded, gamma, discount_override=discount_override), loaded.obs_dim)
    if path.suffix == ".pt":
        payload = _read_pt(path)
        check_metadata(payload["metadata"], str(path), task, gamma, discount_override=discount_override)
        with torch.random.fork_rng(devices=[]):   # loading never moves the caller's random stream
            model = MLPValue(payload["obs_dim"], tuple(payload["hidden"]))
        model.load_state_dict(payload["state_dict"])
        return _MLPArtifact(model, payload["metadata"])
    raise ValueError(f"{path}: unknown V^M artifact type {path.suffix!r} (expected .npz or .pt)")


def default_artifact(task, source: str, gamma: float = 0.998) -> Path:
    """The MLP V^M ``vm_<source>_*.pt`` (``source``: ``vi`` or ``mpc``) built for ``task``'s value hash and
    ``gamma``: in the user data folder (``mbb-suite fit``'s default output) first, then the shipped
    ``baselines/`` (so a variant that changes only the full system, e.g. ``car_v0`` or
    ``--set robot.mass=1.3``, uses the same artifact); artifacts that override the discount (D6, the
    reference's) are never a default. ``baselines/vm_<source>_<task>[_gamma<g>].pt`` (which may not
    exist) otherwise."""
    from mbb_suite.paths import data_dir, user_data_dir

    task = task_lib.load(task)
    user = sorted(user_data_dir().glob(f"vm_{source}_*.pt")) if user_data_dir().is_dir() else []
    for path in user + sorted(data_dir("baselines").glob(f"vm_{source}_*.pt")):   # the user's fits first
        meta = read_metadata(path)
        if meta.get("discount_override"):
            continue
        if meta.get("value_hash") == task.value_hash and math.isclose(float(meta.get("gamma", -1)), gamma):
            return path
    suffix = "" if math.isclose(gamma, 0.998) else f"_gamma{gamma:g}"
    return data_dir("baselines") / f"vm_{source}_{task.name}{suffix}.pt"


# --- datasets: states with rays rendered in MuJoCo ------------------------------------------------

def sample_free_states(task, low: np.ndarray, high: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` states drawn uniformly from the box ``[low, high]`` whose robot is clear of every
    obstacle and wall by its radius (the rest is rejected and redrawn)."""
    task = task_lib.load(task)
    rng = np.random.default_rng(seed)
    out, have = np.empty((n, task.state_dim)), 0
    radius = task.params["radius"]
    while have < n:
        s = rng.uniform(low, high, size=(2 * (n - have) + 16, task.state_dim))
        p = task.position(s)
        ok = ~task.in_obstacle(p, margin=radius) & ~task.outside_arena(p, margin=radius)
        take = s[ok][: n - have]
        out[have:have + len(take)] = take
        have += len(take)
    return out


# --- local quality: does V^M order nearby states like its reference? ------------------------------

def successor_ranking(candidate: ValueFunction, reference: ValueFunction, task, states: np.ndarray, *,
                      action_levels: int = 5, steps: int = 4) -> dict[str, float]:
    """How well ``candidate`` orders the successors of a state the way ``reference`` does.

    PPO with lambda < 1 follows the differences gamma V^M(s') - V^M(s) between neighbouring states, which
    a global R^2 does not measure. From each state (the robot at rest there), every action of an
    ``action_levels`` x ``action_levels`` grid over Box(-1, 1) is held for ``steps`` env steps in MuJoCo;
    both value functions score the resulting observations. Returns the median and mean Spearman rank
    correlation over states (states whose reference values are all equal are skipped), how often both
    pick the same best action, the ratio of their spreads across actions (candidate / reference) and
    the number of states used. 1, 1, ~1 is a candidate that guides like its reference; ~0 is noise.
    """
    from scipy.stats import spearmanr

    from mbb_suite import envs

    if action_levels < 2 or steps < 1:
        raise ValueError(f"action_levels must be >= 2 and steps >= 1, got {action_levels} and {steps}")
    env = envs.make(task)
    levels = np.linspace(-1.0, 1.0, action_levels)
    actions = np.stack(np.meshgrid(levels, levels, indexing="ij"), axis=-1).reshape(-1, 2)
    rhos, same_best, spread_c, spread_r = [], [], [], []
    for state in np.asarray(states, dtype=float):
        successors = []
        for a in actions:
            obs, _ = env.reset(options={"state": state})
            for _ in range(steps):
                obs, _, terminated, _, _ = env.step(a)
                if terminated:
                    break
            successors.append(obs)
        successors = np.array(successors)
        c, r = candidate.predict(successors), reference.predict(successors)
        if np.ptp(r) == 0:
            continue
        rhos.append(spearmanr(c, r).statistic)
        same_best.append(int(np.argmax(c) == np.argmax(r)))
        spread_c.append(c.std())
        spread_r.append(r.std())
    env.close()
    if not rhos:
        raise ValueError("the reference gives every successor the same value at every state; nothing to rank")
    return {"spearman_median": float(np.median(rhos)), "spearman_mean": float(np.mean(rhos)),
            "best_action_agreement": float(np.mean(same_best)),
            "spread_ratio": float(np.mean(spread_c) / np.mean(spread_r)), "states": len(rhos)}
