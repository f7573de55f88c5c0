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
import json
from pathlib import Path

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
    fovy, or its sensor size, focal length and principal point, as MuJoCo's renderer does.
    Cameras must be fixed in the world (the base frame)."""
    if width < 3 or height < 3:
        raise ValueError(f"resolution {width}x{height} too small")
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    mujoco.mj_camlight(model, d)  # cam_xpos/cam_xmat are set here, not by mj_kinematics
    ids = range(model.ncam) if names is None else [_cam_id(model, n) for n in names]
    cams = []
    for c in ids:
        name = model.cam(c).name or f"cam{c}"
        if not _fixed(model, c):
            raise ValueError(
                f"camera {name!r} is attached to a moving body; only world-fixed cameras are supported"
            )
        T = np.eye(4)
        T[:3, :3] = d.cam_xmat[c].reshape(3, 3) @ _MJ_TO_CV
        T[:3, 3] = d.cam_xpos[c]
        cams.append(Camera(name, int(width), int(height), *_intrinsics(model, c, width, height), T))
    if not cams:
        raise ValueError("the model has no cameras")
    return tuple(cams)


def _intrinsics(model: mujoco.MjModel, c: int, width: int, height: int) -> tuple[float, ...]:
    """(fx, fy, cx, cy) at width x height of camera c: from its fovy, or, where it has a
    sensor size, from its focal length and principal point (MuJoCo's renderer takes the
    principal offset from the sensor centre with the opposite sign of the pixel axes)."""
    sensor = model.cam_sensorsize[c]
    if not np.any(sensor > 0):
        return intrinsics_from_fovy(model.cam_fovy[c], width, height)
    f_x, f_y, p_x, p_y = (float(v) for v in model.cam_intrinsic[c])
    sx, sy = width / float(sensor[0]), height / float(sensor[1])  # pixels per length unit
    return f_x * sx, f_y * sy, (width - 1) / 2.0 - p_x * sx, (height - 1) / 2.0 - p_y * sy


def _fixed(model: mujoco.MjModel, c: int) -> bool:
    """Camera c cannot move: on a body welded to the world, in MuJoCo's fixed mode."""
    return model.body_weldid[model.cam_bodyid[c]] == 0 and model.cam_mode[c] == 0


def world_fixed_cameras(model: mujoco.MjModel) -> tuple[list[str], list[str]]:
    """(names of the cameras fixed in the world, names of those on moving bodies)."""
    fixed, moving = [], []
    for c in range(model.ncam):
        name = model.cam(c).name or f"cam{c}"
        (fixed if _fixed(model, c) else moving).append(name)
    return fixed, moving


def add_camera(spec: mujoco.MjSpec, cam: Camera) -> None:
    """Adds a Camera (any pinhole intrinsics) to a model spec as a world-fixed MuJoCo camera
    that MuJoCo's renderer draws with the same projection."""
    T = np.asarray(cam.T_base_cam, np.float64)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (T[:3, :3] @ _MJ_TO_CV).reshape(-1))
    mc = spec.worldbody.add_camera(name=cam.name, pos=T[:3, 3].tolist(), quat=quat.tolist())
    W, H = int(cam.width), int(cam.height)
    centred = abs(cam.cx - (W - 1) / 2) < 1e-9 and abs(cam.cy - (H - 1) / 2) < 1e-9
    if centred and abs(cam.fx - cam.fy) < 1e-9:
        mc.fovy = float(np.degrees(2 * np.arctan((H / 2.0) / cam.fy)))
        return
    mc.resolution = [W, H]
    mc.sensor_size = [float(W), float(H)]  # one length unit per pixel
    mc.focal_length = [float(cam.fx), float(cam.fy)]
    mc.principal_length = [(W - 1) / 2.0 - float(cam.cx), (H - 1) / 2.0 - float(cam.cy)]


def load_cameras_json(path) -> tuple[Camera, ...]:
    """A rig from JSON: a list of cameras (or {"cameras": [...]}), each {"name", "width",
    "height", "fx", "fy", "cx", "cy", "T_base_cam"} (pixels; a 4x4 camera -> base transform,
    OpenCV axes, metres), as meta.json records them."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"cameras file {p} not found")
    try:
        data = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{p}: not valid JSON ({e})") from e
    return cameras_from_dicts(data.get("cameras") if isinstance(data, dict) else data, str(p))


def cameras_from_dicts(entries, where: str = "cameras") -> tuple[Camera, ...]:
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{where}: expected a non-empty list of cameras")
    cams = tuple(c if isinstance(c, Camera) else Camera.from_dict(c) for c in entries)
    names = [c.name for c in cams]
    if len(set(names)) != len(names):
        raise ValueError(f"{where}: camera names must be unique, got {names}")
    return cams


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_base_cam (OpenCV axes: x right, y down, z forward) of a camera at `eye` looking at
    `target`; `up` is the world direction that appears up in the image."""
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the view direction is parallel to `up`")
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = eye
    return T


