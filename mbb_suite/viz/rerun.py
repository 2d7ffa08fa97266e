"""Record episodes of a task into a Rerun ``.rrd`` file (open it with ``rerun FILE``).

Usage::

    from mbb_suite.viz.rerun import record_episodes
    summary = record_episodes("car", "random", episodes=2, out="runs/car.rrd", seed=0)

or ``mbb-suite replay --task car --policy random --episodes 1 --seed 0 --out runs/car.rrd``.

Layout of a recording (all positions in world coordinates, metres, z up):

* static: ``arena/walls`` and ``arena/obstacles`` (``Boxes3D``, one box per wall / per
  ``task.obstacles`` entry, labelled with its name), ``arena/floor`` (car only), ``arena/goal``,
  ``arena/trap`` (when the task has one) and ``arena/start`` (the start box of the position
  coordinates); a goal with an angle window also gets ``arena/goal/heading`` (``Arrows3D``, the
  centre of the window) and ``arena/goal/tolerance`` (its two edges). The robot's own MuJoCo geoms
  are ``robot/body/<geom>`` (boxes, cylinders, ellipsoids), static, in the robot's frame. A recording
  of one policy across the arenas of a family (:mod:`mbb_suite.viz.arena_replay`) logs the ``arena/*``
  entities at each episode's first tick instead (``_log_arena(..., tick=G_k)``): that episode's arena.
* on the ``step`` timeline (sequence), one global counter for the whole file: episode ``k``
  occupies the ticks ``G_k + t`` for ``t = 0 .. T_k``, where ``T_k`` is the number of
  ``env.step`` calls of that episode and ``G_{k+1} = G_k + T_k + 1``. Tick ``G_k`` shows the reset
  state, tick ``G_k + t`` the state after the ``t``-th step. So a file holds
  ``sum(T_k) + episodes`` frames:

  - every frame: ``robot`` (``Transform3D``: translation and rotation of the low-dim state; yaw
    theta about z for the car at (x, y, 0), pitch phi about +y for the quadrotor at (x, 0, z)),
    ``rays`` (``LineStrips3D``, the 8 rays from ``env.ray_origin()`` to their noise-free range),
    ``rays/hits`` (``Points3D``, the end points of the rays that hit something within
    ``max_range``; possibly fewer than 8) and ``episode`` (``Scalars``, the episode index);
  - frames ``t >= 1`` only: ``reward`` (``Scalars``, the reward of step t), ``event``
    (``Scalars``, the index of ``info["event"]`` in :data:`mbb_suite.envs.EVENTS`: 0 none,
    1 goal, 2 collision, 3 tilt, 4 trap, 5 timeout) and ``action`` (``Scalars``, two series, the
    normalised action of step t);
  - frame ``G_k`` only: ``trajectory`` (``LineStrips3D``, the whole path of episode k);
  - the last frame of each episode: ``events`` (``TextLog``: outcome, steps and return);
  - optionally ``mpc/predicted`` (``LineStrips3D``): ``predicted_paths[k][i]`` at tick ``G_k + i``.

Per-step data is collected for a whole episode and sent with one ``rr.send_columns`` call per
entity and episode. Each recording uses its own ``rr.RecordingStream`` (no global state), and the
file is written to a temporary file beside ``out`` and moved into place with ``os.replace``.

Policies are callables ``obs -> action`` (``action`` in ``[-1, 1]^2``); a policy with a ``reset()``
method has it called before every episode. ``mbb_suite.experiments.policies.make_policy`` resolves the names ``--policy`` accepts
to factories ``(env, seed) -> policy``; later stages add theirs there.

Seeding: episode ``k`` is ``env.reset(seed=seed + k)``; the policy factory gets ``seed`` once.

Footprint: recording writes only ``out`` (and its temporary file beside it); the SDK reads or writes no
Rerun config (checked by tests/test_reliability.py with ``HOME`` and the XDG folders redirected). The
Rerun *viewer* (``rerun FILE``) is another program: on its first start it writes its analytics
settings to ``~/.config/rerun/analytics.json`` (and pending events under ``~/.local/share/rerun``);
``rerun analytics disable`` opts out, there is no environment variable for it.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path
from typing import Any, Sequence

import mujoco
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from mbb_suite import envs, scene
from mbb_suite import task as task_lib
from mbb_suite.envs.base import EVENTS, MBBEnv
from mbb_suite.experiments.policies import make_policy
from mbb_suite.experiments.episodes import EpisodeRecord, Policy, run_episode

__all__ = [
    "EpisodeRecord", "Policy", "TIMELINE", "obstacle_boxes", "poses", "run_episode",
    "write_recording", "record_episodes",
]

TIMELINE = "step"

_WALL = (150, 150, 160, 255)
_OBSTACLE = (200, 120, 60, 255)
_FLOOR = (225, 225, 215, 255)
_GOAL = (60, 190, 90, 255)
_TRAP = (220, 60, 60, 255)
_START = (70, 130, 230, 255)
_RAY = (255, 200, 40, 255)
_HIT = (230, 40, 40, 255)
_PATH = (40, 190, 220, 255)
_PREDICTED = (220, 60, 220, 255)
_REGION_THICKNESS = 0.01


# --- geometry -----------------------------------------------------------------------------------------

def _off_plane(task: task_lib.Task) -> tuple[float, float]:
    """Extent of arena boxes along the third axis (as in :mod:`mbb_suite.scene`)."""
    return (0.0, task.height) if task.robot.plane == "xy" else (-0.5 * task.height, 0.5 * task.height)


def _to_world(task: task_lib.Task, uv: np.ndarray, w) -> np.ndarray:
    """Plane coordinates ``(..., 2)`` plus an off-plane coordinate ``w`` -> world points ``(..., 3)``."""
    uv = np.asarray(uv, dtype=float)
    w = np.broadcast_to(np.asarray(w, dtype=float), uv.shape[:-1])
    if task.robot.plane == "xy":
        return np.stack([uv[..., 0], uv[..., 1], w], axis=-1)
    return np.stack([uv[..., 0], w, uv[..., 1]], axis=-1)


def _box_3d(task: task_lib.Task, low2, high2, third: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    lo = _to_world(task, np.asarray(low2, dtype=float), third[0])
    hi = _to_world(task, np.asarray(high2, dtype=float), third[1])
    return 0.5 * (lo + hi), 0.5 * (hi - lo)


def _angle_direction(task: task_lib.Task, angle: float) -> np.ndarray:
    """World direction of a heading (car: in the x-y plane) or of body +z at a pitch (quadrotor)."""
    if task.robot.plane == "xy":
        return np.array([np.cos(angle), np.sin(angle), 0.0])
    return np.array([np.sin(angle), 0.0, np.cos(angle)])


def poses(task: task_lib.Task, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translations ``(N, 3)`` and rotations as ``xyzw`` quaternions ``(N, 4)`` of states ``(N, d)``."""
    states = np.atleast_2d(np.asarray(states, dtype=float))
    translation = _to_world(task, task.position(states), 0.0)
    half = 0.5 * task.angle(states)
    quaternion = np.zeros((len(states), 4))
    quaternion[:, 3] = np.cos(half)
    # car: yaw about world +z; quadrotor: pitch about world +y (body +z tilts toward +x for phi > 0).
    quaternion[:, 2 if task.robot.plane == "xy" else 1] = np.sin(half)
    return translation, quaternion


