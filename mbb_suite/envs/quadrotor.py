"""Planar quadrotor tasks: Quadrotor and Trap-Goal, v1 (the reference's 1.52 kg quadrotor) and v0."""

from __future__ import annotations

import math

import numpy as np

from mbb_suite.envs.base import MBBEnv


class QuadrotorEnv(MBBEnv):
    """## Description
    A planar quadrotor (slide x, slide z and pitch hinge; two thrusters at -l and +l along the body
    x axis pushing along body +z) flies in the x-z plane of a hall with walls at x = +-4.9, the ground
    at z = 0 and the ceiling at z = 9.75. Its MJCF implements appendix Eq. (10) exactly with the task's
    ``[robot]`` parameters: mass m, inertia I_yy, arm l, joint damping equal to the drag coefficients
    C_D^v and C_D^psi; frame and rotors follow the arm (half-span l + 0.06 m). The tasks:

    * ``MBB/Quadrotor-v1`` (``tasks/quadrotor.toml``): the reference's Gazebo quadrotor, m = 1.52 kg
      (hover at 7.45 N per motor), I_yy = 0.131, l = 0.4 m, no drag, thrust [7, 10] N, 100 steps; fly
      from around (3.75, 2) through the "Francis" world (boxes left, top [0.25, 1.75] x [8, 9], right,
      pillar) to the disc of radius 1 around (4, 9) with pitch in [0, pi/3].
    * ``MBB/TrapGoal-v1`` (``tasks/trap_goal.toml``): the same quadrotor with thrust [6.4, 9] N (just
      above hover), two obstacles (tower, shelf), a +100 trap x in [-5, 0], z in [0, 1] (|phi| <= pi/3)
      and the goal disc around (4, 9) with pitch in [-pi/6, pi/3]; start around (0, 4); the reference's
      reward assignment order.
    * ``MBB/Quadrotor-v0``, ``MBB/TrapGoal-v0`` (``tasks/*_v0.toml``): the appendix's parameters for
      the full system too (m = 1.25 kg, I_yy = 0.125, l = 0.3 m, C_D^v = 0.25, C_D^psi = 0.02255,
      thrust [5, 11] N), the goal box Gamma_3 = [3, 5] x [8, 10] with |phi| <= pi/3, MuJoCo-contact
      collisions, exclusive events, 200 steps; Quadrotor-v0's top box is [-0.75, 0.75] x [8, 9].

    ## Action space
    ``Box(-1, 1, (2,), float32)``, mapped linearly onto the thrust range of each motor; finite values
    outside [-1, 1] are clipped; NaN/inf or a wrong shape raise ``ValueError``.

    | Num | Action | Quadrotor-v1 | TrapGoal-v1 | v0 | Unit |
    |-----|--------|--------------|-------------|----|------|
    | 0 | thrust F1 of the motor at body -x (positive pitch torque) | [7, 10] | [6.4, 9] | [5, 11] | N |
    | 1 | thrust F2 of the motor at body +x | [7, 10] | [6.4, 9] | [5, 11] | N |

    ## Observation space
    ``Box(float32, (14,))``; its bounds are the arena for x and z, (-pi, pi] for phi, the declared
    velocity bounds ``MAX_SPEED`` = 10 m/s for vx, vz and ``MAX_RATE`` = 20 rad/s for omega (class
    constants; they bound the reset states. In flight, 10 m/s needs most of a second of full thrust tilted near
    the 1.4 rad limit over 3-4 m of the hall, and the tilt limit keeps |omega| far below 20 rad/s;
    the observations of an episode are not clipped to them), and [0, 30] m for the rays.

    | Num | Observation | Unit |
    |-----|-------------|------|
    | 0 | x | m |
    | 1 | vx, declared in [-10, 10] | m/s |
    | 2 | z | m |
    | 3 | vz, declared in [-10, 10] | m/s |
    | 4 | pitch phi (body +z tilted toward +x is positive), wrapped to (-pi, pi] | rad |
    | 5 | pitch rate omega, declared in [-20, 20] | rad/s |
    | 6-13 | ranges d1..d8 of 8 rays in the body x-z plane at -65.69 .. 65.56 deg about body +z, capped at 30 | m |

    ## Events and rewards
    Collision, v1 (``inflated-centre``, the reference's rule): at the end of a control step the centre
    (x, z) lies in an obstacle box grown by 0.55 m, or x <= -4.4, x >= 4.4, z <= 0.6 or z >= 9.25 (closed
    sets: exactly at the margin collides); a MuJoCo contact of frame or rotors with a hazard during the
    step counts too. v0 (``contact``): a MuJoCo contact with an obstacle, wall, ground or ceiling at any
    physics substep (the step stops there).

    | Event | Condition | Quadrotor v1 / v0 | TrapGoal v1 / v0 |
    |-------|-----------|-------------------|------------------|
    | collision | see above | -400 | -400 |
    | tilt | abs(phi) > 1.4 | -800 | -800 |
    | goal | v1: ||(x, z) - (4, 9)|| <= 1 and pitch window; v0: 3 <= x <= 5, 8 <= z <= 10, abs(phi) <= pi/3 | +1000 | +1000 |
    | trap | -5 <= x <= 0, 0 <= z <= 1, abs(phi) <= pi/3 | -- | +100 |
    | timeout | the step limit: v1 100 steps (5 s), v0 200 steps (10 s) | 0 | -1000 |
    | none | otherwise | 0 | 0 |

    Which event a step reports, when several hold:

    * Quadrotor v1 and v0, TrapGoal-v0 (``exclusive``): collision, tilt, goal, trap, timeout -- the
      first that holds wins.
    * TrapGoal-v1 (``assignment``, the reference env): the rewards are assigned in order and the last
      wins: collision (-400); then goal (+1000) or else trap (+100), overriding a collision; then tilt
      (-800), overriding those; then the step limit (-1000), overriding everything. So a step that is
      both trap and collision pays +100, and a goal reached at the last step pays -1000.

    Every event ends the episode with ``terminated=True``; ``truncated`` is always False. ``info``
    holds ``state`` (``[x, vx, z, vz, phi, omega]``, float64), ``event`` (the winning event) and
    ``is_success`` (the goal).

    ## Starting state
    Uniform over the task's ``[start.low, start.high]`` (Quadrotor x in [3.25, 4.25], z in [1.5, 2.5];
    Trap-Goal x in [-0.5, 0.5], z in [3.5, 4.5]; |phi| <= 0.1, at rest), or exactly ``options["state"]``
    with phi wrapped into (-pi, pi] (``ValueError`` naming the field and the bound for an entry outside
    the declared state bounds above, e.g. ``options['state'] vx = 1000 is outside [-10, 10]``, or in
    MuJoCo contact; a state within the v1 collision margins is placed, and its first step ends in a
    collision). Even at the declared bounds a step cannot tunnel through a wall or an obstacle: contact
    is tested after every physics substep, so the robot ends at most one substep's travel (5 cm at
    10 m/s with 5 ms physics steps) inside a hazard, and the thinnest hazard (the 0.2 m walls, the
    0.5 m obstacles) is much thicker.

    ## Arguments
    ``gym.make("MBB/Quadrotor-v1" | "MBB/TrapGoal-v1" | "MBB/Quadrotor-v0" | "MBB/TrapGoal-v0",
    task=name | path, render_mode=None | "rgb_array", width=480, height=480)``: ``task`` (default the
    id's task file) may be any quadrotor task file.

    ## Version history
    * v1: the reference's full system (1.52 kg, l = 0.4, no drag, its thrust ranges, goal disc,
      centre-point collision margins, 100-step episodes; Trap-Goal: the reward assignment order).
    * v0: the suite's first quadrotor tasks, the appendix's reduced-model parameters for the full system.
    """

    robot_name = "quadrotor"
    default_task = "quadrotor"
    MAX_SPEED = 10.0   # m/s: declared bound of |vx| and |vz| (observation space, reset states)
    MAX_RATE = 20.0    # rad/s: declared bound of |omega|

    def _state_low(self):
        return np.array([self.task.arena_low[0], -self.MAX_SPEED, self.task.arena_low[1], -self.MAX_SPEED,
                         -np.pi, -self.MAX_RATE])

    def _state_high(self):
        return np.array([self.task.arena_high[0], self.MAX_SPEED, self.task.arena_high[1], self.MAX_SPEED,
                         np.pi, self.MAX_RATE])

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
    default_task = "trap_goal"   # MBB/TrapGoal-v1 (and -v0 with task="trap_goal_v0"): the spec above
