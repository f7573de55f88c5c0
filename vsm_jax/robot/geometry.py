"""Exact ground-truth geometry of a posed robot, for any geom type a robot file can hold
(box, sphere, capsule, cylinder, ellipsoid, mesh): the posed surface, area-uniform samples on
it, and the signed distance. This is the simulator's truth, never the model's: tests,
evaluation and the planners' checks use it, and MuJoCo's own queries (`mj_geomDistance`,
`mj_ray`) check it.

Signed distances are exact for the primitives (the ellipsoid's closest point is found by
bisection to float32 precision). For a mesh it is the distance to its triangles as MuJoCo
holds them (scaled, in the geom frame), negative where the generalised winding number says
the point is contained. The robot is the union of its geoms: the minimum over geoms, exact
outside and on the surface, and inside an overlap the deepest single geom's depth.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import trimesh

from vsm_jax.core.safemath import safe_norm as _safe_norm
from vsm_jax.robot.kinematics import Robot, forward, full_qpos, make_geom_poser

_T = mujoco.mjtGeom
SPHERE, CAPSULE, ELLIPSOID = int(_T.mjGEOM_SPHERE), int(_T.mjGEOM_CAPSULE), int(_T.mjGEOM_ELLIPSOID)
CYLINDER, BOX, MESH = int(_T.mjGEOM_CYLINDER), int(_T.mjGEOM_BOX), int(_T.mjGEOM_MESH)
PLANE_TYPE = int(_T.mjGEOM_PLANE)
SUPPORTED_TYPES = (SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH)
TYPE_NAMES = {int(v): k[len("mjGEOM_") :].lower() for k, v in _T.__members__.items()}
_TRI_CHUNK = 256  # mesh triangles per step of the distance scan (bounds memory under vmap)


# --------------------------------------------------------------------------- surfaces


def geom_local_mesh(m: mujoco.MjModel, g: int) -> trimesh.Trimesh:
    """Geom g's surface as a triangle mesh in the geom's own frame (MuJoCo's sizes: box
    half-extents, capsule/cylinder (radius, half-length along z), ellipsoid semi-axes; a mesh
    geom's own vertices and faces as compiled)."""
    t, size = int(m.geom_type[g]), np.asarray(m.geom_size[g], np.float64)
    if t == BOX:
        return trimesh.creation.box(extents=2 * size[:3])
    if t == SPHERE:
        return trimesh.creation.icosphere(subdivisions=3, radius=size[0])
    if t == CAPSULE:
        return trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[32, 16])
    if t == CYLINDER:
        return trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=64)
    if t == ELLIPSOID:
        s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        s.apply_scale(size[:3])
        return s
    if t == MESH:
        mid = int(m.geom_dataid[g])
        va, nv = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
        fa, nf = m.mesh_faceadr[mid], m.mesh_facenum[mid]
        v = np.array(m.mesh_vert[va : va + nv], np.float64)
        f = np.array(m.mesh_face[fa : fa + nf], np.int64)
        return trimesh.Trimesh(v, f, process=False)
    raise ValueError(f"geom {m.geom(g).name!r}: type {TYPE_NAMES.get(t, t)} has no exact geometry")


def project_to_surface(gtype: int, size, p: np.ndarray) -> np.ndarray:
    """Points sampled on a primitive's tessellation moved onto its exact surface (curved
    primitives; flat faces and meshes are exact already)."""
    size = np.asarray(size, np.float64)
    p = np.asarray(p, np.float64)
    if gtype == SPHERE:
        return p * (size[0] / np.linalg.norm(p, axis=-1, keepdims=True).clip(1e-12))
    if gtype == CAPSULE:
        c = np.zeros_like(p)
        c[:, 2] = np.clip(p[:, 2], -size[1], size[1])
        r = p - c
        return c + r * (size[0] / np.linalg.norm(r, axis=-1, keepdims=True).clip(1e-12))
    if gtype == ELLIPSOID:
        s = np.linalg.norm(p / size[:3], axis=-1, keepdims=True)
        return p / s.clip(1e-12)
    if gtype == CYLINDER:
        side = np.abs(p[:, 2]) < size[1] - 1e-9
        rho = np.linalg.norm(p[:, :2], axis=-1).clip(1e-12)
        out = p.copy()
        out[side, :2] *= (size[0] / rho[side])[:, None]
        return out
    return p


