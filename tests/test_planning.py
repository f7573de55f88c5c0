"""Planning: gradients, projection, Task 1 on the exact SDF, the collision checker against
MuJoCo, RRT* on a small scene, the end-effector head and bad targets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsm_jax import planning as pl
from vsm_jax.robot.description import (
    ee_position,
    forward,
    gt_sdf_numpy,
    load_robot,
    mujoco_sphere_distance,
    sample_qpos,
)

try:  # jax >= 0.10: a config context manager at the top level
    from jax import enable_x64 as _enable_x64

    def enable_x64():
        return _enable_x64(True)
except ImportError:  # older jax
    from jax.experimental import enable_x64

TOL_TOUCH = 0.005  # metres: what counts as touching
TOL_FD = 1e-5  # relative: autodiff vs central differences in float64


@pytest.fixture(scope="module")
def robot():
    return load_robot("widowx200")


@pytest.fixture(scope="module")
def sdf(robot):
    return pl.make_fast_gt_sdf(robot)


def test_fast_oracle_matches_mjx_sdf_and_mujoco_fk(robot, sdf):
    q = sample_qpos(robot, 16, seed=1)
    x = (
        np.random.default_rng(0)
        .uniform([-0.4, -0.4, 0.0], [0.4, 0.4, 0.6], (64, 3))
        .astype(np.float32)
    )
    fast = jax.jit(jax.vmap(sdf, in_axes=(0, None)))
    for qi in q[:4]:  # gt_sdf_numpy: robot.py's MJX-posed exact SDF
        np.testing.assert_allclose(fast(x, qi), gt_sdf_numpy(robot, x, qi), atol=1e-5)
    ee = jax.vmap(pl.make_exact_ee_fn(robot))(jnp.asarray(q))
    np.testing.assert_allclose(ee, ee_position(robot, q), atol=1e-5)


def _fd_check(f, q, h=1e-6):
    """f: q -> (K,) objectives; one compiled Jacobian and one compiled batch of 2J values."""
    jac = np.asarray(jax.jit(jax.jacrev(f))(q))
    steps = h * np.eye(len(q))
    vals = np.asarray(jax.jit(jax.vmap(f))(jnp.concatenate([q + steps, q - steps])))
    fd = ((vals[: len(q)] - vals[len(q) :]) / (2 * h)).T
    np.testing.assert_allclose(jac, fd, rtol=TOL_FD, atol=1e-8)
    assert np.all(np.isfinite(jac))


def test_objective_gradients_match_finite_differences(robot):
    """The point objectives, and the contact objectives whose sphere samples are held fixed
    under the derivative: by Danskin's theorem that is the derivative of the whole minimum,
    which the central differences (samples moving with q) see."""
    from vsm_jax.planning import contact

    with enable_x64():
        sdf64 = pl.make_fast_gt_sdf(robot)
        ee64 = pl.make_exact_ee_fn(robot)
        q = jnp.asarray([0.3, 0.2, -0.4, 0.5], jnp.float64)
        target = (jnp.asarray([0.25, 0.1, 0.25], jnp.float64), jnp.asarray(0.02, jnp.float64))
        gap = contact.sphere_gap(sdf64, cap_points=6)
        appr64 = pl.oracle.make_exact_approach_fn(robot)
        objs = (
            pl.metric_objective(sdf64),
            pl.ee_objective(sdf64, ee64),
            contact.contact_objective(gap),
            contact.ee_contact_objective(gap, ee64, appr64),
        )
        _fd_check(lambda q: jnp.stack([o(q, target) for o in objs]), q)
        # Safe math: the end-effector term stays finite with the tip exactly at the centre.
        at_tip = (ee64(q), jnp.asarray(0.0, jnp.float64))
        assert np.all(np.isfinite(jax.grad(lambda q: pl.ee_objective(sdf64, ee64)(q, at_tip))(q)))


def test_projection_keeps_joints_in_limits(robot):
    q = jnp.asarray(np.random.default_rng(0).normal(0, 5, (256, 4)), jnp.float32)
    p = pl.project(q, robot.lower, robot.upper)
    assert np.all(p >= robot.lower) and np.all(p <= robot.upper)


@pytest.fixture(scope="module")
def touch_any(robot, sdf):
    solve = jax.jit(
        pl.make_touch_solver(
            pl.metric_objective(sdf),
            robot.lower,
            robot.upper,
            num_inits=64,
            iters=150,
            gap_fn=pl.body_gap(sdf),
            init_qpos=pl.home_qpos(robot),
        )
    )
    centres, _ = pl.sample_targets(robot, 3, seed=5)
    return [(c, solve(jax.random.PRNGKey(i), (c, pl.SPHERE_RADIUS))) for i, c in enumerate(centres)]


def test_task1_reaches_sphere_on_exact_sdf(robot, touch_any):
    for c, sol in touch_any:
        assert np.all(np.asarray(sol.candidates) >= robot.lower) and np.all(
            np.asarray(sol.candidates) <= robot.upper
        )
        true = mujoco_sphere_distance(robot, np.asarray(sol.qpos), c, pl.SPHERE_RADIUS)
        assert abs(true) < TOL_TOUCH, (c, true)
        assert abs(float(sol.predicted_distance) - true) < 1e-3


@pytest.fixture(scope="module")
def checker(robot, sdf):
    cube = pl.Cube()
    chk = pl.SdfCollisionChecker(
        sdf,
        pl.cube_surface_points(cube),
        tau=0.012,
        lever=pl.lever_arms(robot, n=512),
        coarse_points=pl.cube_surface_points(cube, 3),
    )
    return cube, chk


def test_collision_checker_agrees_with_mujoco_on_clear_cases(robot, checker):
    cube, chk = checker
    q = sample_qpos(robot, 192, seed=3)
    true = np.array([pl.mujoco_box_distance(robot, qi, cube) for qi in q])
    free = chk.clearance(q) >= chk.state_threshold
    clear_free, clear_hit = true > 0.03, true < -0.01
    assert clear_free.sum() > 20 and clear_hit.sum() > 5
    assert np.all(free[clear_free]) and not np.any(free[clear_hit])
    # The single-state check (two-level bound first) decides as the full point set does.
    assert [chk.state_valid(qi) for qi in q[:48]] == list(free[:48])


def test_lever_arms_bound_body_speed(robot):
    """No geom centre moves faster than sum_j r_j |dq_j| (finite differences in MuJoCo)."""
    lever = pl.lever_arms(robot, n=512)
    q = sample_qpos(robot, 64, seed=4).astype(np.float64)
    dq = np.random.default_rng(4).normal(0, 1e-3, q.shape)
    for a, d in zip(q, dq):
        moved = (
            forward(robot, a + d).geom_xpos[robot.geom_ids]
            - forward(robot, a).geom_xpos[robot.geom_ids]
        )
        assert np.linalg.norm(moved, axis=-1).max() <= np.sum(lever * np.abs(d)) + 1e-9


def test_edge_check_is_conservative(robot, checker):
    """Edges the conservative-advancement check accepts are collision-free in a fine MuJoCo
    replay; a straight edge through the cube is rejected."""
    cube, chk = checker
    rng = np.random.default_rng(5)
    q = sample_qpos(robot, 256, rng)
    q = q[chk.clearance(q) >= chk.state_threshold][:40]
    ends = np.clip(q + rng.normal(0, 0.7, q.shape), robot.lower, robot.upper).astype(np.float32)
    ok = [chk.motion_valid(a, b) for a, b in zip(q, ends)]
    assert 5 < sum(ok) < len(ok)
    for a, b, v in zip(q, ends, ok):
        if v:
            assert pl.verify_trajectory(robot, [a, b], cube, max_step=0.02)["collision_free"]
    home = pl.home_qpos(robot)
    assert not chk.motion_valid(home, np.array([0.518, -1.482, -0.071, -0.629], np.float32))


def test_select_goals_prefers_clear_touching_candidates():
    cand = np.array([[0, 0], [1, 1], [1.05, 1], [2, 2], [3, 3]], np.float32)
    obj = np.array([0.0, 1e-7, 1e-7, 1.0, 2e-7])
    clear = np.array([0.0, 0.05, 0.06, 0.2, 0.03])  # the best objective collides
    goals = pl.select_goals(cand, obj, clear, threshold=0.01, min_sep=0.1)
    np.testing.assert_array_equal(goals, cand[[2, 4]])  # by clearance, near-duplicate dropped
    by_obj = pl.select_goals(cand, obj, clear, threshold=0.01, max_goals=1, order="objective")
    np.testing.assert_array_equal(by_obj, cand[[1]])
    assert len(pl.select_goals(cand, obj, clear, threshold=1.0)) == 0


def test_rrt_finds_collision_free_path_around_cube(robot, checker):
    cube, chk = checker
    home = pl.home_qpos(robot)
    goal = np.array([0.518, -1.482, -0.071, -0.629], np.float32)  # the straight edge hits the cube
    assert not pl.verify_trajectory(robot, [home, goal], cube)["collision_free"]
    plan = pl.plan_rrt(chk, robot.lower, robot.upper, home, goal, time_limit=4.0, seed=0)
    assert plan["solved"] and not plan["direct"] and plan["planner"] in ("RRTstar", "RRTConnect")
    path = plan["path"]
    np.testing.assert_allclose(path[0], home, atol=1e-6)
    np.testing.assert_allclose(path[-1], goal, atol=1e-6)
    assert pl.verify_trajectory(robot, path, cube)["collision_free"]
    # A free straight edge is taken as is.
    near = home + np.array([0.2, 0.1, 0.0, 0.0], np.float32)
    direct = pl.plan_rrt(chk, robot.lower, robot.upper, home, near, time_limit=1.0)
    assert direct["direct"] and direct["planner"] == "straight edge" and len(direct["path"]) == 2


def test_ee_head_trains_and_round_trips(robot, tmp_path):
    fk = pl.make_chain_fk(robot)
    # A stand-in for the frozen kinematic features: the link poses (informative, smooth).
    feats = jax.jit(lambda q: jnp.concatenate([fk(q)[0].ravel(), fk(q)[1].ravel()]))
    q, ee = pl.ee_dataset(robot, 1200, seed=0)  # the oracle: MuJoCo's end effector
    head, info = pl.train_head(feats, q[:1000], ee[:1000], steps=100)
    err = pl.head_errors(head, feats, q[1000:], ee[1000:]).mean()
    tanh, _ = pl.train_head(pl.raw_features, q[:1000], ee[:1000], steps=100, activation="tanh")
    err_t = pl.head_errors(tanh, pl.raw_features, q[1000:], ee[1000:]).mean()
    assert err < 0.01 and err < err_t, (err, err_t)
    assert info["train_error_m"] < 0.01 and head["activation"] == "sin"
    # The end effector of a serial arm is a trigonometric polynomial of the joint angles: a
    # sine hidden layer on the raw angles fits it to well under a millimetre.
    scratch, _ = pl.train_head(pl.raw_features, q[:1000], ee[:1000], steps=100)
    assert pl.head_errors(scratch, pl.raw_features, q[1000:], ee[1000:]).mean() < 0.002
    pl.save_head(tmp_path, head, {"features": "test"})
    pl.save_head(tmp_path, scratch, {"features": "raw"}, name="ee_head_scratch")
    back, meta = pl.load_head(tmp_path)
    assert meta["features"] == "test" and meta["in_dim"] == head["w1"].shape[0]
    assert (
        back["activation"] == "sin" and pl.load_head(tmp_path, "ee_head_scratch")[1]["in_dim"] == 4
    )
    x = jnp.asarray(q[:4])
    np.testing.assert_allclose(
        jax.vmap(pl.head_ee_fn(back, feats))(x), jax.vmap(pl.head_ee_fn(head, feats))(x), atol=1e-6
    )
    assert pl.plot_generalisation(
        tmp_path / "g.png", q[:1000], q[1000:], {"test": np.full(200, err)}
    ).is_file()


def test_scratch_network_baseline_learns_the_end_effector(robot):
    """The paper's Task 2 baseline (kinematic net + head trained jointly from scratch) learns
    MuJoCo's end effector on held-out poses far better than the training set's mean; its
    kinematic branch trains with the head (it moves from its initialisation)."""
    q, ee = pl.ee_dataset(robot, 1200, seed=1)
    f, head, info = pl.ee_head.train_scratch_network(
        q[:1000], ee[:1000], kin_omega0=3.0, steps=300, batch=256, lr=1e-3
    )
    err = pl.head_errors(head, f, q[1000:], ee[1000:]).mean()
    mean_err = np.linalg.norm(ee[1000:] - ee[:1000].mean(0), axis=-1).mean()
    assert err < 0.25 * mean_err, (err, mean_err)
    assert info["adam_steps"] == 300 and f(jnp.asarray(q[0])).shape == (128,)
    assert info["kin_rel_change"] > 0.08  # the branch trained (one Adam step moves it ~0.02)


@pytest.mark.parametrize("activation", ["sin", "tanh"])
def test_ee_head_gradient_matches_finite_differences(robot, activation):
    """The planners descend through the head: its Jacobian in q against central differences
    (float64), for both hidden activations."""
    with enable_x64():
        head = pl.ee_head.init_head(jax.random.PRNGKey(3), 4, 64, activation, omega=2.0)
        head = {
            k: (jnp.asarray(v, jnp.float64) if k != "activation" else v) for k, v in head.items()
        }
        f = pl.head_ee_fn(head, pl.raw_features)
        q = jnp.asarray(sample_qpos(robot, 1, seed=4)[0], jnp.float64)
        jac = np.asarray(jax.jacrev(f)(q))
        h = 1e-6
        fd = np.stack([(f(q + h * e) - f(q - h * e)) / (2 * h) for e in jnp.eye(4)], axis=1)
        np.testing.assert_allclose(jac, fd, rtol=TOL_FD, atol=1e-9)


def test_old_tanh_head_files_still_load(tmp_path):
    """Heads saved before `activation`/`omega` existed (tanh, omega 1) load and evaluate as the
    formula they were trained with."""
    rng = np.random.default_rng(0)
    w = {
        k: rng.normal(size=s).astype(np.float32)
        for k, s in [
            ("w1", (4, 8)),
            ("b1", (8,)),
            ("w2", (8, 3)),
            ("b2", (3,)),
            ("x_mean", (4,)),
            ("x_std", (4,)),
            ("y_mean", (3,)),
            ("y_std", (3,)),
        ]
    }
    w["x_std"], w["y_std"] = np.abs(w["x_std"]) + 0.5, np.abs(w["y_std"]) + 0.5
    np.savez(tmp_path / "ee_head.npz", **w)
    head, _ = pl.load_head(tmp_path)
    k = rng.normal(size=4).astype(np.float32)
    want = np.tanh(((k - w["x_mean"]) / w["x_std"]) @ w["w1"] + w["b1"]) @ w["w2"] + w["b2"]
    np.testing.assert_allclose(
        pl.apply_head(head, jnp.asarray(k)), want * w["y_std"] + w["y_mean"], rtol=1e-5
    )


@pytest.mark.parametrize(
    "centre, match",
    [
        ([np.nan, 0.0, 0.2], "NaN"),
        ([3.0, 0.0, 0.3], "unreachable"),
        ("base", "inside the robot"),
        ([0.1, 0.2], "shape"),
    ],
)
def test_bad_targets_raise(robot, centre, match):
    if centre == "base":  # the centre of the fixed base's first geom
        centre = forward(robot, np.zeros(robot.num_joints)).geom_xpos[robot.geom_ids[0]].copy()
    with pytest.raises(ValueError, match=match):
        pl.check_target(robot, centre)


def test_good_target_passes(robot):
    c = pl.sample_targets(robot, 1, seed=2)[0][0]
    np.testing.assert_allclose(pl.check_target(robot, c), c)


def test_home_is_clear_of_cube(robot):
    assert pl.mujoco_box_distance(robot, pl.home_qpos(robot), pl.Cube()) > 0.05


def test_shipped_ee_heads_against_mujoco(robot):
    """The heads shipped beside the pretrained model, on fresh random poses, against MuJoCo's
    end effector: the one on the frozen K(a) within 2.5 cm mean (measured 1.49 cm), the
    from-scratch sine head on raw angles within 1 mm (measured 0.002 cm)."""
    import functools
    from pathlib import Path

    import vsm_jax
    from vsm_jax.core.model import kinematic_features

    d = Path(vsm_jax.__file__).resolve().parents[1] / "assets" / "pretrained" / "widowx200"
    if not (d / "ee_head.npz").is_file():
        pytest.skip("no shipped end-effector head")
    feats = functools.partial(kinematic_features, vsm_jax.load_pretrained())
    head, meta = pl.load_head(d)
    scratch, _ = pl.load_head(d, "ee_head_scratch")
    assert meta["in_dim"] == 128 and meta["hidden"] == 64 and head["w2"].shape == (64, 3)
    q, ee = pl.ee_dataset(robot, 300, seed=12345)
    assert pl.head_errors(head, feats, q, ee).mean() < 0.025
    assert pl.head_errors(scratch, pl.raw_features, q, ee).mean() < 0.001


def test_scratch_head_reuse_checks_its_training_before_any_work(robot, tmp_path):
    """--scratch-from: a from-scratch head trained on the same poses and budget is reused
    as it is; one trained otherwise is refused (before the K head trains) with the reason."""
    from vsm_jax.planning.tasks import train_ee_heads

    fk = pl.make_chain_fk(robot)
    feats = jax.jit(lambda q: fk(q)[0].ravel())
    kw = dict(activation="sin", omega=0.5)
    head, scratch, rep = train_ee_heads(robot, feats, 300, 20, 7, kw, kw, n_test=50)
    pl.save_head(tmp_path, head, {"features": "kinematic", **rep})
    pl.save_head(tmp_path, scratch, {"features": "raw", **rep["scratch"]}, "ee_head_scratch")
    _, again, rep2 = train_ee_heads(
        robot, feats, 300, 20, 7, kw, kw, n_test=50, scratch_from=tmp_path
    )
    assert all(np.array_equal(again[k], scratch[k]) for k in pl.ee_head.WEIGHTS)
    assert rep2["scratch"]["loaded_from"] == str(tmp_path)
    with pytest.raises(ValueError, match="lbfgs_steps"):
        train_ee_heads(robot, None, 300, 21, 7, kw, kw, n_test=50, scratch_from=tmp_path)


def test_corrupt_head_files_are_clear_errors(tmp_path):
    (tmp_path / "ee_head.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ValueError, match="corrupt end-effector head"):
        pl.load_head(tmp_path)
    np.savez(tmp_path / "ee_head.npz", w1=np.zeros((4, 8)))
    with pytest.raises(ValueError, match="missing"):
        pl.load_head(tmp_path)


def test_target_sampler_gives_up_with_a_clear_error_on_a_body_that_fills_every_sphere():
    # On the stick-extended arm the sphere one radius beyond the end effector always holds the
    # stick (MuJoCo: negative distance), so no pose qualifies: an error, not an endless loop.
    ext = load_robot("widowx200_extended")
    with pytest.raises(ValueError, match="--targets"):
        pl.sample_targets(ext, 1, seed=0)
