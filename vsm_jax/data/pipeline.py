"""The self-modeling dataset: depth rendering, fused point clouds, collection, storage, loading.

Pipeline per pose (pure JAX from the depth images on, so a real robot's RGB-D frames take the
same path): five depth images -> back-projection to the base frame + normals from the depth
image -> fusion, floor and scene-box clipping -> resampling to P points of even surface
density -> off-surface samples with signed distances derived from the observations alone
(space carving for the sign, distance to the observed cloud for the magnitude).

On disk: `DIR/meta.json` + `DIR/shard-00000.npz` ... (see the README, "Dataset format").
"""

from __future__ import annotations

import concurrent.futures
import copy
import dataclasses
import json
import os
import time
import zipfile
from collections import deque
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vsm_jax.robot import cameras as camlib
from vsm_jax.robot.cameras import Camera
from vsm_jax.robot.description import Robot, check_qpos, full_qpos, load_robot

SCENE_BOX = {"min": [-0.45, -0.45, 0.0], "max": [0.45, 0.45, 0.84]}  # the original code's clip box
UNITS = {"length": "m", "angle": "rad"}
SPLIT_FRACTIONS = (0.90, 0.05, 0.05)
SHARD_KEYS = ("qpos", "points", "normals", "index")
OFF_KEYS = ("off_points", "off_sdf")
FORMAT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class ObserveConfig:
    """How depth images become one pose's training sample. Lengths in metres."""

    points: int = 8192  # P surface points per pose
    off_points: int = 4096  # M off-surface samples per pose (half near the surface, half uniform)
    ref_points: int = 16384  # observed points that off_sdf magnitudes are measured to
    box_min: tuple = tuple(SCENE_BOX["min"])
    box_max: tuple = tuple(SCENE_BOX["max"])
    floor_clip: float = 0.005  # drop points below this height (the floor)
    near_sigmas: tuple = (0.005, 0.02, 0.05)  # std of near-surface offsets, one drawn per sample
    carve_margin: float = 0.003  # a point must be this far in front of a depth to count as free
    coverage_tol: float = 0.005  # depth agreement that counts a point as seen by another camera
    min_cos: float = 0.2  # clamp of |cos incidence| in the footprint weight
    nn_chunk: int = 512  # off points per brute-force nearest-neighbour block
    depth_noise: float = 0.0  # sensor noise std = depth_noise * z^2 (0.002: 2 mm at 1 m); 0 = off

    def __post_init__(self):
        for k in ("points", "off_points", "ref_points", "nn_chunk"):
            if int(getattr(self, k)) < (2 if k == "off_points" else 1):
                raise ValueError(f"ObserveConfig.{k} must be positive, got {getattr(self, k)}")
        if not all(lo < hi for lo, hi in zip(self.box_min, self.box_max)):
            raise ValueError(f"empty scene box {self.box_min} .. {self.box_max}")


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    """A simple model of real depth cameras (off unless asked for)."""

    depth_noise: float = 0.002  # Gaussian depth noise std = depth_noise * z^2 metres
    ext_rot_deg: float = 0.2  # per-camera extrinsic rotation error (fixed for a dataset)
    ext_trans: float = 0.002  # per-camera extrinsic translation error std (m)
    floor_clip: float = 0.02  # floor clip height under noise (m)


# --------------------------------------------------------------------------- cameras as arrays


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


# --------------------------------------------------------------------------- observation (pure)


def _in_box(p, cfg: ObserveConfig):
    lo, hi = jnp.asarray(cfg.box_min, jnp.float32), jnp.asarray(cfg.box_max, jnp.float32)
    return jnp.all((p >= lo) & (p <= hi), -1)  # False for NaN


def _sample_depth(depth, u, v, fill):
    """depth (H, W) at integer pixel coords, `fill` outside the image."""
    H, W = depth.shape
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    return jnp.where(ok, depth[jnp.clip(v, 0, H - 1), jnp.clip(u, 0, W - 1)], fill), ok


def _coverage(pts, depth, ok, rig: Camera, cfg: ObserveConfig):
    """How many cameras see each fused point (>= 1), so overlapping views are not counted twice."""

    def seen_by(d2, ok2, cam):
        uv, z2 = camlib.project(pts, cam)
        u, v = jnp.round(uv[..., 0]).astype(jnp.int32), jnp.round(uv[..., 1]).astype(jnp.int32)
        dd, inimg = _sample_depth(d2, u, v, jnp.nan)
        okk, _ = _sample_depth(ok2, u, v, False)
        tol = cfg.coverage_tol + 2.0 * z2 / jnp.minimum(cam.fx, cam.fy)
        return inimg & okk & (z2 > 0) & (jnp.abs(dd - z2) < tol)

    seen = jax.vmap(seen_by)(depth, ok, rig)  # (C, N) for N points
    return jnp.maximum(seen.sum(0), 1)


