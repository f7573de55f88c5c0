"""Camera geometry against analytic scenes: intrinsics, depth of a known box, normals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsm_jax.data import pipeline as data
from vsm_jax.robot import cameras as camlib

BOX = '<geom type="box" pos="0.05 -0.03 0.2" size="0.1 0.08 0.2" material="m"/>'  # top face at z = 0.4


def _depth(model, cams, backend):
    if backend == "mjx":
        rig = data.stack_cameras(cams)
        return np.asarray(
            jax.jit(data.make_mjx_depth(model, rig))(jnp.asarray(model.qpos0, jnp.float32))
        )
    gl = data.GLDepth(model, cams)
    try:
        return gl(model.qpos0)
    finally:
        gl.close()


def test_scene_cameras_match_the_paper(robot):
    cams = camlib.cameras_from_model(robot.model, 640, 480)
    assert [c.name for c in cams] == ["cam_pp", "cam_np", "cam_nn", "cam_pn", "cam_top"]
    for c in cams:
        assert np.isclose(
            np.degrees(2 * np.arctan(320 / c.fx)), 69.4, atol=0.05
        )  # D435i horizontal FOV
        assert (c.cx, c.cy) == (319.5, 239.5)
        camlib.check_camera(c)
    side = np.array([c.position for c in cams[:4]])
    assert np.allclose(np.abs(side), [1, 1, 0.42])
    for c in cams[:4]:  # optical axis (camera z) points at (0, 0, 0.42)
        axis = np.asarray(c.T_base_cam)[:3, 2]
        to_target = np.array([0, 0, 0.42]) - c.position
        assert np.allclose(axis, to_target / np.linalg.norm(to_target), atol=1e-5)
    assert np.allclose(cams[4].position, [0, 0, 1.5])
    assert np.allclose(np.asarray(cams[4].T_base_cam)[:3, 2], [0, 0, -1], atol=1e-6)
    low = camlib.cameras_from_model(robot.model, 160, 120)[0]
    assert np.isclose(low.fx * 4, cams[0].fx)
    assert camlib.Camera.from_dict(cams[0].to_dict()).to_dict() == cams[0].to_dict()


@pytest.mark.parametrize("backend", ["mjx", "opengl"])
def test_known_box_depth_and_backprojection(analytic_model, backend):
    model = analytic_model(BOX, pos="0 0 1.2")  # looking straight down from 1.2 m
    (cam,) = camlib.cameras_from_model(model, 160, 120)
    depth = _depth(model, (cam,), backend)[0]
    hit = np.isfinite(depth)
    assert np.allclose(depth[hit], 0.8, atol=1e-4)  # analytic: 1.2 - 0.4
    pts = np.asarray(camlib.backproject(jnp.asarray(depth), cam))
    assert np.allclose(pts[hit][:, 2], 0.4, atol=1e-4)
    # The hit pixels are exactly those whose ray passes over the box's top face.
    rays = np.asarray(camlib.pixel_rays(cam))
    x, y = 0.8 * rays[..., 0], -0.8 * rays[..., 1]  # camera x = base x, camera y = -base y
    inside = (np.abs(x - 0.05) < 0.1) & (np.abs(y + 0.03) < 0.08)
    edge = (np.abs(np.abs(x - 0.05) - 0.1) < 0.006) | (np.abs(np.abs(y + 0.03) - 0.08) < 0.006)
    assert np.array_equal(hit[~edge], inside[~edge])
    uv, z = camlib.project(jnp.asarray(pts[hit]), cam)
    i, j = np.nonzero(hit)
    assert np.allclose(np.asarray(uv), np.stack([j, i], -1), atol=1e-2)
    assert np.allclose(np.asarray(z), 0.8, atol=1e-4)


def _angles(n, ref):
    return np.degrees(np.arccos(np.clip(np.sum(n * ref, -1), -1, 1)))


def test_normals_on_sphere_and_box(analytic_model):
    geoms = (
        '<geom type="sphere" pos="0.15 0 0.3" size="0.1" material="m"/>'
        '<geom type="box" pos="-0.2 0 0.2" size="0.1 0.1 0.1" euler="0 0 0.5" material="m"/>'
    )
    model = analytic_model(geoms, pos="0 -1 0.8", xyaxes="1 0 0 0 0.6 0.8")  # oblique view
    (cam,) = camlib.cameras_from_model(model, 160, 120)
    depth = jnp.asarray(_depth(model, (cam,), "mjx")[0])
    pts = np.asarray(camlib.backproject(depth, cam))
    n, valid = (np.asarray(a) for a in camlib.depth_normals(depth, cam))
    on_sphere = np.abs(np.linalg.norm(pts - [0.15, 0, 0.3], axis=-1) - 0.1) < 1e-4
    sph = on_sphere & valid
    assert sph.sum() > 200
    ref = (pts[sph] - [0.15, 0, 0.3]) / 0.1
    assert np.percentile(_angles(n[sph], ref), 95) < 10
    # Box: the analytic normal is the face normal of the face the point lies on.
    c, s = np.cos(0.5), np.sin(0.5)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    local = (pts - [-0.2, 0, 0.2]) @ R
    face = np.abs(np.abs(local) - 0.1) < 1e-4
    on_box = face.any(-1) & (np.abs(local) < 0.1 + 1e-4).all(-1) & valid & (face.sum(-1) == 1)
    assert on_box.sum() > 100
    k = np.argmax(face[on_box], -1)
    ref = np.zeros((on_box.sum(), 3))
    ref[np.arange(len(k)), k] = np.sign(local[on_box][np.arange(len(k)), k])
    assert np.percentile(_angles(n[on_box], ref @ R.T), 95) < 10
    # Normals face the camera; discontinuities (sphere/box/background edges) are dropped.
    view = pts[valid] - cam.position
    assert np.all(np.sum(n[valid] * view, -1) < 0)
    assert valid.sum() < np.isfinite(pts[..., 0]).sum()


def test_real_frame_no_return_values():
    T = np.eye(4)
    cam = camlib.Camera("rs", 8, 6, 5.0, 5.0, 3.5, 2.5, T)
    depth = np.full((6, 8), 1.0, np.float32)
    depth[0, 0], depth[1, 1], depth[2, 2] = 0.0, np.inf, np.nan
    pts = np.asarray(camlib.backproject(jnp.asarray(depth), cam))
    assert np.isnan(pts[[0, 1, 2], [0, 1, 2]]).all() and np.isfinite(pts[3:]).all()
    n, valid = camlib.depth_normals(jnp.asarray(depth), cam)
    assert not np.asarray(valid)[[0, 1, 2], [0, 1, 2]].any()
    assert np.allclose(np.asarray(n)[4, 5], [0, 0, -1], atol=1e-6)  # a wall facing the camera
    with pytest.raises(ValueError, match="shape"):
        camlib.backproject(jnp.zeros((5, 8)), cam)
    with pytest.raises(ValueError, match="rotation"):
        camlib.check_camera(camlib.Camera("bad", 8, 6, 5.0, 5.0, 3.5, 2.5, 2 * T))
