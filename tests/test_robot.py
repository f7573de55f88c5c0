"""The robot's exact geometry in JAX against MuJoCo itself: the hinge-chain and MJX geom
posers against mj_kinematics, and the exact SDF against mj_geomDistance."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsm_jax.robot.description import (
    forward,
    load_robot,
    make_geom_poser,
    make_gt_sdf,
    mujoco_sphere_distance,
    sample_qpos,
)


@pytest.fixture(scope="module", params=["widowx200", "widowx200_extended"])
def robot(request):
    return load_robot(request.param)


@pytest.mark.parametrize("backend", ["chain", "mjx"])
def test_geom_poses_match_mujoco(robot, backend):
    pose = jax.jit(make_geom_poser(robot, backend))
    for q in sample_qpos(robot, 6, seed=2):
        d = forward(robot, q)
        pos, rot = pose(jnp.asarray(q))
        g = robot.geom_ids
        np.testing.assert_allclose(pos, d.geom_xpos[g], atol=2e-6)
        np.testing.assert_allclose(np.asarray(rot).reshape(len(g), 9), d.geom_xmat[g], atol=2e-6)


def test_exact_sdf_matches_mujoco_distance(robot):
    """Outside the body the SDF is the distance to the nearest geom: a probe sphere of radius r
    at x is sdf(x) - r away from the robot by MuJoCo's own mj_geomDistance."""
    sdf = jax.jit(jax.vmap(make_gt_sdf(robot), in_axes=(0, None)))
    rng = np.random.default_rng(0)
    r = 0.005
    for q in sample_qpos(robot, 2, seed=5):
        x = rng.uniform([-0.4, -0.4, 0.0], [0.4, 0.4, 0.6], (400, 3)).astype(np.float32)
        d = np.asarray(sdf(x, jnp.asarray(q)))
        near = np.argsort(np.abs(d))[:12]  # the hard cases: within centimetres of the body
        near = near[d[near] > r + 1e-3]
        assert len(near) >= 5
        mj = np.array([mujoco_sphere_distance(robot, q, x[i], r) for i in near])
        np.testing.assert_allclose(d[near] - r, mj, atol=5e-5)


def test_unknown_poser_backend_is_a_clear_error(robot):
    with pytest.raises(ValueError, match="backend"):
        make_geom_poser(robot, "warp")
