"""Exact ground-truth geometry of a posed robot: its surface, area-uniform samples on it and
its signed distance, the simulator's truth (never the model's). Tests, evaluation and the
planners' checks use it; MuJoCo's own distance queries check it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import trimesh

from vsm_jax.core.safemath import safe_norm as _safe_norm
from vsm_jax.robot.kinematics import Robot, forward, full_qpos, make_geom_poser

_BOX, _CAPSULE, _SPHERE = (
    int(mujoco.mjtGeom.mjGEOM_BOX),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    int(mujoco.mjtGeom.mjGEOM_SPHERE),
)


def _primitive_mesh(gtype: int, size: np.ndarray):
    if gtype == _BOX:
        return trimesh.creation.box(extents=2 * size[:3])
    if gtype == _CAPSULE:
        return trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[32, 16])
    return trimesh.creation.icosphere(subdivisions=3, radius=size[0])


def posed_geom_meshes(robot: Robot, q, travelling_only: bool = False) -> list:
    """One trimesh per robot geom, posed in the base frame (overlapping, not merged)."""
    d = forward(robot, q)
    meshes = []
    for k, g in enumerate(robot.geom_ids):
        if travelling_only and not robot.travelling[k]:
            continue
        mesh = _primitive_mesh(robot.model.geom_type[g], robot.model.geom_size[g])
        T = np.eye(4)
        T[:3, :3] = d.geom_xmat[g].reshape(3, 3)
        T[:3, 3] = d.geom_xpos[g]
        mesh.apply_transform(T)
        mesh.metadata["body"] = int(robot.geom_body[k])
        meshes.append(mesh)
    return meshes


def posed_mesh(robot: Robot, q, travelling_only: bool = False):
    """The posed robot as one trimesh (the primitives' meshes concatenated)."""
    return trimesh.util.concatenate(posed_geom_meshes(robot, q, travelling_only))


def sample_surface(
    robot: Robot, q, n: int, seed: int = 0, travelling_only: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """n points uniformly on the true outer surface of the posed robot (metres) and the
    body id each lies on. Points of one primitive buried inside another are rejected with the
    exact SDF, so overlaps between primitives do not count as surface."""
    meshes = posed_geom_meshes(robot, q, travelling_only)
    areas = np.array([m.area for m in meshes])
    rng = np.random.default_rng(seed)
    sdf = _batched_gt_sdf(robot)
    qj = jnp.asarray(q, jnp.float32)
    pts, bodies, have = [], [], 0
    while have < n:
        counts = rng.multinomial(int(1.3 * (n - have)) + 64, areas / areas.sum())
        cand = [
            (_sample_mesh(m, int(c), rng)[0], m.metadata["body"])
            for m, c in zip(meshes, counts)
            if c
        ]
        p = np.concatenate([c for c, _ in cand])
        b = np.concatenate([np.full(len(c), body) for c, body in cand])
        keep = _eval_padded(sdf, p, qj) > -1e-4
        pts.append(p[keep])
        bodies.append(b[keep])
        have += int(keep.sum())
    perm = rng.permutation(have)[:n]
    return np.concatenate(pts)[perm].astype(np.float32), np.concatenate(bodies)[perm]


_SDF_CACHE: dict = {}


def _batched_gt_sdf(robot: Robot):
    """jit(vmap(gt_sdf)) over points, cached per robot so repeated calls do not recompile."""
    key = id(robot)
    if key not in _SDF_CACHE or _SDF_CACHE[key][0] is not robot:
        _SDF_CACHE[key] = (robot, jax.jit(jax.vmap(make_gt_sdf(robot), in_axes=(0, None))))
    return _SDF_CACHE[key][1]


def _eval_padded(fn, p: np.ndarray, q) -> np.ndarray:
    """Evaluates fn on points padded to a power of two (a handful of compiled shapes)."""
    n = len(p)
    size = max(1024, 1 << int(np.ceil(np.log2(max(n, 1)))))
    buf = np.zeros((size, 3), np.float32)
    buf[:n] = p
    return np.asarray(fn(jnp.asarray(buf), q))[:n]


def batched_gt_sdf(robot: Robot):
    """jit(vmap(make_gt_sdf(robot))) over points (N, 3) for one pose q (J,), compiled once per robot."""
    return _batched_gt_sdf(robot)


def gt_sdf_numpy(robot: Robot, points, q) -> np.ndarray:
    """Exact SDF at many points (N, 3) for one pose, as a NumPy array (metres)."""
    return _eval_padded(
        _batched_gt_sdf(robot), np.asarray(points, np.float32), jnp.asarray(q, jnp.float32)
    )


def _sample_mesh(mesh, count: int, rng: np.random.Generator):
    tri = mesh.triangles
    w = mesh.area_faces / mesh.area_faces.sum()
    f = rng.choice(len(tri), size=count, p=w)
    u, v = rng.random((2, count))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[f]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0]), f


