"""MBB inside stable-baselines3: PPO and TD3 whose baseline / target is a model-based value V^M."""

from mbb_suite.rl.common import PerTensorClippedAdam, TaskScaledFeatures, initial_log_std, observation_scaling
from mbb_suite.rl.ppo import MBBPolicy, MBBPPO, MBBRolloutBuffer
from mbb_suite.rl.td3 import MBBTD3, ModelValueTarget

__all__ = ["MBBPPO", "MBBPolicy", "MBBRolloutBuffer", "MBBTD3", "ModelValueTarget", "PerTensorClippedAdam",
           "TaskScaledFeatures", "initial_log_std", "observation_scaling"]
