"""The MuJoCo environment shared by every task; robot-specific parts live in the subclasses.

Events (``info["event"]``) and how a step's events become one, per the task file:

* collision, ``[collision] mode``: ``"contact"`` -- a MuJoCo contact between the robot and a hazard at any
  physics substep (the step stops there); ``"inflated-centre"`` -- that, or the robot's centre point (its
  low-dimensional position) within ``obstacle_margin`` of an obstacle box or within ``arena_margin`` of
  the arena's sides at the end of the control step (closed sets: exactly at the margin collides).
* ``[events] resolution``: ``"exclusive"`` -- collision, tilt, goal, trap, timeout: the first that
  holds wins; ``"assignment"`` (the reference Trap-Goal env) -- the rewards are assigned in order and
  the last assignment wins: collision, then goal or else trap, then tilt, then the step limit.

Every event ends the episode with ``terminated=True`` and pays ``[rewards]`` of that event.

Copy and pickle: ``copy.deepcopy(env)`` and ``pickle.dumps(env)`` work at any point of an episode, also
through ``gym.make``'s wrappers, and the copy continues the original's trajectory bitwise under the same
actions (:meth:`MBBEnv.__getstate__`).
"""

from __future__ import annotations

import math
import sys
import types
from typing import Any, Callable

import gymnasium as gym
import mujoco
import numpy as np

from mbb_suite import scene
from mbb_suite import task as task_lib

EVENTS = ("none", "goal", "collision", "tilt", "trap", "timeout")


def _inflated_centre_test(task: task_lib.Task) -> Callable[[float, float], bool] | None:
    """The ``inflated-centre`` collision rule in plain floats (it runs every step), or None for
    ``contact``: the centre ``(u, v)`` in an obstacle box grown by ``obstacle_margin`` (as
    ``task.in_obstacle``) or within ``arena_margin`` of the arena's sides (closed sets)."""
    rule = task.collision
    if rule.mode != "inflated-centre":
        return None
    m = float(rule.obstacle_margin)
    boxes = tuple((float(b.low[0]) - m, float(b.high[0]) + m, float(b.low[1]) - m, float(b.high[1]) + m)
                  for b in task.obstacles)
    m_ulow, m_uhigh, m_vlow, m_vhigh = rule.arena_margin
    u_low, v_low = float(task.arena_low[0]) + m_ulow, float(task.arena_low[1]) + m_vlow
    u_high, v_high = float(task.arena_high[0]) - m_uhigh, float(task.arena_high[1]) - m_vhigh

    def hit(u: float, v: float) -> bool:
        if u <= u_low or u >= u_high or v <= v_low or v >= v_high:
            return True
        for lu, hu, lv, hv in boxes:
            if lu <= u <= hu and lv <= v <= hv:
                return True
        return False

    return hit


def _region_test(region: task_lib.Region | None) -> Callable[[float, float, float], bool]:
    """A scalar membership test equal to ``Region.contains``, in plain floats (it runs every step)."""
    if region is None:
        return lambda u, v, angle: False
    if region.is_disc:
        (cu, cv), r2 = map(float, region.center), float(region.radius) ** 2
        inside = lambda u, v: (u - cu) ** 2 + (v - cv) ** 2 <= r2  # noqa: E731
    else:
        (lu, lv), (hu, hv) = map(float, region.low), map(float, region.high)
        inside = lambda u, v: lu <= u <= hu and lv <= v <= hv  # noqa: E731
    if region.angle_center is None:
        return lambda u, v, angle: inside(u, v)
    centre, tol = float(region.angle_center), float(region.angle_tolerance)
    # |wrap(angle - centre)| via math.remainder (result in [-pi, pi]); same set as Region.contains.
    return lambda u, v, angle: inside(u, v) and abs(math.remainder(angle - centre, 2 * math.pi)) <= tol