def _systematic(cdf, n, u0):
    """n indices drawn by systematic resampling from an unnormalised CDF (stratified, low variance)."""
    total = cdf[-1]
    u = (jnp.arange(n, dtype=jnp.float32) + u0) / n * total
    u = jnp.minimum(u, total * (1 - 1e-6))
    return jnp.clip(jnp.searchsorted(cdf, u, side="right"), 0, cdf.shape[0] - 1)


def _next_valid(mask):
    """For each index, the first index at or after it (else before it) where mask is True."""
    n = mask.shape[0]
    ar = jnp.arange(n)
    after = jax.lax.cummin(jnp.where(mask, ar, n), reverse=True)
    before = jax.lax.cummax(jnp.where(mask, ar, -1))
    return jnp.where(after < n, after, jnp.maximum(before, 0))


def carve_outside(x, depth, rig: Camera, margin: float):
    """Space carving: True where some camera sees point x (N, 3) in front of its observed
    depth by more than `margin`, or where it projects to a pixel with no return. The
    observed depth is the minimum over the 2x2 pixels around the projection (conservative
    at silhouettes). Points outside a camera's image get no evidence from it."""

    def free_in(d, cam):
        H, W = d.shape
        uv, z = camlib.project(x, cam)
        u0 = jnp.floor(uv[..., 0]).astype(jnp.int32)
        v0 = jnp.floor(uv[..., 1]).astype(jnp.int32)
        inimg = (u0 >= 0) & (u0 + 1 < W) & (v0 >= 0) & (v0 + 1 < H) & (z > 0)
        dd = jnp.where(camlib.valid_depth(d), d, jnp.inf)
        dmin = jnp.full(z.shape, jnp.inf)
        for du in (0, 1):
            for dv in (0, 1):
                dmin = jnp.minimum(dmin, _sample_depth(dd, u0 + du, v0 + dv, jnp.inf)[0])
        return inimg & (z < dmin - margin)

    return jnp.any(jax.vmap(free_in, in_axes=(0, 0))(depth, rig), 0)


def nearest_distance(x, ref, chunk: int = 512):
    """Distance from each x (N, 3) to its nearest ref (R, 3), brute force in blocks of `chunk`
    queries. |x - r|^2 = |x|^2 + (|r|^2 - 2 x.r): the cross term is a matmul (fast on CPU and
    GPU) and only a min is reduced (argmin is slow on XLA:CPU). Coordinates are centred on the
    refs first so float32 cancellation stays below ~0.1 mm at mm distances."""
    c = jnp.mean(ref, 0)
    x, ref = x - c, ref - c
    n = x.shape[0]
    pad = (-n) % chunk
    xs = jnp.pad(x, ((0, pad), (0, 0))).reshape(-1, chunk, 3)
    r2 = jnp.sum(ref * ref, -1)

    def block(q):
        cross = jnp.dot(q, ref.T, precision=jax.lax.Precision.HIGHEST)  # no TF32 on GPUs
        return jnp.min(r2[None, :] - 2.0 * cross, -1)

    d2 = jax.lax.map(block, xs).reshape(-1)[:n] + jnp.sum(x * x, -1)
    return jnp.sqrt(jnp.maximum(d2, 0.0))


