<!--
  The task scene: the UR5, the goal marker and the moving obstacle (sphere O and hazard shell H).
  Goal and obstacle are mocap bodies so renders place them where the environment says; the environment
  config, not this file, is authoritative for their positions and radii.
-->
<mujoco model="ur5_safe_reach">
  <include file="ur5.xml"/>

  <option timestep="0.025"/>
  <visual>
    <global offwidth="1280" offheight="960"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.6 0.6 0.6"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.84 0.86" rgb2="0.74 0.76 0.78"
             width="300" height="300"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.05"/>
  </asset>

  <worldbody>
    <light name="key" pos="0 0 3" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" size="2 2 0.05" material="grid" contype="0" conaffinity="0"/>
    <camera name="overview" pos="0.5 -2.5 2.8" xyaxes="0.980 0.200 0 -0.141 0.693 0.707" fovy="50"/>

    <body name="goal" mocap="true" pos="-0.110 -0.595 0.298">
      <geom name="goal_geom" type="sphere" size="0.03" rgba="0.1 0.8 0.2 1" contype="0" conaffinity="0"/>
    </body>

    <body name="obstacle" mocap="true" pos="-0.110 -0.595 0.498">
      <geom name="obstacle_geom" type="sphere" size="0.2" rgba="0.85 0.3 0.1 1" contype="0" conaffinity="0"/>
      <geom name="hazard_geom" type="sphere" size="0.35" rgba="1.0 0.85 0.2 0.25" contype="0"
            conaffinity="0" group="1"/>
    </body>
  </worldbody>
</mujoco>
