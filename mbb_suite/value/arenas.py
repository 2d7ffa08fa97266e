"""V^M of each step's arena behind the one value interface (docs/design.md D12).

:class:`ArenaValue` is a :class:`~mbb_suite.value.ValueFunction` (``forward(obs) -> (N, 1)``,
``predict(obs) -> (N,)``) over a family: row ``r`` of a batch is valued by the grid V^M of the arena
row ``r`` is in (:func:`mbb_suite.vi.arenas.solve_arena`: solved on first use, cached by model hash in
memory and in ``<data>/arenas``), by multilinear interpolation at ``obs[r, :state_dim]`` as
:class:`~mbb_suite.value.GridValue` does. So the PPO/TD3 code that calls a V^M on a batch of
observations does not branch on families; only what tells the value which arena each row is in does.

Which arena a row is in: ``arenas=`` when the caller knows (one id for every row, or one per row);
otherwise the row's own observation tells, through the family's
:func:`~mbb_suite.envs.arenas.observation_tags`: every observation an arena env of this process
returned (reset or step) is recorded there with the arena it was returned in. So the value of a step
is that step's arena's V^M wherever and whenever it is computed -- SB3's per-step ``forward`` during
the rollout, its minibatch ``evaluate_actions``, the batched engine's values of a whole rollout at
once, N learners' rows in one call -- with no id carried by the learner and no branch on families
in the PPO code. A row that was not returned by an arena env of this process (an env in a
subprocess, a made-up observation, one older than the newest ``ObservationTags.capacity`` kept) or
that two arenas returned alike raises ``ValueError`` naming the row: pass ``arenas=`` for those.

A grid V^M is not trainable: the ``update`` variants have nothing to fine-tune here.
"""

from __future__ import annotations

import numpy as np
import torch

from mbb_suite.envs.arenas import AMBIGUOUS, observation_tags
from mbb_suite.task import families
from mbb_suite.value import ValueFunction
from mbb_suite.vi import DEFAULT_GAMMA
from mbb_suite.vi.arenas import arena_task, solve_arena

__all__ = ["ArenaValue"]


class ArenaValue(ValueFunction):
    """V^M(obs; arena) for every arena of ``family`` at discount ``gamma`` (module docstring)."""

    def __init__(self, family, gamma: float = DEFAULT_GAMMA):
        super().__init__()
        self.family = families.load_family(family)
        self.gamma = float(gamma)
        base = self.family.base_task
        self.obs_dim, self.state_dim = base.obs_dim, base.state_dim
        self.metadata = {"form": "arena-grid", "family": self.family.name, "family_hash": self.family.hash,
                         "task": self.family.name, "task_toml": base.source, "gamma": self.gamma, "dt": base.dt}

    def grid(self, i: int):
        """The :class:`~mbb_suite.vi.VIResult` of arena ``i`` (solved on first use)."""
        return solve_arena(arena_task(self.family, int(i)), self.gamma)

    def arenas_of(self, obs: np.ndarray, arenas=None) -> np.ndarray:
        """The arena id of each row of ``obs`` ``(N, obs_dim)``: ``arenas`` (one id, broadcast, or one per
        row) where given, else where the family's envs returned the observation (module docstring)."""
        n = len(obs)
        if arenas is not None:
            ids = np.asarray(arenas, dtype=np.int64).ravel()
            if ids.size == 0 or np.any(ids < 0):
                shown = ids[ids < 0][:5].tolist() if ids.size else []
                raise ValueError(f"ArenaValue: arenas must be ids >= 0, got {ids.size} ids with "
                                 f"{int(np.sum(ids < 0))} negative (e.g. {shown})")
            if ids.size == 1:
                return np.full(n, int(ids[0]))
            if ids.size != n:
                raise ValueError(f"ArenaValue: {ids.size} arena ids for a batch of {n} observations")
            return ids
        ids = observation_tags(self.family).lookup(obs)
        bad = np.flatnonzero(ids < 0)
        if bad.size:
            r = int(bad[0])
            why = ("was returned in two different arenas: its arena cannot be told from it" if ids[r] == AMBIGUOUS else
                   f"was not returned by an arena env of family {self.family.name!r} in this process (an env in "
                   f"a subprocess, a made-up observation, or one older than the newest "
                   f"{observation_tags(self.family).capacity} kept)")
            raise ValueError(f"ArenaValue: row {r} of {n} (and {bad.size - 1} more): the observation {why}; pass "
                             f"arenas= with the ids of the rows")
        return ids

    def values(self, obs: np.ndarray, arenas=None) -> np.ndarray:
        """V^M ``(N,)`` (float64) of observations ``(N, obs_dim)`` in their arenas (:meth:`arenas_of`)."""
        obs = np.asarray(obs)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"expected observations of shape (N, {self.obs_dim}), got {obs.shape}")
        ids = self.arenas_of(obs, arenas)
        states = np.asarray(obs[:, : self.state_dim], dtype=np.float64)
        out = np.empty(len(obs))
        for i in np.unique(ids):
            rows = ids == i
            out[rows] = self.grid(int(i)).value(states[rows])
        return out

    def forward(self, obs: torch.Tensor, arenas=None) -> torch.Tensor:
        values = self.values(obs.detach().cpu().numpy(), arenas)
        return torch.as_tensor(values, dtype=obs.dtype).unsqueeze(-1)

    @torch.no_grad()
    def predict(self, obs: np.ndarray, arenas=None) -> np.ndarray:
        return self.values(obs, arenas)
