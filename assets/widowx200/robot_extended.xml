<!-- Extended-link variant: robot.xml plus a 10 cm stick on gripper_link.
     WidowX 200 built from MuJoCo primitives (box, capsule, sphere) so that MJX ray casting and
     the exact ground-truth SDF cover every geom. Joint origins, axes and limits follow the
     published Interbotix description; the URDF's elbow rpy (pi 0 0) and wrist_rotate rpy
     (-pi 0 0) cancel, so here the frames stay unrotated and the elbow and wrist_angle axes are -y.
     All geoms are render/ray-only (contype=conaffinity=0): the arm is posed kinematically. -->
<mujoco model="widowx200_extended">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <geom contype="0" conaffinity="0" material="robot"/>
    <joint damping="1" armature="0.01"/>
  </default>
  <asset>
    <material name="robot" rgba="0.15 0.15 0.17 1"/>
    <material name="accent" rgba="0.75 0.2 0.15 1"/>
  </asset>
  <worldbody>
    <body name="base_link" pos="0 0 0">
      <geom name="base" type="box" pos="-0.0403 0 0.0358" size="0.1168 0.0765 0.0358"/>
      <body name="shoulder_link" pos="0 0 0.0716">
        <joint name="waist" axis="0 0 1" range="-3.14159265 3.14159265"/>
        <geom name="shoulder" type="box" pos="0 0 0.0233" size="0.045 0.045 0.0262"/>
        <body name="upper_arm_link" pos="0 0 0.03865">
          <joint name="shoulder" axis="0 1 0" range="-1.88495559 1.97222205"/>
          <geom name="upper_arm" type="capsule" fromto="0 0 0 0 0 0.2" size="0.021"/>
          <geom name="upper_arm_elbow" type="capsule" fromto="0 0 0.2 0.05 0 0.2" size="0.019"/>
          <body name="forearm_link" pos="0.05 0 0.2">
            <joint name="elbow" axis="0 -1 0" range="-1.62315620 1.88495559"/>
            <geom name="forearm" type="capsule" fromto="0.017 0 0 0.19 0 0" size="0.0205"/>
            <body name="wrist_link" pos="0.2 0 0">
              <joint name="wrist_angle" axis="0 -1 0" range="-2.14675498 1.74532925"/>
              <geom name="wrist" type="box" pos="0.0308 0 0.0076" size="0.0342 0.022 0.0276"/>
              <body name="gripper_link" pos="0.065 0 0">
                <joint name="wrist_rotate" axis="1 0 0" range="-3.14159265 3.14159265"/>
                <geom name="gripper" type="box" pos="0.0215 0 0.0076" size="0.0215 0.02 0.0276" material="accent"/>
                <site name="ee" pos="0.043 0 0" size="0.005"/>
                <!-- 3D-printed stick, the paper's topology change -->
                <geom name="stick" type="capsule" fromto="0.043 0 0 0.143 0 0" size="0.008" material="accent"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
