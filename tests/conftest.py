import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

import mbb_suite  # noqa: E402,F401  (registers the envs)

TASKS = ["car", "quadrotor", "trap_goal"]


@pytest.fixture(params=TASKS)
def task_name(request):
    return request.param