def _rearm_reset_checker(env: "MBBEnv") -> None:
    """Undo what a failed *first* reset did to gymnasium's ``PassiveEnvChecker`` around ``env``.

    The checker sets ``checked_reset = True`` before it calls the env's first ``reset``; when that
    reset raises (a refused ``options["state"]``), its ``_previous_data`` stays ``None`` and the first
    ``step`` after a later, successful reset fails inside the checker with ``TypeError: cannot unpack
    non-iterable NoneType object`` (gymnasium 1.x). The env therefore looks up the checker that is
    calling it (a few frames up the stack) and re-arms its reset check, so the next ``reset`` is
    checked -- and recorded -- as the first one. The checker stays on; nothing else is touched.
    """
    try:
        from gymnasium.wrappers import PassiveEnvChecker
    except ImportError:   # pragma: no cover - a gymnasium without the checker
        return
    frame = sys._getframe(1)
    for _ in range(8):
        frame = frame.f_back
        if frame is None:
            return
        caller = frame.f_locals.get("self")
        if (isinstance(caller, PassiveEnvChecker) and caller.unwrapped is env
                and getattr(caller, "_previous_data", True) is None and getattr(caller, "checked_reset", False)
                and not getattr(caller, "checked_step", True)):
            caller.checked_reset = False
            return


