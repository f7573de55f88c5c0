"""A robot's kinematics: the Robot record, joint angles, and forward kinematics in MuJoCo
and in pure JAX.

Angles are radians, lengths metres, points in the robot base frame (the MJCF world frame,
whose origin is the base).
"""

from __future__ import annotations

import copy
import dataclasses
import functools

import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """A loaded robot scene. Hashable by identity so it can be a static jit argument.

    `model` is the observation scene: the robot's kinematic tree, the floor and the cameras
    (props and other world geometry removed); `spec` is the MjSpec it was compiled from, for
    variants (a probe, an attached part)."""

    model: mujoco.MjModel
    path: str  # the file it came from
    joint_names: tuple[str, ...]  # the moved joints, in the order of the joint vector
    qpos_adr: np.ndarray  # int (J,) address of each moved joint in MuJoCo's qpos
    lower: np.ndarray  # f32 (J,) radians (metres for a slide joint)
    upper: np.ndarray  # f32 (J,)
    geom_ids: np.ndarray  # int (G,) the robot's own geoms (its kinematic tree, visible ones)
    geom_body: np.ndarray  # int (G,) body of each robot geom
    travelling: np.ndarray  # bool (G,) geom belongs to the travelling links
    ee_site: int  # site id of the end effector
    spec: mujoco.MjSpec | None = None  # what `model` was compiled from
    root_body: int = 1  # body id of the robot's tree root
    travelling_body: int = 1  # body whose subtree is the travelling links
    scene_box: tuple | None = None  # core.box.SceneBox: what observations are clipped to
    floor_z: float = 0.0  # height of the floor (metres)
    camera_names: tuple[str, ...] = ()  # the fixed cameras of the rig, in model order
    source: dict = dataclasses.field(default_factory=dict)  # how it was loaded (meta.json)

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def body_name(self, body_id: int) -> str:
        return self.model.body(int(body_id)).name

    @property
    def ee_name(self) -> str:
        return self.model.site(self.ee_site).name

    @functools.cached_property
    def slide(self) -> np.ndarray:
        """bool (J,): the moved joint is a slide joint (its value in metres, not radians)."""
        m = self.model
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in self.joint_names]
        return np.array([m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE for j in ids], bool)

    @property
    def display_scale(self) -> np.ndarray:
        """f64 (J,): radians or metres to the units people read, degrees for a hinge and
        millimetres for a slide (the command line's and the viewer's numbers)."""
        return np.where(self.slide, 1000.0, 180.0 / np.pi)

    @property
    def display_units(self) -> tuple[str, ...]:
        """The unit of each joint's display value: "deg" or "mm"."""
        return tuple("mm" if s else "deg" for s in self.slide)

    def joint_text(self, joint: int | str, v, signed: bool = False) -> str:
        """A joint's value (radians, metres for a slide joint) for people: 30.0° or 12.0 mm
        (+30.0° with `signed`); `joint` is its index or name."""
        j = self.joint_names.index(joint) if isinstance(joint, str) else int(joint)
        s = f"{float(v) * self.display_scale[j]:{'+' if signed else ''}.1f}"
        return s + (" mm" if self.slide[j] else "°")

    @property
    def travelling_bodies(self) -> np.ndarray:
        """Body ids (sorted) of the travelling links that carry geoms."""
        return np.unique(self.geom_body[self.travelling])


def is_descendant(m: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = m.body_parentid[body]
    return root == 0


_is_descendant = is_descendant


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


def ee_axis(robot: Robot) -> np.ndarray:
    """The end effector's pointing direction as a unit axis of its site's frame (3,): the
    site axis most aligned with the last link, from the last moved joint that carries the
    site to the site (from the site body's parent where the site sits on that joint), in
    the home pose (zeros, clipped to the limits). +x where neither says (a site at the joint
    and the parent's origin); files rarely agree on which site axis points out of a gripper."""
    m = robot.model
    d = forward(robot, np.clip(np.zeros(robot.num_joints), robot.lower, robot.upper))
    s = robot.ee_site
    rot = d.site_xmat[s].reshape(3, 3)
    # the deepest moved joint on the site's own chain: a gripper's finger joints come after
    # the wrist in the file but do not carry the site (dm_control's manipulator)
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot.joint_names]
    chain = [j for j in ids if is_descendant(m, int(m.site_bodyid[s]), int(m.jnt_bodyid[j]))]
    last = chain[-1] if chain else ids[-1]
    axis = np.array([1.0, 0.0, 0.0])
    for origin in (d.xanchor[last], d.xpos[m.body_parentid[m.site_bodyid[s]]]):
        v = rot.T @ (d.site_xpos[s] - origin)
        if np.linalg.norm(v) > 0.01:
            i = int(np.argmax(np.abs(v)))
            axis = np.zeros(3)
            axis[i] = np.sign(v[i])
            break
    return axis


# --------------------------------------------------------------------------- kinematics in JAX


def _quat_mat(q) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, np.float64))
    return m.reshape(3, 3)


def _axis_angle(axis, angle):
    """Rotation matrix about a unit axis (Rodrigues), differentiable in angle."""
    x, y, z = axis
    K = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], jnp.float32)
    return jnp.eye(3) + jnp.sin(angle) * K + (1.0 - jnp.cos(angle)) * (K @ K)


