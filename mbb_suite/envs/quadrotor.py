"""Planar quadrotor tasks (quadrotor, Trap-Goal)."""

from __future__ import annotations

import math

import numpy as np

from mbb_suite.envs.base import MBBEnv


class QuadrotorEnv(MBBEnv):
    """## Description
    A planar quadrotor (slide x, slide z and pitch hinge; two thrusters at -l and +l along the body
    x axis pushing along body +z) flies in the x-z plane of a hall with walls at x = +-4.9, the ground
    at z = 0 and the ceiling at z = 9.75. Its MJCF implements appendix Eq. (10) exactly: mass m,
    inertia I_yy, arm l, and joint damping equal to the drag coefficients C_D^v and C_D^psi.
    ``MBB/Quadrotor-v0`` (``tasks/quadrotor.toml``) must reach the box [3, 5] x [8, 10] with
    |phi| <= pi/3 through four obstacles; ``MBB/TrapGoal-v0`` (``tasks/trap_goal.toml``) has two
    obstacles and a +100 trap region x in [-5, 0], z in [0, 1] that ends the episode.

    ## Action space
    ``Box(-1, 1, (2,), float32)``, mapped linearly onto the thrust range of each motor; finite values
    outside [-1, 1] are clipped; NaN/inf or a wrong shape raise ``ValueError``.

    | Num | Action | Physical range (default) | Unit |
    |-----|--------|--------------------------|------|
    | 0 | thrust F1 of the motor at body -x (positive pitch torque) | [5, 11] | N |
    | 1 | thrust F2 of the motor at body +x | [5, 11] | N |

    ## Observation space
    ``Box(float32, (14,))``.

    | Num | Observation | Unit |
    |-----|-------------|------|
    | 0 | x | m |
    | 1 | vx | m/s |
    | 2 | z | m |
    | 3 | vz | m/s |
    | 4 | pitch phi (body +z tilted toward +x is positive), wrapped to (-pi, pi] | rad |
    | 5 | pitch rate omega | rad/s |
    | 6-13 | ranges d1..d8 of 8 rays in the body x-z plane at -65.69 .. 65.56 deg about body +z, capped at 30 | m |

    ## Rewards and events (exclusive, the first that holds wins)
    | Event | Condition | Quadrotor | Trap-Goal |
    |-------|-----------|-----------|-----------|
    | collision | MuJoCo contact with an obstacle, wall, ground or ceiling | -400 | -400 |
    | tilt | |phi| > 1.4 | -800 | -800 |
    | goal | 3 <= x <= 5, 8 <= z <= 10, |phi| <= pi/3 | +1000 | +1000 |
    | trap | -5 <= x <= 0, 0 <= z <= 1, |phi| <= pi/3 | -- | +100 |
    | timeout | 200 steps (10 s) | 0 | -1000 |
    | none | otherwise | 0 | 0 |

    Every event ends the episode with ``terminated=True``. ``info`` holds ``state``
    (``[x, vx, z, vz, phi, omega]``, float64), ``event`` and ``is_success``.

    ## Starting state
    Uniform over the task's ``[start.low, start.high]`` (quadrotor around (3.75, 2), Trap-Goal around
    (0, 4), |phi| <= 0.1, at rest), or exactly ``options["state"]``.

    ## Arguments
    ``gym.make("MBB/Quadrotor-v0" | "MBB/TrapGoal-v0", task=name | path, render_mode=None | "rgb_array")``
    """

    robot_name = "quadrotor"
    default_task = "quadrotor"

    def _state_low(self):
        return np.array([self.task.arena_low[0], -np.inf, self.task.arena_low[1], -np.inf, -np.pi, -np.inf])

    def _state_high(self):
        return np.array([self.task.arena_high[0], np.inf, self.task.arena_high[1], np.inf, np.pi, np.inf])

    def __init__(self, task=None, render_mode=None, width=480, height=480):
        super().__init__(task, render_mode, width, height)
        self._qpos, self._qvel, self._ctrl = self.data.qpos, self.data.qvel, self.data.ctrl   # fixed views

    def _read_state(self) -> list[float]:
        """``[x, vx, z, vz, phi, omega]`` read from the three joints (phi wrapped to (-pi, pi])."""
        x, z, phi = self._qpos.tolist()
        vx, vz, omega = self._qvel.tolist()
        phi = math.remainder(phi, 2 * math.pi)   # in [-pi, pi]
        return [x, vx, z, vz, math.pi if phi == -math.pi else phi, omega]

    def _write_state(self, state):
        x, vx, z, vz, phi, omega = state
        self.data.qpos[:3] = [x, z, phi]
        self.data.qvel[:3] = [vx, vz, omega]

    def _set_controls(self, thrust1, thrust2):
        ctrl = self._ctrl
        ctrl[0], ctrl[1] = thrust1, thrust2

    def _ray_fan(self):
        # Fan in the body x-z plane centred on body +z: direction i = (sin(phi + angle_i), 0,
        # cos(phi + angle_i)), expanded by angle addition.
        c, s = np.cos(self.task.ray_angles), np.sin(self.task.ray_angles)
        fan = np.zeros((len(c), 3, 2))
        fan[:, 0] = np.stack([s, c], axis=1)
        fan[:, 2] = np.stack([c, -s], axis=1)
        return fan.reshape(-1, 2)


class TrapGoalEnv(QuadrotorEnv):
    __doc__ = QuadrotorEnv.__doc__
    default_task = "trap_goal"