def observe_depth(depth, rig: Camera, key, cfg: ObserveConfig = ObserveConfig()):
    """One pose's sample from its depth images, pure JAX (vmap over poses at the call site).

    depth (C, H, W) z-depth metres (0/inf = no return); rig: the C cameras stacked
    (`stack_cameras`); key: a PRNG key. Returns dict of points (P, 3), normals (P, 3),
    off_points (M, 3), off_sdf (M,) and num_observed (number of usable pixels; 0 means the
    pose produced no surface and the other outputs are meaningless).
    """
    C, H, W = depth.shape
    if (H, W) != (rig.height, rig.width):
        raise ValueError(f"depth images are {H}x{W} but the cameras are {rig.height}x{rig.width}")
    k_res, k_ref, k_src, k_sig, k_off, k_uni = jax.random.split(key, 6)
    pts = jax.vmap(camlib.backproject)(depth, rig)  # (C, H, W, 3)
    nrm, ok = jax.vmap(camlib.depth_normals)(depth, rig)
    mask = ok & _in_box(pts, cfg) & (pts[..., 2] >= cfg.floor_clip)
    # Footprint of a pixel on the surface: (z^2 / (fx fy)) / |cos incidence|, clamped at grazing.
    view = pts - rig.T_base_cam[:, None, None, :3, 3]
    cos = jnp.abs(jnp.sum(nrm * view, -1)) / jnp.linalg.norm(view, axis=-1).clip(1e-9)
    area = depth**2 / (rig.fx * rig.fy)[:, None, None] / jnp.maximum(cos, cfg.min_cos)
    flat = lambda a: a.reshape((C * H * W,) + a.shape[3:])  # noqa: E731
    pts_f, nrm_f, mask_f = flat(pts), flat(nrm), flat(mask)
    cover = _coverage(pts_f, depth, ok & mask, rig, cfg)
    w = jnp.where(mask_f, flat(area) / cover, 0.0)
    cdf = jnp.cumsum(w)
    # A GPU's parallel cumsum is not exactly monotone in float32, so a draw can land on a
    # zero-weight (masked, possibly NaN) pixel: move each draw to the next usable pixel.
    nxt = _next_valid(mask_f)
    idx = nxt[_systematic(cdf, cfg.points, jax.random.uniform(k_res))]
    points, normals = pts_f[idx], nrm_f[idx]
    ref = pts_f[nxt[_systematic(cdf, cfg.ref_points, jax.random.uniform(k_ref))]]

    lo, hi = jnp.asarray(cfg.box_min, jnp.float32), jnp.asarray(cfg.box_max, jnp.float32)
    m_near = cfg.off_points // 2
    src = jax.random.randint(k_src, (m_near,), 0, cfg.points)
    sig = jnp.asarray(cfg.near_sigmas, jnp.float32)[
        jax.random.randint(k_sig, (m_near,), 0, len(cfg.near_sigmas))
    ]
    near = points[src] + sig[:, None] * jax.random.normal(k_off, (m_near, 3))
    # The floor layer (z < floor_clip) is neither observed surface nor observable free space
    # (the floor hides it), so off-surface samples stay above it: reflect, then clip.
    lo = lo.at[2].add(cfg.floor_clip)
    near = near.at[:, 2].set(lo[2] + jnp.abs(near[:, 2] - lo[2]))
    near = jnp.clip(near, lo, hi)
    uni = lo + (hi - lo) * jax.random.uniform(k_uni, (cfg.off_points - m_near, 3))
    off = jnp.concatenate([near, uni])
    margin = cfg.carve_margin + 3.0 * cfg.depth_noise * jnp.max(jnp.where(mask, depth, 0.0)) ** 2
    outside = carve_outside(off, depth, rig, margin)
    dist = nearest_distance(off, ref, cfg.nn_chunk)
    return {
        "points": points,
        "normals": normals,
        "off_points": off,
        "off_sdf": jnp.where(outside, dist, -dist),
        "num_observed": mask_f.sum(),
    }


def add_depth_noise(depth, key, sigma_per_m2: float):
    """Gaussian depth noise growing with z^2 (a stereo camera's error), on returns only."""
    noisy = depth + sigma_per_m2 * depth**2 * jax.random.normal(key, depth.shape)
    return jnp.where(camlib.valid_depth(depth), jnp.maximum(noisy, 1e-4), depth)


# --------------------------------------------------------------------------- depth backends


def make_mjx_depth(model: mujoco.MjModel, rig: Camera, include_static: bool = True):
    """depth(qpos f32[nq]) -> (C, H, W) z-depth by MJX ray casting, pure JAX.

    Rays are scaled to z = 1 in the camera frame, so mjx.ray's distance is the z-depth.
    `include_static=False` skips world-body geoms (the floor): faster, and the fused cloud
    and the carving are the same inside the scene box (the floor is clipped anyway)."""
    from mujoco import mjx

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


# --------------------------------------------------------------------------- observer


