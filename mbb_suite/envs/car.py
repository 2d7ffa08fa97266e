"""Car tasks: the velocity base (``MBB/Car-v1``) and the wheel-servo differential drive (``MBB/Car-v0``)."""

from __future__ import annotations

import math

import numpy as np

from mbb_suite.envs.base import MBBEnv


class CarEnv(MBBEnv):
    """## Description
    A car in a walled 9.8 m x 9.8 m square (walls at x, y = +-4.9) with six 0.7 m cubes must reach the
    disc of radius 1 around (3.5, 3.5) facing 110 deg +- 0.75 rad. The 3-D Dubins car of
    ``mbb_suite.models`` (appendix Eq. 16) is the reduced model of VI and MPC. Every number comes from
    the task file; the task's ``[robot] base`` picks the full system:

    * ``MBB/Car-v1`` (``tasks/car.toml``, base ``"velocity"``): the reference set the kobuki's velocity
      directly. The chassis slides in x and y and turns about z at a fixed height
      (``assets/car_velocity.xml``, no wheel contacts, 10 ms physics steps); velocity servos on its
      forward speed and yaw rate reach the command with time constant ``response_time`` = 0.01 s (97 %
      of a step change within one 50 ms control step), and a stiff damper holds its sideways speed at
      0. It tracks the Dubins car to about 1 cm over 1 s of random commands.
    * ``MBB/Car-v0`` (``tasks/car_v0.toml``, base ``"wheels"``): a differential-drive robot like the
      original TurtleBot (``assets/car.xml``): two driven wheels with torque-limited velocity servos
      (0.2-0.3 s lag, tyre slip), two casters, 2.5 ms physics steps.

    ## Action space
    ``Box(-1, 1, (2,), float32)``, mapped linearly onto the task's physical ranges (``[action]``);
    finite values outside [-1, 1] are clipped; NaN/inf or a wrong shape raise ``ValueError``.

    | Num | Action | v1 range | v0 range | Unit |
    |-----|--------|----------|----------|------|
    | 0 | forward speed v (v1: 0.6 m/s at action 0, the reference's forward bias) | [-0.8, 2] | [-2, 2] | m/s |
    | 1 | turn rate omega (counter-clockwise positive) | [-2, 2] | [-2, 2] | rad/s |

    v1 sets the servos' targets to (v, omega) (sideways speed 0); v0 sets the wheel speed targets
    (v -+ omega track_width / 2) / wheel_radius.

    ## Observation space
    ``Box(float32, (11,))``.

    | Num | Observation | Unit |
    |-----|-------------|------|
    | 0 | x (world) | m |
    | 1 | y (world) | m |
    | 2 | heading theta, wrapped to (-pi, pi] | rad |
    | 3-10 | ranges d1..d8 of 8 horizontal rays at -78.83 .. 78.67 deg about the heading, capped at 30 | m |

    Rays start at the ``lidar`` site (0.3 m above the floor) and see walls and obstacles, never the
    robot or the markers.

    ## Rewards and events (exclusive, the first that holds wins; v1 and v0 alike)
    | Event | Condition | Reward |
    |-------|-----------|--------|
    | collision | MuJoCo contact between the chassis (a sphere of the footprint radius 0.177 m) and a wall or cube, at any physics substep | -400 |
    | goal | ||(x, y) - (3.5, 3.5)|| <= 1 and |wrap(theta - 110 deg)| <= 0.75 | +1000 |
    | timeout | 300 steps (15 s) | -400 |
    | none | otherwise | 0 |

    Every event ends the episode with ``terminated=True`` (the timeout is a scored outcome, D5);
    ``truncated`` is always False. ``info`` holds ``state`` (``[x, y, theta]``, float64), ``event`` and
    ``is_success`` (the goal).

    ## Starting state
    Uniform over ``[start.low, start.high]`` of ``[x, y, theta]`` (x in [-0.72, 0.28],
    y in [-3.77, -2.77], theta in [0, pi]), at rest; or exactly ``options["state"]`` in
    ``reset(options={"state": [x, y, theta]})`` with theta wrapped into (-pi, pi] (theta = 100 places
    the car at heading 100 - 32 pi); ``ValueError`` naming the field and bound for x or y outside the
    arena (the observation space's bounds, e.g. ``options['state'] x = 5.5 is outside [-4.9, 4.9]``)
    or a pose in contact. At its top speed (2 m/s) a car moves 2 cm per physics step, less than the
    chassis radius: it cannot tunnel through a wall or cube.

    ## Arguments
    ``gym.make("MBB/Car-v1" | "MBB/Car-v0", task=name | path, render_mode=None | "rgb_array",
    width=480, height=480)``: ``task`` (default the id's task file) may be any car task file.

    ## Version history
    * v1: velocity base, forward-biased speed range [-0.8, 2] m/s, 10 ms physics steps.
    * v0: the suite's first car: wheel servos, symmetric speed range, 2.5 ms physics steps.
    """

    robot_name = "car"
    default_task = "car"

    def __init__(self, task=None, render_mode=None, width=480, height=480):
        super().__init__(task, render_mode, width, height)
        p = self.task.params
        self._velocity_base = self.task.options["base"] == "velocity"
        self._qpos, self._ctrl = self.data.qpos, self.data.ctrl   # fixed views
        self._half_track, self._wheel_radius = 0.5 * p["track_width"], p["wheel_radius"]

    def _state_low(self):
        return np.array([*self.task.arena_low, -np.pi])

    def _state_high(self):
        return np.array([*self.task.arena_high, np.pi])

    def _read_state(self) -> list[float]:
        """``[x, y, theta]`` of the chassis, theta wrapped to (-pi, pi]: the yaw joint (velocity base)
        or the yaw of the free joint's quaternion (wheels)."""
        if self._velocity_base:
            x_pos, y_pos, theta = self._qpos.tolist()
            theta = math.remainder(theta, 2 * math.pi)                              # in [-pi, pi]
        else:
            x_pos, y_pos, _, w, x, y, z = self._qpos[:7].tolist()
            theta = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))   # in [-pi, pi]
        return [x_pos, y_pos, math.pi if theta == -math.pi else theta]

    def _write_state(self, state):
        x, y, theta = state
        if self._velocity_base:
            self.data.qpos[:] = [x, y, theta]
        else:
            self.data.qpos[:7] = [x, y, 0.0, np.cos(0.5 * theta), 0.0, 0.0, np.sin(0.5 * theta)]

    def _set_controls(self, v, omega):
        ctrl = self._ctrl
        if self._velocity_base:
            ctrl[0], ctrl[2] = v, omega        # forward speed and yaw rate servos (ctrl[1]: the lateral damper)
        else:
            spin = omega * self._half_track
            ctrl[0] = (v - spin) / self._wheel_radius   # left wheel
            ctrl[1] = (v + spin) / self._wheel_radius   # right wheel

    def _ray_fan(self):
        # Horizontal fan about the heading (a 2-D laser scan, whatever small roll/pitch the chassis has):
        # direction i = (cos(a + angle_i), sin(a + angle_i), 0), expanded by angle addition.
        c, s = np.cos(self.task.ray_angles), np.sin(self.task.ray_angles)
        fan = np.zeros((len(c), 3, 2))
        fan[:, 0] = np.stack([c, -s], axis=1)
        fan[:, 1] = np.stack([s, c], axis=1)
        return fan.reshape(-1, 2)
