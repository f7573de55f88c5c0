"""Exact robot geometry for the planners' oracle runs.

The exact SDF is `robot.make_gt_sdf` (on the hinge chain's forward kinematics, which the
planners run millions of times under grad); the end-effector oracle sits on the same chain.
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np

from vsm_jax.robot.description import Robot, ee_axis, make_chain_fk, make_gt_sdf

# The approach point lies this far in front of the end-effector site, along the direction it
# points (`ee_axis`; `targets.sample_targets` uses the same axis).
APPROACH_LENGTH = 0.05


def make_fast_gt_sdf(robot: Robot):
    """The exact SDF of the posed robot, sdf(x f32[3], q f32[J]) -> f32[]: `make_gt_sdf` on
    the hinge chain (kept under this name for the planners' callers)."""
    return make_gt_sdf(robot, backend="chain")


def make_exact_ee_fn(robot: Robot):
    """ee(q f32[J]) -> f32[3]: the end-effector site's exact position (the oracle head)."""
    fk = make_chain_fk(robot)
    return lambda q: fk(q)[2]


def make_exact_approach_fn(robot: Robot, length: float = APPROACH_LENGTH):
    """approach(q f32[J]) -> f32[3]: the point `length` metres in front of the end-effector
    site along the direction it points (`ee_axis`; exact, on the hinge chain): with the site,
    the direction in which the end effector touches."""
    m = robot.model
    fk = make_chain_fk(robot)
    body = int(m.site_bodyid[robot.ee_site])
    k = int(np.nonzero(robot.geom_body == body)[0][0])  # a geom on the site's body
    g = int(robot.geom_ids[k])
    geom_local = np.zeros(9)
    mujoco.mju_quat2Mat(geom_local, m.geom_quat[g])
    site_local = np.zeros(9)
    mujoco.mju_quat2Mat(site_local, m.site_quat[robot.ee_site])
    # body frame = geom frame @ geom_local^T; the site's pointing axis in the body frame:
    axis_in_geom = jnp.asarray(
        geom_local.reshape(3, 3).T @ site_local.reshape(3, 3) @ ee_axis(robot), jnp.float32
    )

    def approach(q):
        _, rot, site = fk(q)
        return site + length * (rot[k] @ axis_in_geom)

    return approach