# --- static logging -----------------------------------------------------------------------------------

def _log_region(rec: rr.RecordingStream, task: task_lib.Task, path: str, region: task_lib.Region, color,
                static: bool = True) -> None:
    if region.is_disc:
        if task.robot.plane == "xy":
            center, rotation = _to_world(task, region.center, 0.5 * _REGION_THICKNESS), [0.0, 0.0, 0.0, 1.0]
        else:   # cylinder axis (rerun: +z) along world y
            s = np.sqrt(0.5)
            center, rotation = _to_world(task, region.center, 0.0), [-s, 0.0, 0.0, s]
        rec.log(path, rr.Cylinders3D(lengths=[_REGION_THICKNESS], radii=[region.radius], centers=[center],
                                     quaternions=[rotation], colors=[color], fill_mode="solid"), static=static)
        size = region.radius
    else:
        low = np.maximum(region.low, task.arena_low)
        high = np.maximum(np.minimum(region.high, task.arena_high), low + 0.05)
        third = (0.0, _REGION_THICKNESS) if task.robot.plane == "xy" else _off_plane(task)
        center, half = _box_3d(task, low, high, third)
        rec.log(path, rr.Boxes3D(centers=[center], half_sizes=[half], colors=[color],
                                 fill_mode=rr.components.FillMode.TransparentFillMajorWireframe), static=static)
        size = 0.5 * float(np.min(high - low))
    if region.angle_center is not None:
        origin = _to_world(task, region.reference, 2 * _REGION_THICKNESS if task.robot.plane == "xy" else 0.0)
        rec.log(f"{path}/heading", rr.Arrows3D(origins=[origin], vectors=[size * _angle_direction(task, region.angle_center)],
                                              colors=[color]), static=static)
        edges = [[origin, origin + size * _angle_direction(task, region.angle_center + sign * region.angle_tolerance)]
                 for sign in (-1.0, 1.0)]
        rec.log(f"{path}/tolerance", rr.LineStrips3D(edges, colors=[color]), static=static)


