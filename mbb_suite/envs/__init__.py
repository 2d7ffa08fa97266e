"""Gymnasium environments of the suite, one id per task file.

| Id | Task file | Full system |
|----|-----------|-------------|
| ``MBB/Car-v1`` | ``tasks/car.toml`` | velocity-controlled car (the reference's kobuki) |
| ``MBB/Quadrotor-v1`` | ``tasks/quadrotor.toml`` | 1.52 kg planar quadrotor, thrust [7, 10] N |
| ``MBB/TrapGoal-v1`` | ``tasks/trap_goal.toml`` | the same quadrotor, thrust [6.4, 9] N, a +100 trap |
| ``MBB/Car-v0`` | ``tasks/car_v0.toml`` | wheel-servo car, v, omega in [-2, 2] |
| ``MBB/Quadrotor-v0`` | ``tasks/quadrotor_v0.toml`` | 1.25 kg quadrotor of appendix Eq. (10), thrust [5, 11] N |
| ``MBB/TrapGoal-v0`` | ``tasks/trap_goal_v0.toml`` | the same, with the trap |

``gym.make(id, task=...)`` takes any task name or file of the id's robot; :func:`make` builds the raw
env of any task by its robot kind. The class docstrings are the spec.

Arena families (:mod:`mbb_suite.envs.arenas`, docs/design.md D12): ``MBB/CarArena-v1``
(``tasks/families/car_arenas.toml``) and ``MBB/QuadrotorArena-v1``
(``tasks/families/quadrotor_arenas.toml``), ``gym.make(id, split="train" | "test", n_arenas=N)``.
Their entry point is :func:`mbb_suite.vi.arenas.arena_env`, named here as a string (never imported
by this layer): which arenas a split holds is decided by the VI.
"""

from mbb_suite.envs.base import EVENTS, MBBEnv
from mbb_suite.envs.car import CarEnv
from mbb_suite.envs.quadrotor import QuadrotorEnv, TrapGoalEnv

# task name -> Gymnasium id
ENV_IDS = {
    "car": "MBB/Car-v1", "quadrotor": "MBB/Quadrotor-v1", "trap_goal": "MBB/TrapGoal-v1",
    "car_v0": "MBB/Car-v0", "quadrotor_v0": "MBB/Quadrotor-v0", "trap_goal_v0": "MBB/TrapGoal-v0",
}
# family name -> Gymnasium id of its arena env
ARENA_IDS = {"car_arenas": "MBB/CarArena-v1", "quadrotor_arenas": "MBB/QuadrotorArena-v1"}
_ARENA_ROBOTS = {"car_arenas": "car", "quadrotor_arenas": "quadrotor"}   # the robot an arena id's family must have
_CLASSES = {"car": CarEnv, "quadrotor": QuadrotorEnv}
_ENTRY_CLASSES = {"car": CarEnv, "quadrotor": QuadrotorEnv, "trap_goal": TrapGoalEnv}


def make(task, **kwargs) -> MBBEnv:
    """The raw (unwrapped) env of any task name, path or loaded task, picked by its robot kind."""
    from mbb_suite import task as task_lib

    loaded = task_lib.load(task)
    return _CLASSES[loaded.robot.name](task=loaded, **kwargs)


def register() -> None:
    """Register the six task ids (each passes its task name as the default ``task``) and the arena ids
    (each passes its family as the default ``family``); idempotent."""
    import gymnasium as gym

    for task_name, env_id in ENV_IDS.items():
        cls = _ENTRY_CLASSES[task_name.removesuffix("_v0")]
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=f"{cls.__module__}:{cls.__name__}", kwargs={"task": task_name})
    for family, env_id in ARENA_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="mbb_suite.vi.arenas:arena_env",
                         kwargs={"family": family, "robot": _ARENA_ROBOTS[family]})


__all__ = ["MBBEnv", "CarEnv", "QuadrotorEnv", "TrapGoalEnv", "EVENTS", "ENV_IDS", "ARENA_IDS", "make", "register"]
