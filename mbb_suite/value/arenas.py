"""V^M of the current episode's arena behind the one value interface (docs/design.md D12).

:class:`ArenaValue` is a :class:`~mbb_suite.value.ValueFunction` (``forward(obs) -> (N, 1)``,
``predict(obs) -> (N,)``) over a family: row ``r`` of a batch is valued by the grid V^M of arena
``arenas[r]`` (:func:`mbb_suite.vi.arenas.solve_arena`: solved on first use, cached by model hash in
memory and in ``<data>/arenas``), by multilinear interpolation at ``obs[r, :state_dim]`` as
:class:`~mbb_suite.value.GridValue` does. So the PPO/TD3 code that calls a V^M on a batch of
observations does not branch on families; only what tells the value which arena each row is in does.

How training is to wire it (not wired yet):

* the arena envs expose the arena of their *current* observation as the attribute ``arena`` (after an
  auto-reset: the new episode's) and as ``info["arena"]`` (of the step's observation);
* before the policy values a batch of the vector env's current observations, call
  ``vm.set_arenas(vec_env.get_attr("arena"))`` (one id per env; SB3: in a callback's
  ``_on_rollout_start`` and ``_on_step``), so ``vm(obs)`` -- the value stored with each step -- is
  that env's arena's V^M;
* a learner that re-evaluates V^M on stored rows (minibatches, a replay buffer) stores the ids with
  the rows and passes them: ``vm(obs, arenas=ids)`` / ``vm.predict(obs, arenas=ids)``; the
  bootstrap of a truncated episode's terminal observation takes ``arenas=[info["arena"]]`` of that
  step (the env has already moved on to the next arena).

A grid V^M is not trainable: the ``update`` variants have nothing to fine-tune here.
"""

from __future__ import annotations

import numpy as np
import torch

from mbb_suite.task import families
from mbb_suite.value import ValueFunction
from mbb_suite.vi import DEFAULT_GAMMA
from mbb_suite.vi.arenas import arena_task, solve_arena

__all__ = ["ArenaValue"]


class ArenaValue(ValueFunction):
    """V^M(obs; arena) for every arena of ``family`` at discount ``gamma`` (module docstring).

    ``arenas``: the ids of the rows to come, set by :meth:`set_arenas` (one id is broadcast to every
    row) or passed per call; a batch whose length differs from the ids' raises ``ValueError``.
    """

    def __init__(self, family, gamma: float = DEFAULT_GAMMA):
        super().__init__()
        self.family = families.load_family(family)
        self.gamma = float(gamma)
        base = self.family.base_task
        self.obs_dim, self.state_dim = base.obs_dim, base.state_dim
        self.arenas: np.ndarray | None = None
        self.metadata = {"form": "arena-grid", "family": self.family.name, "family_hash": self.family.hash,
                         "task": self.family.name, "task_toml": base.source, "gamma": self.gamma, "dt": base.dt}

    def set_arenas(self, ids) -> None:
        """The arena of each row of the next batches (e.g. ``vec_env.get_attr("arena")``)."""
        ids = np.asarray(ids, dtype=np.int64).ravel()
        if ids.size == 0 or np.any(ids < 0):
            raise ValueError(f"arena ids must be a non-empty list of ids >= 0, got {ids.tolist()}")
        self.arenas = ids

    def grid(self, i: int):
        """The :class:`~mbb_suite.vi.VIResult` of arena ``i`` (solved on first use)."""
        return solve_arena(arena_task(self.family, int(i)), self.gamma)

    def _ids(self, n: int, arenas) -> np.ndarray:
        ids = self.arenas if arenas is None else np.asarray(arenas, dtype=np.int64).ravel()
        if ids is None:
            raise ValueError("ArenaValue: no arena set: call set_arenas(ids) or pass arenas=")
        if ids.size == 1:
            return np.full(n, int(ids[0]))
        if ids.size != n:
            raise ValueError(f"ArenaValue: {ids.size} arena ids for a batch of {n} observations")
        return ids

    def values(self, obs: np.ndarray, arenas=None) -> np.ndarray:
        """V^M ``(N,)`` (float64) of observations ``(N, obs_dim)`` in their arenas."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"expected observations of shape (N, {self.obs_dim}), got {obs.shape}")
        ids = self._ids(len(obs), arenas)
        out = np.empty(len(obs))
        for i in np.unique(ids):
            rows = ids == i
            out[rows] = self.grid(int(i)).value(obs[rows, : self.state_dim])
        return out

    def forward(self, obs: torch.Tensor, arenas=None) -> torch.Tensor:
        values = self.values(obs.detach().cpu().numpy(), arenas)
        return torch.as_tensor(values, dtype=obs.dtype).unsqueeze(-1)

    @torch.no_grad()
    def predict(self, obs: np.ndarray, arenas=None) -> np.ndarray:
        return self.values(obs, arenas)
