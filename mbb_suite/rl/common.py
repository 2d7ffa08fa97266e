"""Pieces shared by MBB-PPO and MBB-TD3."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from mbb_suite import task as task_lib


class PerTensorClippedAdam(torch.optim.Adam):
    """Adam that clips each parameter tensor's gradient to ``max_grad_norm`` before stepping.

    The paper's "gradient clipping 0.5" is per tensor in the reference code (docs/fidelity.md, "PPO" row). It
    matters here: with SB3's global clipping the value loss (rewards of +-1000) dominates the norm and
    shrinks the policy gradient of the plain baseline, but not of MBB-fixed, whose V^M gets no gradient.
    Use it with ``max_grad_norm=inf`` on the algorithm so SB3's global clip is a no-op.
    """

    def __init__(self, params, max_grad_norm: float = 0.5, **kwargs):
        super().__init__(params, **kwargs)
        self.max_grad_norm = max_grad_norm

    @torch.no_grad()
    def step(self, closure=None):
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is not None:
                    torch.nn.utils.clip_grad_norm_([p], self.max_grad_norm)
        return super().step(closure)


def observation_scaling(task: task_lib.Task) -> tuple[np.ndarray, np.ndarray]:
    """Fixed (offset, scale) that map a task's observations to roughly [-1, 1].

    Positions by the arena centre and half-extent, angles by pi, velocities by 5, ranges by half the
    arena diagonal. Every method gets the same fixed scaling, so no arm gets a better-normalised
    policy input than another (the reference code gave MBB and the baseline different ones: the
    "observation normalisation" row of docs/fidelity.md).
    """
    spec = task.robot
    offset, scale = np.zeros(task.obs_dim), np.ones(task.obs_dim)
    centre, half = 0.5 * (task.arena_low + task.arena_high), 0.5 * (task.arena_high - task.arena_low)
    for k, idx in enumerate(spec.position_index):
        offset[idx], scale[idx] = centre[k], half[k]
    for i, name in enumerate(spec.state_names):
        if i == spec.angle_index:
            scale[i] = np.pi
        elif i not in spec.position_index:
            scale[i] = 5.0
    half_diagonal = 0.5 * float(np.linalg.norm(task.arena_high - task.arena_low))
    offset[spec.state_dim:], scale[spec.state_dim:] = half_diagonal, half_diagonal
    return offset, scale


class TaskScaledFeatures(BaseFeaturesExtractor):
    """Features = observations with the task's fixed :func:`observation_scaling` applied."""

    def __init__(self, observation_space: gym.spaces.Box, task: str):
        super().__init__(observation_space, features_dim=int(observation_space.shape[0]))
        offset, scale = observation_scaling(task_lib.load(task))
        self.register_buffer("offset", torch.as_tensor(offset, dtype=torch.float32))
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32))

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return (observations - self.offset) / self.scale


def initial_log_std(task: task_lib.Task, physical_std=None) -> np.ndarray:
    """log of the per-action std in Box(-1, 1) units that is ``physical_std`` (default: the task's
    ``[action] init_std``) in physical units, whatever the action range."""
    half_range = 0.5 * (task.action_high - task.action_low)
    std = task.action_init_std if physical_std is None else physical_std
    return np.log(np.asarray(std, dtype=float) / half_range)


class RunningNormFeatures(BaseFeaturesExtractor):
    """Features = clip((obs - mean) / std, -5, 5) with a running mean/std (the reference's baseline input,
    OpenAI Baselines' ``RunningMeanStd``): sums start at 0 with ``sumsq = count = eps = 1e-2`` (so the
    first batch sees mean 0, std 1), std is floored at 0.1, and :meth:`update` adds a batch of raw
    observations (MBB-PPO calls it with each rollout before the update). The statistics are buffers,
    saved with the policy."""

    def __init__(self, observation_space: gym.spaces.Box, eps: float = 1e-2, std_floor: float = 0.1,
                 clip: float = 5.0):
        super().__init__(observation_space, features_dim=int(observation_space.shape[0]))
        dim = int(observation_space.shape[0])
        self.register_buffer("sum", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("sumsq", torch.full((dim,), eps, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(eps, dtype=torch.float64))
        self.std_floor, self.clip = std_floor, clip

    @torch.no_grad()
    def update(self, observations: np.ndarray) -> None:
        x = torch.as_tensor(np.asarray(observations, dtype=np.float64).reshape(-1, self.sum.shape[0]))
        self.sum += x.sum(0)
        self.sumsq += x.square().sum(0)
        self.count += x.shape[0]

    def statistics(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, std) as float32 tensors."""
        mean = self.sum / self.count
        std = torch.sqrt(torch.clamp(self.sumsq / self.count - mean.square(), min=self.std_floor ** 2))
        return mean.float(), std.float()

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        mean, std = self.statistics()
        return ((observations - mean) / std).clamp(-self.clip, self.clip)


class StandardisedFeatures(BaseFeaturesExtractor):
    """Features = clip((obs - mean) / std, -5, 5) with fixed constants: in the ``paper`` protocol an MBB
    arm's policy sees its V^M network's own input standardisation (``MLPValue.obs_mean``/``obs_std``),
    as the reference code overwrote the policy's input with it."""

    def __init__(self, observation_space: gym.spaces.Box, mean, std, clip: float = 5.0):
        super().__init__(observation_space, features_dim=int(observation_space.shape[0]))
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean, dtype=np.float32)))
        self.register_buffer("std", torch.as_tensor(np.asarray(std, dtype=np.float32)))
        self.clip = clip

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return ((observations - self.mean) / self.std).clamp(-self.clip, self.clip)


class TimeoutAsTruncation(gym.Wrapper):
    """The step limit as a truncation (``terminated=False, truncated=True``), its reward still paid: an
    off-policy learner then bootstraps the last transition, r + gamma V(s') (the reference TD3's
    ``done_bool = 0`` at the step limit). Every other event stays terminal."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated and info.get("event") == "timeout":
            terminated, truncated = False, True
        return obs, reward, terminated, truncated, info


def model_vm(model, task: task_lib.Task):
    """The V^M of a trained model: its own, else (a baseline run) the task's default VI V^M at the
    model's gamma, for comparison; None when neither exists."""
    from mbb_suite import value

    if getattr(model, "value_model", None) is not None:
        return model.value_model
    path = value.default_artifact(task, "vi", model.gamma)
    return value.load(path, task=task, gamma=model.gamma) if path.exists() else None
