"""mbb-suite: MuJoCo benchmark suite for MBB, model-based baselines guiding model-free RL.

Importing the package registers the Gymnasium envs ``MBB/Car-v1``, ``MBB/Quadrotor-v1`` and
``MBB/TrapGoal-v1`` (the paper's full systems: ``tasks/car.toml``, ``quadrotor.toml``, ``trap_goal.toml``)
and ``MBB/Car-v0``, ``MBB/Quadrotor-v0``, ``MBB/TrapGoal-v0`` (the suite's first settings:
``tasks/*_v0.toml``), also reachable as ``gym.make("mbb_suite:MBB/Car-v1")``; ``mbb_suite.envs.ENV_IDS``
maps task names to ids.
"""

import os

# Headless rendering by default; must be set before mujoco picks its GL backend.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"

from mbb_suite.io.console import quiet_mujoco_log as _quiet_mujoco_log  # noqa: E402
from mbb_suite.envs import register as _register  # noqa: E402

_register()
_quiet_mujoco_log()   # MuJoCo warnings reach the console, never a MUJOCO_LOG.TXT in the working directory
