"""Chamfer-L1, baselines and per-link SDF metrics, against analytic cases and the exact SDF."""

from types import SimpleNamespace

import numpy as np
import pytest

from vsm_jax.evaluation import mesh as M
from vsm_jax.evaluation import metrics as Mt


@pytest.fixture(scope="module")
def robot():
    from vsm_jax.robot.description import load_robot

    return load_robot("widowx200")


def test_chamfer_self_and_shift():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-0.5, 0.5, (20000, 2)), np.zeros(20000)]
    assert Mt.chamfer_l1(plane, plane)["chamfer"] == 0.0
    # Shifted along the plane's normal, each point's nearest neighbour is its own copy
    # (any other point is sqrt(d² + s²) > d away): the Chamfer is exactly the shift.
    d = 0.0037
    c = Mt.chamfer_l1(plane + [0, 0, d], plane)
    assert c["accuracy"] == pytest.approx(d, rel=1e-9) and c["chamfer"] == pytest.approx(
        d, rel=1e-9
    )


def test_chamfer_errors():
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        Mt.chamfer_l1(np.zeros((5, 2)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="empty"):
        Mt.chamfer_l1(np.zeros((0, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="NaN"):
        Mt.chamfer_l1(np.full((2, 3), np.nan), np.zeros((5, 3)))


def test_travelling_chamfer_assigns_links():
    rng = np.random.default_rng(1)
    a = np.c_[rng.uniform(0, 0.1, (3000, 2)), np.zeros(3000)]  # a plane patch: shifts stay exact
    b = a + [1.0, 0, 0]
    gt, body = np.r_[a, b], np.r_[np.zeros(3000, int), np.ones(3000, int)]
    pred = np.r_[a, b + [0, 0, 0.002]]  # link 1 predicted 2 mm too high
    whole, trav = Mt.travelling_chamfer(pred, gt, body, [1])
    assert trav["chamfer"] > whole["chamfer"]
    assert trav["accuracy"] == pytest.approx(0.002, rel=1e-6)


def test_baselines_pick_right_pose():
    train_q = np.array([[0.0, 0.0], [1.0, 1.0], [-1.0, 0.5]], np.float32)
    assert Mt.nearest_pose(train_q, np.array([0.9, 1.2])) == 1
    assert Mt.nearest_pose(train_q, np.array([-0.8, 0.4])) == 2
    nn, rnd = Mt.baseline_indices(
        [10, 11, 12], train_q, np.array([[0.9, 1.2], [0.1, -0.1]]), seed=0
    )
    assert nn.tolist() == [11, 10]
    assert set(rnd.tolist()) <= {10, 11, 12}
    with pytest.raises(ValueError):
        Mt.nearest_pose(train_q, np.zeros(3))


def test_split_indices_maps_ids_to_rows():
    ds = SimpleNamespace(
        index=np.array([3, 5, 8, 9]), split={"train": [3, 8], "test": [9, 5]}, meta={}
    )
    assert Mt.split_indices(ds, "train").tolist() == [0, 2]
    assert Mt.split_indices(ds, "test").tolist() == [3, 1]
    with pytest.raises(ValueError, match="val"):
        Mt.split_indices(ds, "val")


def test_gt_sdf_through_mesh_pipeline(robot):
    from vsm_jax.robot.description import sample_qpos

    q = sample_qpos(robot, 1, 3)[0]
    m = M.extract_mesh(M.gt_field(robot, q), resolution=128, min_component=0.01, chunk=Mt._CHUNK)
    gt, body = Mt.sample_gt_surface(robot, q, 30000, seed=0)
    pred = Mt.mesh_samples(m, 30000, seed=0)
    whole, trav = Mt.travelling_chamfer(pred, gt, body, Mt.travelling_bodies(robot))
    assert whole["chamfer"] < 2e-3 and trav["chamfer"] < 2.5e-3
    assert np.all(gt[:, 2] >= Mt.FLOOR_Z)


def test_per_link_sdf_gt_and_wrong_pose(robot):
    from vsm_jax.robot.description import sample_qpos

    q, q_wrong = sample_qpos(robot, 2, 11)
    out = Mt.per_link_sdf(
        lambda a: M.gt_field(robot, a), robot, q, q_wrong, n_surface=4000, n_off=4000
    )
    tr = out["travelling"]
    assert tr["surface_abs_sdf"] < 1e-5 and tr["off_surface_abs_err"] < 1e-5
    assert tr["surface_abs_sdf_wrong_pose"] > 0.01 and tr["off_surface_abs_err_wrong_pose"] > 0.01
    assert {"forearm_link", "gripper_link"} <= set(out["links"])
    assert (
        out["links"]["forearm_link"]["travelling"] and not out["links"]["base_link"]["travelling"]
    )