def obstacle_boxes(task: task_lib.Task) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """World centres ``(n, 3)``, half sizes ``(n, 3)`` and names of ``task.obstacles`` (``arena/obstacles``)."""
    boxes = [_box_3d(task, box.low, box.high, _off_plane(task)) for box in task.obstacles]
    return (np.array([c for c, _ in boxes]).reshape(-1, 3), np.array([h for _, h in boxes]).reshape(-1, 3),
            [box.name for box in task.obstacles])


def _log_arena(rec: rr.RecordingStream, task: task_lib.Task, tick: int | None = None) -> None:
    """The arena of ``task``: static (``tick`` None), or from tick ``tick`` of the ``step`` timeline on
    (a recording whose episodes play in different arenas: each episode's arena replaces the one before;
    an entity the new arena lacks, e.g. a trap, is cleared)."""
    static = tick is None
    if not static:
        rec.set_time(TIMELINE, sequence=int(tick))
    third = _off_plane(task)
    walls = scene.wall_boxes(task)
    boxes = [_box_3d(task, low, high, third) for low, high in walls.values()]
    rec.log("arena/walls", rr.Boxes3D(centers=[c for c, _ in boxes], half_sizes=[h for _, h in boxes],
                                      labels=list(walls), colors=[_WALL], fill_mode="solid"), static=static)
    centers, halves, names = obstacle_boxes(task)
    rec.log("arena/obstacles", rr.Boxes3D(centers=centers, half_sizes=halves, labels=names, colors=[_OBSTACLE],
                                          fill_mode="solid"), static=static)
    if task.robot.plane == "xy":
        t = task.wall_thickness
        center, half = _box_3d(task, task.arena_low - t, task.arena_high + t, (-0.01, 0.0))
        rec.log("arena/floor", rr.Boxes3D(centers=[center], half_sizes=[half], colors=[_FLOOR], fill_mode="solid"),
                static=static)
    pos = list(task.robot.position_index)
    start = task_lib.Region(low=task.start_low[pos], high=task.start_high[pos])
    for path, region, color in (("arena/start", start, _START), ("arena/goal", task.goal, _GOAL),
                                ("arena/trap", task.trap, _TRAP)):
        if region is not None:
            _log_region(rec, task, path, region, color, static=static)
        if not static and (region is None or region.angle_center is None):   # not the previous arena's
            for entity in ([path] if region is None else [f"{path}/heading", f"{path}/tolerance"]):
                rec.log(entity, rr.Clear(recursive=True))
    if not static:
        rec.reset_time()


def _geom_color(model: mujoco.MjModel, g: int):
    rgba = model.mat_rgba[model.geom_matid[g]] if model.geom_matid[g] >= 0 else model.geom_rgba[g]
    return tuple(int(round(255 * float(c))) for c in rgba)


