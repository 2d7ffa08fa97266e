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


def test_v0_tasks_keep_their_numbers():
    car, quad, trap = (task_lib.load(n) for n in ("car_v0", "quadrotor_v0", "trap_goal_v0"))
    for t in (car, quad, trap):
        assert t.dt == 0.05 and t.frame_skip * t.physics_timestep == pytest.approx(0.05)
    assert (car.max_steps, quad.max_steps, trap.max_steps) == (300, 200, 200)
    assert car.rewards == {"goal": 1000, "collision": -400, "timeout": -400, "tilt": 0, "trap": 0}
    assert quad.rewards == {"goal": 1000, "collision": -400, "timeout": 0, "tilt": -800, "trap": 0}
    assert trap.rewards == {"goal": 1000, "collision": -400, "timeout": -1000, "tilt": -800, "trap": 100}
    assert len(car.obstacles) == 6 and len(quad.obstacles) == 4 and len(trap.obstacles) == 2
    assert car.params["radius"] == pytest.approx(0.177) and car.options["base"] == "wheels"
    assert car.physics_timestep == 0.0025 and car.action_low.tolist() == [-2, -2]
    assert car.goal.contains([3.5, 3.5], np.deg2rad(110)) and not car.goal.contains([3.5, 3.5], 0.0)
    assert quad.goal.contains([4.0, 9.0], 1.0) and not quad.goal.contains([4.0, 9.0], 1.1)
    assert quad.params["mass"] == 1.25 and quad.action_low.tolist() == [5, 5] and quad.collision.mode == "contact"
    assert trap.trap.contains([-2.5, 0.5], 0.0) and not trap.trap.contains([0.5, 0.5], 0.0)
    assert trap.event_resolution == "exclusive"
    assert quad.obs_dim == 14 and car.obs_dim == 11
    # v0 read the reference's initial std as 0.5 physical
    assert car.action_init_std.tolist() == [0.5, 0.5] and quad.action_init_std.tolist() == [0.5, 0.5]


def test_v1_tasks_are_the_reference_full_systems():
    car, quad, trap = (task_lib.load(n) for n in ("car", "quadrotor", "trap_goal"))
    assert car.options["base"] == "velocity" and car.action_low.tolist() == [-0.8, -2.0]
    assert car.action_high.tolist() == [2.0, 2.0] and car.action_init_std.tolist() == [0.35, 0.5]
    # the reduced models keep the appendix's Delta and parameters
    assert car.model.action_low.tolist() == [-2, -2]
    for t, thrust, std in ((quad, [7.0, 10.0], 0.375), (trap, [6.4, 9.0], 0.325)):
        assert t.params["mass"] == 1.52 and t.params["arm_length"] == 0.4 and t.params["drag_linear"] == 0.0
        assert [t.action_low[0], t.action_high[0]] == thrust and t.action_init_std.tolist() == [std, std]
        assert t.max_steps == 100 and t.collision.mode == "inflated-centre"
        assert t.collision.obstacle_margin == 0.55 and t.collision.arena_margin == (0.5, 0.5, 0.6, 0.5)
        assert t.model.params["mass"] == 1.25 and t.model.action_low.tolist() == [5, 5]
        assert not t.model.goal.is_disc and t.goal.is_disc and t.goal.radius == 1.0
        # hover of the full system at 7.45 N per motor lies inside the thrust range
        assert thrust[0] < 0.5 * t.params["mass"] * t.params["gravity"] < thrust[1]
    assert quad.goal.contains([4.0, 9.0], 0.5) and not quad.goal.contains([4.0, 9.0], -0.1)
    assert trap.goal.contains([4.0, 9.0], -0.5) and not trap.goal.contains([4.0, 9.0], -0.6)
    assert [b.low.tolist() for b in quad.obstacles if b.name == "top"] == [[0.25, 8.0]]
    assert [b.low.tolist() for b in quad.model.obstacles if b.name == "top"] == [[-0.75, 8.0]]
    assert trap.event_resolution == "assignment" and quad.event_resolution == "exclusive"
    # the initial policy's spread is a quarter of each half range (0.5 in the reference's [-2, 2] units)
    for t in (car, quad, trap):
        assert np.allclose(t.action_init_std / (0.5 * (t.action_high - t.action_low)), 0.25)


def test_reduced_view_swaps_in_the_model():
    quad = task_lib.load("quadrotor")
    r = quad.reduced()
    assert r.params["mass"] == 1.25 and quad.params["radius"] == 0.46
    assert r.params["radius"] == 0.36       # the appendix frame: MPC labels and S~ (|x| <= 4.9 - 0.36) agree
    assert r.action_low.tolist() == [5, 5] and r.goal is quad.model.goal and r.obstacles == quad.model.obstacles
    assert r.reduced().params == r.params                       # idempotent
    assert quad.reduced(matched=True) is quad