class MBBEnv(gym.Env):
    """Base class: one task file, one composed MuJoCo scene, sparse event rewards (docs/design.md D1-D5),
    the task's collision rule and event resolution (module docstring).

    Subclasses define how the low-dimensional state is read from (``_read_state``, plain floats) and
    written to ``MjData``, how a physical action becomes actuator controls, and the directions of the
    range rays. ``step`` runs ``frame_skip`` physics steps, then one ``mj_multiRay``; everything else it
    does is in plain floats or preallocated buffers (``make bench``: env steps/s >= 0.7 x that physics).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    default_task: str = ""

    def __init__(self, task: "str | task_lib.Task | None" = None, render_mode: str | None = None,
                 width: int = 480, height: int = 480):
        self.task = task_lib.load(task if task is not None else self.default_task)
        if self.task.robot.name != self.robot_name:
            raise ValueError(f"{type(self).__name__} drives a {self.robot_name}, but task {self.task.name!r} "
                             f"({self.task.path}) has robot kind {self.task.robot.name!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode = render_mode
        self._width, self._height = width, height
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.task.dt)}

        self.model = scene.build_model(self.task)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._hazard_adr = int(m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "hazard")])
        self._lidar_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "lidar")
        self._frame_skip = self.task.frame_skip

        self._action_mid = 0.5 * (self.task.action_high + self.task.action_low)
        self._action_half = 0.5 * (self.task.action_high - self.task.action_low)
        # Plain floats and fixed views for the per-step path (views of MjData stay valid for its life).
        self._mid0, self._mid1 = map(float, self._action_mid)
        self._half0, self._half1 = map(float, self._action_half)
        self._sensordata = self.data.sensordata
        self._lidar_xpos = self.data.site_xpos[self._lidar_site]
        self._substeps = range(self._frame_skip - 1)
        self._noise_std = float(self.task.noise_std)
        self._max_range = float(self.task.max_range)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        n_rays = len(self.task.ray_angles)
        # The declared state bounds (float64): a reset state outside them is refused (_check_state).
        self._bounds_low = np.asarray(self._state_low(), dtype=np.float64)
        self._bounds_high = np.asarray(self._state_high(), dtype=np.float64)
        if not (np.isfinite(self._bounds_low).all() and np.isfinite(self._bounds_high).all()):
            raise ValueError(f"{type(self).__name__}: the declared state bounds must be finite, got "
                             f"{self._bounds_low.tolist()}..{self._bounds_high.tolist()}")
        low = np.concatenate([self._bounds_low, np.zeros(n_rays)]).astype(np.float32)
        high = np.concatenate([self._bounds_high, np.full(n_rays, self.task.max_range)]).astype(np.float32)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)

        self._u_index, self._v_index = self.task.robot.position_index
        self._angle_index = self.task.robot.angle_index
        self._in_goal, self._in_trap = _region_test(self.task.goal), _region_test(self.task.trap)
        self._tilt = math.inf if self.task.tilt_angle is None else float(self.task.tilt_angle)
        self._max_steps = self.task.max_steps
        self._rewards = dict(self.task.rewards)
        self._inflated_hit = _inflated_centre_test(self.task)
        resolution = self.task.event_resolution
        self._resolve = {"exclusive": self._event_exclusive, "assignment": self._event_assignment}[resolution]
        self._ray_vec = np.zeros(3 * n_rays)
        self._ray_fan_matrix = self._ray_fan()
        self._cos_sin = np.zeros(2)
        self._ray_geom = np.zeros(n_rays, dtype=np.int32)
        self._ray_dist = np.zeros(n_rays)
        self._n_rays = n_rays
        self._steps = 0
        self._renderer = None
        self._started = False

    # --- robot-specific hooks -------------------------------------------------------------------
    robot_name: str = ""

    def _state_low(self) -> np.ndarray: raise NotImplementedError
    def _state_high(self) -> np.ndarray: raise NotImplementedError
    def _read_state(self) -> list[float]:
        """The low-dimensional state as plain floats (angle wrapped to (-pi, pi]), read from ``MjData``."""
        raise NotImplementedError

    def _write_state(self, state: np.ndarray) -> None: raise NotImplementedError
    def _set_controls(self, first: float, second: float) -> None: raise NotImplementedError

    def get_state(self) -> np.ndarray:
        """The low-dimensional state (float64, a fresh array; layout in the class docstring)."""
        return np.array(self._read_state())

    def _ray_fan(self) -> np.ndarray:
        """The fixed fan as a ``(3 * n_rays, 2)`` matrix ``F``: at state angle ``a`` (car heading,
        quadrotor pitch) the flattened ray directions are ``F @ (cos a, sin a)``."""
        raise NotImplementedError

    # --- gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode: uniform over the task's start box, or exactly ``options["state"]`` with its
        angle wrapped into (-pi, pi] (:meth:`_check_state`: ``ValueError`` for a state of the wrong shape,
        not finite, outside the declared state bounds or in contact; the env is then not started and
        a later ``reset`` works as usual, also under ``gym.make``'s env checker).
        ``options["keep_step_count"]``: the new episode keeps the step count of the one it replaces
        (the reference code's forced reset at a rollout cut; ``mbb_suite.rl.protocol``)."""
        super().reset(seed=seed)
        options = options or {}
        try:
            if "state" in options:
                state = self._check_state(options["state"])
            else:
                state = self.np_random.uniform(self.task.start_low, self.task.start_high)
            self._place(state)
        except ValueError:
            self._started = False
            _rearm_reset_checker(self)
            raise
        if not options.get("keep_step_count"):
            self._steps = 0
        self._started = True
        return self._observation(state), self._info(state, "none")

    def step(self, action):
        if self._staged is not None:             # computed by mbb_suite.envs.vector.VectorEnv
            return self._take_staged(action)
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if type(action) is np.ndarray and action.shape == (2,) and action.dtype.kind == "f":
            a0, a1 = action.tolist()                     # the common case: exact Python floats
        else:
            a = np.asarray(action, dtype=np.float64)
            if a.shape != (2,):
                raise ValueError(f"action must have shape (2,), got {a.shape}")
            a0, a1 = float(a[0]), float(a[1])
        if not (math.isfinite(a0) and math.isfinite(a1)):
            raise ValueError(f"action must be finite, got {[a0, a1]}")
        # Documented convention: finite actions outside [-1, 1] are clipped, like any actuator limit.
        a0 = -1.0 if a0 < -1.0 else (1.0 if a0 > 1.0 else a0)
        a1 = -1.0 if a1 < -1.0 else (1.0 if a1 > 1.0 else a1)
        collided = self._advance(self._mid0 + self._half0 * a0, self._mid1 + self._half1 * a1)
        values = self._read_state()
        u, v, angle = values[self._u_index], values[self._v_index], values[self._angle_index]
        if not collided and self._inflated_hit is not None:
            collided = self._inflated_hit(u, v)
        event = self._resolve(u, v, angle, collided)
        state = np.array(values)
        if event != "none":
            self._started = False
            return self._observation(state, angle), self._rewards[event], True, False, self._info(state, event)
        # the common case (no event): the reward 0 and info without lookups
        return self._observation(state, angle), 0.0, False, False, {"state": state, "event": "none", "is_success": False}

    def _advance(self, first: float, second: float) -> bool:
        """The physics of one control step at the physical controls ``(first, second)`` (actuator
        units, already clipped), counted in the step count: ``frame_skip`` physics steps, stopping at
        the first substep whose start state touches a hazard. Returns whether the robot touched one
        (during the step or at its end). Shared by :meth:`step` and ``VectorEnv.step``."""
        self._set_controls(first, second)
        m, d, sensor, adr = self.model, self.data, self._sensordata, self._hazard_adr
        # Invariant: the position/velocity stages (incl. the hazard contact sensor) are computed at the
        # current state -- by reset's mj_forward or by the mj_step1 that ends every step -- so the first
        # substep is the control-dependent half of mj_step only (MuJoCo's documented step1/step2 split).
        mujoco.mj_step2(m, d)
        collided = False
        step = mujoco.mj_step
        for _ in self._substeps:
            step(m, d)                           # its forward pass checks the state it starts from
            if sensor[adr] > 0:
                collided = True
                break
        mujoco.mj_step1(m, d)                    # positions, contacts and sensors at the final state
        self._steps += 1
        return collided or sensor[adr] > 0

    _staged = None   # (action, result) staged by VectorEnv for the wrapper chain's next step call

    def _take_staged(self, action):
        """Return the result ``VectorEnv`` computed for this env's step (its wrappers call ``step``
        with the action the vector was given: any other action is refused)."""
        (expected, result), self._staged = self._staged, None
        if action is not expected:
            raise RuntimeError("a wrapper between VectorEnv and the env changed the action; "
                               "VectorEnv batches only wrappers that pass actions through")
        return result

    def render(self):
        if self.render_mode != "rgb_array":
            raise ValueError(f"render() needs render_mode='rgb_array', this env has {self.render_mode!r}")
        return self.render_frame()

    def render_frame(self, camera: str = "overview") -> np.ndarray:
        """An RGB frame ``(height, width, 3)`` of the current scene, whatever ``render_mode`` is."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self._height, self._width)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # --- copy and pickle -----------------------------------------------------------------------------
    _EPISODE_STATE = ("_np_random", "_np_random_seed", "_steps", "_started", "spec")

    def __getstate__(self) -> dict[str, Any]:
        """What a copy or pickle carries: the constructor's arguments (the task, render mode and size),
        the episode state -- the MuJoCo integration state (``mj_getState(mjSTATE_INTEGRATION)``: time,
        qpos, qvel, act, warm-start, controls, applied forces, ...), the RNG (``np_random`` and its
        seed), the step count, whether an episode runs, ``spec`` -- and any attribute set on the env
        from outside. The MuJoCo model, data, their views, the closures and the renderer are rebuilt
        from the task by :meth:`__setstate__` (an edit made to ``env.model`` by hand is not carried)."""
        state = {k: v for k, v in self.__dict__.items()
                 if k not in ("model", "data", "_renderer") and not isinstance(v, (types.FunctionType, types.MethodType))}
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        mj_state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, mj_state, spec)
        state["_mj_state"] = mj_state
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Rebuild the env from its task (``__init__``), then restore :meth:`__getstate__`'s episode state
        and recompute the position and velocity stages (``mj_forward``) that the next ``step`` starts from."""
        state = dict(state)
        mj_state = state.pop("_mj_state")
        type(self).__init__(self, state["task"], state["render_mode"], state["_width"], state["_height"])
        fresh = set(self.__dict__)
        for key, value in state.items():
            if key in self._EPISODE_STATE or key not in fresh:
                setattr(self, key, value)
        mujoco.mj_setState(self.model, self.data, mj_state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)

    # --- pieces -----------------------------------------------------------------------------------
    def _event_exclusive(self, u: float, v: float, angle: float, collided: bool) -> str:
        """D5: collision -> tilt -> goal -> trap -> timeout; the first that holds wins."""
        if collided:
            return "collision"
        if abs(angle) > self._tilt:
            return "tilt"
        if self._in_goal(u, v, angle):
            return "goal"
        if self._in_trap(u, v, angle):
            return "trap"
        if self._steps >= self._max_steps:
            return "timeout"
        return "none"

    def _event_assignment(self, u: float, v: float, angle: float, collided: bool) -> str:
        """The reference Trap-Goal env's order: collision, then goal (else trap), then tilt, then the step
        limit are assigned in turn and the last wins -- tested here from the last one back."""
        if self._steps >= self._max_steps:
            return "timeout"
        if abs(angle) > self._tilt:
            return "tilt"
        if self._in_goal(u, v, angle):
            return "goal"
        if self._in_trap(u, v, angle):
            return "trap"
        if collided:
            return "collision"
        return "none"

    def ray_distances(self, state: np.ndarray | None = None) -> np.ndarray:
        """Noise-free ranges of the rays from the current pose (one ``mj_multiRay`` call);
        ``state`` may be passed when the caller has just read it."""
        state = self.get_state() if state is None else state
        return self._cast_rays(float(state[self._angle_index])).copy()

    def _cast_rays(self, angle: float) -> np.ndarray:
        """Ranges at the state angle ``angle`` into the env's own buffer (overwritten by the next cast;
        callers copy). Runs every step: one matrix-vector product for the fan, one ``mj_multiRay``."""
        self._cos_sin[0], self._cos_sin[1] = math.cos(angle), math.sin(angle)
        np.dot(self._ray_fan_matrix, self._cos_sin, out=self._ray_vec)
        mujoco.mj_multiRay(self.model, self.data, self._lidar_xpos, self._ray_vec, scene.RAY_GROUPS, 1, -1,
                           self._ray_geom, self._ray_dist, None, self._n_rays, self._max_range)
        if -1 in self._ray_geom.tolist():        # nothing within range (a list test: cheaper than numpy's)
            np.copyto(self._ray_dist, self._max_range, where=self._ray_geom < 0)
        return self._ray_dist

    def ray_directions(self, state: np.ndarray | None = None) -> np.ndarray:
        """Unit directions ``(n_rays, 3)`` of the rays at ``state`` (default: the current state)."""
        angle = float((self.get_state() if state is None else np.asarray(state, dtype=float))[self._angle_index])
        return (self._ray_fan_matrix @ np.array([math.cos(angle), math.sin(angle)])).reshape(self._n_rays, 3)

    def ray_origin(self) -> np.ndarray:
        """World position ``(3,)`` the rays start from (the robot's ``lidar`` site)."""
        return self.data.site_xpos[self._lidar_site].copy()

    def _observation(self, state: np.ndarray, angle: float | None = None) -> np.ndarray:
        """A fresh float32 array ``[state, rays]`` (never a view of internal buffers); ``angle`` is
        ``state``'s angle when the caller has it as a float."""
        rays = self._cast_rays(float(state[self._angle_index]) if angle is None else angle)   # copied below
        if self._noise_std > 0:
            # Noisy ranges stay physical: clipped to [0, max_range].
            rays = np.clip(rays + self.np_random.normal(0.0, self._noise_std, rays.shape), 0.0, self._max_range)
        return np.concatenate((state, rays), dtype=np.float32)

    def _info(self, state: np.ndarray, event: str) -> dict[str, Any]:
        return {"state": state, "event": event, "is_success": event == "goal"}

    def _check_state(self, state) -> np.ndarray:
        """``options["state"]`` as a fresh float64 array with its angle wrapped into (-pi, pi]; raises
        ``ValueError`` for a wrong shape, a non-finite entry or an entry outside the declared state
        bounds (the low-dimensional part of the observation space), naming the field and the bound."""
        s = np.array(state, dtype=np.float64)
        dim = self.task.state_dim
        names = self.task.robot.state_names
        if s.shape != (dim,):
            raise ValueError(f"options['state'] must have shape ({dim},) = [{', '.join(names)}], got {s.shape}")
        if not np.isfinite(s).all():
            raise ValueError(f"options['state'] must be finite, got {s.tolist()}")
        a = self._angle_index
        angle = math.remainder(float(s[a]), 2 * math.pi)          # in [-pi, pi]
        s[a] = math.pi if angle == -math.pi else angle
        position = set(self.task.robot.position_index)
        for i, (name, value, lo, hi) in enumerate(zip(names, s.tolist(), self._bounds_low.tolist(),
                                                      self._bounds_high.tolist())):
            if not lo <= value <= hi:
                where = (f": the state lies outside the arena {self.task.arena_low.tolist()}.."
                         f"{self.task.arena_high.tolist()}" if i in position else "")
                raise ValueError(f"options['state'] {name} = {value:g} is outside [{lo:g}, {hi:g}]{where}")
        if self.task.outside_arena(s[list(self.task.robot.position_index)]):
            raise ValueError(f"options['state'] {s.tolist()} lies outside the arena "
                             f"{self.task.arena_low.tolist()}..{self.task.arena_high.tolist()}")
        return s

    def _place(self, state: np.ndarray) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self._write_state(state)
        mujoco.mj_forward(self.model, self.data)
        if self.data.sensordata[self._hazard_adr] > 0:
            raise ValueError(f"state {state.tolist()} is in collision with {self._touching()}")

    def _touching(self) -> str:
        names = set()
        for i in range(self.data.ncon):
            for g in self.data.contact.geom[i]:
                if self.model.geom_conaffinity[g] & scene.HAZARD_CONAFFINITY:
                    names.add(mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g))
        return ", ".join(sorted(names)) or "a hazard"
