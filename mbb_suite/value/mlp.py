"""The paper's V^M regressor: a 64-64 tanh MLP on the standardised full observation (torch)."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from mbb_suite.io.console import interactive


class MLPValue(nn.Module):
    """V^M(obs) = MLP((clip((obs - mean) / std, -5, 5))), 64-64 tanh, linear output in reward units.

    The standardisation constants are buffers fitted on the training data (docs/methods.md, "V^M"), so the
    module takes raw observations, as the env produces them.
    """

    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = (64, 64)):
        super().__init__()
        layers, width = [], obs_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.obs_dim, self.hidden = obs_dim, tuple(hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Values of a batch ``(N, obs_dim)`` as ``(N, 1)`` (the shape SB3 critics use)."""
        x = ((obs - self.obs_mean) / self.obs_std).clamp(-5.0, 5.0)
        return self.net(x)

    @torch.no_grad()
    def predict(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"expected observations of shape (N, {self.obs_dim}), got {obs.shape}")
        return self(torch.from_numpy(obs)).squeeze(-1).numpy().astype(np.float64)


def fit_mlp(obs: np.ndarray, labels: np.ndarray, *, holdout: float = 0.2, epochs: int = 300,
            batch_size: int = 256, lr: float = 3e-3, seed: int = 0, progress: bool = True,
            hidden: tuple[int, ...] = (64, 64)) -> tuple[MLPValue, dict]:
    """Fit :class:`MLPValue` by MSE regression with a seeded held-out split.

    Adam on labels scaled by their std (restored in the output layer), so the default learning rate
    works whatever the reward scale. Returns the model and metrics: MSE and R^2 on the train and
    held-out parts, in reward units.
    """
    obs = np.asarray(obs, dtype=np.float32)
    labels = np.asarray(labels, dtype=np.float32).reshape(-1)
    if len(obs) != len(labels):
        raise ValueError(f"{len(obs)} observations but {len(labels)} labels")
    if not (np.isfinite(obs).all() and np.isfinite(labels).all()):
        raise ValueError("observations and labels must be finite")
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(obs))
    n_test = max(1, int(round(holdout * len(obs))))
    test, train = order[:n_test], order[n_test:]
    torch.manual_seed(seed)

    model = MLPValue(obs.shape[1], hidden)
    mean, std = obs[train].mean(axis=0), obs[train].std(axis=0)
    model.obs_mean.copy_(torch.from_numpy(mean))
    model.obs_std.copy_(torch.from_numpy(np.where(std > 1e-6, std, 1.0)))
    y_mean, y_std = float(labels[train].mean()), float(labels[train].std() or 1.0)

    x_train, y_train = torch.from_numpy(obs[train]), torch.from_numpy((labels[train] - y_mean) / y_std)
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=epochs)
    generator = torch.Generator().manual_seed(seed)
    bar = tqdm(range(epochs), desc="fit V^M", disable=not progress or not interactive(), leave=False)
    for _ in bar:
        perm = torch.randperm(len(x_train), generator=generator)
        for start in range(0, len(perm), batch_size):
            idx = perm[start:start + batch_size]
            loss = torch.mean((model(x_train[idx]).squeeze(-1) - y_train[idx]) ** 2)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        schedule.step()
        bar.set_postfix(loss=f"{loss.item():.4f}")
    # Fold the label scaling into the output layer: the module predicts reward units directly.
    with torch.no_grad():
        last = model.net[-1]
        last.weight.mul_(y_std)
        last.bias.mul_(y_std).add_(y_mean)

    def scores(idx):
        pred, y = model.predict(obs[idx]), labels[idx].astype(np.float64)
        mse = float(np.mean((pred - y) ** 2))
        var = float(np.var(y))
        return mse, (1.0 - mse / var) if var > 0 else math.nan

    train_mse, train_r2 = scores(train)
    test_mse, test_r2 = scores(test)
    metrics = {"n_train": int(len(train)), "n_test": int(len(test)), "train_mse": train_mse, "train_r2": train_r2,
               "test_mse": test_mse, "test_r2": test_r2, "epochs": epochs, "seed": seed}
    return model, metrics
