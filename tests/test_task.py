"""Task files load into validated objects; every bad field is named in the error."""

import re
from pathlib import Path

import numpy as np
import pytest

from mbb_suite import task as task_lib
from mbb_suite.paths import TASKS


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "custom.toml"
    path.write_text(text)
    return path


def _edit(name: str, old: str, new: str) -> str:
    text = (TASKS / f"{name}.toml").read_text()
    assert old in text, f"fixture text {old!r} not in {name}.toml"
    return text.replace(old, new, 1)


def test_shipped_tasks_load_with_decided_numbers():
    car, quad, trap = (task_lib.load(n) for n in ("car", "quadrotor", "trap_goal"))
    for t in (car, quad, trap):
        assert t.dt == 0.05 and t.frame_skip * t.physics_timestep == pytest.approx(0.05)
    assert (car.max_steps, quad.max_steps, trap.max_steps) == (300, 200, 200)
    assert car.rewards == {"goal": 1000, "collision": -400, "timeout": -400, "tilt": 0, "trap": 0}
    assert quad.rewards == {"goal": 1000, "collision": -400, "timeout": 0, "tilt": -800, "trap": 0}
    assert trap.rewards == {"goal": 1000, "collision": -400, "timeout": -1000, "tilt": -800, "trap": 100}
    assert len(car.obstacles) == 6 and len(quad.obstacles) == 4 and len(trap.obstacles) == 2
    assert car.params["radius"] == pytest.approx(0.177)
    assert car.goal.contains([3.5, 3.5], np.deg2rad(110)) and not car.goal.contains([3.5, 3.5], 0.0)
    assert quad.goal.contains([4.0, 9.0], 1.0) and not quad.goal.contains([4.0, 9.0], 1.1)
    assert trap.trap.contains([-2.5, 0.5], 0.0) and not trap.trap.contains([0.5, 0.5], 0.0)
    assert quad.obs_dim == 14 and car.obs_dim == 11


def test_load_by_path_equals_load_by_name(tmp_path):
    path = _write(tmp_path, (TASKS / "car.toml").read_text())
    assert task_lib.load(path).hash == task_lib.load("car").hash


def test_hash_ignores_comments_but_not_values(tmp_path):
    text = (TASKS / "car.toml").read_text()
    assert task_lib.load(_write(tmp_path, "# a comment\n" + text)).hash == task_lib.load("car").hash
    changed = _edit("car", "goal = 1000.0", "goal = 999.0")
    assert task_lib.load(_write(tmp_path, changed)).hash != task_lib.load("car").hash


@pytest.mark.parametrize(
    "old, new, field, value",
    [
        ("max_steps = 300", "max_steps = 300\nmax_stepz = 3", "timing.max_stepz", "3"),          # unknown key
        ("max_steps = 300", 'max_steps = "many"', "timing.max_steps", "many"),                   # wrong type
        ("radius = 1.0", "radius = -1.0", "goal.radius", "-1.0"),                                # bad value
        ("dt = 0.05 ", "dt = 0.051", "timing.physics_timestep", "0.0025"),                       # not a multiple
        ('kind = "car"', 'kind = "boat"', "robot.kind", "boat"),
        ("center = [3.5, 3.5]", "center = [3.5]", "goal.center", "[3.5]"),
    ],
)
def test_bad_field_is_named(tmp_path, old, new, field, value):
    path = _write(tmp_path, _edit("car", old, new))
    with pytest.raises(task_lib.TaskError) as err:
        task_lib.load(path)
    message = str(err.value)
    assert str(path) in message and f"'{field}'" in message and value in message


def test_missing_field_is_named(tmp_path):
    path = _write(tmp_path, _edit("car", "max_range = 30.0\n", ""))
    with pytest.raises(task_lib.TaskError, match=r"'sensor\.max_range'.*missing"):
        task_lib.load(path)


def test_start_region_inside_obstacle_is_rejected(tmp_path):
    text = _edit("car", "low = [-0.722404, -3.77274, 0.0]", "low = [-0.2, -0.2, 0.0]")
    text = text.replace("high = [0.277596, -2.77274, 3.141592653589793]", "high = [0.2, 0.2, 1.0]")
    with pytest.raises(task_lib.TaskError, match=r"'start\.low'.*overlaps obstacle 'cube1'"):
        task_lib.load(_write(tmp_path, text))


def test_goal_inside_obstacle_is_rejected(tmp_path):
    text = _edit("car", "center = [3.5, 3.5]", "center = [0.0, 0.0]")
    with pytest.raises(task_lib.TaskError, match=r"'goal'.*inside obstacle 'cube1'"):
        task_lib.load(_write(tmp_path, text))


def test_obstacle_outside_arena_is_rejected(tmp_path):
    text = _edit("car", "low = [2.65, -1.35]\nhigh = [3.35, -0.65]", "low = [12.65, -1.35]\nhigh = [13.35, -0.65]")
    with pytest.raises(task_lib.TaskError, match=re.escape("'obstacles[1].low'") + ".*'cube2'.*outside the arena"):
        task_lib.load(_write(tmp_path, text))


def test_unknown_task_name_lists_the_known_ones():
    with pytest.raises(task_lib.TaskError, match="car.*quadrotor.*trap_goal"):
        task_lib.load("cartpole")


def test_task_arrays_are_read_only():
    t = task_lib.load("car")
    with pytest.raises(ValueError):
        t.start_low[0] = 1.0


def test_wrap_angle_range():
    angles = np.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi + 1e-9, 0.1, 7.0])
    wrapped = task_lib.wrap_angle(angles)
    assert np.all(wrapped > -np.pi) and np.all(wrapped <= np.pi)
    assert np.allclose(np.cos(wrapped), np.cos(angles)) and np.allclose(np.sin(wrapped), np.sin(angles))