class _LocalSurface:
    """A robot's geoms as local meshes, computed once per robot."""

    def __init__(self, robot: Robot):
        m = robot.model
        self.meshes = [geom_local_mesh(m, int(g)) for g in robot.geom_ids]
        self.areas = np.array([mesh.area for mesh in self.meshes])
        self.types = m.geom_type[robot.geom_ids].astype(int)
        self.sizes = m.geom_size[robot.geom_ids].astype(np.float64)

    def sample(self, k: int, count: int, rng: np.random.Generator) -> np.ndarray:
        """count points area-uniform on geom k's surface, in its frame."""
        p, _ = sample_triangles(self.meshes[k], count, rng)
        return project_to_surface(int(self.types[k]), self.sizes[k], p)


_SURFACES: dict = {}


def local_surface(robot: Robot) -> _LocalSurface:
    key = id(robot)
    if key not in _SURFACES or _SURFACES[key][0] is not robot:
        _SURFACES[key] = (robot, _LocalSurface(robot))
    return _SURFACES[key][1]


def _pose(d: mujoco.MjData, g: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = d.geom_xmat[g].reshape(3, 3)
    T[:3, 3] = d.geom_xpos[g]
    return T


def posed_geom_meshes(robot: Robot, q, travelling_only: bool = False) -> list:
    """One trimesh per robot geom, posed in the base frame (overlapping, not merged)."""
    d = forward(robot, q)
    surf = local_surface(robot)
    meshes = []
    for k, g in enumerate(robot.geom_ids):
        if travelling_only and not robot.travelling[k]:
            continue
        mesh = surf.meshes[k].copy()
        mesh.apply_transform(_pose(d, int(g)))
        mesh.metadata["body"] = int(robot.geom_body[k])
        meshes.append(mesh)
    return meshes


def posed_mesh(robot: Robot, q, travelling_only: bool = False):
    """The posed robot as one trimesh (the geoms' meshes concatenated)."""
    return trimesh.util.concatenate(posed_geom_meshes(robot, q, travelling_only))


def sample_triangles(mesh, count: int, rng: np.random.Generator):
    """count points area-uniform on a mesh's triangles, and the face of each."""
    tri = mesh.triangles
    w = mesh.area_faces / mesh.area_faces.sum()
    f = rng.choice(len(tri), size=count, p=w)
    u, v = rng.random((2, count))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[f]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0]), f


def raw_surface_samples(
    robot: Robot, q, n: int, rng: np.random.Generator, travelling_only: bool = False
):
    """n area-uniform points on the posed geoms' surfaces, buried ones included (cheap: no
    distance queries), and the body of each."""
    surf = local_surface(robot)
    sel = robot.travelling if travelling_only else np.ones(len(robot.geom_ids), bool)
    areas = np.where(sel, surf.areas, 0.0)
    counts = rng.multinomial(n, areas / areas.sum())
    d = forward(robot, q)
    pts, bodies = [], []
    for k in np.nonzero(counts)[0]:
        g = int(robot.geom_ids[k])
        p = surf.sample(k, int(counts[k]), rng)
        pts.append(p @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g])
        bodies.append(np.full(len(p), robot.geom_body[k]))
    return np.concatenate(pts), np.concatenate(bodies)


