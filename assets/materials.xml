<!-- Shared look of every mbb-suite scene: included by each robot model. -->
<mujoco>
  <visual>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.35 0.35 0.35" specular="0.1 0.1 0.1"/>
    <quality shadowsize="2048"/>
    <global offwidth="960" offheight="960"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.84 0.86" rgb2="0.74 0.76 0.78" width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="10 10" reflectance="0.05"/>
    <material name="wall" rgba="0.45 0.47 0.52 1"/>
    <material name="obstacle" rgba="0.62 0.36 0.24 1"/>
    <material name="robot" rgba="0.15 0.35 0.75 1"/>
    <material name="robot_dark" rgba="0.1 0.1 0.12 1"/>
    <material name="goal" rgba="0.2 0.8 0.3 0.35"/>
    <material name="start" rgba="0.25 0.5 1.0 0.3"/>
    <material name="trap" rgba="0.95 0.55 0.1 0.4"/>
  </asset>
</mujoco>
