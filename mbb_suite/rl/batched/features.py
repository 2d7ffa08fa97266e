"""The policy input of N learners: the SB3 path's features extractors, one state per learner.

======================  ==============================================================================
SB3 extractor           batched form (``(N, M, D)`` raw observations -> features)
======================  ==============================================================================
``FlattenExtractor``    the observations as they are
``TaskScaledFeatures``  ``(obs - offset) / scale`` (fixed, the task's)
``StandardisedFeatures``  ``clip((obs - mean) / std, -c, c)`` (fixed, the V^M network's constants)
``RunningNormFeatures``   ``clip((obs - mean_k) / std_k, -c, c)`` with learner k's running sums (float64),
                        :meth:`BatchedFeatures.update` adds learner k's batch (as MBB-PPO does before each update)
======================  ==============================================================================

Any other extractor raises ``NotImplementedError`` naming it.
"""

from __future__ import annotations

import numpy as np
import torch
from stable_baselines3.common.torch_layers import FlattenExtractor

from mbb_suite.rl.common import RunningNormFeatures, StandardisedFeatures, TaskScaledFeatures

SUPPORTED = (FlattenExtractor, TaskScaledFeatures, StandardisedFeatures, RunningNormFeatures)


class BatchedFeatures:
    """N copies of one SB3 features extractor ``template`` (an instance of one of :data:`SUPPORTED`)."""

    def __init__(self, template, n_learners: int):
        if type(template) not in SUPPORTED:
            raise NotImplementedError(f"the batched engine has no features extractor {type(template).__name__}; "
                                      f"supported: {', '.join(c.__name__ for c in SUPPORTED)}")
        self.kind, self.n = type(template), int(n_learners)
        self.template = template
        with torch.no_grad():
            if self.kind is TaskScaledFeatures:
                self.offset, self.scale = template.offset.clone(), template.scale.clone()
            elif self.kind is StandardisedFeatures:
                self.mean, self.std, self.clip = template.mean.clone(), template.std.clone(), template.clip
            elif self.kind is RunningNormFeatures:
                self.sum = template.sum.clone().unsqueeze(0).repeat(self.n, 1)
                self.sumsq = template.sumsq.clone().unsqueeze(0).repeat(self.n, 1)
                self.count = template.count.clone().reshape(1).repeat(self.n)
                self.std_floor, self.clip = template.std_floor, template.clip
                self._refresh()

    @property
    def running(self) -> bool:
        return self.kind is RunningNormFeatures

    def _refresh(self) -> None:
        """(mean, std) per learner as ``RunningNormFeatures.statistics`` computes them."""
        mean = self.sum / self.count.unsqueeze(1)
        std = torch.sqrt(torch.clamp(self.sumsq / self.count.unsqueeze(1) - mean.square(), min=self.std_floor ** 2))
        self._mean, self._std = mean.float().unsqueeze(1), std.float().unsqueeze(1)

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        """Features of raw observations ``(N, M, D)``."""
        if self.kind is FlattenExtractor:
            return obs
        if self.kind is TaskScaledFeatures:
            return (obs - self.offset) / self.scale
        if self.kind is StandardisedFeatures:
            return ((obs - self.mean) / self.std).clamp(-self.clip, self.clip)
        return ((obs - self._mean) / self._std).clamp(-self.clip, self.clip)

    @torch.no_grad()
    def update(self, observations: np.ndarray) -> None:
        """Add each learner's batch ``observations[k] (T, D)`` (raw) to its running sums
        (``RunningNormFeatures.update``, one learner at a time so the sums do not depend on N)."""
        if not self.running:
            return
        for k in range(self.n):
            x = torch.as_tensor(np.asarray(observations[k], dtype=np.float64).reshape(-1, self.sum.shape[1]))
            self.sum[k] += x.sum(0)
            self.sumsq[k] += x.square().sum(0)
            self.count[k] += x.shape[0]
        self._refresh()

    def state_dict(self, k: int) -> dict[str, torch.Tensor]:
        """Learner k's extractor buffers under the SB3 extractor's own names."""
        if self.kind is TaskScaledFeatures:
            return {"offset": self.offset.clone(), "scale": self.scale.clone()}
        if self.kind is StandardisedFeatures:
            return {"mean": self.mean.clone(), "std": self.std.clone()}
        if self.kind is RunningNormFeatures:
            return {"sum": self.sum[k].clone(), "sumsq": self.sumsq[k].clone(), "count": self.count[k].clone()}
        return {}

    @torch.no_grad()
    def load(self, k: int, extractor) -> None:
        """Take learner k's state from an SB3 extractor of the same kind (a fixed one must agree)."""
        if type(extractor) is not self.kind:
            raise ValueError(f"learner {k}: features extractor {type(extractor).__name__}, the batch has {self.kind.__name__}")
        if self.running:
            self.sum[k], self.sumsq[k], self.count[k] = extractor.sum, extractor.sumsq, extractor.count
            self._refresh()
            return
        for name, value in self.state_dict(k).items():
            if not torch.equal(value, getattr(extractor, name)):
                raise ValueError(f"learner {k}: features extractor {self.kind.__name__}.{name} differs from the "
                                 f"batch's (its constants are shared by every learner)")
