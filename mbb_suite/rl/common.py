"""Pieces shared by MBB-PPO and MBB-TD3."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from mbb_suite import task as task_lib


class PerTensorClippedAdam(torch.optim.Adam):
    """Adam that clips each parameter tensor's gradient to ``max_grad_norm`` before stepping.

    The paper's "gradient clipping 0.5" is per tensor in the reference code (paper_spec §7.4). It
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
    policy input than another (the reference code gave MBB and the baseline different ones, §11.7).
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
