<!--
  Differential-drive car (TurtleBot/kobuki-like): a cylindrical chassis on a free joint, two driven
  (spherical, for a clean single contact each) wheels with velocity servos, front and rear
  frictionless casters.

  Collision bits (shared with mbb_suite.scene):
    floor      contype=0 conaffinity=1   touched by wheels and casters only
    hazards    contype=0 conaffinity=2   walls and obstacles, touched by the chassis only
  so every contact of the `chassis` geom (a sphere, see below) is a collision event, and the `hazard` sensor counts them.
  Geom groups: 0 arena (seen by the range rays), 1 markers, 2 robot (never seen by the rays).
-->
<mujoco model="car">
  <include file="materials.xml"/>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.0025" integrator="implicitfast"/>
  <default>
    <default class="wheel">
      <geom type="sphere" size="0.05" contype="1" conaffinity="0" condim="3"
            friction="2.0 0.01 0.001" material="robot_dark" group="2" mass="0.15"/>
      <joint type="hinge" axis="0 1 0" damping="0.001" armature="0.005"/>
    </default>
    <default class="caster">
      <geom type="sphere" size="0.02" contype="1" conaffinity="0" condim="1" material="robot_dark" group="2" mass="0.02"/>
    </default>
  </default>
  <worldbody>
    <body name="robot" pos="0 0 0">
      <freejoint name="root"/>
      <!-- Centre of mass below the axle and a TurtleBot-like pitch/roll inertia (sensor stack): the
           car rests on its two wheels, the casters (3 mm clear of the floor) only catch it when it
           pitches, and wheel torque reactions do not make it hop. -->
      <inertial pos="0 0 0.03" mass="2.0" diaginertia="0.3 0.3 0.04"/>
      <geom name="shell" type="cylinder" size="0.177 0.04" pos="0 0 0.09" material="robot"
            contype="0" conaffinity="0" group="2" mass="0"/>
      <!-- The chassis collides as a sphere of the footprint radius at the shell's mid-height: walls and
           cubes are vertical prisms spanning that height, so it touches them exactly where the
           cylinder would, and MuJoCo's sphere-box collider is analytic (cylinder-box goes through the
           general convex solver, which cost a third of every physics step). Group 3: not drawn. -->
      <geom name="chassis" type="sphere" size="0.177" pos="0 0 0.09" contype="2" conaffinity="0" group="3"
            mass="0"/>
      <geom name="heading" type="box" size="0.09 0.02 0.005" pos="0.08 0 0.135" contype="0" conaffinity="0"
            rgba="1 1 1 1" group="2" mass="0"/>
      <geom name="caster_front" class="caster" pos="0.13 0 0.023"/>
      <geom name="caster_back" class="caster" pos="-0.13 0 0.023"/>
      <site name="lidar" pos="0 0 0.3" size="0.02"/>
      <body name="left_wheel" pos="0 0.115 0.05">
        <joint name="left_wheel" class="wheel" axis="0 1 0"/>
        <geom class="wheel"/>
      </body>
      <body name="right_wheel" pos="0 -0.115 0.05">
        <joint name="right_wheel" class="wheel" axis="0 1 0"/>
        <geom class="wheel"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <velocity name="left_wheel" joint="left_wheel" kv="2" ctrlrange="-100 100" forcerange="-1.5 1.5"/>
    <velocity name="right_wheel" joint="right_wheel" kv="2" ctrlrange="-100 100" forcerange="-1.5 1.5"/>
  </actuator>
  <sensor>
    <contact name="hazard" geom1="chassis" data="found" num="1"/>
  </sensor>
</mujoco>
