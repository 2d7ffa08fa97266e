"""One rollout of N learners (:class:`Rollout`) and what is computed from it as SB3 computes it for one:
the diagonal Gaussian's log-density and KL (torch's ``Normal``), and :func:`advantages`
(``MBBRolloutBuffer.compute_returns_and_advantage``: GAE(lambda), Monte-Carlo returns, the per-batch
standardisation), vectorised over the learners where that leaves each learner's numbers unchanged."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

HALF_LOG_2PI = math.log(math.sqrt(2 * math.pi))   # torch's Normal.log_prob constant


@dataclass
class Rollout:
    """One rollout of N learners, learner axis first (float32 unless said): ``observations (N, T, D)`` raw,
    ``actions (N, T, A)`` as sampled (unclipped), ``log_probs``/``values``/``rewards``/``episode_starts``
    ``(N, T)`` (rewards with SB3's time-limit bootstrap added), ``last_values (N,)`` the values at the
    cut, ``last_dones (N,)`` bool, ``episodes[k]`` the episodes learner k finished (``r``, ``l``, ``event``),
    ``last_observations (N, D)`` the observations at the cut (needed only by a ghost V^pi)."""

    observations: np.ndarray
    actions: np.ndarray
    log_probs: np.ndarray
    values: np.ndarray
    rewards: np.ndarray
    episode_starts: np.ndarray
    last_values: np.ndarray
    last_dones: np.ndarray
    episodes: list = field(default_factory=list)
    last_observations: "np.ndarray | None" = None   # (N, D), the observations at the cut (for a ghost V^pi)


def normal_log_prob(actions: torch.Tensor, mean: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """SB3's ``DiagGaussianDistribution.log_prob``: torch's Normal log-density summed over the last axis."""
    var = scale ** 2
    return (-((actions - mean) ** 2) / (2 * var) - scale.log() - HALF_LOG_2PI).sum(-1)


def normal_kl(old_mean, old_std, mean, std) -> torch.Tensor:
    """torch's ``kl_divergence(Normal(old), Normal(new))`` summed over the last axis."""
    var_ratio = (old_std / std).pow(2)
    t1 = ((old_mean - mean) / std).pow(2)
    return (0.5 * (var_ratio + t1 - 1 - var_ratio.log())).sum(-1)


def advantages(r: Rollout, gamma: float, gae_lambda: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(advantages, returns, mc_returns, raw_advantages)``, ``(N, T)``: ``MBBRolloutBuffer``'s
    arithmetic (SB3's GAE, float32, vectorised over the learners; the batch standardisation per learner)."""
    n = r.values.shape[0]
    values, rewards, starts = r.values.T.copy(), r.rewards.T.copy(), r.episode_starts.T.copy()
    last_values, dones = r.last_values.reshape(n).copy(), r.last_dones.reshape(n)
    steps = values.shape[0]
    adv = np.zeros_like(values)
    last_gae_lam = 0
    for step in reversed(range(steps)):
        if step == steps - 1:
            next_non_terminal = 1.0 - dones.astype(np.float32)
            next_values = last_values
        else:
            next_non_terminal = 1.0 - starts[step + 1]
            next_values = values[step + 1]
        delta = rewards[step] + gamma * next_values * next_non_terminal - values[step]
        last_gae_lam = delta + gamma * gae_lambda * next_non_terminal * last_gae_lam
        adv[step] = last_gae_lam
    returns = adv + values
    mc = np.zeros_like(values)
    running = last_values * (1.0 - dones.astype(np.float32))
    for step in reversed(range(steps)):
        running = rewards[step] + gamma * running
        mc[step] = running
        running = running * (1.0 - starts[step])
    standardised = np.zeros_like(adv)
    for k in range(n):   # one learner's (T, 1) column at a time, as the buffer holds it
        col = adv[:, k:k + 1].copy()
        standardised[:, k:k + 1] = (col - col.mean()) / (col.std() + 1e-8)
    return standardised.T.copy(), returns.T.copy(), mc.T.copy(), adv.T.copy()
