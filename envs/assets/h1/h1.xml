<!--
  Unitree H1 humanoid, torque-controlled, for the HumanoidBench-style tasks of envs/h1.py.

  Written for PEGrad from published numbers (no file copied):
  * bodies, inertials, joints and ranges, joint defaults, primitive collision geoms, contact
    exclusions and the 19 motors with their torque limits: Unitree's MuJoCo model of the H1
    (unitree_mujoco / MuJoCo Menagerie "unitree_h1", h1.xml and scene.xml),
    Copyright (c) 2016-2024 HangZhou YuShu TECHNOLOGY CO.,LTD. ("Unitree Robotics"), BSD-3-Clause;
  * the sites and sensor the tasks read (head, imu, left_foot, right_foot, com, pelvis
    subtreelinvel), the simulation options and the keyframe: HumanoidBench
    (Sferrazza et al. 2024, h1_pos.xml and envs/h1_pos_*.xml), MIT licence.

  Differences from Unitree's file: the visual meshes are dropped (their geoms have
  contype=conaffinity=0 and every body has an explicit inertial, so the dynamics are unchanged);
  collision geoms are drawn (group 0) instead of hidden, so renders show the robot; a floor,
  a tracking camera, the sites, the sensor, the options and the keyframe are added.
  Differences from HumanoidBench's h1_pos.xml (deliberate, see README): <motor> actuators instead
  of position servos, Unitree's hip-pitch range (-1.57, 1.57) instead of (-3.14, 2.53), Unitree's
  ankle inertial (0.446 kg) instead of 0.552 kg, primitive instead of mesh collision geoms.
  Total mass 51.437 kg; nq 26, nv 25, nu 19.
