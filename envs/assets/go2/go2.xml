<!--
  Unitree Go2 quadruped for PEGrad: collision-only MJCF (primitive geoms, no meshes) on a flat floor.

  Numbers (body placements, inertials, joint axes/ranges/damping/armature/friction loss, collision
  primitives, foot contact parameters, torque limits, home keyframe) from Unitree's go2.xml
  (mujoco_menagerie/unitree_go2), Copyright (c) 2016-2022 HangZhou YuShu TECHNOLOGY CO.,LTD.
  ("Unitree Robotics"), BSD-3-Clause licence (licence text in LICENSE next to this file; upstream
  https://github.com/unitreerobotics/unitree_mujoco). Written for PEGrad; not a copy of that file.

  Differences from the Unitree file: no visual meshes (the collision primitives are drawn instead),
  simulation timestep 0.005 s (the SaW task's sim dt), a ground plane, touch/contact/IMU sensors the
  task reads, and sites at the feet. The 12 actuators are plain torque motors with the Unitree
  torque limits (ctrlrange, N m); envs/go2.py turns them into the task's clipped PD servos.

  Orders: qpos/qvel joints are FL, FR, RL, RR (hip, thigh, calf each); actuators are FR, FL, RR, RL
  (Unitree's order). envs/go2.py holds the one mapping between them.
-->
<mujoco model="go2">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="0.005" cone="elliptic" impratio="100"/>

  <default>
    <default class="go2">
      <geom friction="0.6" margin="0.001" condim="1" rgba="0.35 0.35 0.4 1"/>
      <joint axis="0 1 0" damping="2" armature="0.01" frictionloss="0.2"/>
      <motor ctrlrange="-23.7 23.7"/>
      <default class="abduction">
        <joint axis="1 0 0" range="-1.0472 1.0472"/>
      </default>
      <default class="front_hip">
        <joint range="-1.5708 3.4907"/>
      </default>
      <default class="back_hip">
        <joint range="-0.5236 4.5379"/>
      </default>
      <default class="knee">
        <joint range="-2.7227 -0.83776"/>
        <motor ctrlrange="-45.43 45.43"/>
      </default>
      <default class="foot">
        <geom type="sphere" size="0.022" pos="-0.002 0 -0.213" priority="1" solimp="0.015 1 0.031"
          condim="6" friction="0.8 0.02 0.01" rgba="0.1 0.1 0.1 1"/>
      </default>
      <default class="foot_site">
        <site type="sphere" size="0.03" pos="-0.002 0 -0.213" group="4"/>
      </default>
    </default>
  </default>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="-130" elevation="-20"/>
  </visual>

  <asset>
    <texture type="2d" name="grid" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3"
      markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <material name="grid" texture="grid" texuniform="true" texrepeat="5 5" reflectance="0.2"/>
  </asset>

  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="floor" size="0 0 0.05" type="plane" material="grid"/>
    <body name="base" pos="0 0 0.445" childclass="go2">
      <inertial pos="0.021112 0 -0.005366" quat="-0.000543471 0.713435 -0.00173769 0.700719" mass="6.921"
        diaginertia="0.107027 0.0980771 0.0244531"/>
      <freejoint name="root"/>
      <geom name="base_box" type="box" size="0.1881 0.04675 0.057"/>
      <geom name="base_head" type="cylinder" size="0.05 0.045" pos="0.285 0 0.01"/>
      <geom name="base_chin" type="sphere" size="0.047" pos="0.293 0 -0.06"/>
      <site name="imu" pos="-0.02557 0 0.04232"/>

      <body name="FL_hip" pos="0.1934 0.0465 0">
        <inertial pos="-0.0054 0.00194 -0.000105" quat="0.497014 0.499245 0.505462 0.498237" mass="0.678"
          diaginertia="0.00088403 0.000596003 0.000479967"/>
        <joint name="FL_hip_joint" class="abduction"/>
        <geom type="cylinder" size="0.046 0.02" pos="0 0.08 0" quat="1 1 0 0"/>
        <body name="FL_thigh" pos="0 0.0955 0">
          <inertial pos="-0.00374 -0.0223 -0.0327" quat="0.829533 0.0847635 -0.0200632 0.551623" mass="1.152"
            diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="FL_thigh_joint" class="front_hip"/>
          <geom type="box" size="0.1065 0.01225 0.017" pos="0 0 -0.1065" quat="0.707107 0 0.707107 0"/>
          <body name="FL_calf" pos="0 0 -0.213">
            <inertial pos="0.00629595 -0.000622121 -0.141417" quat="0.710672 0.00154099 -0.00450087 0.703508"
              mass="0.241352" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="FL_calf_joint" class="knee"/>
            <geom type="cylinder" size="0.012 0.06" pos="0.008 0 -0.06" quat="0.994493 0 -0.104807 0"/>
            <geom type="cylinder" size="0.011 0.0325" pos="0.02 0 -0.148" quat="0.999688 0 0.0249974 0"/>
            <geom name="FL" class="foot"/>
            <site name="FL_foot" class="foot_site"/>
          </body>
        </body>
      </body>

      <body name="FR_hip" pos="0.1934 -0.0465 0">
        <inertial pos="-0.0054 -0.00194 -0.000105" quat="0.498237 0.505462 0.499245 0.497014" mass="0.678"
          diaginertia="0.00088403 0.000596003 0.000479967"/>
        <joint name="FR_hip_joint" class="abduction"/>
        <geom type="cylinder" size="0.046 0.02" pos="0 -0.08 0" quat="0.707107 0.707107 0 0"/>
        <body name="FR_thigh" pos="0 -0.0955 0">
          <inertial pos="-0.00374 0.0223 -0.0327" quat="0.551623 -0.0200632 0.0847635 0.829533" mass="1.152"
            diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="FR_thigh_joint" class="front_hip"/>
          <geom type="box" size="0.1065 0.01225 0.017" pos="0 0 -0.1065" quat="0.707107 0 0.707107 0"/>
          <body name="FR_calf" pos="0 0 -0.213">
            <inertial pos="0.00629595 0.000622121 -0.141417" quat="0.703508 -0.00450087 0.00154099 0.710672"
              mass="0.241352" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="FR_calf_joint" class="knee"/>
            <geom type="cylinder" size="0.013 0.06" pos="0.01 0 -0.06" quat="0.995004 0 -0.0998334 0"/>
            <geom type="cylinder" size="0.011 0.0325" pos="0.02 0 -0.148" quat="0.999688 0 0.0249974 0"/>
            <geom name="FR" class="foot"/>
            <site name="FR_foot" class="foot_site"/>
          </body>
        </body>
      </body>

      <body name="RL_hip" pos="-0.1934 0.0465 0">
        <inertial pos="0.0054 0.00194 -0.000105" quat="0.505462 0.498237 0.497014 0.499245" mass="0.678"
          diaginertia="0.00088403 0.000596003 0.000479967"/>
        <joint name="RL_hip_joint" class="abduction"/>
        <geom type="cylinder" size="0.046 0.02" pos="0 0.08 0" quat="0.707107 0.707107 0 0"/>
        <body name="RL_thigh" pos="0 0.0955 0">
          <inertial pos="-0.00374 -0.0223 -0.0327" quat="0.829533 0.0847635 -0.0200632 0.551623" mass="1.152"
            diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="RL_thigh_joint" class="back_hip"/>
          <geom type="box" size="0.1065 0.01225 0.017" pos="0 0 -0.1065" quat="0.707107 0 0.707107 0"/>
          <body name="RL_calf" pos="0 0 -0.213">
            <inertial pos="0.00629595 -0.000622121 -0.141417" quat="0.710672 0.00154099 -0.00450087 0.703508"
              mass="0.241352" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="RL_calf_joint" class="knee"/>
            <geom type="cylinder" size="0.013 0.06" pos="0.01 0 -0.06" quat="0.995004 0 -0.0998334 0"/>
            <geom type="cylinder" size="0.011 0.0325" pos="0.02 0 -0.148" quat="0.999688 0 0.0249974 0"/>
            <geom name="RL" class="foot"/>
            <site name="RL_foot" class="foot_site"/>
          </body>
        </body>
      </body>

      <body name="RR_hip" pos="-0.1934 -0.0465 0">
        <inertial pos="0.0054 -0.00194 -0.000105" quat="0.499245 0.497014 0.498237 0.505462" mass="0.678"
          diaginertia="0.00088403 0.000596003 0.000479967"/>
        <joint name="RR_hip_joint" class="abduction"/>
        <geom type="cylinder" size="0.046 0.02" pos="0 -0.08 0" quat="0.707107 0.707107 0 0"/>
        <body name="RR_thigh" pos="0 -0.0955 0">
          <inertial pos="-0.00374 0.0223 -0.0327" quat="0.551623 -0.0200632 0.0847635 0.829533" mass="1.152"
            diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="RR_thigh_joint" class="back_hip"/>
          <geom type="box" size="0.1065 0.01225 0.017" pos="0 0 -0.1065" quat="0.707107 0 0.707107 0"/>
          <body name="RR_calf" pos="0 0 -0.213">
            <inertial pos="0.00629595 0.000622121 -0.141417" quat="0.703508 -0.00450087 0.00154099 0.710672"
              mass="0.241352" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="RR_calf_joint" class="knee"/>
            <geom type="cylinder" size="0.013 0.06" pos="0.01 0 -0.06" quat="0.995004 0 -0.0998334 0"/>
            <geom type="cylinder" size="0.011 0.0325" pos="0.02 0 -0.148" quat="0.999688 0 0.0249974 0"/>
            <geom name="RR" class="foot"/>
            <site name="RR_foot" class="foot_site"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor class="abduction" name="FR_hip" joint="FR_hip_joint"/>
    <motor class="go2" name="FR_thigh" joint="FR_thigh_joint"/>
    <motor class="knee" name="FR_calf" joint="FR_calf_joint"/>
    <motor class="abduction" name="FL_hip" joint="FL_hip_joint"/>
    <motor class="go2" name="FL_thigh" joint="FL_thigh_joint"/>
    <motor class="knee" name="FL_calf" joint="FL_calf_joint"/>
    <motor class="abduction" name="RR_hip" joint="RR_hip_joint"/>
    <motor class="go2" name="RR_thigh" joint="RR_thigh_joint"/>
    <motor class="knee" name="RR_calf" joint="RR_calf_joint"/>
    <motor class="abduction" name="RL_hip" joint="RL_hip_joint"/>
    <motor class="go2" name="RL_thigh" joint="RL_thigh_joint"/>
    <motor class="knee" name="RL_calf" joint="RL_calf_joint"/>
  </actuator>

  <sensor>
    <!-- IMU at the Unitree imu site -->
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_acc" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <velocimeter name="imu_vel" site="imu"/>
    <!-- foot contact normal force (N), for feet air time -->
    <touch name="FL_touch" site="FL_foot"/>
    <touch name="FR_touch" site="FR_foot"/>
    <touch name="RL_touch" site="RL_foot"/>
    <touch name="RR_touch" site="RR_foot"/>
    <!-- number of contacts between the base body's geoms and the floor (termination) -->
    <contact name="base_contact" body1="base" geom2="floor" data="found"/>
    <!-- applied actuator torque and velocity (actuator order), for batched energy accounting -->
    <actuatorfrc name="FR_hip_frc" actuator="FR_hip"/>
    <actuatorfrc name="FR_thigh_frc" actuator="FR_thigh"/>
    <actuatorfrc name="FR_calf_frc" actuator="FR_calf"/>
    <actuatorfrc name="FL_hip_frc" actuator="FL_hip"/>
    <actuatorfrc name="FL_thigh_frc" actuator="FL_thigh"/>
    <actuatorfrc name="FL_calf_frc" actuator="FL_calf"/>
    <actuatorfrc name="RR_hip_frc" actuator="RR_hip"/>
    <actuatorfrc name="RR_thigh_frc" actuator="RR_thigh"/>
    <actuatorfrc name="RR_calf_frc" actuator="RR_calf"/>
    <actuatorfrc name="RL_hip_frc" actuator="RL_hip"/>
    <actuatorfrc name="RL_thigh_frc" actuator="RL_thigh"/>
    <actuatorfrc name="RL_calf_frc" actuator="RL_calf"/>
    <actuatorvel name="FR_hip_vel" actuator="FR_hip"/>
    <actuatorvel name="FR_thigh_vel" actuator="FR_thigh"/>
    <actuatorvel name="FR_calf_vel" actuator="FR_calf"/>
    <actuatorvel name="FL_hip_vel" actuator="FL_hip"/>
    <actuatorvel name="FL_thigh_vel" actuator="FL_thigh"/>
    <actuatorvel name="FL_calf_vel" actuator="FL_calf"/>
    <actuatorvel name="RR_hip_vel" actuator="RR_hip"/>
    <actuatorvel name="RR_thigh_vel" actuator="RR_thigh"/>
    <actuatorvel name="RR_calf_vel" actuator="RR_calf"/>
    <actuatorvel name="RL_hip_vel" actuator="RL_hip"/>
    <actuatorvel name="RL_thigh_vel" actuator="RL_thigh"/>
    <actuatorvel name="RL_calf_vel" actuator="RL_calf"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 0.27 1 0 0 0 0 0.9 -1.8 0 0.9 -1.8 0 0.9 -1.8 0 0.9 -1.8"/>

  </keyframe>
</mujoco>