def geom_local_mesh(m: mujoco.MjModel, g: int):
    """Geom g's surface as a trimesh in its own frame."""
    return _primitive_mesh(int(m.geom_type[g]), m.geom_size[g])


def geom_sdf(gtype: int, size, p):
    """Exact signed distance from local point(s) p (..., 3) to one geom of type gtype."""
    return primitive_sdf(gtype, jnp.asarray(size, jnp.float32), jnp.asarray(p, jnp.float32))


def primitive_sdf(gtype: int, size, p):
    """Exact signed distance from local point(s) p (..., 3) to a box / capsule / sphere
    (MuJoCo sizes: box half-extents, capsule (radius, half-length along z), sphere radius)."""
    if gtype == _SPHERE:
        return _safe_norm(p) - size[..., 0]
    if gtype == _CAPSULE:
        h = size[..., 1]
        z = jnp.clip(p[..., 2], -h, h)
        return _safe_norm(p - jnp.stack([0.0 * z, 0.0 * z, z], -1)) - size[..., 0]
    qb = jnp.abs(p) - size[..., :3]
    return _safe_norm(jnp.maximum(qb, 0.0)) + jnp.minimum(jnp.max(qb, axis=-1), 0.0)


def make_gt_sdf(
    robot: Robot, per_geom: bool = False, travelling_only: bool = False, backend: str = "auto"
):
    """Exact ground-truth signed distance of the posed robot, pure JAX:
    sdf(x f32[3], q f32[J]) -> f32[] metres (or f32[G] per geom with `per_geom`).

    The union is the min over primitives: exact outside and on the surface; inside an
    overlap of primitives it is the deepest single-primitive depth (a lower bound on the
    true depth). vmap over x with q unbatched poses the robot once. `backend`: see
    `make_geom_poser`."""
    pose = make_geom_poser(robot, backend)
    sel = np.ones(len(robot.geom_ids), bool) if not travelling_only else robot.travelling
    types = robot.model.geom_type[robot.geom_ids]
    sizes = jnp.asarray(robot.model.geom_size[robot.geom_ids], jnp.float32)
    groups = [(t, np.nonzero((types == t) & sel)[0]) for t in (_BOX, _CAPSULE, _SPHERE)]
    groups = [(t, idx) for t, idx in groups if len(idx)]
    order = np.concatenate([idx for _, idx in groups])
    inverse = np.argsort(order)

    def sdf(x, q):
        pos, rot = pose(q)
        parts = []
        for t, idx in groups:
            local = jnp.einsum("gji,gj->gi", rot[idx], x[None, :] - pos[idx])
            parts.append(primitive_sdf(t, sizes[idx], local))
        d = jnp.concatenate(parts)[inverse]
        return d if per_geom else jnp.min(d)

    return sdf


def add_probe_sphere(robot: Robot, radius: float) -> tuple[mujoco.MjModel, int]:
    """A copy of the robot's model with a free-floating (mocap) probe sphere; returns the
    model and the probe's geom id. The probe is invisible to rays and to the renderer."""
    spec = mujoco.MjSpec.from_file(robot.path)
    body = spec.worldbody.add_body(name="_probe", mocap=True)
    body.add_geom(
        name="_probe_geom",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[radius, 0, 0],
        contype=0,
        conaffinity=0,
        rgba=[0, 0, 0, 0],
    )
    m = spec.compile()
    return m, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "_probe_geom")


_PROBES: dict = {}


def mujoco_sphere_distance(
    robot: Robot, q, center, radius: float, travelling_only: bool = False
) -> float:
    """MuJoCo's own closest distance (mj_geomDistance) between the posed robot and a sphere;
    negative when they interpenetrate. The independent check of planners' answers."""
    key = (id(robot), float(radius))
    if key not in _PROBES or _PROBES[key][0] is not robot:
        _PROBES[key] = (robot, *add_probe_sphere(robot, radius))
    _, m, probe = _PROBES[key]
    d = mujoco.MjData(m)
    d.qpos[:] = full_qpos(robot, q)
    d.mocap_pos[0] = np.asarray(center, dtype=np.float64)
    mujoco.mj_kinematics(m, d)
    best = np.inf
    fromto = np.zeros(6)
    for k, g in enumerate(robot.geom_ids):
        if travelling_only and not robot.travelling[k]:
            continue
        best = min(best, mujoco.mj_geomDistance(m, d, int(g), probe, 10.0, fromto))
    return float(best)
