"""The one-step-lookahead greedy policy on a V^M grid (:func:`greedy_policy`), scored exactly like a
backup."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from mbb_suite import models
from mbb_suite import task as task_lib
from mbb_suite.vi import _kernels
from mbb_suite.vi.artifact import VIResult, _check
from mbb_suite.vi.backup import _transitions, discounting


def greedy_policy(result: VIResult, task: "str | Path | task_lib.Task", action_size=None, dt: float | None = None,
                  substeps: int | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """One-step-lookahead greedy policy on V^M.

    For an observation (or a batch ``(B, obs_dim)``) it integrates the reduced model from the
    observation's first D entries for every action of a grid (default ``[vi.policy]``), scores each
    with the event value or ``γ^(Δt/dt) V^M(s')`` exactly like a backup (with the artifact's own
    ``discount_per_backup`` where it overrides D6), and returns the best action
    mapped into the env's ``[-1, 1]^2`` (float32, shape ``(2,)`` or ``(B, 2)``).
    """
    full = task_lib.load(task)
    task = full.reduced()
    _check(result.metadata, task, result.gamma, "<VIResult>", discount_override=True)
    settings = result.settings
    size = tuple(action_size) if action_size is not None else settings.policy_action_size
    dt = settings.policy_dt if dt is None else float(dt)
    substeps = settings.policy_substeps if substeps is None else int(substeps)
    actions = settings.action_grid(size)
    # Model actions in the env's Box(-1, 1) (the full system's mapping; the env clips what it cannot do).
    normalised = ((actions - 0.5 * (full.action_high + full.action_low))
                  / (0.5 * (full.action_high - full.action_low))).clip(-1.0, 1.0).astype(np.float32)
    model = models.from_task(task)
    values = np.ascontiguousarray(result.values, dtype=float).ravel()
    shape, strides, periodic = result.grid.kernel_args()
    base, unit = discounting(settings, result.gamma, task)
    discount = base ** (dt / unit)
    dim = result.grid.ndim

    def policy(obs: np.ndarray) -> np.ndarray:
        o = np.asarray(obs, dtype=float)
        single = o.ndim == 1
        states = o.reshape(-1, o.shape[-1])[:, :dim]
        coords, terminal = _transitions(task, model, result.grid, states, actions, dt, substeps,
                                        settings.integrator, settings.margin, base, unit)
        q = _kernels.q_values(values, shape, strides, periodic, coords, terminal, discount)
        best = normalised[np.argmax(q, axis=1)]
        return best[0] if single else best

    policy.actions = actions
    return policy