def test_hashes_separate_full_system_from_what_vm_depends_on():
    car, car_v0 = task_lib.load("car"), task_lib.load("car_v0")
    assert car.hash != car_v0.hash and car.value_hash == car_v0.value_hash and car.model_hash == car_v0.model_hash
    quad, quad_v0 = task_lib.load("quadrotor"), task_lib.load("quadrotor_v0")
    assert quad.model_hash == quad_v0.model_hash               # same reduced model and sets: one VI grid
    assert quad.value_hash != quad_v0.value_hash               # the rays see another top box
    heavier = task_lib.load("quadrotor", ["robot.mass=1.6"])
    assert heavier.hash != quad.hash and heavier.value_hash == quad.value_hash
    for name, change in (("car", "goal.radius=0.5"), ("quadrotor", "model.goal.high=[5.0, 9.5]"),
                         ("quadrotor", "rewards.goal=900.0"), ("quadrotor", "model.mass=1.3"),
                         ("quadrotor", "model.action.high=[12, 12]")):
        base, other = task_lib.load(name), task_lib.load(name, [change])
        assert other.model_hash != base.model_hash and other.value_hash != base.value_hash, change
    # the quadrotor's VI and MPC plan to the appendix's Gamma_3 ([model.goal]), not the env's disc
    assert task_lib.load("quadrotor", ["goal.radius=0.5"]).model_hash == quad.model_hash
    moved = task_lib.load("quadrotor", ["obstacles[1].low=[0.5, 8.0]"])
    assert moved.model_hash == quad.model_hash and moved.value_hash != quad.value_hash


def test_extends_merges_tables_and_replaces_arrays_and_regions(tmp_path):
    path = _write(tmp_path, 'extends = "quadrotor"\nname = "q2"\n[robot]\nmass = 2.0\n'
                            '[goal]\nlow = [3.0, 8.0]\nhigh = [5.0, 9.0]\n'
                            '[[obstacles]]\nname = "only"\nlow = [-1.0, 4.0]\nhigh = [1.0, 5.0]\n')
    t = task_lib.load(path)
    assert t.name == "q2" and t.params["mass"] == 2.0 and t.params["inertia"] == 0.131   # merged
    assert not t.goal.is_disc and t.goal.angle_center is None                            # replaced whole
    assert [b.name for b in t.obstacles] == ["only"]
    again = task_lib.loads(t.source)                      # the resolved TOML rebuilds the same task
    assert again.hash == t.hash and again.value_hash == t.value_hash
    (tmp_path / "loop.toml").write_text('extends = "loop.toml"\nname = "x"\n')
    with pytest.raises(task_lib.TaskError, match="extends itself"):
        task_lib.load(tmp_path / "loop.toml")
    (tmp_path / "bad.toml").write_text('extends = "car"\n[robot]\nmass = 1.0\n')
    with pytest.raises(task_lib.TaskError, match=r"'robot\.mass'.*unknown key"):
        task_lib.load(tmp_path / "bad.toml")


def test_overrides_are_validated_and_recorded():
    t = task_lib.load("car", ["robot.base=wheels", "action.low=[-2, -2]", "timing.physics_timestep=0.0025"])
    assert t.options["base"] == "wheels" and t.action_low.tolist() == [-2, -2]
    assert t.overrides == ("robot.base=wheels", "action.low=[-2, -2]", "timing.physics_timestep=0.0025")
    assert "with --set" in t.label and task_lib.load(t.source).hash == t.hash
    with pytest.raises(task_lib.TaskError, match=r"with --set robot\.mas=1.*'robot\.mas'.*unknown key"):
        task_lib.load("quadrotor", ["robot.mas=1.25"])
    with pytest.raises(task_lib.TaskError, match=r"'robot\.base'.*velocity.*wheels.*'boat'"):
        task_lib.load("car", ["robot.base=boat"])
    with pytest.raises(task_lib.TaskError, match="key=value"):
        task_lib.load("car", ["robot.mass"])
    with pytest.raises(task_lib.TaskError, match="out of range"):
        task_lib.load("car", ["obstacles[9].low=[0, 0]"])
    with pytest.raises(task_lib.TaskError, match=r"'collision\.mode'"):
        task_lib.load("quadrotor", ["collision.mode=sticky"])


def test_goal_outside_arena_and_duplicate_obstacles_are_refused():
    with pytest.raises(task_lib.TaskError, match=r"'goal'.*outside the arena"):
        task_lib.load("car", ["goal.center=[7.0, 0.0]"])
    with pytest.raises(task_lib.TaskError, match=r"'obstacles\[1\]\.name'.*duplicate.*'cube1'"):
        task_lib.load("car", ['obstacles[1].name="cube1"'])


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
        ("dt = 0.05 ", "dt = 0.051", "timing.physics_timestep", "0.01"),                         # not a multiple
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
    with pytest.raises(task_lib.TaskError, match="car.*car_v0.*quadrotor.*trap_goal"):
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
