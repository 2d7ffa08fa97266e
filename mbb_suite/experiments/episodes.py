"""Running episodes of a task with a policy into :class:`EpisodeRecord` s (states, rays, actions,
rewards, events, an MPC policy's plans): what :mod:`mbb_suite.viz.rerun` writes into a recording and
:mod:`mbb_suite.viz.training` re-renders. Needs no Rerun SDK; the names are re-exported by
:mod:`mbb_suite.viz.rerun`.

Policies are callables ``obs -> action`` (``action`` in ``[-1, 1]^2``); a policy with a ``reset()``
method has it called before every episode, one with ``predicted_states`` has its plan kept per step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from mbb_suite.envs.base import MBBEnv

__all__ = ["EpisodeRecord", "Policy", "run_episode"]

Policy = Callable[[np.ndarray], Any]


@dataclass
class EpisodeRecord:
    """One episode, frames ``0 .. T`` (0 = reset) and steps ``1 .. T``.

    ``states`` ``(T+1, state_dim)``, ``ray_origins`` ``(T+1, 3)``, ``ray_directions`` ``(T+1, n, 3)``
    (unit vectors), ``ray_distances`` ``(T+1, n)`` (noise-free, ``max_range`` where nothing is hit),
    ``actions`` ``(T, 2)``, ``rewards`` ``(T,)``, ``events`` (``T`` strings, the last one not "none").
    """

    index: int
    seed: int | None
    states: np.ndarray
    ray_origins: np.ndarray
    ray_directions: np.ndarray
    ray_distances: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    events: list[str]
    plans: np.ndarray | None = None   # (T, K, 2) planned positions of a planning policy at each step
    scalars: dict[str, np.ndarray] | None = None   # extra per-frame series (T+1,), e.g. values/vm
    iteration: int | None = None      # training iteration of the policy (training recordings)

    @property
    def steps(self) -> int:
        return len(self.rewards)

    @property
    def outcome(self) -> str:
        return self.events[-1] if self.events else "none"

    @property
    def total_reward(self) -> float:
        return float(np.sum(self.rewards))


def _rays(env: MBBEnv, state: np.ndarray):
    return env.ray_origin(), env.ray_directions(state), env.ray_distances()


def run_episode(env: MBBEnv, policy: Policy, seed: int | None = None, index: int = 0,
                max_steps: int | None = None) -> EpisodeRecord:
    """Run one episode from ``env.reset(seed=seed)`` until it terminates or truncates.

    ``max_steps`` (default ``task.max_steps``) only guards against an env that never ends: going past
    it raises ``RuntimeError`` (every event of the suite, timeout included, terminates).
    """
    limit = env.task.max_steps if max_steps is None else max_steps
    if hasattr(policy, "reset"):
        policy.reset()
    obs, info = env.reset(seed=seed)
    states, rays = [info["state"].copy()], [_rays(env, info["state"])]
    actions, rewards, events = [], [], []
    plans = [] if hasattr(policy, "predicted_states") else None   # e.g. the MPC expert's plan
    while True:
        action = np.asarray(policy(obs), dtype=np.float64)
        if plans is not None and policy.predicted_states is not None:
            plans.append(env.task.position(np.asarray(policy.predicted_states)))
        obs, reward, terminated, truncated, info = env.step(action)
        actions.append(np.clip(action, -1.0, 1.0))   # what the env applied
        rewards.append(float(reward))
        events.append(str(info["event"]))
        states.append(info["state"].copy())
        rays.append(_rays(env, info["state"]))
        if terminated or truncated:
            break
        if len(rewards) > limit:
            raise RuntimeError(f"episode of task {env.task.name!r} did not end within {limit} steps")
    return EpisodeRecord(
        index=index, seed=seed, states=np.array(states), ray_origins=np.array([r[0] for r in rays]),
        ray_directions=np.array([r[1] for r in rays]), ray_distances=np.array([r[2] for r in rays]),
        actions=np.array(actions).reshape(-1, 2), rewards=np.array(rewards), events=events,
        plans=_pad_plans(plans) if plans else None,
    )


def _pad_plans(plans: list[np.ndarray]) -> np.ndarray:
    """Stack plans of varying length (a shrinking horizon) by repeating each one's last point."""
    k = max(len(p) for p in plans)
    return np.stack([np.concatenate([p, np.repeat(p[-1:], k - len(p), axis=0)]) for p in plans])
