"""The shipped self-model loads and beats the nearest-neighbour baseline (issue 4)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vsm_jax
from vsm_jax.evaluation import metrics as metrics
from vsm_jax.robot.description import load_robot
from vsm_jax.training.checkpoint import PRETRAINED


@pytest.fixture(scope="module")
def params():
    return vsm_jax.load_pretrained()


def test_pretrained_loads_with_paper_architecture(params):
    from vsm_jax.core.model import num_params

    assert num_params(params) == 248_321
    cfg = json.loads((PRETRAINED / "widowx200" / "config.json").read_text())
    assert cfg["joint_names"] == ["waist", "shoulder", "elbow", "wrist_angle"]
    d = vsm_jax.query_sdf(params, jnp.array([0.0, 0.0, 0.03]), jnp.zeros(4))
    assert float(d) < 0  # inside the base


def test_pretrained_beats_nearest_neighbour_on_test_poses(params):
    robot = load_robot("widowx200")
    cfg = json.loads((PRETRAINED / "widowx200" / "config.json").read_text())
    dm = cfg["dataset_meta"]
    ds = metrics.poses_only_dataset(robot, dm["num_poses"], dm["seed"])
    res = metrics.evaluate_checkpoint(
        params,
        ds,
        robot,
        resolution=96,
        n_poses=3,
        n_samples=20_000,
        n_sdf_poses=2,
        min_component=0.01,
    )
    s = res["summary"]
    ours = s["ours"]["exact"]["mean"]
    nn = s["nearest"]["exact"]["mean"]
    assert ours < nn, (ours, nn)
    tr = s["sdf"]["travelling"]
    assert tr["surface_abs_sdf"] * 3 < tr["surface_abs_sdf_wrong_pose"]


def test_pretrained_gradients_are_finite_and_near_unit(params):
    robot = load_robot("widowx200")
    q = jnp.array([0.4, -0.3, 0.5, 0.2])
    x = jax.random.uniform(jax.random.PRNGKey(0), (64, 3), minval=-0.3, maxval=0.3) + jnp.array(
        [0, 0, 0.3]
    )
    g = jax.vmap(jax.grad(vsm_jax.query_sdf, argnums=1), in_axes=(None, 0, None))(params, x, q)
    n = np.linalg.norm(np.asarray(g), axis=1)
    assert np.all(np.isfinite(n)) and 0.7 < np.median(n) < 1.3  # a metric field: Eikonal holds
    del robot


def test_pretrained_carries_its_domain(params):
    """The shipped model's domain comes from its config.json (scene box) and its robot
    (joint limits), so check_query refuses what it was never trained on."""
    from vsm_jax.core.model import model_domain

    robot = load_robot("widowx200")
    cfg = json.loads((PRETRAINED / "widowx200" / "config.json").read_text())
    d = model_domain(params)
    np.testing.assert_array_equal(np.asarray(d["joint_lower"]), robot.lower)
    np.testing.assert_array_equal(np.asarray(d["joint_upper"]), robot.upper)
    np.testing.assert_allclose(np.asarray(d["box_min"]), cfg["scene_box"][0])
    np.testing.assert_allclose(np.asarray(d["box_max"]), cfg["scene_box"][1])
    x, q = np.array([0.1, 0.0, 0.3]), np.array([0.4, -0.3, 0.5, 0.2])
    vsm_jax.check_query(params, x, q)
    with pytest.raises(ValueError, match="degrees"):
        vsm_jax.check_query(params, x, np.degrees(q))
    with pytest.raises(ValueError, match="scene box"):
        vsm_jax.check_query(params, np.array([0.3, 0.0, -0.15]), q)
    # the domain does not change the field
    bare = {**params, "norm": {k: v for k, v in params["norm"].items() if k not in d}}
    assert float(vsm_jax.query_sdf(bare, x, q)) == float(vsm_jax.query_sdf(params, x, q))