class Observer:
    """Joint angles -> observations through one scene's cameras, compiled once per batch size.

    `true_cams` render; `cams` (= true_cams, or a miscalibrated copy under noise) are what the
    observer believes, and are what a dataset's meta.json records."""

    def __init__(
        self,
        robot: Robot,
        width: int,
        height: int,
        backend: str = "mjx",
        cfg: ObserveConfig = ObserveConfig(),
        noise: NoiseConfig | None = None,
        seed: int = 0,
        include_static: bool = True,
    ):
        if backend not in ("mjx", "opengl"):
            raise ValueError(f"backend must be 'mjx' or 'opengl', got {backend!r}")
        self.robot, self.backend = robot, backend
        self.true_cams = camlib.cameras_from_model(robot.model, width, height)
        self.noise = noise
        if noise is not None:
            rng = np.random.default_rng([seed, 0xCA1])
            self.cams = tuple(
                camlib.perturb_camera(c, rng, noise.ext_rot_deg, noise.ext_trans)
                for c in self.true_cams
            )
            # Noisy, miscalibrated views lift the floor by a few mm (0.2 deg at 1.4 m ~ 5 mm):
            # clip it higher, as one must with a real camera.
            cfg = dataclasses.replace(
                cfg, depth_noise=noise.depth_noise, floor_clip=max(cfg.floor_clip, noise.floor_clip)
            )
        else:
            self.cams = self.true_cams
        self.cfg, self.seed = cfg, int(seed)
        rig_true, rig_obs = stack_cameras(self.true_cams), stack_cameras(self.cams)
        qpos0 = jnp.asarray(robot.model.qpos0, jnp.float32)
        adr = jnp.asarray(robot.qpos_adr)

        def from_depth(depth, index, seed):
            # a pure function of (seed, pose index); the seed is an argument, not a constant,
            # so one compiled observer serves every sampling seed
            key = jax.random.fold_in(jax.random.key(seed), index)
            k_noise, k_obs = jax.random.split(key)
            if cfg.depth_noise > 0:
                depth = add_depth_noise(depth, k_noise, cfg.depth_noise)
            out = observe_depth(depth, rig_obs, k_obs, cfg)
            out["depth"] = depth
            return out

        if backend == "mjx":
            render = make_mjx_depth(robot.model, rig_true, include_static)

            def full(q, index, seed):
                return from_depth(render(qpos0.at[adr].set(q)), index, seed)

            self._fn = jax.jit(_over_poses_seeded(full))
        else:
            self._gl = GLDepth(robot.model, self.true_cams)
            self._fn = jax.jit(_over_poses_seeded(from_depth), donate_argnums=0)

    def __call__(self, qpos, index, seed: int):
        """qpos (B, J) f32 moved-joint radians, index (B,) int pose ids and seed (the noise and
        sampling: a new seed does not recompile) -> dict of device arrays with a leading B
        axis (dispatched asynchronously). The seed is required: `get_observer` shares one
        observer between seeds, so the one it was built with means nothing here."""
        q = jnp.asarray(qpos, jnp.float32)
        idx = jnp.asarray(index, jnp.int32)
        s = _seed_array(seed)
        if self.backend == "mjx":
            return self._fn(q, idx, s)
        full = full_qpos(self.robot, np.asarray(qpos))
        depth = np.stack([self._gl(f) for f in full])
        return self._fn(jnp.asarray(depth), idx, s)

    def lower(self, batch: int):
        """The compiled batch function (for benchmarks that time compilation apart)."""
        J = self.robot.num_joints
        if self.backend == "mjx":
            return self._fn.lower(
                jax.ShapeDtypeStruct((batch, J), jnp.float32),
                jax.ShapeDtypeStruct((batch,), jnp.int32),
                jax.ShapeDtypeStruct((), jnp.uint32),
            ).compile()
        C, H, W = len(self.cams), self.cams[0].height, self.cams[0].width
        return self._fn.lower(
            jax.ShapeDtypeStruct((batch, C, H, W), jnp.float32),
            jax.ShapeDtypeStruct((batch,), jnp.int32),
            jax.ShapeDtypeStruct((), jnp.uint32),
        ).compile()


def _seed_array(seed) -> jax.Array:
    s = int(seed)
    if not 0 <= s < 2**32:
        raise ValueError(f"seed must be an integer in [0, 2**32); got {seed}")
    return jnp.asarray(s, jnp.uint32)


def _over_poses_seeded(fn):
    """`_over_poses` over (q or depth, index) with one seed shared by the batch."""
    return lambda xs, index, seed: _over_poses(lambda x, i: fn(x, i, seed))(xs, index)


def _over_poses(fn):
    """Batches fn over a leading pose axis: vmap on accelerators; a sequential lax.map on CPU,
    where XLA runs vmapped batched matmuls and gathers several times slower than one at a time."""
    if jax.default_backend() != "cpu":
        return jax.vmap(fn)
    return lambda *xs: jax.lax.map(lambda a: fn(*a), xs)


_OBSERVERS: dict = {}


_ROBOTS: dict = {}


def _robot(robot_or_scene) -> Robot:
    """A Robot, loading a scene name/path once per process (so its observers stay compiled)."""
    if isinstance(robot_or_scene, Robot):
        return robot_or_scene
    key = str(robot_or_scene)
    if key not in _ROBOTS:
        _ROBOTS[key] = load_robot(robot_or_scene)
    return _ROBOTS[key]


def get_observer(
    robot_or_scene,
    width=160,
    height=120,
    backend="mjx",
    points=8192,
    off_points=4096,
    noise: bool | NoiseConfig = False,
    seed=0,
    **cfg_kw,
) -> Observer:
    """A cached Observer (compiles once per robot and settings). Without noise the seed is
    only the sampling seed, passed at call time, so observers of different seeds are one;
    with noise it also draws the camera miscalibration, fixed at construction."""
    robot = _robot(robot_or_scene)
    noise_cfg = NoiseConfig() if noise is True else (noise or None)
    cfg = ObserveConfig(points=int(points), off_points=int(off_points), **cfg_kw)
    key = (id(robot), width, height, backend, cfg, noise_cfg, seed if noise_cfg else None)
    hit = _OBSERVERS.get(key)
    if hit is None or hit.robot is not robot:
        hit = _OBSERVERS[key] = Observer(robot, width, height, backend, cfg, noise_cfg, seed)
    return hit


