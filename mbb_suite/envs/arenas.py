"""The arena-family envs: ``MBB/CarArena-v1`` (:class:`CarArenaEnv`) and ``MBB/QuadrotorArena-v1``
(:class:`QuadrotorArenaEnv`) -- the base task's env whose obstacles are those of an arena of a
family (:mod:`mbb_suite.task.families`), redrawn at every reset (docs/design.md D12). One mixin
(:class:`ArenaEnv`) gives every robot's env the arena rules; a robot's class only names its env.

Which ids a split holds -- its ids in order less the rejected ones, so that ``n_arenas=N`` means
the first N accepted arenas -- needs the VI (a higher layer), so the env is given a *catalogue*:
an object with ``id(slot) -> arena id`` (the slot-th accepted arena of the split) and
``task(i) -> Task`` (the accepted arena's task; ``ValueError`` for a rejected id).
``gym.make("MBB/CarArena-v1", split=..., n_arenas=...)`` (or ``"MBB/QuadrotorArena-v1"``) builds the env
with the VI's catalogue through the entry point :func:`mbb_suite.vi.arenas.arena_env`.

Which arena an observation was seen in (:class:`ObservationTags`, :func:`observation_tags`): every
observation an arena env returns (reset and step) is recorded with its arena's id, per family, in
this process, so that a V^M evaluated later on stored observations -- a rollout's steps all at once,
minibatches, another learner's rows -- finds the arena of each row from the row itself
(:class:`mbb_suite.value.arenas.ArenaValue`), and no learner has to carry the ids along.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from mbb_suite.envs.base import _rearm_reset_checker
from mbb_suite.envs.car import CarEnv
from mbb_suite.envs.quadrotor import QuadrotorEnv
from mbb_suite.task import families


AMBIGUOUS = -1


class ObservationTags:
    """The arena each recent observation of a family's envs was returned in (this process only).

    Keyed by the observation's float32 bytes (how the env returns it and how SB3's buffer and the
    batched engine store it), the newest :attr:`capacity` observations are kept (oldest dropped
    first). An observation returned in two different arenas is marked ambiguous (:data:`AMBIGUOUS`):
    its arena cannot be told from it. With the car's start region a box over (x, y, theta), two arenas
    return the same float32 observation only when both are reset to the same exact state
    (``options["state"]``); likewise the quadrotor's, a box over (x, z, phi) with zero velocities.
    """

    def __init__(self, capacity: int = 1 << 18):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self._ids: "OrderedDict[bytes, int]" = OrderedDict()

    def __len__(self) -> int:
        return len(self._ids)

    def record(self, obs: np.ndarray, arena: int) -> None:
        """``obs`` (one observation) was returned in ``arena``."""
        key = np.ascontiguousarray(obs, dtype=np.float32).tobytes()
        ids = self._ids
        old = ids.get(key)
        ids[key] = arena if old is None or old == arena else AMBIGUOUS
        ids.move_to_end(key)
        if len(ids) > self.capacity:
            ids.popitem(last=False)

    def lookup(self, obs: np.ndarray) -> np.ndarray:
        """The arena ids ``(N,)`` of observations ``(N, D)``: -1 (:data:`AMBIGUOUS`) for an observation
        seen in two arenas, -2 for one not seen (or no longer kept)."""
        rows = np.ascontiguousarray(np.asarray(obs, dtype=np.float32).reshape(len(obs), -1))
        get = self._ids.get
        return np.fromiter((get(row.tobytes(), -2) for row in rows), dtype=np.int64, count=len(rows))

    def clear(self) -> None:
        self._ids.clear()


_TAGS: dict[str, ObservationTags] = {}


def observation_tags(family) -> ObservationTags:
    """The :class:`ObservationTags` of a family (by its content hash) in this process."""
    key = families.load_family(family).hash
    tags = _TAGS.get(key)
    if tags is None:
        tags = _TAGS[key] = ObservationTags()
    return tags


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
    * Every observation returned (reset and step) is recorded with the current arena in the family's
      :func:`observation_tags` (a V^M valued later on stored observations reads the arena there).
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
                            f"gym.make('MBB/CarArena-v1' or 'MBB/QuadrotorArena-v1', ...) or "
                            f"mbb_suite.vi.arenas.arena_env(...)")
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
        observation_tags(self.family).record(obs, i)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["arena"] = self.arena
        observation_tags(self.family).record(obs, self.arena)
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
    """``MBB/QuadrotorArena-v1``: :class:`~mbb_suite.envs.quadrotor.QuadrotorEnv` on the arenas of a
    quadrotor family (default ``tasks/families/quadrotor_arenas.toml``: 3-5 boxes in place of the four
    of the x-z hall); :class:`ArenaEnv` gives the arena rules. ``gym.make("MBB/QuadrotorArena-v1",
    split="train" | "test", n_arenas=100, family="quadrotor_arenas", render_mode=None, width=480,
    height=480)``."""

    _robot_env = QuadrotorEnv


ARENA_CLASSES = {"car": CarArenaEnv, "quadrotor": QuadrotorArenaEnv}
