"""Reduced (low-dimensional) models of the robots, written once for numpy and CasADi.

Each model is a continuous-time vector field ``f(s, a)`` on the low-dimensional state and the
physical action. The same code runs on

* numpy arrays, batched along leading axes: ``s`` of shape ``(..., n)``, ``a`` of shape ``(..., 2)``;
* CasADi symbols or matrices (``SX``/``MX``/``DM``) of shape ``(n, 1)`` and ``(2, 1)``.

:func:`euler_step` and :func:`rk4_step` discretise any model; parameters come from the task file.

* :class:`DubinsCar` -- appendix Eq. (16): ``[x, y, theta]``, action ``[v, omega]``.
* :class:`PlanarQuadrotor` -- appendix Eq. (10): ``[x, vx, z, vz, phi, omega]``, action ``[F1, F2]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mbb_suite import task as task_lib

__all__ = ["DubinsCar", "PlanarQuadrotor", "from_task", "euler_step", "rk4_step"]


class _NumpyOps:
    sin, cos = staticmethod(np.sin), staticmethod(np.cos)

    @staticmethod
    def unstack(x):
        x = np.asarray(x, dtype=float)
        return [x[..., i] for i in range(x.shape[-1])]

    @staticmethod
    def stack(parts):
        return np.stack(np.broadcast_arrays(*parts), axis=-1)


class _CasadiOps:
    def __init__(self):
        import casadi

        self.sin, self.cos, self._ca = casadi.sin, casadi.cos, casadi

    def unstack(self, x):
        return [x[i] for i in range(x.shape[0])]

    def stack(self, parts):
        return self._ca.vertcat(*parts)


def _ops(*values):
    for value in values:
        module = type(value).__module__
        if module.startswith("casadi"):
            return _CasadiOps()
    return _NumpyOps


@dataclass(frozen=True)
class DubinsCar:
    """3-D Dubins car (Eq. 16): x' = v cos(theta), y' = v sin(theta), theta' = omega."""

    state_dim: int = 3
    action_dim: int = 2

    def __call__(self, s, a):
        ops = _ops(s, a)
        _, _, theta = ops.unstack(s)
        v, omega = ops.unstack(a)
        return ops.stack([v * ops.cos(theta), v * ops.sin(theta), omega])


@dataclass(frozen=True)
class PlanarQuadrotor:
    """6-D planar quadrotor (Eq. 10) with thrusts F1 (at -l, positive torque) and F2 (at +l)."""

    mass: float
    inertia: float
    arm_length: float
    drag_linear: float
    drag_angular: float
    gravity: float
    state_dim: int = 6
    action_dim: int = 2

    def __call__(self, s, a):
        ops = _ops(s, a)
        _, vx, _, vz, phi, omega = ops.unstack(s)
        f1, f2 = ops.unstack(a)
        m, thrust = self.mass, f1 + f2
        return ops.stack([
            vx,
            (-self.drag_linear * vx + thrust * ops.sin(phi)) / m,
            vz,
            (-(m * self.gravity + self.drag_linear * vz) + thrust * ops.cos(phi)) / m,
            omega,
            (-self.drag_angular * omega + self.arm_length * (f1 - f2)) / self.inertia,
        ])


def from_task(task: "str | task_lib.Task", matched: bool = False):
    """The reduced model of a task's robot with the parameters of its ``[model]`` table, or with the
    full system's (``[robot]``) when ``matched``."""
    task = task_lib.load(task).reduced(matched=matched)
    if task.robot.name == "car":
        return DubinsCar()
    p = task.params
    return PlanarQuadrotor(p["mass"], p["inertia"], p["arm_length"], p["drag_linear"], p["drag_angular"],
                           p["gravity"])


def euler_step(model, s, a, dt: float):
    """One explicit Euler step ``s + dt f(s, a)`` (the appendix's MPC and VI discretisation)."""
    return s + dt * model(s, a)


def rk4_step(model, s, a, dt: float):
    """One classical Runge-Kutta 4 step with the action held constant (zero-order hold)."""
    k1 = model(s, a)
    k2 = model(s + 0.5 * dt * k1, a)
    k3 = model(s + 0.5 * dt * k2, a)
    k4 = model(s + dt * k3, a)
    return s + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
