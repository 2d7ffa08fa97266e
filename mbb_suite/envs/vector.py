"""N envs stepped together (issue 24 item 8): :class:`VectorEnv`.

``VectorEnv(envs).step(actions)`` with ``actions (N, 2)`` returns what ``envs[k].step(actions[k])``
would return for every k, bitwise -- observations, rewards, terminations, truncations, infos -- and
leaves every env, and every wrapper around it, in the state those N calls would have left:

* **one check for all**: the actions' shape, finiteness and that every env was reset, before any env
  steps (so an error leaves every env as it was);
* **per env, the env's own code**: action clipping and scaling, the physics (``MBBEnv._advance``:
  ``frame_skip`` MuJoCo steps, the hazard check after each), the state read-out, the collision rule,
  the event order and the ray cast (one ``mj_multiRay``). What a step costs is these MuJoCo calls
  (docs/performance.md, "The env floor"): ``mj_multiRay`` casts from one point, so N robots need N
  calls; ``mujoco.rollout`` restarts the forward pass (one ``mj_step1`` more per step) and cannot
  stop at a contact; and numpy on N <= 10 rows (events as arrays) was measured slower than the
  scalar tests it replaces;
* **as one array**: the N observations (one float32 array, the casts of the env's ``np.concatenate``);
* **wrappers**: the result is handed to each env's own wrapper chain (``envs[k].step(actions[k])``
  runs as usual and its innermost ``MBBEnv.step`` returns the staged result), so Monitor,
  ``TimeLimit``, ``OrderEnforcing``, the env checker and ``TimeoutAsTruncation`` keep their
  semantics. Only wrappers that pass the action through unchanged (:data:`PASS_THROUGH`) may sit
  between; a vector over other envs (another wrapper, an env class with its own ``step``, envs of
  other shapes, observation noise) steps them one by one (``batched`` is False), with the same results.

Episode ends are the caller's: an env whose episode ended is reset with ``envs[k].reset()`` (or
:meth:`VectorEnv.reset`) before its next step, as a single env is.

Usage (the batched engines)::

    vec = VectorEnv(envs)                    # envs as the SB3 path builds them (Monitor, ...)
    obs, rewards, terminated, truncated, infos = vec.step(actions)   # actions (N, 2)
    for k in np.flatnonzero(terminated | truncated):
        obs[k], _ = vec.reset(k)
"""

from __future__ import annotations

import math
from typing import Sequence

import gymnasium as gym
import numpy as np

from mbb_suite.envs.base import MBBEnv

# wrappers that hand the action to the env unchanged, by class name (no import of their packages)
PASS_THROUGH = frozenset({"TimeLimit", "OrderEnforcing", "PassiveEnvChecker", "RecordEpisodeStatistics",
                          "Monitor", "TimeoutAsTruncation"})