-->
<mujoco model="h1">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="0.002" solver="Newton" iterations="100" ls_iterations="50"/>

  <statistic meansize="0.05" center="0 0 1" extent="1.8"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="160" elevation="-20"/>
  </visual>

  <default>
    <default class="h1">
      <joint damping="1" armature="0.1"/>
      <default class="collision">
        <geom group="0" mass="0" density="0" material="body"/>
        <default class="foot">
          <geom type="capsule" size="0.014" material="foot"/>
          <default class="foot1">
            <geom fromto="-0.035 0 -0.056 0.02 0 -0.045"/>
          </default>
          <default class="foot2">
            <geom fromto="0.02 0 -0.045 0.115 0 -0.056"/>
          </default>
          <default class="foot3">
            <geom fromto="0.14 -0.03 -0.056 0.14 0.03 -0.056"/>
          </default>
        </default>
      </default>
      <site size="0.01" rgba="1 0.3 0.3 0.6" group="4"/>
    </default>
  </default>

  <asset>
    <material name="body" rgba="0.25 0.25 0.28 1"/>
    <material name="foot" rgba="0.1 0.1 0.1 1"/>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="3072"/>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3"
      markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="5 5" reflectance="0.2"/>
  </asset>

  <worldbody>
    <light pos="0 0 3.5" dir="0 0 -1" directional="true"/>
    <light mode="targetbodycom" target="torso_link" pos="2 0 2.5"/>
    <geom name="floor" size="0 0 0.05" type="plane" material="groundplane"/>

    <body name="pelvis" pos="0 0 1.06" childclass="h1">
      <camera name="track" pos="0 -3.2 0.4" xyaxes="1 0 0 0 0.2 1" mode="trackcom"/>
      <inertial pos="-0.0002 4e-05 -0.04522" quat="0.498303 0.499454 -0.500496 0.501741" mass="5.39"
        diaginertia="0.0490211 0.0445821 0.00824619"/>
      <freejoint name="root"/>
      <site name="com" pos="0 0 0"/>

      <body name="left_hip_yaw_link" pos="0 0.0875 -0.1742">
        <inertial pos="-0.04923 0.0001 0.0072" quat="0.69699 0.219193 0.233287 0.641667" mass="2.244"
          diaginertia="0.00304494 0.00296885 0.00189201"/>
        <joint name="left_hip_yaw" axis="0 0 1" range="-0.43 0.43"/>
        <geom class="collision" type="cylinder" size="0.06 0.035" pos="-0.067 0 0" quat="0.707123 0 0.70709 0"/>
        <body name="left_hip_roll_link" pos="0.039468 0 0">
          <inertial pos="-0.0058 -0.00319 -9e-05" quat="0.0438242 0.70721 -0.0729075 0.701867" mass="2.232"
            diaginertia="0.00243264 0.00225325 0.00205492"/>
          <joint name="left_hip_roll" axis="1 0 0" range="-0.43 0.43"/>
          <geom class="collision" type="cylinder" size="0.05 0.03" pos="0 -0.02 0" quat="1 1 0 0"/>
          <body name="left_hip_pitch_link" pos="0 0.11536 0">
            <inertial pos="0.00746 -0.02346 -0.08193" quat="0.979828 0.0513522 -0.0169854 -0.192382" mass="4.152"
              diaginertia="0.0829503 0.0821457 0.00510909"/>
            <joint name="left_hip_pitch" axis="0 1 0" range="-1.57 1.57"/>
            <geom class="collision" type="capsule" size="0.03" fromto="0.02 0 -0.4 -0.02 0 0.02"/>
            <geom class="collision" type="capsule" size="0.03" fromto="0.02 0 -0.4 0.02 0 0.02"/>
            <geom class="collision" type="cylinder" size="0.05 0.02" pos="0 -0.07 0" quat="1 1 0 0"/>
            <body name="left_knee_link" pos="0 0 -0.4">
              <inertial pos="-0.00136 -0.00512 -0.1384" quat="0.626132 -0.034227 -0.0416277 0.777852" mass="1.721"
                diaginertia="0.0125237 0.0123104 0.0019428"/>
              <joint name="left_knee" axis="0 1 0" range="-0.26 2.05"/>
              <geom class="collision" type="capsule" size="0.025" fromto="0.02 0 -0.4 0.02 0 0"/>
              <geom class="collision" type="sphere" size="0.05" pos="0 0 -0.115"/>
              <body name="left_ankle_link" pos="0 0 -0.4">
                <inertial pos="0.06722 0.00015 -0.04497" quat="0.489101 0.503197 0.565782 0.432972" mass="0.446"
                  diaginertia="0.00220848 0.00218961 0.000214202"/>
                <joint name="left_ankle" axis="0 1 0" range="-0.87 0.52"/>
                <geom class="foot1"/>
                <geom class="foot2"/>
                <geom class="foot3"/>
                <site name="left_foot" pos="0 0 -0.05"/>
              </body>
            </body>
          </body>
        </body>
      </body>

      <body name="right_hip_yaw_link" pos="0 -0.0875 -0.1742">
        <inertial pos="-0.04923 -0.0001 0.0072" quat="0.641667 0.233287 0.219193 0.69699" mass="2.244"
          diaginertia="0.00304494 0.00296885 0.00189201"/>
        <joint name="right_hip_yaw" axis="0 0 1" range="-0.43 0.43"/>
        <geom class="collision" type="cylinder" size="0.06 0.035" pos="-0.067 0 0" quat="0.707123 0 0.70709 0"/>
        <body name="right_hip_roll_link" pos="0.039468 0 0">
          <inertial pos="-0.0058 0.00319 -9e-05" quat="-0.0438242 0.70721 0.0729075 0.701867" mass="2.232"
            diaginertia="0.00243264 0.00225325 0.00205492"/>
          <joint name="right_hip_roll" axis="1 0 0" range="-0.43 0.43"/>
          <geom class="collision" type="cylinder" size="0.05 0.03" pos="0 0.02 0" quat="1 1 0 0"/>
          <body name="right_hip_pitch_link" pos="0 -0.11536 0">
            <inertial pos="0.00746 0.02346 -0.08193" quat="0.979828 -0.0513522 -0.0169854 0.192382" mass="4.152"
              diaginertia="0.0829503 0.0821457 0.00510909"/>
            <joint name="right_hip_pitch" axis="0 1 0" range="-1.57 1.57"/>
            <geom class="collision" type="capsule" size="0.03" fromto="0.02 0 -0.4 -0.02 0 0.02"/>
            <geom class="collision" type="capsule" size="0.03" fromto="0.02 0 -0.4 0.02 0 0.02"/>
            <geom class="collision" type="cylinder" size="0.05 0.02" pos="0 0.07 0" quat="1 1 0 0"/>
            <body name="right_knee_link" pos="0 0 -0.4">
              <inertial pos="-0.00136 0.00512 -0.1384" quat="0.777852 -0.0416277 -0.034227 0.626132" mass="1.721"
                diaginertia="0.0125237 0.0123104 0.0019428"/>
              <joint name="right_knee" axis="0 1 0" range="-0.26 2.05"/>
              <geom class="collision" type="capsule" size="0.025" fromto="0.02 0 -0.4 0.02 0 0"/>
              <geom class="collision" type="sphere" size="0.05" pos="0 0 -0.115"/>
              <body name="right_ankle_link" pos="0 0 -0.4">
                <inertial pos="0.06722 -0.00015 -0.04497" quat="0.432972 0.565782 0.503197 0.489101" mass="0.446"
                  diaginertia="0.00220848 0.00218961 0.000214202"/>
                <joint name="right_ankle" axis="0 1 0" range="-0.87 0.52"/>
                <geom class="foot1"/>
                <geom class="foot2"/>
                <geom class="foot3"/>
                <site name="right_foot" pos="0 0 -0.05"/>
              </body>
            </body>
          </body>
        </body>
      </body>

      <body name="torso_link">
        <inertial pos="0.000489 0.002797 0.20484" quat="0.999989 -0.00130808 -0.00282289 -0.00349105" mass="17.789"
          diaginertia="0.487315 0.409628 0.127837"/>
        <joint name="torso" axis="0 0 1" range="-2.35 2.35"/>
        <geom name="head" class="collision" type="capsule" size="0.06" fromto="0.05 0 0.68 0.05 0 0.6"/>
        <geom name="helmet" class="collision" type="sphere" size="0.073" pos="0.045 0 0.68"/>
        <geom name="torso" class="collision" type="box" size="0.07 0.1 0.22" pos="0 0 0.25"/>
        <geom name="hip" class="collision" type="capsule" size="0.05" fromto="0 -0.1 -0.05 0 0.1 -0.05"/>
        <site name="imu" pos="-0.04452 -0.01891 0.27756"/>
        <site name="head" pos="0 0 0.7"/>

        <body name="left_shoulder_pitch_link" pos="0.0055 0.15535 0.42999" quat="0.976296 0.216438 0 0">
          <inertial pos="0.005045 0.053657 -0.015715" quat="0.814858 0.579236 -0.0201072 -0.00936488" mass="1.033"
            diaginertia="0.00129936 0.000987113 0.000858198"/>
          <joint name="left_shoulder_pitch" axis="0 1 0" range="-2.87 2.87"/>
          <body name="left_shoulder_roll_link" pos="-0.0055 0.0565 -0.0165" quat="0.976296 -0.216438 0 0">
            <inertial pos="0.000679 0.00115 -0.094076" quat="0.732491 0.00917179 0.0766656 0.676384" mass="0.793"
              diaginertia="0.00170388 0.00158256 0.00100336"/>
            <joint name="left_shoulder_roll" axis="1 0 0" range="-0.34 3.11"/>
            <geom name="left_shoulder" class="collision" type="capsule" size="0.04" fromto="0 0.01 0.008 0 -0.07 -0.02"/>
            <body name="left_shoulder_yaw_link" pos="0 0 -0.1343">
              <inertial pos="0.01365 0.002767 -0.16266" quat="0.703042 -0.0331229 -0.0473362 0.708798" mass="0.839"
                diaginertia="0.00408038 0.00370367 0.000622687"/>
              <joint name="left_shoulder_yaw" axis="0 0 1" range="-1.3 4.45"/>
              <geom class="collision" type="capsule" size="0.03" fromto="0 0 0.15 0 0 -0.2"/>
              <body name="left_elbow_link" pos="0.0185 0 -0.198">
                <inertial pos="0.15908 -0.000144 -0.015776" quat="0.0765232 0.720327 0.0853116 0.684102" mass="0.669"
                  diaginertia="0.00601829 0.00600579 0.000408305"/>
                <joint name="left_elbow" axis="0 1 0" range="-1.25 2.61"/>
                <geom class="collision" type="capsule" size="0.025" fromto="0 0 0 0.28 0 -0.015"/>
                <geom class="collision" type="sphere" size="0.033" pos="0.28 0 -0.015"/>
              </body>
            </body>
          </body>
        </body>

        <body name="right_shoulder_pitch_link" pos="0.0055 -0.15535 0.42999" quat="0.976296 -0.216438 0 0">
          <inertial pos="0.005045 -0.053657 -0.015715" quat="0.579236 0.814858 0.00936488 0.0201072" mass="1.033"
            diaginertia="0.00129936 0.000987113 0.000858198"/>
          <joint name="right_shoulder_pitch" axis="0 1 0" range="-2.87 2.87"/>
          <body name="right_shoulder_roll_link" pos="-0.0055 -0.0565 -0.0165" quat="0.976296 0.216438 0 0">
            <inertial pos="0.000679 -0.00115 -0.094076" quat="0.676384 0.0766656 0.00917179 0.732491" mass="0.793"
              diaginertia="0.00170388 0.00158256 0.00100336"/>
            <joint name="right_shoulder_roll" axis="1 0 0" range="-3.11 0.34"/>
            <geom name="right_shoulder" class="collision" type="capsule" size="0.04" fromto="0 -0.01 0.008 0 0.07 -0.02"/>
            <body name="right_shoulder_yaw_link" pos="0 0 -0.1343">
              <inertial pos="0.01365 -0.002767 -0.16266" quat="0.708798 -0.0473362 -0.0331229 0.703042" mass="0.839"
                diaginertia="0.00408038 0.00370367 0.000622687"/>
              <joint name="right_shoulder_yaw" axis="0 0 1" range="-4.45 1.3"/>
              <geom class="collision" type="capsule" size="0.03" fromto="0 0 0.15 0 0 -0.2"/>
              <body name="right_elbow_link" pos="0.0185 0 -0.198">
                <inertial pos="0.15908 0.000144 -0.015776" quat="-0.0765232 0.720327 -0.0853116 0.684102" mass="0.669"
                  diaginertia="0.00601829 0.00600579 0.000408305"/>
                <joint name="right_elbow" axis="0 1 0" range="-1.25 2.61"/>
                <geom class="collision" type="capsule" size="0.025" fromto="0 0 0 0.28 0 -0.015"/>
                <geom class="collision" type="sphere" size="0.033" pos="0.28 0 -0.015"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="torso_link" body2="left_shoulder_roll_link"/>
    <exclude body1="torso_link" body2="right_shoulder_roll_link"/>
  </contact>

  <!-- Torque limits (N m) as Unitree's model: hips and torso 200, knees 300, ankles and shoulder
       pitch/roll 40, shoulder yaw and elbows 18. -->
  <actuator>
    <motor class="h1" name="left_hip_yaw" joint="left_hip_yaw" ctrlrange="-200 200"/>
    <motor class="h1" name="left_hip_roll" joint="left_hip_roll" ctrlrange="-200 200"/>
    <motor class="h1" name="left_hip_pitch" joint="left_hip_pitch" ctrlrange="-200 200"/>
    <motor class="h1" name="left_knee" joint="left_knee" ctrlrange="-300 300"/>
    <motor class="h1" name="left_ankle" joint="left_ankle" ctrlrange="-40 40"/>
    <motor class="h1" name="right_hip_yaw" joint="right_hip_yaw" ctrlrange="-200 200"/>
    <motor class="h1" name="right_hip_roll" joint="right_hip_roll" ctrlrange="-200 200"/>
    <motor class="h1" name="right_hip_pitch" joint="right_hip_pitch" ctrlrange="-200 200"/>
    <motor class="h1" name="right_knee" joint="right_knee" ctrlrange="-300 300"/>
    <motor class="h1" name="right_ankle" joint="right_ankle" ctrlrange="-40 40"/>
    <motor class="h1" name="torso" joint="torso" ctrlrange="-200 200"/>
    <motor class="h1" name="left_shoulder_pitch" joint="left_shoulder_pitch" ctrlrange="-40 40"/>
    <motor class="h1" name="left_shoulder_roll" joint="left_shoulder_roll" ctrlrange="-40 40"/>
    <motor class="h1" name="left_shoulder_yaw" joint="left_shoulder_yaw" ctrlrange="-18 18"/>
    <motor class="h1" name="left_elbow" joint="left_elbow" ctrlrange="-18 18"/>
    <motor class="h1" name="right_shoulder_pitch" joint="right_shoulder_pitch" ctrlrange="-40 40"/>
    <motor class="h1" name="right_shoulder_roll" joint="right_shoulder_roll" ctrlrange="-40 40"/>
    <motor class="h1" name="right_shoulder_yaw" joint="right_shoulder_yaw" ctrlrange="-18 18"/>
    <motor class="h1" name="right_elbow" joint="right_elbow" ctrlrange="-18 18"/>
  </actuator>

  <sensor>
    <!-- world-frame linear velocity of the centre of mass of the whole robot -->
    <subtreelinvel name="pelvis_subtreelinvel" body="pelvis"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 0.98 1 0 0 0 0 0 -0.4 0.8 -0.4 0 0 -0.4 0.8 -0.4 0 0 0 0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