def _log_robot_body(rec: rr.RecordingStream, env: MBBEnv) -> None:
    """The robot's MuJoCo geoms (group 2), static, in the frame of its root body at the reset pose."""
    m, d = env.model, env.data
    root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "robot")
    r_pos, r_mat = d.xpos[root].copy(), d.xmat[root].reshape(3, 3).copy()
    for g in range(m.ngeom):
        body = int(m.geom_bodyid[g])
        while body not in (0, root):
            body = int(m.body_parentid[body])
        if body != root:
            continue
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
        center = r_mat.T @ (d.geom_xpos[g] - r_pos)
        wxyz = np.zeros(4)
        mujoco.mju_mat2Quat(wxyz, (r_mat.T @ d.geom_xmat[g].reshape(3, 3)).ravel())
        quat, size, color = [[*wxyz[1:], wxyz[0]]], m.geom_size[g], [_geom_color(m, g)]
        kind = m.geom_type[g]
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            archetype = rr.Boxes3D(centers=[center], half_sizes=[size], quaternions=quat, colors=color, fill_mode="solid")
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            archetype = rr.Cylinders3D(centers=[center], radii=[size[0]], lengths=[2 * size[1]], quaternions=quat,
                                       colors=color, fill_mode="solid")
        elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            archetype = rr.Ellipsoids3D(centers=[center], half_sizes=[[size[0]] * 3], colors=color, fill_mode="solid")
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            archetype = rr.Capsules3D(translations=[center], radii=[size[0]], lengths=[2 * size[1]], quaternions=quat,
                                      colors=color)
        elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            archetype = rr.Ellipsoids3D(centers=[center], half_sizes=[size], quaternions=quat, colors=color,
                                        fill_mode="solid")
        else:
            continue
        rec.log(f"robot/body/{name}", archetype, static=True)


# --- per-episode logging ------------------------------------------------------------------------------