def render_observation(
    robot_or_scene,
    qpos_batch,
    width=160,
    height=120,
    backend="mjx",
    points=8192,
    off_points=4096,
    noise=False,
    seed=0,
    index=None,
    batch=16,
    return_depth=True,
    **cfg_kw,
) -> dict:
    """Observes the robot at actual joint angles qpos_batch (B, J) radians through the scene's
    cameras and the same pipeline as `collect`. Returns numpy arrays: points (B, P, 3),
    normals (B, P, 3), off_points (B, M, 3), off_sdf (B, M), depth (B, C, H, W), num_observed (B,).
    Pass a changed scene (e.g. "widowx200_extended") or angles a broken motor really
    reached to see what the robot would see."""
    obs = get_observer(
        robot_or_scene, width, height, backend, points, off_points, noise, seed, **cfg_kw
    )
    q = check_qpos(obs.robot, np.asarray(qpos_batch, np.float32).reshape(-1, obs.robot.num_joints))
    idx = np.arange(len(q)) if index is None else np.asarray(index).reshape(-1)
    if len(idx) != len(q):
        raise ValueError(f"index has {len(idx)} entries for {len(q)} poses")
    outs = []
    for s in range(0, len(q), batch):
        qb, ib = _pad(q[s : s + batch], batch), _pad(idx[s : s + batch], batch)
        o = obs(qb, ib, seed)
        n = min(batch, len(q) - s)
        outs.append({k: np.asarray(v)[:n] for k, v in o.items() if return_depth or k != "depth"})
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def _pad(a, n):
    """a padded to n rows by repeating its last row (the padding's results are discarded)."""
    a = np.asarray(a)
    return a if len(a) == n else np.concatenate([a, np.repeat(a[-1:], n - len(a), 0)])


# --------------------------------------------------------------------------- poses and splits


def pose_qpos(robot: Robot, seed: int, indices) -> np.ndarray:
    """Uniform random joint angles within the limits for pose ids `indices`, (n, J) f32.
    Pose i's angles depend only on (seed, i), so a resumed run recomputes the same poses."""
    idx = np.asarray(indices, np.int64).reshape(-1)
    u = (
        np.stack([np.random.default_rng([int(seed), int(i)]).random(robot.num_joints) for i in idx])
        if len(idx)
        else np.zeros((0, robot.num_joints))
    )
    return (robot.lower + u * (robot.upper - robot.lower)).astype(np.float32)


def make_split(n: int, seed: int, fractions=SPLIT_FRACTIONS) -> dict:
    """A train/val/test split of pose ids 0..n-1 fixed by the seed (sorted lists)."""
    perm = np.random.default_rng([int(seed), 0x5E17]).permutation(n)
    n_val = int(round(fractions[1] * n))
    n_test = int(round(fractions[2] * n))
    n_train = n - n_val - n_test
    parts = perm[:n_train], perm[n_train : n_train + n_val], perm[n_train + n_val :]
    return {k: sorted(int(i) for i in p) for k, p in zip(("train", "val", "test"), parts)}


# --------------------------------------------------------------------------- writing


def _atomic_write_bytes(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)  # readers see the old file or the complete new one, never half of it


def write_meta(out: Path, meta: dict) -> None:
    _atomic_write_bytes(
        Path(out) / "meta.json", lambda f: f.write(json.dumps(meta, indent=1).encode())
    )


def write_shard(path: Path, arrays: dict) -> None:
    """Writes one shard atomically (`*.npz.tmp`, then rename)."""
    _atomic_write_bytes(Path(path), lambda f: np.savez(f, **arrays))


def shard_name(k: int) -> str:
    return f"shard-{k:05d}.npz"


def write_dataset(
    out,
    qpos,
    points,
    normals,
    joint_names,
    robot="real",
    cameras=(),
    off_points=None,
    off_sdf=None,
    split=None,
    seed=0,
    shard_size=500,
    scene_box=SCENE_BOX,
    extra_meta=None,
) -> Path:
    """Writes arrays in the dataset format (e.g. a real robot's recordings): qpos (n, J)
    radians, points/normals (n, P, 3) metres, base frame. Returns the directory."""
    out = _prepare_out(out)
    qpos, points, normals = (np.asarray(a, np.float32) for a in (qpos, points, normals))
    n = len(qpos)
    meta = {
        "format_version": FORMAT_VERSION,
        "robot": str(robot),
        "joint_names": list(joint_names),
        "units": dict(UNITS),
        "cameras": [c.to_dict() if isinstance(c, Camera) else c for c in cameras],
        "scene_box": scene_box,
        "split": split or make_split(n, seed),
        "points_per_pose": int(points.shape[1]),
        "off_points_per_pose": None if off_points is None else int(np.shape(off_points)[1]),
        "num_poses": n,
        "seed": seed,
        "shard_size": int(shard_size),
        **(extra_meta or {}),
    }
    write_meta(out, meta)
    for k, s in enumerate(range(0, n, shard_size)):
        sl = slice(s, s + shard_size)
        arrays = {
            "qpos": qpos[sl],
            "points": points[sl],
            "normals": normals[sl],
            "index": np.arange(s, min(s + shard_size, n), dtype=np.int64),
        }
        if off_points is not None:
            arrays["off_points"] = np.asarray(off_points, np.float32)[sl]
            arrays["off_sdf"] = np.asarray(off_sdf, np.float32)[sl]
        write_shard(out / shard_name(k), arrays)
    return out


