"""Pinhole depth cameras: intrinsics/extrinsics, depth -> points, normals from the depth image.

Conventions (the same as a RealSense / OpenCV depth frame, so real data plugs in unchanged):

- Camera frame: x right, y down, z forward along the optical axis (OpenCV). MuJoCo's own
  camera frame (x right, y up, looking along -z) is converted when reading an MJCF.
- `T_base_cam` (4x4) maps camera-frame points to the robot base frame:
  p_base = T_base_cam[:3, :3] @ p_cam + T_base_cam[:3, 3].
- Pixel (row i, column j) has its centre at (u, v) = (j, i); a centred principal point is
  cx = (W - 1) / 2, cy = (H - 1) / 2.
- Depth images are z-depth along the optical axis in metres, shape (H, W). 0, negative, NaN
  or inf mean "no return".

Everything below the `Camera` class is pure JAX on one image; jit/vmap at the call site.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# MuJoCo camera axes (x right, y up, -z forward) -> OpenCV axes (x right, y down, z forward).
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclasses.dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole depth camera. A pytree: intrinsics and pose are leaves (so a camera can be
    traced or perturbed under jit), name and resolution are static."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    T_base_cam: np.ndarray  # (4, 4) camera (OpenCV axes) -> robot base frame

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    @property
    def position(self) -> np.ndarray:
        return np.asarray(self.T_base_cam)[:3, 3]

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "width": int(self.width),
            "height": int(self.height),
            "fx": float(self.fx),
            "fy": float(self.fy),
            "cx": float(self.cx),
            "cy": float(self.cy),
            "T_base_cam": np.asarray(self.T_base_cam, np.float64).tolist(),
        }

    @staticmethod
    def from_dict(d: dict) -> Camera:
        try:
            cam = Camera(
                name=str(d["name"]),
                width=int(d["width"]),
                height=int(d["height"]),
                fx=float(d["fx"]),
                fy=float(d["fy"]),
                cx=float(d["cx"]),
                cy=float(d["cy"]),
                T_base_cam=np.asarray(d["T_base_cam"], np.float64),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"bad camera entry {d!r}: {e}") from e
        check_camera(cam)
        return cam


jax.tree_util.register_dataclass(
    Camera,
    data_fields=["fx", "fy", "cx", "cy", "T_base_cam"],
    meta_fields=["name", "width", "height"],
)


def check_camera(cam: Camera) -> Camera:
    """Validates a camera's resolution, intrinsics and pose (a rigid transform)."""
    if cam.width < 3 or cam.height < 3:
        raise ValueError(f"camera {cam.name!r}: resolution {cam.width}x{cam.height} too small")
    if not (cam.fx > 0 and cam.fy > 0):
        raise ValueError(
            f"camera {cam.name!r}: focal lengths must be > 0 px, got {cam.fx}, {cam.fy}"
        )
    T = np.asarray(cam.T_base_cam, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"camera {cam.name!r}: T_base_cam must be a finite 4x4, got {T.shape}")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise ValueError(f"camera {cam.name!r}: T_base_cam rotation is not a proper rotation")
    return cam


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> tuple[float, ...]:
    """(fx, fy, cx, cy) of MuJoCo's renderer: square pixels, vertical FOV fovy."""
    fy = (height / 2.0) / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return float(fy), float(fy), (width - 1) / 2.0, (height - 1) / 2.0


def cameras_from_model(
    model: mujoco.MjModel, width: int = 640, height: int = 480, names=None
) -> tuple[Camera, ...]:
    """Reads the MJCF's cameras (all, or `names`) at the given resolution. The default
    640x480 is a RealSense D435i's full depth resolution; intrinsics follow each camera's
    fovy, as MuJoCo's renderer does. Cameras must be fixed in the world (the base frame)."""
    if width < 3 or height < 3:
        raise ValueError(f"resolution {width}x{height} too small")
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    mujoco.mj_camlight(model, d)  # cam_xpos/cam_xmat are set here, not by mj_kinematics
    ids = range(model.ncam) if names is None else [_cam_id(model, n) for n in names]
    cams = []
    for c in ids:
        name = model.cam(c).name or f"cam{c}"
        if model.cam_bodyid[c] != 0:
            raise ValueError(
                f"camera {name!r} is attached to a moving body; only world-fixed cameras are supported"
            )
        if np.any(model.cam_sensorsize[c] > 0):
            raise ValueError(
                f"camera {name!r} uses sensorsize/focal intrinsics; give it a fovy instead"
            )
        T = np.eye(4)
        T[:3, :3] = d.cam_xmat[c].reshape(3, 3) @ _MJ_TO_CV
        T[:3, 3] = d.cam_xpos[c]
        cams.append(
            Camera(
                name,
                int(width),
                int(height),
                *intrinsics_from_fovy(model.cam_fovy[c], width, height),
                T,
            )
        )
    if not cams:
        raise ValueError("the model has no cameras")
    return tuple(cams)


def _cam_id(model, name: str) -> int:
    c = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if c < 0:
        raise ValueError(f"camera {name!r} not in the model")
    return c


