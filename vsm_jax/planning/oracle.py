"""Exact robot geometry for the planners' oracle runs.

The exact SDF is `robot.make_gt_sdf` (on the hinge chain's forward kinematics, which the
planners run millions of times under grad); the end-effector oracle sits on the same chain.
"""

from __future__ import annotations

from vsm_jax.robot.description import Robot, make_chain_fk, make_gt_sdf


def make_fast_gt_sdf(robot: Robot):
    """The exact SDF of the posed robot, sdf(x f32[3], q f32[J]) -> f32[]: `make_gt_sdf` on
    the hinge chain (kept under this name for the planners' callers)."""
    return make_gt_sdf(robot, backend="chain")


def make_exact_ee_fn(robot: Robot):
    """ee(q f32[J]) -> f32[3]: the end-effector site's exact position (the oracle head)."""
    fk = make_chain_fk(robot)
    return lambda q: fk(q)[2]
