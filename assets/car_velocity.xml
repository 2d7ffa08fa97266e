<!--
  Velocity-controlled car (the v1 base: the reference set the kobuki's velocity directly). The chassis
  moves on slide x, slide y and a yaw hinge at a fixed height: no wheel or floor contacts, so a coarse
  physics step is exact enough. Three actuators with site transmission in the body frame (site `base`,
  on the yaw axis at the centre of mass):
    forward   velocity servo on the body's forward speed (gear "1 0 0 0 0 0"), ctrl = v
    lateral   a damper on the body's sideways speed (gear "0 1 0 0 0 0"), holding it at 0 (no tyre slip);
              its ctrl has no effect (gain 0, bias -kv * speed)
    yaw_rate  velocity servo on the yaw rate (gear "0 0 0 0 0 1"), ctrl = omega
  The mass matrix is diag(m, m, I_zz), so each servo is a first-order lag with time constant
  tau = m / kv (forward, lateral) or I_zz / kv (yaw): mbb_suite.scene sets the kv values from the
  robot's mass and inertia below and the task's [robot] response_time, and the ctrl ranges from
  [action]; the numbers here are placeholders for tau = 0.01 s. The `implicitfast` integrator treats
  the servos' damping implicitly, so any tau is stable at any physics step.

  Collision bits (shared with mbb_suite.scene and assets/car.xml):
    floor      contype=0 conaffinity=1   touched by nothing here (no wheel contacts)
    hazards    contype=0 conaffinity=2   walls and obstacles, touched by the chassis only
  so every contact of the `chassis` geom (a sphere of the footprint radius) is a collision event, and
  the `hazard` sensor counts them.
  Geom groups: 0 arena (seen by the range rays), 1 markers, 2 robot (never seen by the rays), 3 the
  chassis collision sphere (not drawn). The wheels are visual only.
-->
<mujoco model="car_velocity">
  <include file="materials.xml"/>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast"/>
  <default>
    <default class="wheel">
      <geom type="cylinder" size="0.05 0.012" euler="1.5707963267948966 0 0" contype="0" conaffinity="0"
            material="robot_dark" group="2" mass="0"/>
    </default>
  </default>
  <worldbody>
    <body name="robot" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <!-- Centre of mass on the yaw axis: the mass matrix is diagonal and constant. -->
      <inertial pos="0 0 0" mass="2.0" diaginertia="0.3 0.3 0.04"/>
      <geom name="shell" type="cylinder" size="0.177 0.04" pos="0 0 0.09" material="robot"
            contype="0" conaffinity="0" group="2" mass="0"/>
      <!-- The chassis collides as a sphere of the footprint radius at the shell's mid-height (as in
           assets/car.xml): walls and cubes are vertical prisms spanning that height. -->
      <geom name="chassis" type="sphere" size="0.177" pos="0 0 0.09" contype="2" conaffinity="0" group="3"
            mass="0"/>
      <geom name="heading" type="box" size="0.09 0.02 0.005" pos="0.08 0 0.135" contype="0" conaffinity="0"
            rgba="1 1 1 1" group="2" mass="0"/>
      <site name="base" pos="0 0 0" size="0.01"/>
      <site name="lidar" pos="0 0 0.3" size="0.02"/>
      <body name="left_wheel" pos="0 0.115 0.05">
        <geom class="wheel"/>
      </body>
      <body name="right_wheel" pos="0 -0.115 0.05">
        <geom class="wheel"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <velocity name="forward" site="base" gear="1 0 0 0 0 0" kv="200" ctrlrange="-2 2"/>
    <general name="lateral" site="base" gear="0 1 0 0 0 0" gainprm="0" biastype="affine" biasprm="0 0 -200"
             ctrlrange="-1 1"/>
    <velocity name="yaw_rate" site="base" gear="0 0 0 0 0 1" kv="4" ctrlrange="-2 2"/>
  </actuator>
  <sensor>
    <contact name="hazard" geom1="chassis" data="found" num="1"/>
  </sensor>
</mujoco>
