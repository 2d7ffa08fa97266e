import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

import mbb_suite  # noqa: E402,F401  (registers the envs)

TASKS = ["car", "quadrotor", "trap_goal"]


@pytest.fixture(params=TASKS)
def task_name(request):
    return request.param

import torch  # noqa: E402

# One intra-op thread: the tests' networks are tiny, and oversubscribed threads are slow on 2 cores.
torch.set_num_threads(1)
