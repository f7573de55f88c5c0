"""Shared fixtures (kept small): the robot, and tiny analytic scenes for camera tests."""

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="session")
def robot():
    from vsm_jax.robot.description import load_robot

    return load_robot("widowx200")


ANALYTIC_SCENE = """
<mujoco>
  <visual><global offwidth="320" offheight="240"/><map znear="0.01" zfar="10"/></visual>
  <asset><material name="m" rgba="0.5 0.5 0.5 1"/></asset>
  <worldbody>
    {geoms}
    <camera name="cam" pos="{pos}" xyaxes="{xyaxes}" fovy="54.8879"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="session")
def analytic_model():
    """model(geoms_xml, cam_pos, cam_xyaxes) -> MjModel with one camera `cam`."""
    import mujoco

    def make(geoms: str, pos="0 0 1", xyaxes="1 0 0 0 1 0"):
        xml = ANALYTIC_SCENE.format(geoms=geoms, pos=pos, xyaxes=xyaxes)
        return mujoco.MjModel.from_xml_string(xml)

    return make