def perturb_camera(cam: Camera, rng: np.random.Generator, rot_deg: float, trans_m: float) -> Camera:
    """The camera with a small random extrinsic error (a miscalibration): a rotation of
    about rot_deg about a random axis and a Gaussian offset of std trans_m per axis."""
    w = rng.normal(size=3) * np.deg2rad(rot_deg)
    th = np.linalg.norm(w)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / max(th, 1e-12)
    dR = np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k
    T = np.array(cam.T_base_cam, np.float64)
    T[:3, :3] = dR @ T[:3, :3]
    T[:3, 3] += rng.normal(size=3) * trans_m
    return dataclasses.replace(cam, T_base_cam=T)


# --------------------------------------------------------------------------- pure JAX


def valid_depth(depth):
    """True where a pixel has a return (finite, > 0)."""
    return jnp.isfinite(depth) & (depth > 0)


def pixel_rays(cam: Camera):
    """(H, W, 3) camera-frame ray directions scaled so their z is 1 (depth * ray = point)."""
    j = jnp.arange(cam.width, dtype=jnp.float32)
    i = jnp.arange(cam.height, dtype=jnp.float32)
    x = (j[None, :] - cam.cx) / cam.fx
    y = (i[:, None] - cam.cy) / cam.fy
    x, y = jnp.broadcast_arrays(x, y)
    return jnp.stack([x, y, jnp.ones_like(x)], -1)


def _to_base(cam: Camera, p_cam):
    T = jnp.asarray(cam.T_base_cam, jnp.float32)
    return p_cam @ T[:3, :3].T + T[:3, 3]


def backproject_cam(depth, cam: Camera):
    """Depth (H, W) -> camera-frame points (H, W, 3); NaN where there is no return."""
    _check_depth(depth, cam)
    z = jnp.where(valid_depth(depth), depth, jnp.nan).astype(jnp.float32)
    return z[..., None] * pixel_rays(cam)


def backproject(depth, cam: Camera):
    """Depth (H, W) -> base-frame points (H, W, 3) in metres; NaN where there is no return."""
    return _to_base(cam, backproject_cam(depth, cam))


def project(points, cam: Camera):
    """Base-frame points (..., 3) -> (pixel coords (..., 2) as (u, v), z-depth (...,))."""
    T = jnp.asarray(cam.T_base_cam, jnp.float32)
    p = (points - T[:3, 3]) @ T[:3, :3]  # R^T (p - t)
    z = p[..., 2]
    zs = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
    uv = jnp.stack([cam.fx * p[..., 0] / zs + cam.cx, cam.fy * p[..., 1] / zs + cam.cy], -1)
    return uv, z


def depth_normals(
    depth,
    cam: Camera,
    slope: float = 4.0,
    jump_abs: float = 0.002,
    min_cos: float = 0.05,
):
    """Surface normals from the depth image alone (works on a real RGB-D frame).

    Per axis, central differences of the back-projected points where both neighbours
    continue the surface, else the one continuing side; a neighbour is a discontinuity when
    its depth differs by more than jump_abs + slope * z / f (slope = tan of the steepest
    incidence kept, 4 ~ 76 deg). Pixels with no continuous neighbour on an axis, or seen at
    a grazing angle (|cos| < min_cos), are invalid. Normals face the camera.

    Returns (normals (H, W, 3) unit, base frame; valid (H, W) bool).
    """
    p = backproject_cam(depth, cam)
    z = p[..., 2]
    tau = jump_abs + slope * jnp.nan_to_num(z, nan=0.0) / jnp.minimum(cam.fx, cam.fy)

    def axis_diff(axis):
        pad = [(0, 0), (0, 0), (0, 0)]
        pad[axis] = (1, 1)
        pp = jnp.pad(p, pad, constant_values=jnp.nan)
        n = p.shape[axis]
        nxt = jax.lax.slice_in_dim(pp, 2, n + 2, axis=axis)
        prv = jax.lax.slice_in_dim(pp, 0, n, axis=axis)
        ok_n = jnp.abs(nxt[..., 2] - z) < tau  # False for NaN neighbours or centre
        ok_p = jnp.abs(z - prv[..., 2]) < tau
        both = (ok_n & ok_p)[..., None]
        d = jnp.where(both, nxt - prv, jnp.where(ok_n[..., None], nxt - p, p - prv))
        return jnp.where((ok_n | ok_p)[..., None], d, 0.0), ok_n | ok_p

    du, ok_u = axis_diff(1)  # along image x (columns)
    dv, ok_v = axis_diff(0)  # along image y (rows)
    n = jnp.cross(du, dv)
    norm = jnp.linalg.norm(n, axis=-1, keepdims=True)
    n = n / jnp.where(norm > 0, norm, 1.0)
    view = p / jnp.linalg.norm(jnp.nan_to_num(p), axis=-1, keepdims=True).clip(1e-9)
    cos = jnp.sum(jnp.nan_to_num(n * view), -1)
    n = jnp.where((cos > 0)[..., None], -n, n)  # face the camera
    valid = ok_u & ok_v & (norm[..., 0] > 0) & (jnp.abs(cos) >= min_cos) & jnp.isfinite(z)
    R = jnp.asarray(cam.T_base_cam, jnp.float32)[:3, :3]
    n_base = jnp.where(valid[..., None], n @ R.T, 0.0)
    return n_base, valid


def _check_depth(depth, cam: Camera):
    if depth.shape != (cam.height, cam.width):
        raise ValueError(
            f"depth for camera {cam.name!r} must have shape (H, W) = ({cam.height}, {cam.width}); got {depth.shape}"
        )