def _log_episode(rec: rr.RecordingStream, task: task_lib.Task, ep: EpisodeRecord, offset: int,
                 predicted: np.ndarray | None, where: str = "") -> None:
    frames = ep.steps + 1
    ticks = offset + np.arange(frames)
    frame_index = [rr.TimeColumn(TIMELINE, sequence=ticks)]
    step_index = [rr.TimeColumn(TIMELINE, sequence=ticks[1:])]
    if ep.iteration is not None:   # training recordings: also an `iteration` timeline
        frame_index.append(rr.TimeColumn("iteration", sequence=np.full(frames, ep.iteration)))
        step_index.append(rr.TimeColumn("iteration", sequence=np.full(frames - 1, ep.iteration)))
        rec.send_columns("iteration", indexes=frame_index,
                         columns=rr.Scalars.columns(scalars=np.full(frames, float(ep.iteration))))
    for name, series in (ep.scalars or {}).items():
        series = np.asarray(series, dtype=float)
        if series.shape != (frames,):
            raise ValueError(f"episode {ep.index}: scalar series {name!r} must have {frames} values, got {series.shape}")
        finite = np.isfinite(series)   # e.g. no advantage at the terminal frame
        index = [rr.TimeColumn(TIMELINE, sequence=ticks[finite])]
        if ep.iteration is not None:
            index.append(rr.TimeColumn("iteration", sequence=np.full(int(finite.sum()), ep.iteration)))
        rec.send_columns(name, indexes=index, columns=rr.Scalars.columns(scalars=series[finite]))

    translation, quaternion = poses(task, ep.states)
    rec.send_columns("robot", indexes=frame_index,
                     columns=rr.Transform3D.columns(translation=translation, quaternion=quaternion))

    n = ep.ray_distances.shape[1]
    ends = ep.ray_origins[:, None, :] + ep.ray_distances[..., None] * ep.ray_directions    # (frames, n, 3)
    strips = np.stack([np.broadcast_to(ep.ray_origins[:, None, :], ends.shape), ends], axis=2)   # (frames, n, 2, 3)
    rec.send_columns("rays", indexes=frame_index,
                     columns=rr.LineStrips3D.columns(strips=strips.reshape(frames * n, 2, 3), colors=[_RAY] * (frames * n),
                                                     radii=[0.01] * (frames * n)).partition([n] * frames))
    hit = ep.ray_distances < task.max_range
    rec.send_columns("rays/hits", indexes=frame_index,
                     columns=rr.Points3D.columns(positions=ends[hit].reshape(-1, 3), colors=[_HIT] * int(hit.sum()),
                                                 radii=[0.04] * int(hit.sum())).partition(hit.sum(axis=1)))
    rec.send_columns("episode", indexes=frame_index,
                     columns=rr.Scalars.columns(scalars=np.full(frames, float(ep.index))))

    if ep.steps:
        rec.send_columns("reward", indexes=step_index, columns=rr.Scalars.columns(scalars=ep.rewards))
        codes = np.array([EVENTS.index(e) for e in ep.events], dtype=float)
        rec.send_columns("event", indexes=step_index, columns=rr.Scalars.columns(scalars=codes))
        rec.send_columns("action", indexes=step_index,
                         columns=rr.Scalars.columns(scalars=ep.actions.reshape(-1)).partition([2] * ep.steps))

    rec.send_columns("trajectory", indexes=[rr.TimeColumn(TIMELINE, sequence=ticks[:1])],
                     columns=rr.LineStrips3D.columns(strips=[translation], labels=[f"episode {ep.index}"],
                                                     colors=[_PATH]))
    level = "INFO" if ep.outcome in ("goal", "trap") else "WARN"
    text = f"episode {ep.index}{where} (seed {ep.seed}): {ep.outcome} after {ep.steps} steps, return {ep.total_reward:g}"
    rec.send_columns("events", indexes=[rr.TimeColumn(TIMELINE, sequence=ticks[-1:])],
                     columns=rr.TextLog.columns(text=[text], level=[level]))

    if predicted is not None and len(predicted):
        rec.send_columns("mpc/predicted", indexes=[rr.TimeColumn(TIMELINE, sequence=ticks[: len(predicted)])],
                         columns=rr.LineStrips3D.columns(strips=predicted, colors=[_PREDICTED] * len(predicted)))


def _check_predicted(task: task_lib.Task, predicted, ep: EpisodeRecord) -> np.ndarray | None:
    if predicted is None:
        return None
    p = np.asarray(predicted, dtype=float)
    if p.ndim != 3 or p.shape[2] not in (2, 3):
        raise ValueError(f"predicted paths of episode {ep.index} must have shape (N, K, 3) (world) or (N, K, 2) "
                         f"(plane), got {p.shape}")
    if len(p) > ep.steps + 1:
        raise ValueError(f"episode {ep.index} has {ep.steps + 1} frames but {len(p)} predicted paths")
    if p.shape[1] < 1:
        raise ValueError(f"predicted paths of episode {ep.index} must have at least one point, got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"predicted paths of episode {ep.index} must be finite")
    return _to_world(task, p, 0.0) if p.shape[2] == 2 else p


def _blueprint(series: Sequence[str] = ()) -> rrb.Blueprint:
    """3-D arena view beside time series: reward, event, action, then one view per extra series group."""
    groups = sorted({name.split("/")[0] for name in series})
    extra = [rrb.TimeSeriesView(name=g, contents=[f"/{g}/**", f"/{g}"]) for g in groups]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="scene", origin="/",
                              contents=["/arena/**", "/robot/**", "/rays/**", "/trajectory", "/mpc/**"]),
            rrb.Vertical(
                *extra,
                rrb.TimeSeriesView(name="reward", contents=["/reward"]),
                rrb.TimeSeriesView(name="event", contents=["/event"]),
                rrb.TimeSeriesView(name="action", contents=["/action"]),
                rrb.TextLogView(name="episodes", contents=["/events"]),
            ),
            column_shares=[3, 1],
        ),
        collapse_panels=True,
    )


