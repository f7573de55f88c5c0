<!-- Extended-link variant: robot.xml plus a 10 cm stick on gripper_link.
     WidowX 200 built from MuJoCo primitives (box, capsule, sphere) so that MJX ray casting and
     the exact ground-truth SDF cover every geom. Joint origins, axes and limits follow the
     published Interbotix description; the URDF's elbow rpy (pi 0 0) and wrist_rotate rpy
     (-pi 0 0) cancel, so here the frames stay unrotated and the elbow and wrist_angle axes are -y.
     Primitive dimensions were fitted to the published link meshes (each link's union of
     primitives against its mesh surface, in the link frame); experiments/fidelity.py measures
     the result against the URDF (assets/widowx200/FIDELITY.json). The turntable and the
     shoulder disc are round in the real arm: here each is a stack of concentric boxes.
     All geoms are render/ray-only (contype=conaffinity=0): the arm is posed kinematically. -->
<mujoco model="widowx200_extended">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <geom contype="0" conaffinity="0" material="robot"/>
    <joint damping="1" armature="0.01"/>
  </default>
  <custom>
    <!-- the joints the paper moves (wrist_rotate is held at 0); vsm-jax reads this default -->
    <text name="vsm_joints" data="waist shoulder elbow wrist_angle"/>
  </custom>
  <asset>
    <material name="robot" rgba="0.15 0.15 0.17 1"/>
    <material name="accent" rgba="0.75 0.2 0.15 1"/>
  </asset>
  <worldbody>
    <body name="base_link" pos="0 0 0">
      <geom name="base" type="box" pos="-0.0005 -0.0003 0.0045" size="0.0766 0.0487 0.0045"/>
      <geom name="base_1" type="box" pos="0.0006 0 0.0045" size="0.0435 0.0765 0.0045"/>
      <geom name="base_2" type="box" pos="-0.092 0 0.0045" size="0.0538 0.0515 0.0045"/>
      <geom name="base_3" type="box" pos="-0.1033 -0.0001 0.0185" size="0.0505 0.0409 0.0185"/>
      <geom name="base_4" type="box" pos="0 0 0.0389" size="0.0492 0.0335 0.0301"/>
      <geom name="base_5" type="box" pos="-0.0054 -0.0001 0.0387" size="0.0258 0.0505 0.0303"/>
      <geom name="base_6" type="box" pos="-0.0101 0.0004 0.0341" size="0.0155 0.0188 0.0316"/>
      <geom name="base_7" type="box" pos="0.0061 0 0.0374" size="0.0281 0.0427 0.0316"/>
      <body name="shoulder_link" pos="0 0 0.0716">
        <joint name="waist" axis="0 0 1" range="-3.14159265 3.14159265"/>
        <geom name="shoulder" type="box" pos="0.0012 0.0005 0.0002" size="0.0466 0.0267 0.0028"/>
        <geom name="shoulder_1" type="box" pos="-0.0483 0.0001 0.0015" size="0.0024 0.0172 0.0015"/>
        <geom name="shoulder_2" type="box" pos="-0.0006 0.0002 0.0002" size="0.0359 0.0442 0.0002"/>
        <geom name="shoulder_3" type="box" pos="0 0.033 0.0249" size="0.0142 0.017 0.0246"/>
        <geom name="shoulder_4" type="box" pos="0 -0.033 0.0249" size="0.0142 0.017 0.0246"/>
        <body name="upper_arm_link" pos="0 0 0.03865">
          <joint name="shoulder" axis="0 1 0" range="-1.88495559 1.97222205"/>
          <geom name="upper_arm" type="box" pos="0 0.004 0.0236" size="0.0144 0.01 0.0305"/>
          <geom name="upper_arm_1" type="box" pos="0 -0.0012 0.0875" size="0.01 0.0112 0.1007"/>
          <geom name="upper_arm_2" type="box" pos="0.0034 0 0.1859" size="0.0175 0.0211 0.0243"/>
          <geom name="upper_arm_3" type="box" pos="0.0342 -0.0001 0.1999" size="0.027 0.0173 0.0146"/>
          <body name="forearm_link" pos="0.05 0 0.2">
            <joint name="elbow" axis="0 -1 0" range="-1.62315620 1.88495559"/>
            <geom name="forearm" type="box" pos="0.0159 0.021 0" size="0.0189 0.002 0.0136"/>
            <geom name="forearm_1" type="box" pos="0.0159 -0.021 0" size="0.0189 0.002 0.0136"/>
            <geom name="forearm_2" type="box" pos="0.0364 0 0" size="0.0185 0.023 0.0144"/>
            <geom name="forearm_3" type="box" pos="0.0993 0 -0.0002" size="0.0622 0.01 0.0101"/>
            <geom name="forearm_4" type="box" pos="0.1686 -0.0001 0.0001" size="0.0427 0.0203 0.0152"/>
            <body name="wrist_link" pos="0.2 0 0">
              <joint name="wrist_angle" axis="0 -1 0" range="-2.14675498 1.74532925"/>
              <geom name="wrist" type="box" pos="0.013 0.0205 0.0016" size="0.0154 0.0015 0.0126"/>
              <geom name="wrist_1" type="box" pos="0.013 -0.0205 0.0016" size="0.0154 0.0015 0.0126"/>
              <geom name="wrist_2" type="box" pos="0.0411 0.0205 0.0132" size="0.0139 0.0015 0.0174"/>
              <geom name="wrist_3" type="box" pos="0.0411 -0.0205 0.0132" size="0.0139 0.0015 0.0174"/>
              <geom name="wrist_4" type="box" pos="0.047 0 0.012" size="0.018 0.0143 0.0232"/>
              <geom name="wrist_5" type="box" pos="0.064 0.0001 -0.0018" size="0.001 0.0185 0.0163"/>
              <body name="gripper_link" pos="0.065 0 0">
                <joint name="wrist_rotate" axis="1 0 0" range="-3.14159265 3.14159265"/>
                <geom name="gripper" type="box" pos="0.023 0 0.012" size="0.02 0.0142 0.0232" material="accent"/>
                <geom name="gripper_1" type="box" pos="0.0015 0.0001 0.0007" size="0.0015 0.0194 0.0101" material="accent"/>
                <geom name="gripper_2" type="box" pos="0.0015 0 0.0162" size="0.0015 0.0142 0.019" material="accent"/>
                <geom name="gripper_3" type="box" pos="0.0015 -0.0001 -0.004" size="0.0015 0.0138 0.0147" material="accent"/>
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
