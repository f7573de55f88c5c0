"""Touch targets of robots whose end-effector site points along another axis than +x, or
sits inside the last link: checked against the link's own frame and MuJoCo's distances."""

import mujoco
import numpy as np
import pytest

from tests import _robots
from vsm_jax.planning import targets as T
from vsm_jax.robot.description import ee_axis, forward, load_robot, mujoco_sphere_distance


def _arm(tmp_path, site: str):
    assert '<site name="tip" pos=".1 0 0"/>' in _robots.ARM3
    xml = _robots.ARM3.replace('<site name="tip" pos=".1 0 0"/>', site)
    p = tmp_path / "arm.xml"
    p.write_text(xml)
    return load_robot(p, ee="tip")


@pytest.mark.parametrize(
    "site",
    [
        '<site name="tip" pos=".1 0 0"/>',  # +x along the link
        '<site name="tip" pos=".1 0 0" quat="0.7071068 0 0 0.7071068"/>',  # link x = site -y
        '<site name="tip" pos=".1 0 0" quat="0.7071068 0 -0.7071068 0"/>',  # link x = site +z
        '<site name="tip" pos=".095 0 0"/>',  # 5 mm inside the link's end face
        # a finger joint after the wrist in the file, beside the site: not the site's chain
        '<site name="tip" pos=".1 0 0"/><body name="finger" pos=".1 .03 0">'
        '<joint name="f1" axis="0 0 1" range="-.5 .5"/>'
        '<geom name="gf" type="box" size=".005 .005 .005"/></body>',
    ],
)
def test_targets_lie_ahead_of_the_last_link_and_outside_the_body(tmp_path, site):
    r = _arm(tmp_path, site)
    assert r.joint_names[-1] == ("f1" if "finger" in site else "j3")
    d = mujoco.MjData(r.model)
    forward(r, np.zeros(r.num_joints), d)
    link_x = d.xmat[r.model.body("l3").id].reshape(3, 3)[:, 0]
    pointing = d.site_xmat[r.ee_site].reshape(3, 3) @ ee_axis(r)
    np.testing.assert_allclose(pointing, link_x, atol=1e-6)

    centres, poses = T.sample_targets(r, 3, seed=1)
    for c, q in zip(centres, poses):
        forward(r, q, d)
        ahead = c - d.site_xpos[r.ee_site]
        lx = d.xmat[r.model.body("l3").id].reshape(3, 3)[:, 0]
        # straight ahead of the link, at least one radius out, and not cutting into the body
        np.testing.assert_allclose(ahead / np.linalg.norm(ahead), lx, atol=1e-5)
        assert np.linalg.norm(ahead) >= T.SPHERE_RADIUS - 1e-6
        assert mujoco_sphere_distance(r, q, c, T.SPHERE_RADIUS) >= -1e-3