# The paper's D435i: 69.4 deg horizontal field of view at 4:3; fovy is what that gives.
PAPER_FOVY_DEG = 54.8879
PAPER_RIG = ("cam_pp", "cam_np", "cam_nn", "cam_pn", "cam_top")


def paper_rig(box, width: int = 640, height: int = 480, margin: float = 0.05):
    """The paper's five cameras for any scene box: four around it at 45 deg azimuths, level
    with its centre and aimed at it, and one above looking down, each as close as it can be
    while the whole box stays inside its image with `margin` of the half field of view to
    spare. Returns Cameras (square pixels, the paper's vertical field of view)."""
    lo, hi = (np.asarray(v, np.float64) for v in (box[0], box[1]))
    c = (lo + hi) / 2
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    fx, fy, cx, cy = intrinsics_from_fovy(PAPER_FOVY_DEG, width, height)
    tx, ty = (1 - margin) * (width / 2) / fx, (1 - margin) * (height / 2) / fy

    def place(direction, up):
        direction = np.asarray(direction, np.float64) / np.linalg.norm(direction)
        R = look_at(c + direction, c, up)[:3, :3]

        def fits(dist):
            p = (corners - (c + dist * direction)) @ R  # camera frame
            z = p[:, 2]
            return bool(
                np.all(z > 1e-3)
                and np.all(np.abs(p[:, 0]) <= tx * z)
                and np.all(np.abs(p[:, 1]) <= ty * z)
            )

        a, b = 0.0, 1.0
        while not fits(b):
            a, b = b, 2 * b
        for _ in range(50):
            mid = (a + b) / 2
            a, b = (a, mid) if fits(mid) else (mid, b)
        return look_at(c + b * direction, c, up)

    dirs = {"cam_pp": (1, 1, 0), "cam_np": (-1, 1, 0), "cam_nn": (-1, -1, 0), "cam_pn": (1, -1, 0)}
    cams = [Camera(n, width, height, fx, fy, cx, cy, place(v, (0, 0, 1))) for n, v in dirs.items()]
    cams.append(Camera("cam_top", width, height, fx, fy, cx, cy, place((0, 0, 1), (0, 1, 0))))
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


# Per-pixel geometry in explicit float32 multiply-adds over the last (x, y, z) axis: no
# matmul (a GPU's is TF32 by default; one of K = 3 is its own kernel) and no reduction over a
# 3-long axis (slow on a GPU), so each stage fuses into elementwise passes over the image.


def dot3(a, b):
    """a . b over the last axis of length 3."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def norm3(a):
    """|a| over the last axis of length 3."""
    return jnp.sqrt(dot3(a, a))


def cross3(a, b):
    """a x b over the last axis of length 3."""
    return jnp.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        -1,
    )


def rotate(R, p):
    """R (3, 3) applied to points p (..., 3)."""
    return jnp.stack(
        [R[i, 0] * p[..., 0] + R[i, 1] * p[..., 1] + R[i, 2] * p[..., 2] for i in range(3)], -1
    )


def _to_base(cam: Camera, p_cam):
    T = jnp.asarray(cam.T_base_cam, jnp.float32)
    return rotate(T[:3, :3], p_cam) + T[:3, 3]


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
    p = rotate(T[:3, :3].T, points - T[:3, 3])  # R^T (p - t)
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
    n = cross3(du, dv)
    norm = norm3(n)[..., None]
    n = n / jnp.where(norm > 0, norm, 1.0)
    view = p / norm3(jnp.nan_to_num(p))[..., None].clip(1e-9)
    cos = jnp.nan_to_num(dot3(n, view))
    n = jnp.where((cos > 0)[..., None], -n, n)  # face the camera
    valid = ok_u & ok_v & (norm[..., 0] > 0) & (jnp.abs(cos) >= min_cos) & jnp.isfinite(z)
    R = jnp.asarray(cam.T_base_cam, jnp.float32)[:3, :3]
    n_base = jnp.where(valid[..., None], rotate(R, n), 0.0)
    return n_base, valid


def _check_depth(depth, cam: Camera):
    if depth.shape != (cam.height, cam.width):
        raise ValueError(
            f"depth for camera {cam.name!r} must have shape (H, W) = ({cam.height}, {cam.width}); got {depth.shape}"
        )
