"""Task files: load and validate ``tasks/*.toml`` into typed, immutable objects.

A task file is the single source of truth for a task: arena, obstacles, robot parameters, action
ranges, start region, goal and trap sets, rewards, episode limit, timing and sensors. Scene, env, VI
and MPC all read the :class:`Task` returned by :func:`load`; no number of a task lives in code.

Every problem in a file raises :class:`TaskError` naming the file, the field and the bad value.

Layout (the package face only re-exports; each module reads whole):

* :mod:`~mbb_suite.task.schema` -- :class:`Task` and its parts (:class:`Region`, :class:`Box`,
  :class:`Collision`, :class:`Model`, :class:`RobotSpec`, :data:`ROBOTS`), :class:`TaskError`, :func:`wrap_angle`;
* :mod:`~mbb_suite.task.validate` -- every field's check (``_parse``), the hashes, the field reader ``_Reader``
  and :func:`solver_table`;
* :mod:`~mbb_suite.task.loading` -- :func:`load`, :func:`loads`, :func:`available`, ``extends``, the ``--set``
  overrides (:func:`parse_override`, :func:`apply_overrides`) and :func:`read_toml`.
"""

from mbb_suite.task.loading import (REGION_TABLES, _extend, _finish, _locate, _merge, _resolve,  # noqa: F401
                                    apply_overrides, available, load, loads, parse_override, read_toml)
from mbb_suite.task.schema import (CAR_BASES, COLLISION_MODES, EVENT_RESOLUTIONS, ROBOTS, Box, Collision,  # noqa: F401
                                   Model, Region, RobotSpec, Task, TaskError, wrap_angle)
from mbb_suite.task.validate import (SOLVER_SECTIONS, _Reader, _action_range, _digest, _frozen,  # noqa: F401
                                     _jsonable, _parse, _read_model, _read_obstacles, _read_region,
                                     _robot_params, solver_table)

__all__ = ["Task", "TaskError", "Region", "Box", "Collision", "Model", "RobotSpec", "ROBOTS", "load", "loads",
           "available", "wrap_angle", "parse_override", "apply_overrides"]
