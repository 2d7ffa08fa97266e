"""The tasks as dm_control suite environments (``dm_env.Environment``), beside the Gymnasium ids.

```python
from mbb_suite import suite

env = suite.load("car")                                     # any task name or path to a task TOML
env = suite.load("quadrotor", ["robot.mass=1.25"], task_kwargs={"random": 0})   # --set overrides, seed
timestep = env.reset()                                      # StepType.FIRST, reward and discount None
timestep = env.step(np.zeros(2))                            # action in [-1, 1]^2, as the Gymnasium env's
timestep.observation["state"], timestep.observation["rays"]
```

:func:`load` returns dm_control's :class:`dm_control.rl.control.Environment` over a :class:`Physics`
(dm_control's ``mujoco.Physics`` of the task's scene, ``mbb_suite.scene.build_model``) and a
:class:`Task` (a ``dm_control.suite.base.Task``); ``environment_kwargs`` go to the ``Environment``
(``flat_observation=True``, a ``time_limit`` in seconds with dm_control's meaning). The control period
is the task's ``dt`` (``frame_skip`` physics steps per ``env.step``).

**The same MDP as the Gymnasium env.** The physics *is* the MuJoCo model and data of the task's
Gymnasium env (``mbb_suite.envs.make(task)``, shared, not copied: ``env.physics.env``), and one control
step (:meth:`Physics.step` with the action the :class:`Task` set) is that env's ``step``: the same
action mapping and clipping, physics substeps that stop at a hazard contact, collision rule, event
resolution, rewards and ray noise. So for the same seed (``task_kwargs={"random": seed}`` here,
``env.reset(seed=seed)`` there) or the same ``initial_state`` and the same actions the trajectories are
bitwise equal (``tests/test_suite.py``): observations, rewards and where episodes end.

**Observations**: an ordered dict of float32 arrays, the two parts of the Gymnasium observation:

| key | car | quadrotor, Trap-Goal |
|-----|-----|----------------------|
| ``state`` | ``[x, y, theta]`` | ``[x, vx, z, vz, phi, omega]`` |
| ``rays`` | ranges d1..d8 (m, capped at ``max_range``) | ranges d1..d8 |

They are the observation of the last reset or step (one draw of the ray noise per step, as in the
Gymnasium env); before the first reset, the noise-free observation of the physics' current state.

**Actions**: ``BoundedArray((2,), float64, -1, 1)``, mapped linearly onto the task's ``[action]`` ranges
(finite values outside [-1, 1] are clipped; NaN/inf raise ``ValueError``).

**Rewards and discounts** (dm_env's conventions): a step's reward is the reward of its event (0 when
none). A terminal event -- goal, collision, tilt, trap -- ends the episode (``StepType.LAST``) with
discount 0; the step limit (the ``timeout`` event, ``max_steps``) ends it with discount 1, a truncation,
and still pays the task's timeout reward (car -400, Trap-Goal -1000, quadrotor 0), so the returns equal
the Gymnasium env's, where the timeout is a terminal, scored event (``terminated=True``). Under the
``assignment`` event order (Trap-Goal v1) the step limit overrides every other event, so its last step
always has discount 1. ``env.task.last_event`` names the event of the last step (``"none"`` after a reset).

**Seeds**: ``task_kwargs={"random": seed}`` (an int, a ``numpy.random.Generator``, a ``RandomState``
that draws the seed, or None for fresh entropy) seeds the generator of the start states and the ray
noise exactly as ``env.reset(seed=seed)`` seeds the Gymnasium env's ``np_random``;
``task_kwargs={"initial_state": s}`` starts every episode exactly at the low-dim state ``s``
(``reset(options={"state": s})``'s checks and angle wrapping).

:data:`TASKS` are the paper's tasks (v1), :data:`ALL_TASKS` every task file shipped (v0 too), as
dm_control's ``suite.BENCHMARKING`` / ``suite.ALL_TASKS`` but of task names (one domain per task).
``copy.deepcopy`` and ``pickle`` of the environment (and ``physics.copy()``) work mid-episode and the copy
continues the same trajectory (the Gymnasium env's copy guarantee, ``mbb_suite.envs.base``).
Not supported: ``legacy_step=False``, ``n_sub_steps`` and ``control_timestep`` (the step is the task's).
"""

from __future__ import annotations

import collections
import copy
import threading

import numpy as np
from dm_control import mujoco
from dm_control.mujoco import wrapper
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs
from gymnasium.utils import seeding

from mbb_suite import envs
from mbb_suite import task as task_lib

TASKS = ("car", "quadrotor", "trap_goal")
ALL_TASKS = tuple(task_lib.available())
TERMINAL_EVENTS = ("goal", "collision", "tilt", "trap")   # discount 0; the timeout: discount 1

__all__ = ["load", "Physics", "Task", "TASKS", "ALL_TASKS", "TERMINAL_EVENTS"]


