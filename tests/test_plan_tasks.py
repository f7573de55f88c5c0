"""Planning end to end: physical contact measured in MuJoCo, the contact objective's
sphere samples against the exact geometry, touch solvers judged in MuJoCo, the batched
trajectory optimiser replayed in MuJoCo and its certifier rejecting a colliding path, the
robot and domain read from a checkpoint, and the plan command's one-line errors."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsm_jax import planning as pl
from vsm_jax.planning import contact as C
from vsm_jax.planning import targets as T
from vsm_jax.planning import tasks
from vsm_jax.planning import trajopt as TO
from vsm_jax.robot.description import forward, load_robot, make_gt_sdf, sample_qpos

ROOT = Path(__file__).resolve().parents[1]
TOL_EXACT = 1e-4  # metres: MuJoCo's distances against the exact primitives' SDF
# A goal whose straight edge from home passes through the cube (MuJoCo: -0.1 m).
BLOCKED_GOAL = np.array([0.518, -1.482, -0.071, -0.629], np.float32)


@pytest.fixture(scope="module")
def robot():
    return load_robot("widowx200")


@pytest.fixture(scope="module")
def gt(robot):
    return pl.make_fast_gt_sdf(robot)


def test_geom_distances_match_exact_primitives(robot):
    """mj_geomDistance between each robot geom and the sphere equals the exact SDF of that
    primitive at the centre minus the radius (exact for a sphere against a convex body),
    penetrating spheres included."""
    per_geom = jax.jit(make_gt_sdf(robot, per_geom=True))
    rng = np.random.default_rng(0)
    checked = 0
    for q in sample_qpos(robot, 4, seed=11):
        d = forward(robot, q)
        for g in robot.geom_ids[::6]:
            centre = d.geom_xpos[g] + rng.normal(0, 0.03, 3)
            want = np.asarray(per_geom(jnp.asarray(centre, jnp.float32), jnp.asarray(q))) - 0.02
            got = T.geom_sphere_distances(robot, q, centre, 0.02)
            np.testing.assert_allclose(got, want, atol=TOL_EXACT)
            checked += int(np.sum(got < 0))
    assert checked > 0  # some of them interpenetrate


def test_contact_measure_on_planted_spheres(robot):
    """A sphere resting on the gripper's face is a contact of the end-effector link; pushed
    5 mm into it, or touching while another link cuts in, it is not."""
    c, q = T.sample_targets(robot, 1, seed=3)
    c, q = c[0], q[0]
    ok = T.contact_measure(robot, q, c, link="ee")
    assert ok["contact"] and ok["link"] == "gripper_link" and abs(ok["link_distance"]) < 1e-4
    axis = forward(robot, q).site_xmat[robot.ee_site].reshape(3, 3)[:, 0]
    pushed = T.contact_measure(robot, q, c - 0.005 * axis, link="ee")
    assert not pushed["contact"] and pushed["link_distance"] == pytest.approx(-0.005, abs=1e-4)
    # Another link: a sphere at the forearm's first geom, inside it: Task 1 picks that link,
    # and for Task 2 the end effector is far (no contact either way).
    fg = robot.geom_ids[list(robot.model.geom_bodyid[robot.geom_ids]).index(4)]
    inside = forward(robot, q).geom_xpos[fg]
    any_ = T.contact_measure(robot, q, inside, link="any")
    assert any_["link"] == "forearm_link" and any_["link_distance"] < -0.01
    assert not any_["contact"]
    s = T.contact_summary([ok, pushed])
    assert s["contact_rate"] == 0.5 and s["link_abs_distance_median_m"] == pytest.approx(
        0.0025, abs=1e-4
    )


def test_sphere_gap_is_the_exact_distance(robot):
    """On the exact SDF the sampled gap equals MuJoCo's sphere-body distance for spheres
    clear of the body and has its sign for spheres cutting in (its derivative:
    test_planning's finite differences)."""
    gt = pl.make_fast_gt_sdf(robot)
    gap = jax.jit(C.sphere_gap(gt, cap_points=6))
    centres, qs = T.sample_targets(robot, 4, seed=9)
    r = np.float32(0.02)
    for c, q in zip(centres, qs):
        axis = forward(robot, q).site_xmat[robot.ee_site].reshape(3, 3)[:, 0]
        for shift, exact in ((0.01, True), (0.0, True), (-0.004, False)):
            cc = (c + shift * axis).astype(np.float32)
            g = float(gap(jnp.asarray(q), (jnp.asarray(cc), jnp.asarray(r))))
            true = T.true_sphere_distance(robot, q, cc, float(r))
            if exact:
                assert g == pytest.approx(true, abs=2e-4), (shift, g, true)
            else:
                assert g < 0 and abs(g - true) < 0.002, (g, true)


def test_task2_contact_objective_touches_with_the_end_effector_in_mujoco(robot, gt):
    """Task 2 on the exact field and kinematics (small sizes): the end-effector link rests on
    the sphere within 3 mm and nothing else cuts in by more than 1 mm (MuJoCo); the
    candidates start from the screened bank and stay in the joint box."""
    cfg = dataclasses.replace(
        tasks.PRESETS["cpu"], inits=16, iters=120, bank=1024, num_targets=2, seed=4
    )
    model = tasks.load_self_model(None, "gt")
    heads = tasks.load_heads(model, cfg, None, log=lambda *a: None)
    centres = tasks.seeded_targets(robot, cfg)
    rep = tasks.run_touch("touch-ee", model, heads, cfg, centres, log=lambda *a: None)
    for t in rep["tasks"]:
        q = np.asarray(t["qpos"])
        assert np.all(q >= robot.lower) and np.all(q <= robot.upper)
        assert t["contact"]["contact"] and t["contact"]["link"] == "gripper_link", t["contact"]
    assert rep["summary"]["contact"]["contact_rate"] == 1.0
    assert rep["summary"]["baseline_home"]["contact"]["contact_rate"] == 0.0


def test_trajopt_path_is_collision_free_in_mujoco_and_the_certifier_rejects_a_colliding_one(
    robot, gt
):
    """The batched optimiser (exact field, small sizes) finds a path around the cube that the
    certifier accepts and MuJoCo replays without contact; the straight path through the
    cube, planted as a trajectory, is rejected by the certifier and collides in MuJoCo."""
    cube = T.workspace_cube(robot)
    assert cube == pl.Cube()  # on the WidowX the workspace rule gives the paper's cube
    chk = pl.SdfCollisionChecker(
        gt, pl.cube_surface_points(cube), tau=0.012, lever=pl.lever_arms(robot, n=512)
    )
    home = T.home_qpos(robot)
    cfg = TO.TrajOptConfig(waypoints=16, via_seeds=7, via_pool=96, iters=80, score_states=8)
    opt = jax.jit(
        TO.make_trajopt(
            TO.make_obstacle_distances(gt, cube, 4, 3, 8),
            chk.lever,
            robot.lower,
            robot.upper,
            chk.tau,
            chk.margin,
            cfg,
            TO.make_fast_clearance(gt, cube, 3, 0),
        )
    )
    certified = []
    for seed in range(3):  # three draws of the via-point pool; one compiled optimiser
        res = opt(jax.random.PRNGKey(seed), home, TO.pad_goals(BLOCKED_GOAL[None], 1))
        paths = np.asarray(res.paths)
        assert paths.shape == (8, 16, 4)
        np.testing.assert_allclose(paths[:, 0], np.repeat(home[None], 8, 0), atol=1e-6)
        np.testing.assert_allclose(paths[:, -1], np.repeat(BLOCKED_GOAL[None], 8, 0), atol=1e-6)
        assert np.all(paths >= robot.lower - 1e-6) and np.all(paths <= robot.upper + 1e-6)
        best = paths[np.asarray(res.order)[:3]]
        certified += [p for p, ok in zip(best, chk.paths_valid(best)) if ok]
    assert certified
    for path in certified:  # every certified path is free in the fine replay
        assert T.verify_trajectory(robot, path, cube)["collision_free"]
    planted = home + np.linspace(0, 1, 16)[:, None] * (BLOCKED_GOAL - home)
    assert not T.verify_trajectory(robot, planted, cube)["collision_free"]
    assert not chk.path_valid(planted)


def test_robot_and_domain_come_from_the_checkpoint(tmp_path):
    """A checkpoint whose config names another robot is planned on that robot, its scene box
    is the domain targets are checked against; a robot file that is gone is an error naming
    it."""
    from vsm_jax.training.checkpoint import export_model, load_pretrained

    params = load_pretrained()
    scene = ROOT / "assets" / "widowx200" / "scene_extended.xml"
    box = [[-0.4, -0.4, 0.0], [0.4, 0.4, 0.5]]
    names = ["waist", "shoulder", "elbow", "wrist_angle"]
    export_model(
        params, tmp_path / "m", {"robot": str(scene), "joint_names": names, "scene_box": box}
    )
    model = tasks.load_self_model(str(tmp_path / "m"))
    assert Path(model.robot.path).name == "scene_extended.xml"
    assert model.scene_box == tuple(tuple(b) for b in box)
    with pytest.raises(ValueError, match=r"target 1 .* outside the self-model's domain.*0\.5"):
        tasks.check_targets(model.robot, [[0.2, 0.0, 0.3], [0.2, 0.0, 0.49]], 0.02, model.scene_box)
    export_model(params, tmp_path / "gone", {"robot": str(tmp_path / "nowhere.xml")})
    with pytest.raises(FileNotFoundError, match="nowhere.xml"):
        tasks.load_self_model(str(tmp_path / "gone"))


def test_plan_config_and_presets():
    assert tasks.device_preset()[0] == "cpu"  # the test machine has no GPU
    assert tasks.PRESETS["cpu"].inits < tasks.PRESETS["gpu"].inits
    with pytest.raises(ValueError, match="inits"):
        tasks.PlanConfig(inits=0)
    with pytest.raises(ValueError, match="planner"):
        tasks.PlanConfig(planner="prm")


def _plan(*args, tmp_path):
    return subprocess.run(
        [sys.executable, "-m", "experiments.plan", *args, "--out", str(tmp_path / "o")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.parametrize(
    "content, match",
    [
        ("[[0.2, 0.0, 0.3],", "is not valid JSON"),
        ("[]", "holds no targets"),
        ('{"x": 1}', "must hold a list"),
        ("[[0.3, 0.0, -0.15], [0.0, 0.5, 0.2]]", "target 0 .*outside the self-model's domain"),
    ],
)
def test_plan_command_refuses_bad_targets_in_one_line(tmp_path, capsys, content, match):
    f = tmp_path / "targets.json"
    f.write_text(content)
    if match == "is not valid JSON":  # one case through a real process: exit code and streams
        p = _plan("--task", "touch-any", "--targets", str(f), tmp_path=tmp_path)
        assert p.returncode == 2, p.stderr
        # (mujoco-mjx prints its optional imports' failures on import; not this command's)
        out = [ln for ln in p.stdout.splitlines() if not ln.startswith("Failed to import")]
        assert out[0].startswith("vsm-jax plan: preset cpu (no GPU found")
        lines = [ln for ln in p.stderr.splitlines() if ln.startswith("vsm-jax plan:")]
        assert len(lines) == 1 and "Traceback" not in p.stderr
        assert str(f) in lines[0] and "is not valid JSON" in lines[0]
        return
    from vsm_jax.cli.plan import entrypoint

    with pytest.raises(SystemExit) as e:
        entrypoint(["--task", "touch-any", "--targets", str(f), "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vsm-jax plan: error: ")
    import re

    assert re.search(match, err[0]), err[0]
    if "domain" in match:
        assert "[0.3, 0.0, -0.15]" in err[0] and "0.84" in err[0]
    else:
        assert str(f) in err[0]
