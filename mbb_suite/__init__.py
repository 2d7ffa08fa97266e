"""mbb-suite: MuJoCo benchmark suite for MBB, model-based baselines guiding model-free RL.

Importing the package registers the Gymnasium envs ``MBB/Car-v0``, ``MBB/Quadrotor-v0`` and
``MBB/TrapGoal-v0`` (also reachable as ``gym.make("mbb_suite:MBB/Car-v0")``).
"""

import os

# Headless rendering by default; must be set before mujoco picks its GL backend.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"

from mbb_suite.envs import register as _register  # noqa: E402

_register()
