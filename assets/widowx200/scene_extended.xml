<!-- robot_extended.xml on a floor with the five RealSense D435i-like depth cameras of the paper:
     four side cameras at (+-1, +-1, 0.42) m looking at (0, 0, 0.42), one at (0, 0, 1.5) looking down.
     fovy is the vertical field of view that a 69.4 deg horizontal FOV gives at 4:3 (640x480). -->
<mujoco model="scene">
  <include file="robot_extended.xml"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <map znear="0.01" zfar="10"/>
  </visual>
  <custom>
    <!-- the original code's clip box (x0 y0 z0 x1 y1 z1, metres); vsm-jax reads this default -->
    <numeric name="vsm_scene_box" data="-0.45 -0.45 0 0.45 0.45 0.84"/>
  </custom>
  <asset>
    <material name="floor" rgba="0.8 0.8 0.8 1"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor" contype="0" conaffinity="0"/>
    <camera name="cam_pp" pos="1 1 0.42" xyaxes="-0.707107 0.707107 0.000000 0.000000 0.000000 1.000000" fovy="54.8879"/>
    <camera name="cam_np" pos="-1 1 0.42" xyaxes="-0.707107 -0.707107 0.000000 0.000000 0.000000 1.000000" fovy="54.8879"/>
    <camera name="cam_nn" pos="-1 -1 0.42" xyaxes="0.707107 -0.707107 0.000000 -0.000000 0.000000 1.000000" fovy="54.8879"/>
    <camera name="cam_pn" pos="1 -1 0.42" xyaxes="0.707107 0.707107 -0.000000 0.000000 0.000000 1.000000" fovy="54.8879"/>
    <camera name="cam_top" pos="0 0 1.5" xyaxes="1.000000 0.000000 0.000000 0.000000 1.000000 0.000000" fovy="54.8879"/>
  </worldbody>
</mujoco>