class Physics(mujoco.Physics):
    """dm_control's ``Physics`` over the MuJoCo model and data of a task's Gymnasium env (:attr:`env`).

    :meth:`step` with an action set by :meth:`set_action` (the :class:`Task` does it) runs one control
    step of the env (``MBBEnv.step``) and keeps its outcome (:attr:`outcome`); without one it is
    dm_control's plain ``Physics.step``. MuJoCo warnings raise ``PhysicsError`` as in dm_control.
    """

    @classmethod
    def from_task(cls, task: "str | task_lib.Task", overrides=()) -> "Physics":
        """The physics of a task name, path or loaded task with ``--set``-style ``overrides``."""
        env = envs.make(task_lib.load(task, overrides))
        physics = cls(wrapper.MjData(env.data))    # wraps the env's own mujoco.MjData and MjModel
        physics._env = env
        physics._action = None
        physics.outcome = None
        return physics

    @property
    def env(self):
        """The task's Gymnasium env (unwrapped ``MBBEnv``) whose model and data this physics holds."""
        return self._env

    def set_action(self, action) -> None:
        """The normalised action in [-1, 1]^2 that the next :meth:`step` applies."""
        self._action = np.asarray(action, dtype=np.float64)

    def step(self, nstep: int = 1) -> None:
        action, self._action = self._action, None
        if action is None:
            super().step(nstep)
            return
        if nstep != self._env.task.frame_skip:
            raise ValueError(f"a control step of {self._env.task.name!r} is {self._env.task.frame_skip} physics "
                             f"steps, got nstep={nstep}")
        with self.check_invalid_state():
            self.outcome = self._env.step(action)

    def copy(self, share_model=False) -> "Physics":
        """An independent copy (its own env, model and data; ``share_model`` is ignored)."""
        return copy.deepcopy(self)

    def __getstate__(self) -> dict:
        # The env carries the MuJoCo state (MBBEnv.__getstate__); the outcome is the last observation.
        return {"env": self._env, "outcome": self.outcome, "legacy_step": self.legacy_step}

    def __setstate__(self, state: dict) -> None:
        self._contexts_lock = threading.Lock()      # as dm_control's Physics.__setstate__
        self._warnings_cause_exception = True
        self._reload_from_data(wrapper.MjData(state["env"].data))
        self._env, self._action, self.outcome = state["env"], None, state["outcome"]
        self.legacy_step = state["legacy_step"]


class Task(base.Task):
    """A suite task: starts, observations, rewards and ends of the Gymnasium env (module docstring)."""

    def __init__(self, random=None, initial_state=None):
        if isinstance(random, np.random.Generator):
            generator = random
        elif isinstance(random, np.random.RandomState):
            generator, _ = seeding.np_random(int(random.randint(2**31 - 1)))
        else:
            generator, _ = seeding.np_random(random)
        super().__init__(random=random if isinstance(random, (int, np.random.RandomState)) else None)
        self.np_random = generator
        self.initial_state = None if initial_state is None else np.array(initial_state, dtype=np.float64)
        self.last_event = None

    def initialize_episode(self, physics: Physics) -> None:
        env = physics.env
        env.np_random = self.np_random
        options = None if self.initial_state is None else {"state": self.initial_state}
        obs, info = env.reset(options=options)
        physics.outcome = (obs, 0.0, False, False, info)
        super().initialize_episode(physics)

    def before_step(self, action, physics: Physics) -> None:
        physics.set_action(getattr(action, "continuous_actions", action))

    def after_step(self, physics: Physics) -> None:
        self.last_event = physics.outcome[4]["event"]
        super().after_step(physics)

    def action_spec(self, physics: Physics) -> specs.BoundedArray:
        return specs.BoundedArray((2,), np.float64, -1.0, 1.0, name="action")

    def get_observation(self, physics: Physics) -> collections.OrderedDict:
        env = physics.env
        if physics.outcome is None:                    # before the first reset: noise-free, current state
            state = env.get_state()
            obs = np.concatenate((state, env.ray_distances(state)), dtype=np.float32)
        else:
            obs = physics.outcome[0]
        dim = env.task.state_dim
        return collections.OrderedDict(state=obs[:dim].copy(), rays=obs[dim:].copy())

    def get_reward(self, physics: Physics) -> float:
        return float(physics.outcome[1])

    def get_termination(self, physics: Physics) -> float | None:
        event = physics.outcome[4]["event"]
        if event in TERMINAL_EVENTS:
            return 0.0
        return 1.0 if event == "timeout" else None


def load(task: "str | task_lib.Task" = "car", overrides=(), task_kwargs: dict | None = None,
         environment_kwargs: dict | None = None) -> control.Environment:
    """A task as a ``dm_env.Environment`` (module docstring): ``task`` a name of :data:`ALL_TASKS`, a path to
    a task TOML or a loaded task; ``overrides`` ``"key=value"`` settings as ``--set`` and
    ``mbb_suite.task.load`` take; ``task_kwargs`` ``random`` and ``initial_state`` (:class:`Task`);
    ``environment_kwargs`` for ``dm_control.rl.control.Environment``."""
    environment_kwargs = dict(environment_kwargs or {})
    refused = sorted({"control_timestep", "n_sub_steps", "legacy_step"} & set(environment_kwargs))
    if refused:
        raise ValueError(f"environment_kwargs {refused} are not supported: the control step is the task's "
                         f"(timing.dt, frame_skip physics steps)")
    physics = Physics.from_task(task, overrides)
    return control.Environment(physics, Task(**(task_kwargs or {})), n_sub_steps=physics.env.task.frame_skip,
                               **environment_kwargs)
