"""The robot: MJCF loading, joint limits, poses, variants and exact ground-truth geometry.

Everything here is the simulator's truth, never the model's: tests, evaluation and the
planners' checks use it. Angles are radians, lengths metres, points in the robot base frame
(the MJCF world frame, whose origin is the base).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from vsm_jax.core.safemath import safe_norm as _safe_norm

ASSETS = Path(__file__).resolve().parents[2] / "assets"
MOVED_JOINTS = ("waist", "shoulder", "elbow", "wrist_angle")
# Short names for the shipped scenes; any other value is taken as a path to an MJCF file.
SCENES = {
    "widowx200": ASSETS / "widowx200" / "scene.xml",
    "widowx200_extended": ASSETS / "widowx200" / "scene_extended.xml",
}
_BOX, _CAPSULE, _SPHERE = (
    int(mujoco.mjtGeom.mjGEOM_BOX),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    int(mujoco.mjtGeom.mjGEOM_SPHERE),
)


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """A loaded robot scene. Hashable by identity so it can be a static jit argument."""

    model: mujoco.MjModel
    path: str  # the MJCF file it came from
    joint_names: tuple[str, ...]  # the moved joints, in qpos-vector order
    qpos_adr: np.ndarray  # int (J,) address of each moved joint in MuJoCo's qpos
    lower: np.ndarray  # f32 (J,) radians
    upper: np.ndarray  # f32 (J,) radians
    geom_ids: np.ndarray  # int (G,) the robot's own geoms (not on the world body)
    geom_body: np.ndarray  # int (G,) body of each robot geom
    travelling: np.ndarray  # bool (G,) geom belongs to the elbow's body or below
    ee_site: int  # site id of the end effector

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def body_name(self, body_id: int) -> str:
        return self.model.body(int(body_id)).name


def resolve_scene(name_or_path: str | Path) -> Path:
    p = SCENES.get(str(name_or_path), Path(name_or_path))
    if not p.is_file():
        raise FileNotFoundError(f"robot scene {name_or_path!r} not found (looked for {p})")
    return p


def load_robot(
    scene: str | Path = "widowx200",
    joint_names: tuple[str, ...] = MOVED_JOINTS,
    ee_site: str = "ee",
    travelling_from: str = "elbow",
) -> Robot:
    """Loads an MJCF scene. `travelling_from` names the joint whose body and descendants
    are the links that travel (the ones metrics must report on their own)."""
    path = resolve_scene(scene)
    try:
        m = mujoco.MjModel.from_xml_path(str(path))
    except Exception as e:  # MuJoCo raises ValueError with its own parser message
        raise ValueError(f"could not load MJCF {path}: {e}") from e
    adr, lo, hi = [], [], []
    for name in joint_names:
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise ValueError(f"joint {name!r} not in {path}")
        if not m.jnt_limited[jid]:
            raise ValueError(f"joint {name!r} in {path} has no range: sampling needs limits")
        adr.append(m.jnt_qposadr[jid])
        lo.append(m.jnt_range[jid, 0])
        hi.append(m.jnt_range[jid, 1])
    geom_ids = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] != 0], dtype=np.int64)
    bad = [m.geom(g).name for g in geom_ids if m.geom_type[g] not in (_BOX, _CAPSULE, _SPHERE)]
    if bad:
        raise ValueError(f"robot geoms {bad} in {path} are not box/capsule/sphere")
    geom_body = m.geom_bodyid[geom_ids].astype(np.int64)
    tj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, travelling_from)
    if tj < 0:
        raise ValueError(f"joint {travelling_from!r} not in {path}")
    root = m.jnt_bodyid[tj]
    travelling = np.array([_is_descendant(m, b, root) for b in geom_body])
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, ee_site)
    if sid < 0:
        raise ValueError(f"end-effector site {ee_site!r} not in {path}")
    return Robot(
        model=m,
        path=str(path),
        joint_names=tuple(joint_names),
        qpos_adr=np.array(adr, dtype=np.int64),
        lower=np.array(lo, dtype=np.float32),
        upper=np.array(hi, dtype=np.float32),
        geom_ids=geom_ids,
        geom_body=geom_body,
        travelling=travelling,
        ee_site=int(sid),
    )


def _is_descendant(m: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = m.body_parentid[body]
    return root == 0


# --------------------------------------------------------------------------- joint angles


def check_qpos(robot: Robot, q, name: str = "qpos", tol: float = 1e-5) -> np.ndarray:
    """Validates joint angles (..., J) in radians; returns them as float32."""
    q = np.asarray(q)
    if q.ndim == 0 or q.shape[-1] != robot.num_joints:
        raise ValueError(
            f"{name} must have shape (..., {robot.num_joints}) for joints "
            f"{robot.joint_names}; got {q.shape}"
        )
    if not np.issubdtype(q.dtype, np.floating):
        raise ValueError(f"{name} must be floating point radians; got dtype {q.dtype}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{name} contains NaN or infinite joint angles")
    below, above = q < robot.lower - tol, q > robot.upper + tol
    if below.any() or above.any():
        j = int(np.argwhere(below | above)[0][-1])
        raise ValueError(
            f"{name}: joint {robot.joint_names[j]!r} outside its limits "
            f"[{robot.lower[j]:.4f}, {robot.upper[j]:.4f}] rad"
        )
    return q.astype(np.float32)


def sample_qpos(robot: Robot, n: int, seed: int | np.random.Generator = 0) -> np.ndarray:
    """Uniform random joint angles within the limits, (n, J) float32 radians."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    u = rng.random((n, robot.num_joints))
    return (robot.lower + u * (robot.upper - robot.lower)).astype(np.float32)


