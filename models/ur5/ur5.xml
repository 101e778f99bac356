<!--
  UR5 written for mjx_safe_sac from Universal Robots' published DH table and link masses.

  Frames follow the common ROS `ur_description` layout (joint axes z, y, y, y, z, y). The base body is
  turned 180 degrees about z so that the world frame is UR's DH base frame: forward kinematics of this
  model equals the DH table's exactly (tests/test_model.py checks it).

  Link masses are UR's (forearm 2.275 kg as in ROS); centres of mass are UR's published DH-frame values
  expressed in these body frames. UR publishes no inertia tensors: the diagonal inertias are solid-cylinder
  estimates (radius, length per link in the comments). Primitive geoms only and no contacts: the task's costs
  are analytic sphere distances, so collision detection stays out of the physics.
-->
<mujoco model="ur5">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <joint type="hinge" damping="0.5" armature="0.01"/>
    <geom contype="0" conaffinity="0" group="0" rgba="0.7 0.7 0.75 1"/>
    <default class="joint_cap">
      <geom rgba="0.2 0.45 0.75 1"/>
    </default>
  </default>

  <worldbody>
    <body name="base" quat="0 0 0 1">
      <!-- cylinder r 0.075, length 0.08 -->
      <inertial pos="0 0 0.04" mass="4.0" diaginertia="0.007758 0.007758 0.01125"/>
      <geom name="base_geom" type="cylinder" size="0.075 0.04" pos="0 0 0.04" rgba="0.25 0.25 0.28 1"/>

      <body name="shoulder" pos="0 0 0.089159">
        <!-- cylinder r 0.06, length 0.15, along z -->
        <inertial pos="0 0.00193 -0.02561" mass="3.7" diaginertia="0.010268 0.010268 0.00666"/>
        <joint name="shoulder_pan" axis="0 0 1"/>
        <geom name="shoulder_geom" class="joint_cap" type="cylinder" size="0.06 0.075" pos="0 0 0"/>
        <geom name="shoulder_side_geom" class="joint_cap" type="cylinder" size="0.06 0.07" pos="0 0.07 0"
              quat="0.70710678 0.70710678 0 0"/>

        <body name="upper_arm" pos="0 0.13585 0" quat="0.70710678 0 0.70710678 0">
          <!-- cylinder r 0.054, length 0.425, along z -->
          <inertial pos="0 -0.02249 0.2125" mass="8.393" diaginertia="0.132449 0.132449 0.012237"/>
          <joint name="shoulder_lift" axis="0 1 0"/>
          <geom name="upper_arm_geom" type="capsule" size="0.054" fromto="0 0 0 0 0 0.425"/>

          <body name="forearm" pos="0 -0.1197 0.425">
            <!-- cylinder r 0.04, length 0.39225, along z -->
            <inertial pos="0 0.01035 0.24225" mass="2.275" diaginertia="0.030079 0.030079 0.00182"/>
            <joint name="elbow" axis="0 1 0"/>
            <geom name="elbow_geom" class="joint_cap" type="cylinder" size="0.055 0.07" pos="0 0.05 0"
                  quat="0.70710678 0.70710678 0 0"/>
            <geom name="forearm_geom" type="capsule" size="0.04" fromto="0 0 0 0 0 0.39225"/>

            <body name="wrist_1" pos="0 0 0.39225" quat="0.70710678 0 0.70710678 0">
              <!-- cylinder r 0.04, length 0.12, along y -->
              <inertial pos="0 0.0912 0.01634" mass="1.219" diaginertia="0.00195 0.000975 0.00195"/>
              <joint name="wrist_1" axis="0 1 0"/>
              <geom name="wrist_1_geom" class="joint_cap" type="cylinder" size="0.04 0.06" pos="0 0.093 0"
                    quat="0.70710678 0.70710678 0 0"/>

              <body name="wrist_2" pos="0 0.093 0">
                <!-- cylinder r 0.04, length 0.12, along z -->
                <inertial pos="0 0.01634 0.09285" mass="1.219" diaginertia="0.00195 0.00195 0.000975"/>
                <joint name="wrist_2" axis="0 0 1"/>
                <geom name="wrist_2_geom" class="joint_cap" type="cylinder" size="0.04 0.06" pos="0 0 0.09465"/>

                <body name="wrist_3" pos="0 0 0.09465">
                  <!-- cylinder r 0.0375, length 0.0345, along y -->
                  <inertial pos="0 0.081141 0" mass="0.1879" diaginertia="0.0000847 0.0001321 0.0000847"/>
                  <joint name="wrist_3" axis="0 1 0"/>
                  <geom name="flange_geom" type="cylinder" size="0.0375 0.01725" pos="0 0.06505 0"
                        quat="0.70710678 0.70710678 0 0" rgba="0.3 0.3 0.3 1"/>
                  <!-- The tool flange (UR's tool0): the end-effector point the reward measures. -->
                  <site name="ee" pos="0 0.0823 0" size="0.015" rgba="1 0.6 0 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
