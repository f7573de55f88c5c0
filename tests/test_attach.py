"""The attached-part recovery (vsm_jax.resilience.parts) against independent oracles: analytic capsule
distances, MuJoCo's link frames, and the extended-link MJCF's own stick (its exact SDF)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vsm_jax
from vsm_jax import resilience as D
from vsm_jax.core.model import kinematic_features, query_sdf
from vsm_jax.resilience import parts as A
from vsm_jax.robot import description as R
from vsm_jax.training import checkpoint as ckpt


@pytest.fixture(scope="module")
def robot():
    return D.scene_robot("widowx200")


@pytest.fixture(scope="module")
def model():
    return vsm_jax.load_pretrained()


@pytest.fixture(scope="module")
def head(model, robot):
    h, rep = A.train_frame_head(
        functools.partial(kinematic_features, model), robot, n=3000, n_test=200, steps=300
    )
    return h, rep


def test_capsule_sdf_is_the_analytic_distance():
    a = jnp.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    b = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]])
    r = jnp.array([0.1, 0.2])
    p = jnp.array(
        [
            [0.5, 0.3, 0.0],  # beside the first segment: 0.3 - 0.1
            [1.5, 0.0, 0.0],  # beyond its end: 0.5 - 0.1
            [0.5, 0.0, 0.0],  # on its axis: -0.1 (inside)
            [0.0, 1.5, 0.5],  # beside the second: 0.5 - 0.2
            [0.0, 0.5, 0.0],  # between both: min(0.5 - 0.1, 0.5 - 0.2)
        ]
    )
    want = np.array([0.2, 0.4, -0.1, 0.3, 0.3])
    np.testing.assert_allclose(np.asarray(A.capsules_sdf(a, b, r, p)), want, atol=1e-5)


def test_frame_head_matches_mujoco_link_frames(robot, model, head):
    h, rep = head
    q = R.sample_qpos(robot, 20, 123)
    k = jax.vmap(functools.partial(kinematic_features, model))(jnp.asarray(q))
    Rp, op = jax.vmap(functools.partial(A.head_frames, h))(k)
    d = None
    bodies = A.link_bodies(robot)
    assert [robot.body_name(b) for b in bodies][-1] == "wrist_link"
    for i, qi in enumerate(q):
        d = R.forward(robot, qi, d)
        for j, b in enumerate(bodies):
            np.testing.assert_allclose(np.asarray(op[i, j]), d.xpos[b], atol=4e-3)
            Rt = d.xmat[b].reshape(3, 3)
            ang = np.degrees(
                np.arccos(np.clip((np.trace(np.asarray(Rp[i, j]).T @ Rt) - 1) / 2, -1, 1))
            )
            assert ang < 3.0, (i, j, ang)
        assert np.allclose(np.asarray(Rp[i, 0]) @ np.asarray(Rp[i, 0]).T, np.eye(3), atol=1e-5)


def test_fit_part_finds_the_stick_of_the_extended_link(robot, model, head):
    """Observations of the stick-extended arm (exact geometry); the fitted part must be the
    MJCF's stick (capsule on the gripper, in wrist_link's frame) and the recovered model must
    match the extended body's exact SDF near it at poses it never saw."""
    h, _ = head
    scen = D.ExtendedLink()
    q = R.sample_qpos(robot, 24, 7)
    obs = D.observe(scen, q, n_points=512, n_off=512, method="exact", seed=3)
    tr, va, te = obs.take(np.arange(16)), obs.take(np.arange(16, 20)), obs.take(np.arange(20, 24))
    rep = A.fit_part(model, h, tr, va, A.PartConfig(max_capsules=2, steps=300))
    assert rep["part"] is not None and rep["link"] == 3, rep["candidates"]
    # The stick in wrist_link's frame: gripper_link sits 0.065 m along x, the stick runs from
    # x = 0.043 to 0.143 in the gripper's frame, radius 8 mm. A capsule may reach back into
    # the gripper (inside the body costs nothing), so only its far end and radius are pinned.
    # (Exact-geometry samples also cover gripper faces no camera sees, which the learned
    # model misses: a second capsule may take those.)
    a, b = np.asarray(rep["part"]["a"]), np.asarray(rep["part"]["b"])
    far = np.where((a[:, 0] > b[:, 0])[:, None], a, b)
    i = int(np.argmax(far[:, 0]))
    np.testing.assert_allclose(far[i], [0.208, 0.0, 0.0], atol=0.012)
    assert abs(float(rep["part"]["r"][i]) - 0.008) < 0.003, rep["radii_m"]
    recovered = A.with_part(model, rep["part"])
    ext = R.make_gt_sdf(scen.body(robot))
    dcfg = D.DetectConfig(points=512)
    before = D.summary_error(D.observation_errors(model, te, dcfg))
    after = D.summary_error(D.observation_errors(recovered, te, dcfg))
    assert after < 0.8 * before, (before, after)
    ext_robot = scen.body(robot)
    intact = R.make_gt_sdf(robot)
    g = ext_robot.model.geom("stick").id
    for i in range(len(te)):
        dd = R.forward(ext_robot, te.commands[i])
        a = jnp.asarray(te.commands[i])
        ends = [dd.geom_xpos[g] + s * dd.geom_xmat[g].reshape(3, 3)[:, 2] * 0.05 for s in (1, -1)]
        tip = max(ends, key=lambda e: float(intact(jnp.asarray(e, jnp.float32), a)))  # free end
        for off in ([0.0, 0.0, 0.03], [0.0, 0.0, 0.015], [0.02, 0.0, 0.0]):
            x = jnp.asarray(tip + np.asarray(off), jnp.float32)
            truth, got = float(ext(x, a)), float(query_sdf(recovered, x, a))
            assert abs(got - truth) < 3e-3, (i, off, got, truth)


