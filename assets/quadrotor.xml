<!--
  Planar quadrotor (Eq. 10 of the MBB appendix): slide x, slide z and pitch hinge on one body whose
  inertial is exactly m and I_yy; joint damping realises the drag terms C_D^v (slides) and C_D^psi
  (hinge). Two thrusters at -l and +l along body x push along body +z: thrust1 at -l gives +y torque,
  so omega_dot = (l (F1 - F2) - C_D^psi omega) / I_yy as in the paper.
  Mass, inertia, arm length (thrust sites, rotors, motors and the frame's half-length), drag and thrust
  range are overwritten from the task file's [robot] and [action] by mbb_suite.scene; the numbers below
  are the appendix's (DECISIONS D3, the v0 tasks). v1 (tasks/quadrotor.toml, trap_goal.toml): 1.52 kg,
  I_yy 0.131, arm 0.4 m (half-span 0.46 m with the 0.06 m rotors), no drag. The explicit inertial is
  the whole body (MuJoCo ignores the geoms' mass when a body has one).
  Collision bits: hazards (walls, ground, ceiling, obstacles) have conaffinity=2; robot geoms contype=2.
-->
<mujoco model="quadrotor">
  <include file="materials.xml"/>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="robot" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0" damping="0.25"/>
      <joint name="z" type="slide" axis="0 0 1" damping="0.25"/>
      <joint name="pitch" type="hinge" axis="0 1 0" damping="0.02255"/>
      <inertial pos="0 0 0" mass="1.25" diaginertia="0.125 0.125 0.125"/>
      <geom name="frame" type="box" size="0.3 0.04 0.02" material="robot" contype="2" conaffinity="0" group="2"/>
      <geom name="rotor1" type="cylinder" size="0.06 0.01" pos="-0.3 0 0.03" material="robot_dark"
            contype="2" conaffinity="0" group="2"/>
      <geom name="rotor2" type="cylinder" size="0.06 0.01" pos="0.3 0 0.03" material="robot_dark"
            contype="2" conaffinity="0" group="2"/>
      <!-- Visual only: a body pod and motor housings, so the robot reads well in side views. -->
      <geom name="pod" type="sphere" size="0.09" material="robot" contype="0" conaffinity="0" group="2" mass="0"/>
      <geom name="motor1" type="capsule" size="0.035 0.04" pos="-0.3 0 0.0" material="robot_dark" contype="0"
            conaffinity="0" group="2" mass="0"/>
      <geom name="motor2" type="capsule" size="0.035 0.04" pos="0.3 0 0.0" material="robot_dark" contype="0"
            conaffinity="0" group="2" mass="0"/>
      <site name="thrust1" pos="-0.3 0 0.03" size="0.01"/>
      <site name="thrust2" pos="0.3 0 0.03" size="0.01"/>
      <site name="lidar" pos="0 0 0" size="0.02"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="thrust1" site="thrust1" gear="0 0 1 0 0 0" ctrlrange="5 11"/>
    <motor name="thrust2" site="thrust2" gear="0 0 1 0 0 0" ctrlrange="5 11"/>
  </actuator>
  <sensor>
    <contact name="hazard" subtree1="robot" data="found" num="1"/>
  </sensor>
</mujoco>
