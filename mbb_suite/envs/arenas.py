"""The arena-family envs: ``MBB/CarArena-v1`` (:class:`CarArenaEnv`; :class:`QuadrotorArenaEnv` for a
quadrotor family, none ships yet) -- the base task's env whose obstacles are those of an arena of a
family (:mod:`mbb_suite.task.families`), redrawn at every reset (docs/design.md D12).

Which ids a split holds -- its ids in order less the rejected ones, so that ``n_arenas=N`` means
the first N accepted arenas -- needs the VI (a higher layer), so the env is given a *catalogue*:
an object with ``id(slot) -> arena id`` (the slot-th accepted arena of the split) and
``task(i) -> Task`` (the accepted arena's task; ``ValueError`` for a rejected id).
``gym.make("MBB/CarArena-v1", split=..., n_arenas=...)`` builds the env with the VI's catalogue
through the entry point :func:`mbb_suite.vi.arenas.arena_env`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from mbb_suite.envs.base import _rearm_reset_checker
from mbb_suite.envs.car import CarEnv
from mbb_suite.envs.quadrotor import QuadrotorEnv
from mbb_suite.task import families


class ArenaEnv:
    """Mixin over a robot's env (:class:`CarArenaEnv`, :class:`QuadrotorArenaEnv`): one family, one split.

    * ``reset(seed=...)`` draws a slot ``k`` uniformly from ``0 .. n_arenas - 1`` with the env's RNG
      (``np_random``; then the start state from the same stream) and plays arena ``catalogue.id(k)``:
      train slots are the first ``n_arenas`` accepted train arenas (ids from 0), test slots the
      first ``n_arenas`` accepted test arenas (ids from 2**20).
    * ``reset(options={"arena": i})`` plays arena ``i`` (an id of the env's split: ``ValueError`` for an
      id of the other split or a rejected one); it combines with ``options["state"]`` (the base env's
      exact start) and ``options["keep_step_count"]``.
    * ``info["arena"]`` (reset and every step) and the attribute ``arena`` are the current arena's id;
      ``task`` is its task (``family.base_task`` before the first reset).
    * Observation and action spaces are the base task's (the same objects for every arena); the rays
      see the current arena's boxes. Changing arenas rebuilds the MuJoCo model and data from the
      arena's task (the old ones are freed: the RSS stays flat over thousands of switches); a reset
      on the current arena rebuilds nothing.
    * Copy and pickle work as for the base env, the arena included.
    """

    _robot_env: type = object

    def __init__(self, family, split: str = "train", n_arenas: int = 100, catalogue=None,
                 render_mode: str | None = None, width: int = 480, height: int = 480):
        self.family = families.load_family(family)
        if split not in families.SPLITS:
            raise ValueError(f"split must be one of {list(families.SPLITS)}, got {split!r}")
        if isinstance(n_arenas, bool) or not isinstance(n_arenas, (int, np.integer)) or n_arenas < 1:
            raise ValueError(f"n_arenas must be an integer >= 1, got {n_arenas!r}")
        if catalogue is None:
            raise TypeError(f"{type(self).__name__} needs the catalogue of accepted arenas: build it with "
                            f"gym.make('MBB/CarArena-v1', ...) or mbb_suite.vi.arenas.arena_env(...)")
        self.split, self.n_arenas, self.catalogue = split, int(n_arenas), catalogue
        self._robot_env.__init__(self, self.family.base_task, render_mode, width, height)
        self._spaces = (self.observation_space, self.action_space)
        self.arena: int | None = None

    # --- arenas ---------------------------------------------------------------------------------
    def _check_arena(self, i) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise ValueError(f"options['arena'] must be an integer id, got {i!r}")
        if i < 0 or families.split_of(int(i)) != self.split:
            first, end = families.SPLITS[self.split]
            raise ValueError(f"options['arena'] = {i} is not an id of the {self.split!r} split "
                             f"({first} .. {end - 1})")
        return int(i)

    def _load_arena(self, i: int) -> None:
        """Rebuild the scene, data and per-step closures for arena ``i`` (no-op if it is current)."""
        if i == self.arena:
            return
        task = self.catalogue.task(i)            # ValueError for a rejected id: nothing changed yet
        steps = self._steps
        self.close()                             # the renderer holds the old model's context
        self._robot_env.__init__(self, task, self.render_mode, self._width, self._height)
        self.observation_space, self.action_space = self._spaces
        self._steps = steps
        self.arena = i

    # --- gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        gym.Env.reset(self, seed=seed)
        options = dict(options or {})
        try:
            if "arena" in options:
                i = self._check_arena(options.pop("arena"))
            else:
                i = int(self.catalogue.id(int(self.np_random.integers(self.n_arenas))))
            self._load_arena(i)
        except ValueError:
            self._started = False
            _rearm_reset_checker(self)
            raise
        obs, info = super().reset(options=options)
        info["arena"] = i
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["arena"] = self.arena
        return obs, reward, terminated, truncated, info

    # --- copy and pickle -----------------------------------------------------------------------------
    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        mj_state = state.pop("_mj_state")
        ArenaEnv.__init__(self, state["family"], state["split"], state["n_arenas"], state["catalogue"],
                          state["render_mode"], state["_width"], state["_height"])
        if state["arena"] is not None:
            self._load_arena(state["arena"])
        fresh = set(self.__dict__)
        for key, value in state.items():
            if key in self._EPISODE_STATE or key not in fresh:
                setattr(self, key, value)
        mujoco.mj_setState(self.model, self.data, mj_state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)


class CarArenaEnv(ArenaEnv, CarEnv):
    """``MBB/CarArena-v1``: :class:`~mbb_suite.envs.car.CarEnv` on the arenas of a car family
    (default ``tasks/families/car_arenas.toml``: 5-9 boxes of 0.5-1.1 m in place of the six cubes);
    :class:`ArenaEnv` gives the arena rules. ``gym.make("MBB/CarArena-v1", split="train" | "test",
    n_arenas=100, family="car_arenas", render_mode=None, width=480, height=480)``."""

    _robot_env = CarEnv


class QuadrotorArenaEnv(ArenaEnv, QuadrotorEnv):
    """:class:`~mbb_suite.envs.quadrotor.QuadrotorEnv` on the arenas of a quadrotor family (none ships yet)."""

    _robot_env = QuadrotorEnv


ARENA_CLASSES = {"car": CarArenaEnv, "quadrotor": QuadrotorArenaEnv}
