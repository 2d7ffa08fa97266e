"""The command line: demo output, rendering and scene export."""

import matplotlib.image
import mujoco

from mbb_suite import cli


def test_demo_writes_a_picture_and_a_recording_per_task(tmp_path, capsys):
    assert cli.main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for name in ("car", "quadrotor", "trap_goal"):
        png, rrd = tmp_path / f"{name}.png", tmp_path / f"{name}.rrd"
        assert matplotlib.image.imread(png).shape[:2] == (480, 480)
        assert rrd.stat().st_size > 10_000 and str(rrd) in out
    assert "car        vi-greedy episode" in out and "event 'goal'" in out


def test_scene_export_compiles(tmp_path):
    xml = tmp_path / "car.xml"
    assert cli.main(["scene", "--task", "car", "--out", str(xml)]) == 0
    model = mujoco.MjModel.from_xml_path(str(xml))
    assert model.nu == 2 and any(model.geom(i).name == "obstacle_cube1" for i in range(model.ngeom))


def test_tasks_lists_every_env(capsys):
    assert cli.main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert "MBB/Car-v0" in out and "MBB/Quadrotor-v0" in out and "MBB/TrapGoal-v0" in out
