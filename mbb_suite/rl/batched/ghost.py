"""The ghost V^pi of N MBB learners (``MBBPPO._train_ghost``, ``policy_kwargs=dict(ghost_critic=True)``).

Per learner: a 64-64 tanh critic on the policy's features, initialised as ``mbb_suite.rl.ppo`` does
(``torch.manual_seed(seed + 7919)``, PyTorch's default layer init), with its own
``PerTensorClippedAdam`` and its own minibatch stream (``numpy.random.default_rng(seed)``). Each
iteration, after the normaliser took the batch and before the policy update: the ghost's values of the
batch and of the cut, their GAE(lambda) advantages (:func:`mbb_suite.rl.ppo.gae`, float64), then
``n_epochs`` passes of MSE regression on the TD(lambda) targets ``advantages + values``. It reads the
rollout only, so the policy's steps are the same with and without it.
"""

from __future__ import annotations

import numpy as np
import torch

from mbb_suite.rl.batched.stacked import BatchedAdam, FlatParams, clip_per_tensor, mlp
from mbb_suite.rl.ppo import gae

LAYERS = ["ghost.0", "ghost.2", "ghost.4"]


class BatchedGhost:
    """N ghost critics; :meth:`train` fits them to one rollout, :attr:`values` / :attr:`raw_advantages`
    ``(N, T)`` are the last batch's (``MBBRolloutBuffer.ghost_values`` / ``ghost_raw_advantages``)."""

    def __init__(self, seeds, features_dim: int, lr: float, eps: float, betas, max_grad_norm: float):
        self.n = len(seeds)
        sizes = [features_dim, 64, 64, 1]
        specs = []
        for name, (a, b) in zip(LAYERS, zip(sizes[:-1], sizes[1:])):
            specs += [(f"{name}.weight", (b, a)), (f"{name}.bias", (b,))]
        self.params = FlatParams(self.n, specs)
        for k, seed in enumerate(seeds):
            with torch.random.fork_rng(devices=[]):   # mbb_suite.rl.ppo._ghost_network after manual_seed(seed)
                torch.manual_seed(int(seed) % 2**31 + 7919)
                net = torch.nn.Sequential(torch.nn.Linear(features_dim, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64),
                                          torch.nn.Tanh(), torch.nn.Linear(64, 1))
            self.params.load_row(k, {f"ghost.{key}": value for key, value in net.state_dict().items()})
        self.adam = BatchedAdam(self.params, lr, betas, eps)
        self.max_grad_norm = float(max_grad_norm)
        self.rngs = [np.random.default_rng(int(s)) for s in seeds]
        self.values = self.raw_advantages = None

    def __call__(self, features: torch.Tensor, tensors: "dict | None" = None) -> torch.Tensor:
        """Ghost values ``(N, M)`` of features ``(N, M, D)``."""
        tensors = self.params.tensors() if tensors is None else tensors
        return mlp(features, tensors, LAYERS, torch.tanh).squeeze(-1)

    def train(self, features: torch.Tensor, last_features: torch.Tensor, rollout, gamma: float, gae_lambda: float,
              n_epochs: int, batch_size: int) -> None:
        """``MBBPPO._train_ghost`` for every learner: ``features (N, T, D)`` of the batch and
        ``last_features (N, 1, D)`` of the cut (the renormalised policy's)."""
        n, steps = features.shape[:2]
        with torch.no_grad():
            values = self(features).numpy().T.copy()                      # (T, N) as the buffer holds them
            last = self(last_features)[:, 0].numpy()
        advantages = gae(rollout.rewards.T, values, rollout.episode_starts.T, last,
                         np.asarray(rollout.last_dones, dtype=np.float32).reshape(n), gamma, gae_lambda)
        self.values, self.raw_advantages = values.T.copy(), advantages.T.copy()
        targets = torch.as_tensor((advantages + values).T.copy(), dtype=torch.float32)   # (N, T)
        table = features.reshape(n * steps, -1)
        offsets = (torch.arange(n) * steps).unsqueeze(1)
        for _ in range(n_epochs):
            order = torch.from_numpy(np.stack([rng.permutation(steps) for rng in self.rngs]))
            for start in range(0, steps, batch_size):
                idx = order[:, start:start + batch_size]
                flat = (idx + offsets).reshape(-1)
                x = table.index_select(0, flat).view(n, idx.shape[1], -1)
                loss = ((self(x) - targets.reshape(-1).index_select(0, flat).view(n, -1)) ** 2).mean(1)
                self.params.zero_grad()
                loss.sum().backward()
                clip_per_tensor(self.params, self.max_grad_norm)
                self.adam.step()

    def state_dict(self, k: int) -> dict[str, torch.Tensor]:
        return self.params.row(k)
