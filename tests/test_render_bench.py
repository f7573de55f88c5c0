"""The rendering bench's depth (`vsm_jax.bench.render`) against MuJoCo's own ray caster
(mj_ray) on a few pixels; MuJoCo Warp's renderer against it too where warp is installed."""

import mujoco
import numpy as np
import pytest

from vsm_jax.bench import render as RB
from vsm_jax.robot import cameras as camlib
from vsm_jax.robot.description import full_qpos, load_robot


def _mj_ray_depth(robot, qfull, cam, pixels):
    """z-depth at (row, col) pixels by mujoco.mj_ray along rays scaled to z = 1."""
    d = mujoco.MjData(robot.model)
    d.qpos[:] = qfull
    mujoco.mj_kinematics(robot.model, d)
    geomid = np.zeros(1, np.int32)
    out = []
    for i, j in pixels:
        v_cam = np.array([(j - cam.cx) / cam.fx, (i - cam.cy) / cam.fy, 1.0])
        vec = cam.T_base_cam[:3, :3] @ v_cam
        dist = mujoco.mj_ray(robot.model, d, cam.T_base_cam[:3, 3], vec, None, 1, -1, geomid)
        out.append(dist if dist >= 0 else np.inf)
    return np.array(out)


def _check_against_mj_ray(depth, robot, q, W, H, rng):
    cams = camlib.cameras_from_model(robot.model, W, H)
    for b in range(len(q)):
        for c, cam in enumerate(cams):
            px = np.stack([rng.integers(0, H, 12), rng.integers(0, W, 12)], 1)
            want = _mj_ray_depth(robot, q[b], cam, px)
            got = depth[b, c][px[:, 0], px[:, 1]]
            # a pixel may sit on a silhouette in one float path and not the other: allow one
            hit = np.isfinite(want) & np.isfinite(got)
            assert np.sum(np.isfinite(want) != np.isfinite(got)) <= 1
            np.testing.assert_allclose(got[hit], want[hit], atol=1e-4)
            assert hit.sum() >= 3  # the views look at the robot and the floor


def test_mjx_depth_matches_mj_ray():
    robot = load_robot("widowx200")
    W, H = 40, 30
    q = full_qpos(robot, np.array([[0.3, -0.4, 0.5, 0.2], [-1.0, 0.2, -0.3, 0.8]]))
    depth = np.asarray(RB.mjx_depth(robot, W, H)(q.astype(np.float32)))
    assert depth.shape == (2, 5, H, W)
    _check_against_mj_ray(depth, robot, q, W, H, np.random.default_rng(0))


def test_bench_rows_are_consistent():
    robot = load_robot("widowx200")
    r = RB.bench_mjx(robot, 16, 12, poses=2, batch=1)
    assert r["poses_timed"] == 2 and r["cameras"] == 5
    assert r["rays_per_s"] == pytest.approx(r["poses_per_s"] * 5 * 16 * 12)
    assert r["s_per_10k_poses"] == pytest.approx(1e4 / r["poses_per_s"])


@pytest.mark.skipif(RB.warp_available() is not None, reason="mujoco_warp / warp not installed")
def test_warp_depth_matches_mj_ray_and_mjx():
    robot = load_robot("widowx200")
    W, H = 40, 30
    q = full_qpos(robot, np.array([[0.3, -0.4, 0.5, 0.2], [-1.0, 0.2, -0.3, 0.8]]))
    r = RB.WarpDepth(robot, W, H, 2)
    r.render(q)
    r.synchronize()
    _check_against_mj_ray(r.depth(), robot, q, W, H, np.random.default_rng(1))
    g = RB.agreement(robot, W, H, n_poses=2)
    assert g["hit_agreement"] > 0.995 and g["max_abs_diff_m"] < 1e-3