def _needed_bodies(m: mujoco.MjModel, leaves) -> list[int]:
    """The bodies on the paths from the world to `leaves`, parents first."""
    need = set()
    for b in leaves:
        b = int(b)
        while b > 0 and b not in need:
            need.add(b)
            b = int(m.body_parentid[b])
    return sorted(need)  # MuJoCo numbers parents before children


def make_chain_fk(robot: Robot):
    """Returns fk(q f32[J]) -> (geom pos (G, 3), geom rot (G, 3, 3), ee site pos (3,)), MuJoCo's
    kinematics written out for trees of hinge and slide joints (any number per body; joints
    not moved stay at qpos0). A few 3x3 products per body: fast, and quick to compile under
    grad and scan, which the planners need. Ball and free joints raise ValueError."""
    m = robot.model
    adr_to_index = {int(a): i for i, a in enumerate(robot.qpos_adr)}
    hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
    s_body = int(m.site_bodyid[robot.ee_site])
    bodies = []  # (body, parent, pos, rot, joints: [(type, axis, anchor, index or None, qpos0)])
    for b in _needed_bodies(m, list(m.geom_bodyid[robot.geom_ids]) + [s_body]):
        joints = []
        for j in range(m.jnt_bodyid.shape[0]):
            if m.jnt_bodyid[j] != b:
                continue
            if m.jnt_type[j] not in (hinge, slide):
                raise ValueError(
                    f"body {m.body(b).name!r}: the chain FK handles hinge and slide joints only"
                )
            a = int(m.jnt_qposadr[j])
            joints.append(
                (
                    int(m.jnt_type[j]),
                    tuple(float(v) for v in m.jnt_axis[j]),
                    m.jnt_pos[j].astype(np.float32),
                    adr_to_index.get(a),
                    float(m.qpos0[a]),
                )
            )
        bodies.append(
            (
                b,
                int(m.body_parentid[b]),
                m.body_pos[b].astype(np.float32),
                _quat_mat(m.body_quat[b]).astype(np.float32),
                joints,
            )
        )
    g = robot.geom_ids
    g_body = m.geom_bodyid[g]
    g_pos = jnp.asarray(m.geom_pos[g], jnp.float32)
    g_rot = jnp.asarray(np.stack([_quat_mat(m.geom_quat[i]) for i in g]), jnp.float32)
    s_pos = jnp.asarray(m.site_pos[robot.ee_site], jnp.float32)

    def fk(q):
        pos = {0: jnp.zeros(3)}
        rot = {0: jnp.eye(3)}
        for b, p, bpos, brot, joints in bodies:
            P = pos[p] + rot[p] @ bpos
            R = rot[p] @ brot
            for jtype, axis, anchor, idx, q0 in joints:
                if idx is None:  # held at qpos0: no displacement
                    continue
                delta = q[idx] - q0  # MuJoCo measures joint displacement from qpos0
                if jtype == slide:
                    P = P + R @ (jnp.asarray(axis, jnp.float32) * delta)
                else:
                    Rj = _axis_angle(axis, delta)
                    P = P + R @ (anchor - Rj @ anchor)  # rotate about the joint's anchor
                    R = R @ Rj
            pos[b], rot[b] = P, R
        GP = jnp.stack([pos[int(b)] for b in g_body])
        GR = jnp.stack([rot[int(b)] for b in g_body])
        geom_pos = GP + jnp.einsum("gij,gj->gi", GR, g_pos)
        geom_rot = jnp.einsum("gij,gjk->gik", GR, g_rot)
        return geom_pos, geom_rot, pos[s_body] + rot[s_body] @ s_pos

    return fk


def kinematic_copy(model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of the model for kinematics and ray casting only: contacts switched off, so
    MJX's put_model and put_data accept geom pairs it cannot collide (a cylinder against a
    mesh, say)."""
    m = copy.copy(model)
    m.geom_contype[:] = 0
    m.geom_conaffinity[:] = 0
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    return m


def put_kinematic_model(model: mujoco.MjModel):
    """The contact-free `kinematic_copy` of the model on the device."""
    return mjx.put_model(kinematic_copy(model))


def make_geom_poser(robot: Robot, backend: str = "auto"):
    """Returns pose(q f32[J]) -> (pos (G,3), rot (G,3,3)) of the robot geoms, pure JAX.
    "chain": `make_chain_fk` (hinge and slide joints); "mjx": MJX's kinematics (any joint
    tree); "auto": the chain where the robot allows it."""
    if backend not in ("auto", "chain", "mjx"):
        raise ValueError(f"backend must be 'auto', 'chain' or 'mjx'; got {backend!r}")
    if backend in ("auto", "chain"):
        try:
            fk = make_chain_fk(robot)
            return lambda q: fk(q)[:2]
        except ValueError:
            if backend == "chain":
                raise
    mx = put_kinematic_model(robot.model)
    qpos0 = jnp.asarray(robot.model.qpos0, jnp.float32)
    adr = jnp.asarray(robot.qpos_adr)
    gid = jnp.asarray(robot.geom_ids)

    def pose(q):
        d = mjx.make_data(mx).replace(qpos=qpos0.at[adr].set(q))
        d = mjx.kinematics(mx, d)
        return d.geom_xpos[gid], d.geom_xmat[gid]

    return pose