def full_qpos(robot: Robot, q) -> np.ndarray:
    """Moved-joint angles (..., J) -> MuJoCo's full qpos (..., nq); others at qpos0."""
    q = np.asarray(q, dtype=np.float64)
    out = np.broadcast_to(robot.model.qpos0, q.shape[:-1] + (robot.model.nq,)).copy()
    out[..., robot.qpos_adr] = q
    return out


def forward(robot: Robot, q, data: mujoco.MjData | None = None) -> mujoco.MjData:
    """Poses the robot (one pose) with MuJoCo's kinematics."""
    d = data if data is not None else mujoco.MjData(robot.model)
    d.qpos[:] = full_qpos(robot, q)
    mujoco.mj_kinematics(robot.model, d)
    mujoco.mj_camlight(robot.model, d)  # camera poses too (cam_xpos / cam_xmat)
    return d


def ee_position(robot: Robot, q) -> np.ndarray:
    """End-effector site position(s) (..., 3) in metres for joint angles (..., J)."""
    q = np.asarray(q)
    flat = q.reshape(-1, robot.num_joints)
    d = mujoco.MjData(robot.model)
    out = np.stack([forward(robot, qi, d).site_xpos[robot.ee_site].copy() for qi in flat])
    return out.reshape(q.shape[:-1] + (3,)).astype(np.float32)


# --------------------------------------------------------------------------- exact geometry


def _primitive_mesh(gtype: int, size: np.ndarray):
    import trimesh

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
    import trimesh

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


def _quat_mat(q) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, np.float64))
    return m.reshape(3, 3)


def _axis_angle(axis, angle):
    """Rotation matrix about a unit axis (Rodrigues), differentiable in angle."""
    x, y, z = axis
    K = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], jnp.float32)
    return jnp.eye(3) + jnp.sin(angle) * K + (1.0 - jnp.cos(angle)) * (K @ K)


def make_chain_fk(robot: Robot):
    """Returns fk(q f32[J]) -> (geom pos (G, 3), geom rot (G, 3, 3), ee site pos (3,)).
    Supports the bodies of a tree with at most one hinge joint each (the arm's case)."""
    m = robot.model
    adr_to_index = {int(a): i for i, a in enumerate(robot.qpos_adr)}
    bodies = []  # (body, parent, pos, rot, joint: (axis, anchor, index or None, qpos0) or None)
    for b in range(1, m.nbody):
        jnts = [j for j in range(m.njnt) if m.jnt_bodyid[j] == b]
        if len(jnts) > 1 or any(m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE for j in jnts):
            raise ValueError(f"body {m.body(b).name!r}: the chain FK handles one hinge per body")
        joint = None
        if jnts:
            j = jnts[0]
            a = int(m.jnt_qposadr[j])
            joint = (
                tuple(m.jnt_axis[j]),
                m.jnt_pos[j].astype(np.float32),
                adr_to_index.get(a),
                float(m.qpos0[a]),
            )
        bodies.append(
            (
                b,
                int(m.body_parentid[b]),
                m.body_pos[b].astype(np.float32),
                _quat_mat(m.body_quat[b]).astype(np.float32),
                joint,
            )
        )
    g = robot.geom_ids
    g_body = m.geom_bodyid[g]
    g_pos = jnp.asarray(m.geom_pos[g], jnp.float32)
    g_rot = jnp.asarray(np.stack([_quat_mat(m.geom_quat[i]) for i in g]), jnp.float32)
    s_body = int(m.site_bodyid[robot.ee_site])
    s_pos = jnp.asarray(m.site_pos[robot.ee_site], jnp.float32)

    def fk(q):
        pos = {0: jnp.zeros(3)}
        rot = {0: jnp.eye(3)}
        for b, p, bpos, brot, joint in bodies:
            P = pos[p] + rot[p] @ bpos
            R = rot[p] @ brot
            if joint is not None:
                axis, anchor, idx, q0 = joint
                angle = q[idx] if idx is not None else q0
                Rj = _axis_angle(axis, angle)
                P = P + R @ (anchor - Rj @ anchor)  # rotate about the joint's anchor
                R = R @ Rj
            pos[b], rot[b] = P, R
        GP = jnp.stack([pos[int(b)] for b in g_body])
        GR = jnp.stack([rot[int(b)] for b in g_body])
        geom_pos = GP + jnp.einsum("gij,gj->gi", GR, g_pos)
        geom_rot = jnp.einsum("gij,gjk->gik", GR, g_rot)
        return geom_pos, geom_rot, pos[s_body] + rot[s_body] @ s_pos

    return fk


def make_geom_poser(robot: Robot, backend: str = "auto"):
    """Returns pose(q f32[J]) -> (pos (G,3), rot (G,3,3)) of the robot geoms, pure JAX.
    "chain": the hinge chain above (a few 3x3 products per body: fast, and quick to compile
    under grad/scan, which the planners need); "mjx": MJX's kinematics (any joint tree);
    "auto": the chain where the robot allows it."""
    if backend not in ("auto", "chain", "mjx"):
        raise ValueError(f"backend must be 'auto', 'chain' or 'mjx'; got {backend!r}")
    if backend in ("auto", "chain"):
        try:
            fk = make_chain_fk(robot)
            return lambda q: fk(q)[:2]
        except ValueError:
            if backend == "chain":
                raise
    mx = mjx.put_model(robot.model)
    qpos0 = jnp.asarray(robot.model.qpos0, jnp.float32)
    adr = jnp.asarray(robot.qpos_adr)
    gid = jnp.asarray(robot.geom_ids)

    def pose(q):
        d = mjx.make_data(mx).replace(qpos=qpos0.at[adr].set(q))
        d = mjx.kinematics(mx, d)
        return d.geom_xpos[gid], d.geom_xmat[gid]

    return pose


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
