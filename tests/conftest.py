import ast
import os
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")

# numba's on-disk cache of the VI kernels goes to a folder of this test run, shared by its pytest-xdist
# workers (they inherit the variable), not beside the sources in the work tree; set before numba is imported.
_NUMBA_CACHE = None
if not os.environ.get("NUMBA_CACHE_DIR"):
    _NUMBA_CACHE = os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="mbb-tests-numba-")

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


def pytest_unconfigure(config):
    if _NUMBA_CACHE is not None:
        shutil.rmtree(_NUMBA_CACHE, ignore_errors=True)


@pytest.fixture(scope="session", autouse=True)
def own_folders(tmp_path_factory):
    """Each test session -- each pytest-xdist worker its own -- has its own user data folder (``$MBB_DATA``:
    the VI grids, V^M and MPC artifacts that commands build or cache) and its own working directory, where
    the relative defaults (``results/``, ``runs/``, ``./data``) land: no test writes into the work tree, and
    workers share no files."""
    root = tmp_path_factory.mktemp("session")
    (root / "work").mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MBB_DATA", str(root / "data"))
        mp.chdir(root / "work")
        yield root


def _shares_fixtures(path) -> bool:
    """Does the test file define a fixture of a scope wider than a test (module, class, package, session)?"""
    try:
        tree = ast.parse(path.read_text())
    except (OSError, SyntaxError):
        return False
    for node in ast.walk(tree):
        for deco in getattr(node, "decorator_list", ()):
            if isinstance(deco, ast.Call) and ast.unparse(deco.func) in ("pytest.fixture", "fixture"):
                if any(k.arg == "scope" and ast.unparse(k.value).strip("'\"") != "function" for k in deco.keywords):
                    return True
    return False


@pytest.hookimpl(optionalhook=True, tryfirst=True)
def pytest_xdist_make_scheduler(config, log):
    """``--dist loadgroup`` (``make test``): the tests of a file that defines a module- or class-scoped fixture
    (an expensive one: a VI solve, every paper target at the QUICK budget) run on one worker, which builds it
    once, not once per worker; every other test is scheduled on its own. (The files with the most tests go
    first.) xdist's own ``xdist_group`` marks no longer group under pytest 9, which this replaces."""
    if config.getvalue("dist") != "loadgroup":
        return None
    from xdist.scheduler import LoadScopeScheduling

    shared: dict[str, bool] = {}

    class SharedFixtureScheduling(LoadScopeScheduling):
        def _split_scope(self, nodeid: str) -> str:
            file = nodeid.split("::", 1)[0]
            if file not in shared:
                shared[file] = _shares_fixtures(config.rootpath / file)
            return file if shared[file] else nodeid

    return SharedFixtureScheduling(config, log)
