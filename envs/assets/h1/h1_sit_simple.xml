<!-- Scene of h1-sit_simple: the H1 of h1.xml (Unitree, BSD-3; HumanoidBench, MIT) and the chair of chair.xml. -->
<mujoco model="h1 sit_simple">
  <include file="h1.xml"/>
  <include file="chair.xml"/>
</mujoco>