def sample_surface(
    robot: Robot, q, n: int, seed: int = 0, travelling_only: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """n points uniformly on the true outer surface of the posed robot (metres) and the
    body id each lies on. Points of one geom buried inside another are rejected with the
    exact SDF, so overlaps between geoms do not count as surface."""
    rng = np.random.default_rng(seed)
    pts, bodies, have = [], [], 0
    while have < n:
        p, b = raw_surface_samples(robot, q, int(1.3 * (n - have)) + 64, rng, travelling_only)
        keep = gt_sdf_numpy(robot, p, q) > -1e-4
        pts.append(p[keep])
        bodies.append(b[keep])
        have += int(keep.sum())
    perm = rng.permutation(have)[:n]
    return np.concatenate(pts)[perm].astype(np.float32), np.concatenate(bodies)[perm]


def geometry_bounds(robot: Robot, qs, points_per_geom: int = 64, seed: int = 0) -> np.ndarray:
    """(2, 3) axis-aligned bounds of the robot's geoms over poses qs (P, J): their meshes'
    vertices plus surface samples (so curved primitives count fully)."""
    surf = local_surface(robot)
    rng = np.random.default_rng(seed)
    local = [
        np.concatenate([mesh.vertices, surf.sample(k, points_per_geom, rng)])
        for k, mesh in enumerate(surf.meshes)
    ]
    d = mujoco.MjData(robot.model)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for q in np.asarray(qs).reshape(-1, robot.num_joints):
        forward(robot, q, d)
        for k, g in enumerate(robot.geom_ids):
            w = local[k] @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
            lo, hi = np.minimum(lo, w.min(0)), np.maximum(hi, w.max(0))
    return np.stack([lo, hi])


# --------------------------------------------------------------------------- signed distances


def _box_sdf(half, p):
    qb = jnp.abs(p) - half
    return _safe_norm(jnp.maximum(qb, 0.0)) + jnp.minimum(jnp.max(qb, axis=-1), 0.0)


def _cylinder_sdf(size, p):
    d = jnp.stack([_safe_norm(p[..., :2]) - size[..., 0], jnp.abs(p[..., 2]) - size[..., 1]], -1)
    return jnp.minimum(jnp.max(d, -1), 0.0) + _safe_norm(jnp.maximum(d, 0.0))


def _ellipsoid_sdf(axes: np.ndarray, p, iters: int = 60):
    """Exact signed distance to one ellipsoid of semi-axes `axes` (static), by bisection on
    the closest point's Lagrange multiplier (Eberly's method). Equal axes are reduced to a
    lower dimension so every remaining axis is distinct. The gradient is (p - x)/d with x the
    closest point (held constant: the envelope theorem)."""
    axes = np.asarray(axes, np.float64)
    order = np.argsort(-axes, kind="stable")
    e_sorted = axes[order]
    y_all = jnp.abs(p[..., order])
    groups: list[list[int]] = []  # runs of (nearly) equal axes
    for i, e in enumerate(e_sorted):
        if groups and abs(e - e_sorted[groups[-1][0]]) <= 1e-6 * e_sorted[0]:
            groups[-1].append(i)
        else:
            groups.append([i])
    e = jnp.asarray([e_sorted[gr[0]] for gr in groups], jnp.float32)
    y = jnp.stack(
        [_safe_norm(y_all[..., gr]) if len(gr) > 1 else y_all[..., gr[0]] for gr in groups], -1
    )
    if len(groups) == 1:  # a sphere
        return _safe_norm(p) - e[0]
    y = jax.lax.stop_gradient(y)
    ey = e * y
    em = e[-1]
    t_lo = -em * em + ey[..., -1]
    t_hi = -em * em + jnp.linalg.norm(ey, axis=-1)

    def f(t):
        return jnp.sum((ey / (t[..., None] + e * e)) ** 2, -1) - 1.0

    def step(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        pos = f(mid) > 0
        return jnp.where(pos, mid, lo), jnp.where(pos, hi, mid)

    t_lo, t_hi = jax.lax.fori_loop(0, iters, step, (t_lo, t_hi))
    t = 0.5 * (t_lo + t_hi)
    x = e * e * y / (t[..., None] + e * e)
    # Where t sits at -em^2 (inside, near the smallest axis's plane) the last coordinate is
    # 0/0 in that formula: take it from the surface equation instead.
    rest = jnp.sum((x[..., :-1] / e[:-1]) ** 2, -1)
    x_last = em * jnp.sqrt(jnp.clip(1.0 - rest, 0.0, 1.0))
    x = x.at[..., -1].set(jnp.where(t + em * em > 1e-3 * em * em, x[..., -1], x_last))
    inside = jnp.sum((y / e) ** 2, -1) < 1.0
    # Closest point back in the original coordinates: per group, along that group's direction.
    xp = []
    for k, gr in enumerate(groups):
        yg = y_all[..., gr]
        if len(gr) > 1:
            dirn = yg / jnp.maximum(_safe_norm(yg)[..., None], 1e-30)
            xp.append(dirn * x[..., k : k + 1])
        else:
            xp.append(x[..., k : k + 1])
    x_sorted = jnp.concatenate(xp, -1)
    closest = jax.lax.stop_gradient(x_sorted * jnp.sign(p[..., order]))
    dist = _safe_norm(p[..., order] - closest)
    return jnp.where(inside, -dist, dist)


def primitive_sdf(gtype: int, size, p):
    """Exact signed distance from local point(s) p (..., 3) to a box / sphere / capsule /
    cylinder (MuJoCo sizes: box half-extents, sphere radius, capsule and cylinder (radius,
    half-length along z)). Ellipsoids go through `geom_sdf` (their axes are static)."""
    if gtype == SPHERE:
        return _safe_norm(p) - size[..., 0]
    if gtype == CAPSULE:
        h = size[..., 1]
        z = jnp.clip(p[..., 2], -h, h)
        return _safe_norm(p - jnp.stack([0.0 * z, 0.0 * z, z], -1)) - size[..., 0]
    if gtype == CYLINDER:
        return _cylinder_sdf(size, p)
    if gtype == BOX:
        return _box_sdf(size[..., :3], p)
    raise ValueError(f"primitive_sdf: geom type {TYPE_NAMES.get(gtype, gtype)} is not a primitive")


def _dot(a, b):
    # Written out, not jnp.sum(a * b, -1): XLA:CPU's YNNPACK fusion of a broadcast product,
    # its reduction and an epilogue returns wrong rows past ~32k rows (jaxlib 0.10.2).
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _dot2(v):
    return _dot(v, v)


def _triangle_dist2(p, a, b, c):
    """Squared distance from p (3,) to triangles (T, 3) x 3 (exact; degenerate triangles
    fall back to their edges)."""
    ba, pa, cb, pb, ac, pc = b - a, p - a, c - b, p - b, a - c, p - c
    nor = jnp.cross(ba, ac)
    n2 = _dot2(nor)
    s = (
        jnp.sign(_dot(jnp.cross(ba, nor), pa))
        + jnp.sign(_dot(jnp.cross(cb, nor), pb))
        + jnp.sign(_dot(jnp.cross(ac, nor), pc))
    )

    def edge(e, pe):
        t = jnp.clip(_dot(e, pe) / jnp.maximum(_dot2(e), 1e-30), 0.0, 1.0)
        return _dot2(e * t[..., None] - pe)

    edges = jnp.minimum(jnp.minimum(edge(ba, pa), edge(cb, pb)), edge(ac, pc))
    plane = _dot(nor, pa) ** 2 / jnp.maximum(n2, 1e-30)
    return jnp.where((s < 2.0) | (n2 < 1e-24), edges, plane)


def _solid_angle(p, a, b, c):
    """Signed solid angle of triangles (T, 3) x 3 seen from p (Van Oosterom & Strackee)."""
    ra, rb, rc = a - p, b - p, c - p
    la, lb, lc = (jnp.sqrt(_dot2(r)) for r in (ra, rb, rc))
    num = _dot(ra, jnp.cross(rb, rc))
    den = la * lb * lc + _dot(ra, rb) * lc + _dot(ra, rc) * lb + _dot(rb, rc) * la
    return 2.0 * jnp.arctan2(num, den)


def _meshes_sdf(tri, seg, n_geoms: int, p):
    """Signed distance from one point p (3,) to each of n_geoms meshes whose posed triangles
    tri (T, 3, 3) belong to geom seg (T,) (padding triangles carry seg == n_geoms)."""
    n_chunks = tri.shape[0] // _TRI_CHUNK
    tri = tri.reshape(n_chunks, _TRI_CHUNK, 3, 3)
    seg = seg.reshape(n_chunks, _TRI_CHUNK)

    def body(carry, xs):
        best, wind = carry
        t, s = xs
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        d2 = _triangle_dist2(p, a, b, c)
        best = jnp.minimum(best, jax.ops.segment_min(d2, s, n_geoms + 1))
        wind = wind + jax.ops.segment_sum(_solid_angle(p, a, b, c), s, n_geoms + 1)
        return (best, wind), None

    init = (jnp.full(n_geoms + 1, jnp.inf, jnp.float32), jnp.zeros(n_geoms + 1, jnp.float32))
    (best, wind), _ = jax.lax.scan(body, init, (tri, seg))
    best, wind = best[:n_geoms], wind[:n_geoms]
    inside = jnp.abs(wind) > 2.0 * jnp.pi  # winding number above 1/2
    dist = jnp.sqrt(jnp.maximum(best, 1e-30))
    return jnp.where(inside, -dist, dist)


def geom_sdf(gtype: int, size, p):
    """Exact signed distance from local point(s) p (..., 3) to one non-mesh geom."""
    size = np.asarray(size, np.float64)
    p = jnp.asarray(p, jnp.float32)
    if gtype == ELLIPSOID:
        return _ellipsoid_sdf(size[:3], p)
    return primitive_sdf(gtype, jnp.asarray(size, jnp.float32), p)


_PRIM_JIT: dict = {}


def posed_geoms_sdf(m: mujoco.MjModel, d: mujoco.MjData, geom_ids, points) -> np.ndarray:
    """Exact signed distance (N, G) from world points (N, 3) to each posed non-mesh geom of
    a MuJoCo model and data (for tools working on a raw MjModel); compiled per geom type and
    a power-of-two number of points."""
    geom_ids = np.asarray(geom_ids, int)
    p = np.asarray(points, np.float64).reshape(-1, 3)
    n = len(p)
    size = max(256, 1 << int(np.ceil(np.log2(max(n, 1)))))
    R = d.geom_xmat[geom_ids].reshape(-1, 3, 3)
    local = np.einsum("gji,ngj->ngi", R, p[:, None, :] - d.geom_xpos[geom_ids][None])
    local = np.concatenate([local, np.zeros((size - n,) + local.shape[1:])]).astype(np.float32)
    out = np.zeros((size, len(geom_ids)), np.float32)
    types = m.geom_type[geom_ids]
    for t in np.unique(types):
        k = np.nonzero(types == t)[0]
        if t == ELLIPSOID:
            for i in k:
                out[:, i] = np.asarray(geom_sdf(ELLIPSOID, m.geom_size[geom_ids[i]], local[:, i]))
            continue
        if int(t) not in _PRIM_JIT:
            _PRIM_JIT[int(t)] = jax.jit(lambda sz, q, t=int(t): primitive_sdf(t, sz, q))
        sz = jnp.asarray(m.geom_size[geom_ids[k]], jnp.float32)
        out[:, k] = np.asarray(_PRIM_JIT[int(t)](sz, jnp.asarray(local[:, k])))
    return out[:n]


def make_gt_sdf(
    robot: Robot, per_geom: bool = False, travelling_only: bool = False, backend: str = "auto"
):
    """Exact ground-truth signed distance of the posed robot, pure JAX:
    sdf(x f32[3], q f32[J]) -> f32[] metres (or f32[G] per geom with `per_geom`).

    vmap over x with q unbatched poses the robot once. `backend`: see `make_geom_poser`."""
    pose = make_geom_poser(robot, backend)
    m = robot.model
    sel = np.ones(len(robot.geom_ids), bool) if not travelling_only else robot.travelling
    types = m.geom_type[robot.geom_ids]
    sizes = m.geom_size[robot.geom_ids]
    groups = [(t, np.nonzero((types == t) & sel)[0]) for t in (BOX, CAPSULE, SPHERE, CYLINDER)]
    groups = [(t, idx) for t, idx in groups if len(idx)]
    ellipsoids = np.nonzero((types == ELLIPSOID) & sel)[0]
    meshes = np.nonzero((types == MESH) & sel)[0]
    order = np.concatenate([idx for _, idx in groups] + [ellipsoids, meshes]).astype(int)
    inverse = np.argsort(order)
    if len(order) == 0:
        raise ValueError("make_gt_sdf: no geoms selected")
    if len(meshes):
        local = [geom_local_mesh(m, int(robot.geom_ids[k])).triangles for k in meshes]
        seg = np.concatenate([np.full(len(t), i) for i, t in enumerate(local)])
        tri = np.concatenate(local)
        pad = (-len(tri)) % _TRI_CHUNK
        far = np.full((pad, 3, 3), 1e6)  # padding: far away, in a segment of its own
        far[:, 1, 0] += 1.0
        far[:, 2, 1] += 1.0
        tri_local = jnp.asarray(np.concatenate([tri, far]), jnp.float32)
        seg = jnp.asarray(np.concatenate([seg, np.full(pad, len(meshes))]), jnp.int32)
        n_real = len(tri)

    def sdf(x, q):
        # f32 products, not a GPU's default TF32 (~5e-4 relative): this is the ground truth
        with jax.default_matmul_precision("highest"):
            return _sdf(x, q)

    def _sdf(x, q):
        pos, rot = pose(q)
        parts = []
        for t, idx in groups:
            loc = jnp.einsum("gji,gj->gi", rot[idx], x[None, :] - pos[idx])
            parts.append(primitive_sdf(t, jnp.asarray(sizes[idx], jnp.float32), loc))
        for k in ellipsoids:
            loc = rot[k].T @ (x - pos[k])
            parts.append(_ellipsoid_sdf(sizes[k][:3], loc)[None])
        if len(meshes):
            # pose the triangles (once per pose under vmap over x), then one scan over them
            R, P = rot[meshes][seg[:n_real]], pos[meshes][seg[:n_real]]
            posed = jnp.einsum("tij,tvj->tvi", R, tri_local[:n_real]) + P[:, None, :]
            posed = jnp.concatenate([posed, tri_local[n_real:]])
            parts.append(_meshes_sdf(posed, seg, len(meshes), x))
        d = jnp.concatenate(parts)[inverse]
        return d if per_geom else jnp.min(d)

    return sdf


_SDF_CACHE: dict = {}


def batched_gt_sdf(robot: Robot):
    """jit(vmap(make_gt_sdf(robot))) over points (N, 3) for one pose q (J,), compiled once
    per robot."""
    key = id(robot)
    if key not in _SDF_CACHE or _SDF_CACHE[key][0] is not robot:
        _SDF_CACHE[key] = (robot, jax.jit(jax.vmap(make_gt_sdf(robot), in_axes=(0, None))))
    return _SDF_CACHE[key][1]


def _eval_padded(fn, p: np.ndarray, q, chunk: int) -> np.ndarray:
    """fn on points padded to a power of two (a handful of compiled shapes), in chunks."""
    out = []
    for s in range(0, max(len(p), 1), chunk):
        blk = p[s : s + chunk]
        n = len(blk)
        size = max(1024, 1 << int(np.ceil(np.log2(max(n, 1)))))
        buf = np.zeros((size, 3), np.float32)
        buf[:n] = blk
        out.append(np.asarray(fn(jnp.asarray(buf), q))[:n])
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def gt_sdf_numpy(robot: Robot, points, q) -> np.ndarray:
    """Exact SDF at many points (N, 3) for one pose, as a NumPy array (metres)."""
    has_mesh = bool(np.any(robot.model.geom_type[robot.geom_ids] == MESH))
    return _eval_padded(
        batched_gt_sdf(robot),
        np.asarray(points, np.float32).reshape(-1, 3),
        jnp.asarray(q, jnp.float32),
        4096 if has_mesh else 1 << 16,
    )


# --------------------------------------------------------------------------- MuJoCo's own check


def add_probe_sphere(robot: Robot, radius: float) -> tuple[mujoco.MjModel, int]:
    """A copy of the robot's model with a free-floating (mocap) probe sphere; returns the
    model and the probe's geom id. The probe is invisible to rays and to the renderer."""
    spec = robot.spec.copy()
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
    negative when they interpenetrate. The independent check of planners' answers. (For a
    mesh geom MuJoCo measures to its convex hull.)"""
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
