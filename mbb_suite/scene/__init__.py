"""Compose the MuJoCo scene of a task: robot asset (:func:`asset_path`: ``assets/quadrotor.xml``, and
for the car ``assets/car_velocity.xml`` or ``assets/car.xml`` by its ``[robot] base``) plus the arena,
obstacles and goal/start/trap markers described by the task file, with MuJoCo's ``MjSpec``.

Conventions shared with the robot assets and the env:

* geom group 0: arena (walls, floor/ground, ceiling, obstacles) -- the only group the range rays see;
  group 1: visual-only markers (start, goal, trap); group 2: the robot.
* hazards (walls, obstacles, and for the quadrotor ground and ceiling) have ``conaffinity=2`` and
  collide only with robot geoms of ``contype=2``; the robot's ``hazard`` contact sensor counts them.
* the plane of motion is x-y (car, third axis z in [0, height]) or x-z (quadrotor, third axis y,
  centred on 0 with depth ``height``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from mbb_suite import task as task_lib
from mbb_suite.paths import ASSETS

__all__ = ["build_spec", "build_model", "to_xml", "wall_boxes", "asset_path", "RAY_GROUPS"]

HAZARD_CONAFFINITY = 2
RAY_GROUPS = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)   # rays see geom group 0 only
_MARKER_THICKNESS = 0.004


def _box_3d(task: task_lib.Task, low2, high2, third: tuple[float, float]):
    """Centre and half-size in 3-D of a plane box ``[low2, high2]`` spanning ``third`` off-plane."""
    (u0, v0), (u1, v1) = low2, high2
    w0, w1 = third
    if task.robot.plane == "xy":
        lo, hi = (u0, v0, w0), (u1, v1, w1)
    else:
        lo, hi = (u0, w0, v0), (u1, w1, v1)
    lo, hi = np.array(lo), np.array(hi)
    return 0.5 * (lo + hi), 0.5 * (hi - lo)


def _add_box(body, name, center, half, material, *, hazard: bool, group: int):
    body.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=center, size=half, material=material, group=group,
        contype=0, conaffinity=HAZARD_CONAFFINITY if hazard else 0,
    )


def _off_plane(task: task_lib.Task) -> tuple[float, float]:
    return (0.0, task.height) if task.robot.plane == "xy" else (-0.5 * task.height, 0.5 * task.height)


def wall_boxes(task: task_lib.Task) -> dict[str, tuple[tuple[float, float], tuple[float, float]]]:
    """The four walls as plane boxes ``name -> (low, high)`` hugging the arena on its sides; for the
    quadrotor (x-z plane) the lower and upper ones are the ground and the ceiling."""
    lo, hi, t = task.arena_low, task.arena_high, task.wall_thickness
    walls = {
        "wall_u_low": ((lo[0] - t, lo[1] - t), (lo[0], hi[1] + t)),
        "wall_u_high": ((hi[0], lo[1] - t), (hi[0] + t, hi[1] + t)),
        "wall_v_low": ((lo[0] - t, lo[1] - t), (hi[0] + t, lo[1])),
        "wall_v_high": ((lo[0] - t, hi[1]), (hi[0] + t, hi[1] + t)),
    }
    if task.robot.plane == "xz":
        walls = dict(zip(("wall_left", "wall_right", "ground", "ceiling"), walls.values()))
    return walls


def _add_arena(spec: mujoco.MjSpec, task: task_lib.Task) -> None:
    world = spec.worldbody
    lo, hi, t = task.arena_low, task.arena_high, task.wall_thickness
    third = _off_plane(task)
    for name, (low2, high2) in wall_boxes(task).items():
        center, half = _box_3d(task, low2, high2, third)
        _add_box(world, name, center, half, "wall", hazard=True, group=0)
    for box in task.obstacles:
        center, half = _box_3d(task, box.low, box.high, third)
        _add_box(world, f"obstacle_{box.name}", center, half, "obstacle", hazard=True, group=0)
    if task.robot.plane == "xy":
        # The floor carries the wheels; it is no hazard (conaffinity 1 = wheels and casters only).
        size = 0.5 * (hi - lo) + t
        world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, pos=[*(0.5 * (lo + hi)), 0.0],
                       size=[*size, 0.1], material="floor", group=0, contype=0, conaffinity=1)


def _add_markers(spec: mujoco.MjSpec, task: task_lib.Task) -> None:
    world = spec.worldbody
    pos = list(task.robot.position_index)
    # Markers lie flat on the floor (car) or just behind the robot's plane (quadrotor, seen from -y).
    third = (0.0, _MARKER_THICKNESS) if task.robot.plane == "xy" else (0.4, 0.4 + _MARKER_THICKNESS)
    regions = [("start", task_lib.Region(low=task.start_low[pos], high=task.start_high[pos]))]
    regions.append(("goal", task.goal))
    if task.trap is not None:
        regions.append(("trap", task.trap))
    for name, region in regions:
        if region.is_disc:
            cu, cv = region.center
            if task.robot.plane == "xy":   # flat on the floor
                pos, quat = [cu, cv, 0.5 * _MARKER_THICKNESS], [1.0, 0.0, 0.0, 0.0]
            else:                          # in the x-z plane, just behind the robot: cylinder axis along y
                s = float(np.sqrt(0.5))
                pos, quat = [cu, third[0] + 0.5 * _MARKER_THICKNESS, cv], [s, s, 0.0, 0.0]
            world.add_geom(name=f"marker_{name}", type=mujoco.mjtGeom.mjGEOM_CYLINDER, pos=pos, quat=quat,
                           size=[region.radius, 0.5 * _MARKER_THICKNESS, 0],
                           material=name, group=1, contype=0, conaffinity=0)
        else:
            low = np.maximum(region.low, task.arena_low)
            high = np.maximum(np.minimum(region.high, task.arena_high), low + 0.05)
            center, half = _box_3d(task, low, high, third)
            _add_box(world, f"marker_{name}", center, half, name, hazard=False, group=1)


def _add_camera_and_light(spec: mujoco.MjSpec, task: task_lib.Task) -> None:
    """An orthographic ``overview`` camera looking straight at the plane of motion, so pictures are
    true to scale; for the quadrotor a visual-only backdrop closes the hall behind the robot."""
    world = spec.worldbody
    lo, hi, t = task.arena_low, task.arena_high, task.wall_thickness
    (cu, cv) = 0.5 * (lo + hi)
    extent = float(np.max(hi - lo)) + 2 * t + 0.2          # orthographic fovy is a length
    ortho = mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC
    directional = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    if task.robot.plane == "xy":
        world.add_camera(name="overview", pos=[cu, cv, 20.0], xyaxes=[1, 0, 0, 0, 1, 0], fovy=extent, proj=ortho)
        world.add_light(name="sun", pos=[cu, cv, 10.0], dir=[0.3, 0.3, -1], type=directional, diffuse=[0.45] * 3)
    else:
        world.add_camera(name="overview", pos=[cu, -20.0, cv], xyaxes=[1, 0, 0, 0, 0, 1], fovy=extent, proj=ortho)
        world.add_light(name="sun", pos=[cu, -10.0, cv], dir=[0.3, 1, -0.3], type=directional, diffuse=[0.45] * 3)
        center, half = _box_3d(task, lo - t, hi + t, (0.5 * task.height + 0.1, 0.5 * task.height + 0.12))
        world.add_geom(name="backdrop", type=mujoco.mjtGeom.mjGEOM_BOX, pos=center, size=half, material="floor",
                       group=1, contype=0, conaffinity=0)


def asset_path(task: task_lib.Task):
    """The robot's MJCF: the car's base picks ``car_velocity.xml`` (v1) or ``car.xml`` (wheel servos, v0)."""
    if task.robot.name == "car" and task.options["base"] == "velocity":
        return ASSETS / "car_velocity.xml"
    return ASSETS / f"{task.robot.name}.xml"


def _apply_velocity_base(spec: mujoco.MjSpec, task: task_lib.Task) -> None:
    """The velocity car's servos: kv from the chassis' mass and yaw inertia so that each is a first-order
    lag of time constant ``response_time`` (tau = m / kv, I_zz / kv); ctrl ranges from ``[action]``."""
    tau = task.options["response_time"]
    body = spec.body("robot")
    mass, yaw_inertia = float(body.mass), float(body.inertia[2])
    forward, lateral, yaw = spec.actuator("forward"), spec.actuator("lateral"), spec.actuator("yaw_rate")
    for actuator, kv in ((forward, mass / tau), (yaw, yaw_inertia / tau)):
        actuator.gainprm[0], actuator.biasprm[2] = kv, -kv        # MuJoCo's velocity servo: kv (ctrl - speed)
    # The lateral damper is 10x stiffer (tau / 10): the sideways slip of a turn, omega v tau / 10, stays
    # below 4 mm/s at the fastest turn (no tyre slip, as the Dubins car); implicit, so stable at any step.
    lateral.biasprm[2] = -10.0 * mass / tau
    forward.ctrlrange = [task.action_low[0], task.action_high[0]]
    yaw.ctrlrange = [task.action_low[1], task.action_high[1]]


def _apply_robot_params(spec: mujoco.MjSpec, task: task_lib.Task) -> None:
    p = task.params
    if task.robot.name == "car":
        if task.options["base"] == "velocity":
            _apply_velocity_base(spec, task)
        chassis = spec.geom("chassis")
        chassis.size[0] = p["radius"]
        spec.geom("shell").size[0] = p["radius"]
        if task.height < chassis.pos[2]:
            # The collision sphere stands for the footprint disc only where hazards span its centre.
            raise ValueError(f"{task.path}: arena.height = {task.height} m is below the car's chassis "
                             f"(centre at {chassis.pos[2]} m); walls and cubes must reach it")
        for side, sign in (("left", 1.0), ("right", -1.0)):
            body = spec.body(f"{side}_wheel")
            body.pos = [0.0, sign * 0.5 * p["track_width"], p["wheel_radius"]]
            spec.body(f"{side}_wheel").first_geom().size[0] = p["wheel_radius"]
    else:
        body = spec.body("robot")
        body.mass = p["mass"]
        body.inertia = [p["inertia"]] * 3
        # Linear damping only (MuJoCo 4 joints also take higher-order damping terms).
        spec.joint("x").damping = [p["drag_linear"], 0.0, 0.0]
        spec.joint("z").damping = [p["drag_linear"], 0.0, 0.0]
        spec.joint("pitch").damping = [p["drag_angular"], 0.0, 0.0]
        spec.option.gravity = [0.0, 0.0, -p["gravity"]]
        arm = p["arm_length"]
        for i, sign in ((1, -1.0), (2, 1.0)):
            spec.site(f"thrust{i}").pos[0] = sign * arm
            spec.geom(f"rotor{i}").pos[0] = sign * arm
            spec.geom(f"motor{i}").pos[0] = sign * arm
        spec.geom("frame").size[0] = arm
    # The env maps Box(-1, 1) onto the task's action range; the actuators' own limits match it.
    if task.robot.name == "quadrotor":
        for i in range(2):
            spec.actuator(f"thrust{i + 1}").ctrlrange = [task.action_low[i], task.action_high[i]]


def build_spec(task: "str | task_lib.Task") -> mujoco.MjSpec:
    """The editable ``MjSpec`` of a task's scene (robot + arena + markers + camera)."""
    task = task_lib.load(task)
    spec = mujoco.MjSpec.from_file(str(asset_path(task)))
    spec.modelname = task.name
    spec.option.timestep = task.physics_timestep
    _apply_robot_params(spec, task)
    _add_arena(spec, task)
    _add_markers(spec, task)
    _add_camera_and_light(spec, task)
    return spec


def build_model(task: "str | task_lib.Task") -> mujoco.MjModel:
    """Compile a task's scene."""
    task = task_lib.load(task)
    return build_spec(task).compile()


def to_xml(task: "str | task_lib.Task") -> str:
    """The composed scene as a standalone MJCF string (e.g. to open in ``python -m mujoco.viewer``)."""
    return build_spec(task_lib.load(task)).to_xml()
