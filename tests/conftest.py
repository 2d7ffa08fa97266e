import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

import mbb_suite  # noqa: E402,F401  (registers the envs)

# Every task with a Gymnasium id: the v1 tasks (MBB/*-v1) and their v0 variants (MBB/*-v0).
TASKS = ["car", "quadrotor", "trap_goal", "car_v0", "quadrotor_v0", "trap_goal_v0"]


@pytest.fixture(params=TASKS)
def task_name(request):
    return request.param

import torch  # noqa: E402

# One intra-op thread: the tests' networks are tiny, and oversubscribed threads are slow on 2 cores.
torch.set_num_threads(1)
