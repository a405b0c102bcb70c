<!--
  The chair of HumanoidBench's sit_simple task (Sferrazza et al. 2024, tasks/sit_simple.xml,
  MIT licence), written here from its numbers: a static body at (-0.25, 0, 0) whose two collision
  boxes are the seat block (top at z = 0.475 m) and the backrest. Only the collision boxes are
  kept (HumanoidBench's legs, seat plate and back rails are visual-only geoms). The body has no
  joint, so it is welded to the world and its mass plays no part in the dynamics.
  Included by h1_sit_simple.xml.
-->
<mujoco model="h1 chair">
  <asset>
    <material name="wood" rgba="0.72 0.55 0.36 1"/>
  </asset>
  <worldbody>
    <body name="chair" pos="-0.25 0 0">
      <geom name="chair_back" type="box" pos="-0.23 0 0.65" size="0.02 0.21 0.2" material="wood"/>
      <geom name="chair_seat" type="box" pos="0 0 0.2375" size="0.21 0.21 0.2375" material="wood"/>
    </body>
  </worldbody>
</mujoco>
