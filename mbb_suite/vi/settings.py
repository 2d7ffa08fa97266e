"""The ``[vi]`` table of a task file, validated into :class:`VISettings` (:func:`read_settings`): grid,
action grid, backup step, margin, mode, tolerance, the greedy policy's grid; and the solver's
choices and default discount."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mbb_suite import task as task_lib
from mbb_suite.task import _Reader
from mbb_suite.vi.grid import Grid

DEFAULT_GAMMA = 0.998            # PPO's discount (D8); TD3 uses 0.99
MODES = ("max", "boltzmann")
INTEGRATORS = ("euler", "rk4")


@dataclass(frozen=True)
class VISettings:
    """The ``[vi]`` table of a task file (see the task files for the meaning of each key)."""

    grid: Grid
    action_size: tuple[int, int]
    action_low: tuple[float, float]
    action_high: tuple[float, float]
    dt: float                       # Δt of one backup, s
    substeps: int
    integrator: str
    margin: float                   # m, obstacles grown by it, arena shrunk by it
    mode: str
    temperature: float              # τ of the Boltzmann backup
    tolerance: float                # on max |ΔV| and on the final Bellman residual
    max_sweeps: int
    block_size: int                 # states per vectorised Gauss-Seidel block
    policy_action_size: tuple[int, int]
    policy_dt: float
    policy_substeps: int
    discount_per_backup: float | None = None   # overrides gamma ** (dt / task dt) per backup (D6 overridden)

    def replace(self, **changes) -> "VISettings":
        data = {f: getattr(self, f) for f in self.__dataclass_fields__}
        data.update(changes)
        return VISettings(**data)

    def to_dict(self) -> dict:
        out = {f: getattr(self, f) for f in self.__dataclass_fields__ if f != "grid"}
        out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items()}
        out["grid"] = self.grid.to_dict()
        return out

    def action_grid(self, size: tuple[int, int] | None = None) -> np.ndarray:
        """The action grid ``(A, 2)`` in physical units (an axis of size 1 takes the range's middle)."""
        size = self.action_size if size is None else size
        axes = [np.linspace(lo, hi, n) if n > 1 else np.array([0.5 * (lo + hi)])
                for lo, hi, n in zip(self.action_low, self.action_high, size)]
        a0, a1 = np.meshgrid(*axes, indexing="ij")
        return np.stack([a0.ravel(), a1.ravel()], axis=-1)


def _boolean_list(reader: _Reader, key: str, length: int, default) -> tuple[bool, ...]:
    value = reader._raw(key, default)
    if not isinstance(value, list) or len(value) != length or not all(isinstance(v, bool) for v in value):
        raise reader.error(key, f"expected a list of {length} booleans, got {value!r}")
    return tuple(value)


def _int_list(reader: _Reader, key: str, length: int, default=..., minimum: int = 1) -> tuple[int, ...]:
    value = reader._raw(key, default)
    if (not isinstance(value, list) or len(value) != length
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        raise reader.error(key, f"expected a list of {length} integers, got {value!r}")
    if any(v < minimum for v in value):
        raise reader.error(key, f"every entry must be >= {minimum}, got {value!r}")
    return tuple(value)


def _choice(reader: _Reader, key: str, choices, default) -> str:
    value = reader.string(key, default)
    if value not in choices:
        raise reader.error(key, f"expected one of {list(choices)}, got {value!r}")
    return value


def read_settings(task: "str | Path | task_lib.Task", grid_size=None) -> VISettings:
    """Validate the task's ``[vi]`` table; ``grid_size`` overrides ``vi.grid.size``.

    Unknown keys, wrong types or bad values raise :class:`~mbb_suite.task.TaskError` naming the file
    and the field, e.g. ``tasks/car.toml: field 'vi.grid.size': ...``.
    """
    task = task_lib.load(task).reduced()     # the action grid spans the reduced model's action set
    top = task_lib.solver_table(task, "vi", "value iteration settings")
    dim = task.state_dim

    g = top.sub("grid")
    low, high = g.vector("low", dim), g.vector("high", dim)
    size = _int_list(g, "size", dim, minimum=2)
    periodic = _boolean_list(g, "periodic", dim, [False] * dim)
    if np.any(low >= high):
        raise g.error("high", f"must exceed low {low.tolist()} on every axis, got {high.tolist()}")
    g.done()
    if grid_size is not None:
        grid_size = tuple(int(n) for n in grid_size)
        if len(grid_size) != dim or any(n < 2 for n in grid_size):
            raise ValueError(f"grid size override must have {dim} entries >= 2 "
                             f"({', '.join(task.robot.state_names)}), got {list(grid_size)}")
        size = grid_size
    grid = Grid(tuple(map(float, low)), tuple(map(float, high)), tuple(size), periodic)

    act = top.sub("actions")
    action_size = _int_list(act, "size", 2)
    a_low = act.vector("low", 2, None)
    a_high = act.vector("high", 2, None)
    a_low = task.action_low if a_low is None else a_low
    a_high = task.action_high if a_high is None else a_high
    if np.any(a_low >= a_high):
        raise act.error("high", f"must exceed low {a_low.tolist()}, got {a_high.tolist()}")
    for key, bad in (("low", np.any(a_low < task.action_low - 1e-12)), ("high", np.any(a_high > task.action_high + 1e-12))):
        if bad:
            raise act.error(key, f"action grid [{a_low.tolist()}, {a_high.tolist()}] leaves the model's action "
                                 f"range [{task.action_low.tolist()}, {task.action_high.tolist()}] ([model.action])")
    act.done()

    dt = top.number("dt", positive=True)
    substeps = top.integer("substeps", 1, positive=True)
    integrator = _choice(top, "integrator", INTEGRATORS, "euler")
    margin = top.number("margin", nonnegative=True)
    mode = _choice(top, "mode", MODES, "boltzmann")
    temperature = top.number("temperature", 1.0, positive=True)
    tolerance = top.number("tolerance", positive=True)
    max_sweeps = top.integer("max_sweeps", positive=True)
    block_size = top.integer("block_size", 16384, positive=True)
    discount_per_backup = top.number("discount_per_backup", None)
    if discount_per_backup is not None and not 0.0 < discount_per_backup <= 1.0:
        raise top.error("discount_per_backup", f"must be in (0, 1] (the discount of one {dt:g} s backup), "
                                               f"got {discount_per_backup!r}")

    pol = top.sub("policy", required=False)
    if pol is None:
        policy_action_size, policy_dt, policy_substeps = action_size, dt, substeps
    else:
        policy_action_size = _int_list(pol, "action_size", 2, list(action_size))
        policy_dt = pol.number("dt", dt, positive=True)
        policy_substeps = pol.integer("substeps", substeps, positive=True)
        pol.done()
    top.done()
    return VISettings(
        grid=grid, action_size=action_size, action_low=tuple(map(float, a_low)),
        action_high=tuple(map(float, a_high)), dt=dt, substeps=substeps, integrator=integrator,
        margin=margin, mode=mode, temperature=temperature, tolerance=tolerance, max_sweeps=max_sweeps,
        block_size=block_size, policy_action_size=policy_action_size, policy_dt=policy_dt,
        policy_substeps=policy_substeps, discount_per_backup=discount_per_backup,
    )