def test_attached_params_roundtrip_and_fused_refuses(tmp_path, model, head):
    h, _ = head
    part = {
        "head": A.link_head(h, 3),
        "a": jnp.array([[0.1, 0.0, 0.0]]),
        "b": jnp.array([[0.2, 0.0, 0.0]]),
        "r": jnp.array([0.01]),
    }
    p = A.with_part(model, part)
    ckpt.export_model(p, tmp_path / "m")
    back = vsm_jax.load_checkpoint(tmp_path / "m")
    x = jnp.array([[0.3, 0.0, 0.3], [0.0, 0.1, 0.2]], jnp.float32)
    a = jnp.zeros(4)
    f = jax.vmap(query_sdf, in_axes=(None, 0, None))
    np.testing.assert_allclose(np.asarray(f(back, x, a)), np.asarray(f(p, x, a)), atol=1e-7)
    base = np.asarray(f(model, x, a))
    got = np.asarray(f(p, x, a))
    assert np.all(got <= base + 1e-7)  # a union can only add body
    assert A.with_part(p, None).keys() == model.keys()
    from vsm_jax.kernels import fused as fused

    with pytest.raises(NotImplementedError, match="attached part"):
        fused.fold(p, a[None])


def test_attach_bad_input_is_a_clear_error(robot, model, head):
    h, _ = head
    obs = D.observe(
        D.ExtendedLink(), R.sample_qpos(robot, 3, 1), n_points=64, n_off=64, method="exact"
    )
    blind = D.Observation(
        obs.commands, obs.actual, obs.points, obs.normals, None, None, obs.scene, obs.method
    )
    with pytest.raises(ValueError, match="free-space"):
        A.fit_part(model, h, blind, blind)
    with pytest.raises(ValueError, match="val_poses"):
        A.recover_with_part(model, h, obs, obs, val_poses=3)


def test_corrupt_attached_part_and_mismatched_frame_head_are_clear_errors(
    tmp_path, robot, model, head
):
    h, _ = head
    part = {
        "head": A.link_head(h, 3),
        "a": jnp.zeros((1, 3)),
        "b": jnp.ones((1, 3)),
        "r": jnp.ones(1),
    }
    bad = A.with_part(model, {k: v for k, v in part.items() if k != "r"})
    ckpt.export_model(bad, tmp_path / "m")
    with pytest.raises(ValueError, match="attached part lacks"):
        vsm_jax.load_checkpoint(tmp_path / "m")
    obs = D.observe(
        D.ExtendedLink(), R.sample_qpos(robot, 2, 1), n_points=64, n_off=64, method="exact"
    )
    wide = {**h, "w1": jnp.zeros((h["w1"].shape[0] + 1, h["w1"].shape[1]))}
    with pytest.raises(ValueError, match="kinematic features"):
        A.fit_part(model, wide, obs, obs)