def _batchable(env: gym.Env) -> bool:
    """Whether ``env`` is an ``MBBEnv`` with the base ``step``, behind pass-through wrappers only."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.ActionWrapper) or type(env).__name__ not in PASS_THROUGH:
            return False
        env = env.env
    return isinstance(env, MBBEnv) and type(env).step is MBBEnv.step


class VectorEnv:
    """``envs`` stepped together (the module docstring is the spec); ``envs[k]`` keep their identity
    and can be used on their own between calls."""

    def __init__(self, envs: Sequence[gym.Env]):
        if len(envs) == 0:
            raise ValueError("VectorEnv needs at least one env")
        self.envs = list(envs)
        self.n = len(self.envs)
        self.cores: list = [env.unwrapped for env in self.envs]
        first = self.cores[0]
        self.batched = (all(_batchable(env) for env in self.envs) and all(c._noise_std == 0 for c in self.cores)
                        and len({(c.task.state_dim, c._n_rays) for c in self.cores}) == 1)
        self._wrapped = [env is not core for env, core in zip(self.envs, self.cores)]
        if not self.batched:
            return
        self._state_dim = first.task.state_dim

    # --- the API ------------------------------------------------------------------------------------
    def reset(self, k: int, **kwargs) -> tuple[np.ndarray, dict]:
        """``envs[k].reset(**kwargs)``."""
        return self.envs[k].reset(**kwargs)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """Step every env with its row of ``actions (N, 2)``: ``(obs (N, D) float32, rewards (N,)
        float64, terminated (N,) bool, truncated (N,) bool, infos)``, each row what ``envs[k].step``
        returns (through its wrappers)."""
        actions = np.asarray(actions)
        if actions.shape != (self.n, 2):
            raise ValueError(f"actions must have shape ({self.n}, 2), got {actions.shape}")
        if not self.batched:
            return self._collect(None, [env.step(a) for env, a in zip(self.envs, actions)])
        values = actions.tolist() if actions.dtype.kind == "f" else actions.astype(np.float64).tolist()
        for k, (a0, a1) in enumerate(values):
            if not (math.isfinite(a0) and math.isfinite(a1)):
                raise ValueError(f"action must be finite, got {[a0, a1]} (env {k})")
            if not self.cores[k]._started:
                raise RuntimeError(f"env {k}: call reset() before step()")
        obs, results = self._core_step(values)
        if not any(self._wrapped):
            return self._collect(obs, results)
        return self._collect(obs, [self._through_wrappers(k, actions[k], r) if self._wrapped[k] else r
                                   for k, r in enumerate(results)])

    # --- pieces -------------------------------------------------------------------------------------
    def _core_step(self, actions: list[list[float]]) -> tuple[np.ndarray, list[tuple]]:
        """``(obs (N, D), results)``: every env's ``MBBEnv.step`` result for its action (Python floats),
        computed per env by the env's own code (action clipping and scaling, physics, state read-out,
        collision rule, event order, ray cast); the N observations built as one float32 array, the
        same casts as the env's ``np.concatenate``."""
        rows, events = [], []
        for core, (a0, a1) in zip(self.cores, actions):
            a0 = -1.0 if a0 < -1.0 else (1.0 if a0 > 1.0 else a0)
            a1 = -1.0 if a1 < -1.0 else (1.0 if a1 > 1.0 else a1)
            collided = core._advance(core._mid0 + core._half0 * a0, core._mid1 + core._half1 * a1)
            values = core._read_state()
            u, v, angle = values[core._u_index], values[core._v_index], values[core._angle_index]
            if not collided and core._inflated_hit is not None:
                collided = core._inflated_hit(u, v)
            event = core._resolve(u, v, angle, collided)
            if event != "none":
                core._started = False
            rows.append(values + core._cast_rays(angle).tolist())
            events.append(event)
        obs = np.array(rows, dtype=np.float32)
        states = np.array(rows)[:, :self._state_dim]
        results = []
        for k, event in enumerate(events):
            if event != "none":
                core = self.cores[k]
                results.append((obs[k], core._rewards[event], True, False, core._info(states[k], event)))
            else:
                results.append((obs[k], 0.0, False, False, {"state": states[k], "event": "none", "is_success": False}))
        return obs, results

    def _through_wrappers(self, k: int, action: np.ndarray, result: tuple) -> tuple:
        """``envs[k].step(action)`` with its innermost ``MBBEnv.step`` returning ``result``."""
        core = self.cores[k]
        core._staged = (action, result)
        try:
            return self.envs[k].step(action)
        finally:
            core._staged = None

    @staticmethod
    def _collect(obs: "np.ndarray | None", results: list[tuple]):
        """The N results as arrays; ``obs`` is kept where every result still holds its row."""
        observations, rewards, terminated, truncated, infos = zip(*results)
        if obs is None or any(o is not row for o, row in zip(observations, obs)):
            obs = np.stack(observations).astype(np.float32, copy=False)
        return (obs, np.array(rewards, dtype=np.float64), np.array(terminated, dtype=bool),
                np.array(truncated, dtype=bool), list(infos))


__all__ = ["VectorEnv", "PASS_THROUGH"]
