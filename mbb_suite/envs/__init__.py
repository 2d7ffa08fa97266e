"""Gymnasium environments of the suite: ``MBB/Car-v0``, ``MBB/Quadrotor-v0``, ``MBB/TrapGoal-v0``."""

from mbb_suite.envs.base import EVENTS, MBBEnv
from mbb_suite.envs.car import CarEnv
from mbb_suite.envs.quadrotor import QuadrotorEnv, TrapGoalEnv

ENV_IDS = {"car": "MBB/Car-v0", "quadrotor": "MBB/Quadrotor-v0", "trap_goal": "MBB/TrapGoal-v0"}
_CLASSES = {"car": CarEnv, "quadrotor": QuadrotorEnv}


def make(task, **kwargs) -> MBBEnv:
    """The raw (unwrapped) env of any task name, path or loaded task, picked by its robot kind."""
    from mbb_suite import task as task_lib

    loaded = task_lib.load(task)
    return _CLASSES[loaded.robot.name](task=loaded, **kwargs)


def register() -> None:
    import gymnasium as gym

    for cls, env_id in ((CarEnv, ENV_IDS["car"]), (QuadrotorEnv, ENV_IDS["quadrotor"]),
                        (TrapGoalEnv, ENV_IDS["trap_goal"])):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=f"{cls.__module__}:{cls.__name__}")


__all__ = ["MBBEnv", "CarEnv", "QuadrotorEnv", "TrapGoalEnv", "EVENTS", "ENV_IDS", "make", "register"]
