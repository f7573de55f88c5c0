"""Exact robot geometry for the planners' oracle runs, on a lean forward kinematics.

`make_gt_sdf` (robot.py) poses the geoms with MJX, general but ~30 us per pose on a CPU and
slow to compile under grad/scan; planning runs it millions of times. Here the same SDF and
end-effector position come from a hand-rolled hinge chain (a few 3x3 products per body),
checked against MuJoCo and `make_gt_sdf` in the tests.
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np

from vsm_jax.robot import Robot, primitive_sdf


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


def make_fast_gt_sdf(robot: Robot):
    """The exact SDF of the posed robot (min over primitives), sdf(x f32[3], q f32[J]) -> f32[],
    numerically the same as `make_gt_sdf(robot)`."""
    fk = make_chain_fk(robot)
    types = robot.model.geom_type[robot.geom_ids]
    sizes = jnp.asarray(robot.model.geom_size[robot.geom_ids], jnp.float32)
    groups = [(int(t), np.nonzero(types == t)[0]) for t in np.unique(types)]

    def sdf(x, q):
        pos, rot, _ = fk(q)
        parts = []
        for t, idx in groups:
            local = jnp.einsum("gji,gj->gi", rot[idx], x[None, :] - pos[idx])
            parts.append(primitive_sdf(t, sizes[idx], local))
        return jnp.min(jnp.concatenate(parts))

    return sdf


def make_exact_ee_fn(robot: Robot):
    """ee(q f32[J]) -> f32[3]: the end-effector site's exact position (the oracle head)."""
    fk = make_chain_fk(robot)
    return lambda q: fk(q)[2]