def _prepare_out(out) -> Path:
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-probe"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise OSError(f"output directory {out} is not writable: {e}") from e
    return out


# --------------------------------------------------------------------------- collection


_CONFIG_KEYS = (
    "robot",
    "joint_names",
    "num_poses",
    "seed",
    "backend",
    "noise",
    "points_per_pose",
    "off_points_per_pose",
    "shard_size",
    "width",
    "height",
)


def collect(
    out,
    robot="widowx200",
    poses: int = 10000,
    width: int = 640,
    height: int = 480,
    backend: str = "mjx",
    seed: int = 0,
    points: int = 8192,
    off_points: int = 4096,
    shard_size: int = 500,
    batch: int | None = None,
    noise: bool = False,
    progress: bool = True,
    max_shards: int | None = None,
    **cfg_kw,
) -> Path:
    """Collects (or resumes) a dataset in `out`; returns the directory.

    Shards cover fixed pose-id ranges and pose i depends only on (seed, i), so a resumed run
    validates and keeps complete shards, deletes stray `.tmp` files and recomputes the rest
    bit-for-bit the same. `max_shards` stops after that many new shards (tests, chunked jobs).
    """
    if poses < 1 or shard_size < 1:
        raise ValueError(f"poses and shard_size must be >= 1, got {poses}, {shard_size}")
    rob = _robot(robot)
    out = _prepare_out(out)
    if batch is None:
        batch = default_batch(
            width, height, len(camlib.cameras_from_model(rob.model, width, height))
        )
    batch = max(1, min(int(batch), shard_size))
    obs = get_observer(rob, width, height, backend, points, off_points, noise, seed, **cfg_kw)
    meta = {
        "format_version": FORMAT_VERSION,
        "robot": rob.path,
        "joint_names": list(rob.joint_names),
        "units": dict(UNITS),
        "cameras": [c.to_dict() for c in obs.cams],
        "scene_box": {"min": list(obs.cfg.box_min), "max": list(obs.cfg.box_max)},
        "split": make_split(poses, seed),
        "points_per_pose": int(points),
        "off_points_per_pose": int(off_points),
        "num_poses": int(poses),
        "seed": int(seed),
        "backend": backend,
        "noise": dataclasses.asdict(obs.noise) if obs.noise else False,
        "shard_size": int(shard_size),
        "width": int(width),
        "height": int(height),
        "observe": {k: v for k, v in dataclasses.asdict(obs.cfg).items()},
    }
    if obs.noise:
        meta["cameras_true"] = [c.to_dict() for c in obs.true_cams]
    meta_path = out / "meta.json"
    if meta_path.exists():
        try:
            old = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(
                f"{meta_path} is unreadable ({e}); remove it or use another --out"
            ) from e
        diff = [k for k in _CONFIG_KEYS if old.get(k) != json.loads(json.dumps(meta[k]))]
        if diff:
            k = diff[0]
            raise ValueError(
                f"{out} holds a dataset collected with other settings ({k}: {old.get(k)!r}, "
                f"now {meta[k]!r}); use another --out"
            )
    write_meta(out, meta)
    for tmp in out.glob("*.tmp"):
        tmp.unlink()  # a killed run's half-written shard

    n_shards = -(-poses // shard_size)
    todo = []
    for k in range(n_shards):
        idx = np.arange(k * shard_size, min((k + 1) * shard_size, poses), dtype=np.int64)
        path = out / shard_name(k)
        if path.exists():
            try:
                _read_shard(path, rob.num_joints, points, off_points, expect_index=idx)
                continue
            except ValueError as e:
                print(f"redoing {path.name}: {e}")
                path.unlink()
        todo.append((k, idx))
    if max_shards is not None:
        todo = todo[:max_shards]
    total = sum(len(i) for _, i in todo)
    if total == 0:
        return out

    bar = _progress(total, progress)
    writer = concurrent.futures.ThreadPoolExecutor(1)  # shard writes overlap device work
    writes: deque = deque()
    pending: deque = deque()
    buffers: dict = {}

    def consume(item):
        k, idx, s, n, res = item
        res = {
            key: np.asarray(v)[:n] for key, v in res.items() if key != "depth"
        }  # blocks on the device
        bad = np.nonzero(res["num_observed"] == 0)[0]
        if len(bad):
            raise RuntimeError(f"pose {int(idx[s + bad[0]])} produced no observed surface points")
        for key in ("points", "normals", "off_points", "off_sdf"):
            if not np.all(np.isfinite(res[key])):
                raise RuntimeError(
                    f"non-finite {key} in poses {int(idx[s])}..{int(idx[s + n - 1])}"
                )
        buf = buffers.setdefault(k, {"parts": [], "have": 0})
        buf["parts"].append((s, res))
        buf["have"] += n
        if buf["have"] == len(idx):
            parts = [r for _, r in sorted(buf.pop("parts"), key=lambda p: p[0])]
            del buffers[k]
            arrays = {
                "qpos": pose_qpos(rob, seed, idx),
                "index": idx,
                **{
                    key: np.concatenate([p[key] for p in parts]).astype(np.float32)
                    for key in ("points", "normals", "off_points", "off_sdf")
                },
            }
            while len(writes) >= 2:
                writes.popleft().result()
            writes.append(writer.submit(write_shard, out / shard_name(k), arrays))
        bar.update(n)

    try:
        for k, idx in todo:
            q = pose_qpos(rob, seed, idx)
            for s in range(0, len(idx), batch):
                n = min(batch, len(idx) - s)
                res = obs(_pad(q[s : s + n], batch), _pad(idx[s : s + n], batch), seed)  # async
                pending.append((k, idx, s, n, res))
                if len(pending) > 1:  # keep one batch queued on the device while the host works
                    consume(pending.popleft())
        while pending:
            consume(pending.popleft())
        while writes:
            writes.popleft().result()
    finally:
        writer.shutdown(wait=True)
        bar.close()
    return out


def default_batch(width: int, height: int, n_cams: int = 5) -> int:
    """Poses per device call: ~48M rays a call on a GPU (32 poses at 640x480), ~1M on a CPU."""
    rays = width * height * n_cams
    budget = 48e6 if jax.default_backend() == "gpu" else 1e6
    return int(max(1, min(256, budget // rays)))


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total, enabled):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="pose", desc="collect", smoothing=0.1)


# --------------------------------------------------------------------------- loading


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """A loaded dataset: arrays in pose-id order (numpy), meta.json and the split."""

    path: Path
    meta: dict
    qpos: np.ndarray  # (n, J) f32 radians
    points: np.ndarray  # (n, P, 3) f32 metres, base frame
    normals: np.ndarray  # (n, P, 3) f32 unit
    index: np.ndarray  # (n,) int64 pose ids
    off_points: np.ndarray | None  # (n, M, 3) f32 or None (e.g. real data without them)
    off_sdf: np.ndarray | None  # (n, M) f32 metres or None
    split: dict  # name -> int64 pose ids

    @property
    def has_off_surface(self) -> bool:
        return self.off_points is not None

    @property
    def joint_names(self) -> tuple:
        return tuple(self.meta["joint_names"])

    @property
    def cameras(self) -> tuple:
        return tuple(Camera.from_dict(c) for c in self.meta.get("cameras", []))

    @property
    def scene_box(self) -> tuple:
        box = self.meta.get("scene_box", SCENE_BOX)
        return np.asarray(box["min"], np.float32), np.asarray(box["max"], np.float32)

    def __len__(self) -> int:
        return len(self.index)

    def subset(self, name: str) -> Dataset:
        if name not in self.split:
            raise ValueError(f"split {name!r} not in {sorted(self.split)} of {self.path}")
        rows = np.searchsorted(self.index, self.split[name])
        ok = (rows < len(self.index)) & (
            self.index[np.minimum(rows, len(self.index) - 1)] == self.split[name]
        )
        if not ok.all():
            raise ValueError(f"split {name!r} of {self.path} names poses not in the loaded data")
        take = lambda a: None if a is None else a[rows]  # noqa: E731
        return dataclasses.replace(
            self,
            qpos=self.qpos[rows],
            points=self.points[rows],
            normals=self.normals[rows],
            index=self.index[rows],
            off_points=take(self.off_points),
            off_sdf=take(self.off_sdf),
        )


def _read_shard(path: Path, J: int, P: int, M: int | None, expect_index=None) -> dict:
    """Loads and validates one shard; every failure is a ValueError naming the file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as e:
        raise ValueError(f"{path}: corrupt or unreadable shard ({type(e).__name__}: {e})") from e
    missing = [k for k in SHARD_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"{path}: missing arrays {missing} (has {sorted(arrays)})")
    has_off = [k in arrays for k in OFF_KEYS]
    if any(has_off) and not all(has_off):
        raise ValueError(f"{path}: off_points and off_sdf must come together")
    n = len(arrays["index"])
    shapes = {"qpos": (n, J), "points": (n, P, 3), "normals": (n, P, 3), "index": (n,)}
    if all(has_off):
        if M is not None and arrays["off_sdf"].ndim == 2 and arrays["off_sdf"].shape[1] != M:
            raise ValueError(
                f"{path}: off_sdf has {arrays['off_sdf'].shape[1]} samples per pose, meta says {M}"
            )
        m = arrays["off_sdf"].shape[1] if arrays["off_sdf"].ndim == 2 else -1
        shapes.update(off_points=(n, m, 3), off_sdf=(n, m))
    for k, shape in shapes.items():
        a = arrays[k]
        want = np.int64 if k == "index" else np.float32
        if a.dtype != want:
            raise ValueError(f"{path}: {k} has dtype {a.dtype}, expected {np.dtype(want).name}")
        if a.shape != shape:
            raise ValueError(f"{path}: {k} has shape {a.shape}, expected {shape}")
        if k != "index" and not np.all(np.isfinite(a)):
            raise ValueError(f"{path}: {k} contains NaN or infinite values")
    nn = np.linalg.norm(arrays["normals"], axis=-1)
    if n and np.abs(nn - 1).max() > 1e-3:
        raise ValueError(
            f"{path}: normals are not unit vectors (|n| in [{nn.min():.4f}, {nn.max():.4f}])"
        )
    if expect_index is not None and not np.array_equal(arrays["index"], expect_index):
        raise ValueError(
            f"{path}: holds poses {arrays['index'][:3]}..., expected {expect_index[0]}..{expect_index[-1]}"
        )
    return arrays


def load_dataset(path, split: str | None = None, robot: Robot | str | None = None) -> Dataset:
    """Loads and validates a dataset directory (shapes, dtypes, finiteness, unit normals,
    joint names, complete and unique pose ids). Errors name the offending file:
    FileNotFoundError for a missing directory/meta/shard, ValueError for bad content.
    `robot` (a Robot or scene name) also checks joint names and limits against it."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"dataset directory {path} does not exist")
    meta_path = path / "meta.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{meta_path} not found (every dataset needs one)")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{meta_path}: not valid JSON ({e})") from e
    for k in ("joint_names", "units", "points_per_pose", "num_poses"):
        if k not in meta:
            raise ValueError(f"{meta_path}: missing key {k!r}")
    if meta["units"] != UNITS:
        raise ValueError(f"{meta_path}: units must be {UNITS}, got {meta['units']}")
    names = tuple(meta["joint_names"])
    if robot is not None:
        robot = _robot(robot)
        if names != robot.joint_names:
            raise ValueError(
                f"{meta_path}: joint_names {list(names)} do not match the robot's {list(robot.joint_names)}"
            )
    J, P, N = len(names), int(meta["points_per_pose"]), int(meta["num_poses"])
    M = meta.get("off_points_per_pose")
    shards = sorted(path.glob("shard-*.npz"))
    if not shards:
        raise FileNotFoundError(f"no shard-*.npz files in {path}")
    parts, seen, with_off = [], {}, None
    for s in shards:
        a = _read_shard(s, J, P, M)
        off = "off_sdf" in a
        if with_off is not None and off != with_off:
            raise ValueError(f"{s}: off-surface arrays present in some shards but not others")
        with_off = off
        if robot is not None:
            try:
                check_qpos(robot, a["qpos"], name=f"{s}: qpos")
            except ValueError as e:
                raise ValueError(str(e)) from e
        for i in a["index"]:
            if int(i) in seen:
                raise ValueError(f"{s}: pose {int(i)} also in {seen[int(i)].name} (duplicate)")
            seen[int(i)] = s
        parts.append(a)
    index = np.concatenate([p["index"] for p in parts])
    if index.min() < 0 or index.max() >= N:
        raise ValueError(f"{path}: pose ids outside 0..{N - 1} (num_poses in meta.json)")
    if len(index) != N:
        have = np.zeros(N, bool)
        have[index] = True
        first = int(np.argmin(have))
        size = meta.get("shard_size")
        where = (
            f"{shard_name(first // size)} (poses {first // size * size}..)"
            if size
            else f"pose {first}"
        )
        raise FileNotFoundError(
            f"{path}: missing {N - len(index)} of {N} poses, first missing in {where}"
        )
    order = np.argsort(index, kind="stable")
    cat = lambda k: np.concatenate([p[k] for p in parts])[order]  # noqa: E731
    split_ids = {k: np.asarray(v, np.int64) for k, v in meta.get("split", {}).items()}
    for k, v in split_ids.items():
        if len(v) and (v.min() < 0 or v.max() >= N):
            raise ValueError(f"{meta_path}: split {k!r} has pose ids outside 0..{N - 1}")
    ds = Dataset(
        path,
        meta,
        cat("qpos"),
        cat("points"),
        cat("normals"),
        index[order],
        cat("off_points") if with_off else None,
        cat("off_sdf") if with_off else None,
        split_ids,
    )
    return ds.subset(split) if split is not None else ds


def timed_collect(**kw) -> tuple[Path, float]:
    """collect(**kw) and its wall time in seconds (for benchmarks)."""
    t0 = time.perf_counter()
    out = collect(**kw)
    return out, time.perf_counter() - t0