@contextlib.contextmanager
def recording(out: "str | os.PathLike", series: Sequence[str], name: str):
    """A Rerun recording stream saving to ``out`` atomically (a temporary file in the same folder, renamed
    when the block ends; removed if it raises), with the layout's blueprint for ``series`` (the episode
    scalars' names), ``name`` and the world's axes logged."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.{uuid.uuid4().hex}.tmp"   # same directory: os.replace is atomic
    rec = rr.RecordingStream("mbb_suite", recording_id=uuid.uuid4())
    try:
        rec.save(tmp, default_blueprint=_blueprint(list(series)))
        rec.send_recording_name(name)
        rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        yield rec
        rec.flush()
        rec.disconnect()
        os.replace(tmp, out)
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise


def write_recording(env: MBBEnv, episodes: Sequence[EpisodeRecord], out: str | os.PathLike,
                    predicted_paths: Sequence[np.ndarray | None] | None = None, *,
                    name: str | None = None) -> Path:
    """Write recorded ``episodes`` of ``env``'s task to the ``.rrd`` file ``out`` (layout: module doc).

    ``predicted_paths``, if given, has one entry per episode: ``None`` or an array ``(N, K, 3)`` of world
    points (or ``(N, K, 2)`` plane coordinates), ``N <= steps + 1``, path ``i`` drawn at the episode's
    frame ``i``. The env is used for the task and the robot's geoms; its state is left as it is.
    """
    task = env.task
    if predicted_paths is not None and len(predicted_paths) != len(episodes):
        raise ValueError(f"predicted_paths must have one entry per episode ({len(episodes)}), got {len(predicted_paths)}")
    checked = [_check_predicted(task, predicted_paths[i] if predicted_paths is not None else None, ep)
               for i, ep in enumerate(episodes)]
    with recording(out, sorted({s for ep in episodes for s in (ep.scalars or {})}),
                   name or f"{task.name}: {len(episodes)} episode(s)") as rec:
        _log_arena(rec, task)
        _log_robot_body(rec, env)
        offset = 0
        for ep, predicted in zip(episodes, checked):
            _log_episode(rec, task, ep, offset, predicted)
            offset += ep.steps + 1
    return Path(out)


def record_episodes(task: "str | os.PathLike | task_lib.Task", policy: "str | Policy", episodes: int,
                    out: str | os.PathLike, seed: int = 0,
                    predicted_paths: Sequence[np.ndarray | None] | None = None) -> dict[str, Any]:
    """Run ``episodes`` episodes of ``task`` with ``policy`` and write them to the ``.rrd`` file ``out``.

    ``policy`` is a name or model path for ``make_policy`` (its factory gets ``(env, seed)``) or a callable
    ``obs -> action``. Episode ``k`` starts from ``env.reset(seed=seed + k)``. Returns a summary:
    ``path``, ``task``, ``episodes`` (count), ``seeds``, ``steps`` (env steps per episode),
    ``total_steps``, ``frames`` (ticks on the ``step`` timeline, ``total_steps + episodes``),
    ``events`` (outcome per episode) and ``returns`` (per episode).
    """
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    env = envs.make(task)
    try:
        if not (callable(policy) or isinstance(policy, (str, os.PathLike))):
            raise TypeError(f"policy must be a name, a model path or a callable obs -> action, got {policy!r}")
        pol = make_policy(str(policy) if isinstance(policy, os.PathLike) else policy, env, seed)
        records = [run_episode(env, pol, seed=seed + k, index=k) for k in range(int(episodes))]
        if predicted_paths is None and any(ep.plans is not None for ep in records):
            predicted_paths = [ep.plans for ep in records]
        path = write_recording(env, records, out, predicted_paths)
    finally:
        env.close()
    steps = [ep.steps for ep in records]
    return {
        "path": str(path), "task": env.task.name, "episodes": len(records), "seeds": [ep.seed for ep in records],
        "steps": steps, "total_steps": sum(steps), "frames": sum(steps) + len(records),
        "events": [ep.outcome for ep in records], "returns": [ep.total_reward for ep in records],
    }
