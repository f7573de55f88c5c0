"""Render: joint angles -> depth images through a rig of cameras.

Two backends of one contract, depth (C, H, W) z-depth in metres with inf where nothing is hit:
MJX ray casting (pure JAX, batched with vmap on an accelerator) and MuJoCo's OpenGL renderer
(host side, one pose at a time; the reference).
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from vsm_jax.robot import cameras as camlib
from vsm_jax.robot.cameras import Camera


def stack_cameras(cams) -> Camera:
    """Cameras of one resolution as a single Camera whose leaves have a leading (C,) axis,
    so per-camera functions can be vmapped over the rig."""
    cams = tuple(cams)
    if len({(c.width, c.height) for c in cams}) != 1:
        raise ValueError("all cameras of a rig must share one resolution")
    f32 = lambda k: jnp.asarray(np.array([getattr(c, k) for c in cams]), jnp.float32)  # noqa: E731
    return Camera(
        "+".join(c.name for c in cams),
        cams[0].width,
        cams[0].height,
        f32("fx"),
        f32("fy"),
        f32("cx"),
        f32("cy"),
        f32("T_base_cam"),
    )


def make_mjx_depth(model: mujoco.MjModel, rig: Camera, include_static: bool = True):
    """depth(qpos f32[nq]) -> (C, H, W) z-depth by MJX ray casting, pure JAX.

    Rays are scaled to z = 1 in the camera frame, so mjx.ray's distance is the z-depth.
    `include_static=False` skips world-body geoms (the floor): faster, and the fused cloud
    and the carving are the same inside the scene box (the floor is clipped anyway)."""
    mx = mjx.put_model(model)
    R, t = rig.T_base_cam[:, :3, :3], rig.T_base_cam[:, :3, 3]
    rays = jax.vmap(camlib.pixel_rays)(rig).reshape(R.shape[0], -1, 3)
    dirs = jnp.einsum("cij,cnj->cni", R, rays)  # world-frame ray directions (C, HW, 3)
    C, H, W = R.shape[0], rig.height, rig.width

    host = mujoco.MjData(model)
    mujoco.mj_kinematics(model, host)
    d0 = mjx.put_data(model, host)  # also serves scenes with no joints (mjx cannot scan those)

    def depth(qpos):
        d = d0 if model.nq == 0 else mjx.kinematics(mx, d0.replace(qpos=qpos))

        def one_camera(args):  # lax.map over cameras bounds the memory to one view at a time
            origin, vecs = args
            ray = lambda v: mjx.ray(mx, d, origin, v, flg_static=include_static)[0]  # noqa: E731
            return jax.vmap(ray)(vecs)

        dist = jax.lax.map(one_camera, (t, dirs))
        return jnp.where(dist >= 0, dist, jnp.inf).reshape(C, H, W)

    return depth


class GLDepth:
    """MuJoCo's OpenGL renderer as the reference depth backend (host side, one pose at a time)."""

    def __init__(self, model: mujoco.MjModel, cams):
        self.cams = tuple(cams)
        W, H = self.cams[0].width, self.cams[0].height
        self.model = copy.copy(
            model
        )  # the offscreen buffer may need to grow; leave the caller's model alone
        self.model.vis.global_.offwidth = max(W, model.vis.global_.offwidth)
        self.model.vis.global_.offheight = max(H, model.vis.global_.offheight)
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, H, W)
        self.renderer.enable_depth_rendering()
        # The renderer returns the far plane where nothing is hit.
        self.far = 0.99 * self.model.vis.map.zfar * self.model.stat.extent

    def __call__(self, qpos_full: np.ndarray) -> np.ndarray:
        self.data.qpos[:] = qpos_full
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        out = []
        for c in self.cams:
            self.renderer.update_scene(self.data, camera=c.name)
            d = np.array(self.renderer.render(), np.float32)
            out.append(np.where(d < self.far, d, np.inf))
        return np.stack(out)

    def close(self):
        self.renderer.close()
