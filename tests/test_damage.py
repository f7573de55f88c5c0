"""Damage: identification on the exact SDF oracle, stuck-joint diagnosis, recovery, bad input.

Small CPU sizes; the exact ground-truth SDF stands in for a perfect self-model and
exact-geometry samples stand in for the cameras, so any error is the search's own.
"""

import dataclasses
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest

from tests import _robots
from vsm_jax import resilience as D
from vsm_jax.cli import damage as C
from vsm_jax.core.model import ModelConfig, init_params
from vsm_jax.resilience import experiment as X
from vsm_jax.robot import description as R
from vsm_jax.training import checkpoint as ckpt

# Small search: the model compiles once per test run (one call site), each search ~2 s on CPU.
SMALL = D.IdentifyConfig(
    elites=4, samples=128, coarse_steps=4, rounds=24, points=96, chunk=512, shrink=0.7
)
ANGLE_TOL_DEG = 3.0
TINY = dict(coord_width=32, kin_width=32, kin_layers=2, head_width=64, head_layers=2)


@pytest.fixture(scope="module")
def robot():
    return D.scene_robot("widowx200")


@pytest.fixture(scope="module")
def gt(robot):
    return R.make_gt_sdf(robot)


def test_random_search_finds_known_angles(robot, gt):
    q = R.sample_qpos(robot, 2, 5)
    obs = D.observe(D.Intact(), q, n_points=256, method="exact")
    for i in range(len(q)):
        r = D.identify_pose(gt, obs.points[i], robot, SMALL, seed=i)
        err = np.degrees(np.abs(D.angle_diff(robot, r["angles"], q[i])))
        assert err.max() < ANGLE_TOL_DEG, (np.degrees(q[i]), err)
        assert r["cost_m"] < 1e-3


def test_stuck_joint_is_identified(robot, gt):
    scen = D.BrokenMotor("elbow", math.radians(30.0))
    cmd = np.array(
        [[0.3, 0.2, -0.8, 0.4], [-1.0, -0.3, 1.2, -0.6], [2.0, 0.6, -0.2, 0.9]], np.float32
    )  # elbow commanded at -46, 69, -11 deg
    cur = D.observe(scen, cmd, n_points=256, method="exact", seed=1)
    intact = D.observe(D.Intact(), R.sample_qpos(robot, 2, 9), n_points=256, method="exact", seed=2)
    dcfg = D.DetectConfig(points=256)
    calib = D.calibrate(gt, intact, dcfg)
    det = D.detect(gt, cur, calib, cfg=dcfg)
    assert det["detected"] and calib.threshold < 1e-3
    inferred = np.stack(
        [D.identify_pose(gt, c, robot, SMALL, seed=i)["angles"] for i, c in enumerate(cur.points)]
    )
    diag = D.diagnose(robot, cmd, inferred, det["detected"])
    assert diag["identified"] == "broken-motor" and diag["joint"] == "elbow", diag
    assert abs(diag["angle_deg"] - 30.0) < 5.0
    # The pooled stuck-joint fit names the joint and angle and explains the damage.
    hyp = D.fit_stuck_joint(
        gt, cur, robot, calib, D.HypothesisConfig(points=64, off_points=64, coarse_deg=4.0), dcfg
    )
    assert hyp["joint"] == "elbow" and hyp["explained"], hyp
    assert abs(hyp["angle_deg"] - 30.0) < 2.0
    d2 = D.diagnose(robot, cmd, inferred, True, hypothesis=hyp)
    assert d2["identified"] == "broken-motor" and d2["joint"] == "elbow"
    assert (
        D.diagnose(robot, cmd, cmd, True, hypothesis={**hyp, "explained": False})["identified"]
        == "topology-change"
    )
    # All joints follow their commands -> a topology change; nothing detected -> none.
    assert D.diagnose(robot, cmd, cmd, True)["identified"] == "topology-change"
    assert D.diagnose(robot, cmd, inferred, False)["identified"] == "none"
    # And the intact robot raises no alarm.
    assert not D.detect(gt, intact, calib, cfg=dcfg)["detected"]


def test_recovery_lowers_the_error(robot, tmp_path):
    params = init_params(
        jax.random.PRNGKey(0),
        ModelConfig(coord_width=32, kin_width=32, kin_layers=2, head_width=64, head_layers=2),
    )
    scen = D.BrokenMotor("shoulder", 0.0)
    obs = D.observe(
        scen, R.sample_qpos(robot, 5, 3), n_points=256, n_off=256, method="exact", seed=3
    )
    train_obs, held = obs.take(np.arange(4)), obs.take(np.array([4]))
    cfg = D.RecoverConfig(
        steps=90,
        batch_poses=2,
        surface_points=128,
        offsurface_points=128,
        lr=1e-3,
        steps_per_call=15,
        eval_every=30,
        patience=10,
    )
    res = D.recover(
        params,
        train_obs,
        held,
        tmp_path,
        robot,
        cfg,
        D.DetectConfig(points=256),
        log=lambda *a: None,
    )
    curve = [c["error_m"] for c in res["curve"]]
    assert len(curve) >= 3 and curve[-1] < 0.9 * curve[0], curve


def test_bad_input_is_a_clear_error(robot, gt):
    with pytest.raises(ValueError, match="empty"):
        D.identify_pose(gt, np.zeros((0, 3), np.float32), robot, SMALL)
    with pytest.raises(ValueError, match="unknown joint"):
        D.make_scenario("broken-motor", "knee", 10.0)
    with pytest.raises(ValueError, match="outside its limits"):
        D.make_scenario("broken-motor", "elbow", 150.0)
    with pytest.raises(ValueError, match="outside its limits"):
        D.observe(D.BrokenMotor("wrist_angle", -3.0), np.zeros((1, 4), np.float32), method="exact")
    with pytest.raises(ValueError, match="unknown scenario"):
        D.make_scenario("melted")
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        D.identify_pose(gt, np.zeros((10, 2), np.float32), robot, SMALL)


def _tiny_params():
    return init_params(
        jax.random.PRNGKey(0),
        ModelConfig(coord_width=32, kin_width=32, kin_layers=2, head_width=64, head_layers=2),
    )


def test_clamp_params_is_the_clamp_repair():
    """The stuck angle folded into the weights answers as the model fed that angle."""
    from vsm_jax.core.model import query_sdf

    params = _tiny_params()
    j, theta = 3, 1.2
    clamped = D.clamp_params(params, j, theta)
    rep = D.clamp_joint(params, j, theta)
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.4, 0.4, (64, 3)).astype(np.float32)
    for a in rng.uniform(-1.5, 1.5, (3, 4)).astype(np.float32):
        a_true = a.copy()
        a_true[j] = theta
        want = jax.vmap(query_sdf, in_axes=(None, 0, None))(params, x, a_true)
        got = jax.vmap(query_sdf, in_axes=(None, 0, None))(clamped, x, a)
        got2 = jax.vmap(rep, in_axes=(0, None))(x, a)
        np.testing.assert_allclose(got, want, atol=1e-5)
        np.testing.assert_allclose(got2, want, atol=1e-5)


def test_recovery_freezes_selects_on_validation_and_never_reads_the_heldout(robot):
    """Frozen layers and a clamped joint's input row do not move; the returned params are the
    validation-best ones, and the held-out poses (only logged) cannot change them."""
    j = 1
    params = D.clamp_params(_tiny_params(), j, 0.0)
    scen = D.BrokenMotor("shoulder", 0.0)
    obs = D.observe(
        scen, R.sample_qpos(robot, 8, 4), n_points=128, n_off=128, method="exact", seed=4
    )
    train_obs = obs.take(np.arange(6))
    cfg = D.RecoverConfig(
        steps=30,
        batch_poses=2,
        surface_points=64,
        offsurface_points=64,
        lr=1e-3,
        warmup_steps=5,
        steps_per_call=10,
        eval_every=10,
        patience=10,
        trainable=("kin", "head", "out"),
        distill_weight=1e2,
        distill_poses=2,
        distill_points=64,
        val_poses=2,
    )
    dcfg = D.DetectConfig(points=128)
    quiet = lambda *a: None  # noqa: E731
    kw = dict(log=quiet, frozen_joints=(j,))
    r1 = D.recover(params, train_obs, obs.take(np.array([6])), None, robot, cfg, dcfg, **kw)
    r2 = D.recover(params, train_obs, obs.take(np.array([7])), None, robot, cfg, dcfg, **kw)
    net0, net1 = params["net"], r1["params"]["net"]
    np.testing.assert_array_equal(net1["coord_0"]["kernel"], net0["coord_0"]["kernel"])
    np.testing.assert_array_equal(net1["kin_0"]["kernel"][j], 0.0)
    assert r1["selected_step"] > 0  # lr 1e-3 on an untrained net: some step beats the start
    assert not np.allclose(net1["kin_0"]["kernel"], net0["kin_0"]["kernel"])
    val = [c["val_error_m"] for c in r1["curve"]]
    assert r1["selected_step"] == r1["curve"][int(np.argmin(val))]["step"]
    assert len(r1["val_poses"]) == 2 and r1["val_poses"] == r2["val_poses"]
    for a, b in zip(
        jax.tree_util.tree_leaves(net1), jax.tree_util.tree_leaves(r2["params"]["net"])
    ):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="val_poses"):
        D.recover(
            params,
            train_obs,
            obs.take(np.array([6])),
            None,
            robot,
            dataclasses.replace(cfg, val_poses=6),
            dcfg,
        )


def test_start_fields_match_query_sdf():
    """The starting model's field at the new observations (the change-focused targets), in
    padded chunks of poses, is query_sdf pose by pose (11 poses: a partial last chunk)."""
    from vsm_jax.core.model import query_sdf

    p = _tiny_params()
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, (11, 4)).astype(np.float32)
    x = (rng.uniform(-0.3, 0.3, (11, 50, 3)) + [0, 0, 0.3]).astype(np.float32)
    (f,) = D.fields_at(p, a, x)
    ref = np.stack([jax.vmap(query_sdf, in_axes=(None, 0, None))(p, x[i], a[i]) for i in range(11)])
    np.testing.assert_allclose(f, ref, atol=1e-6)


def test_threshold_compares_a_set_with_the_worst_intact_set_of_its_size():
    e = {"mean": np.zeros(4), "tail": np.array([1.0, 4.0, 2.0, 3.0])}
    c = D.Calibration("tail", 1.5, e, 2)
    assert c.threshold_for(1) == 1.5 * 4.0  # one pose: the worst intact pose
    assert c.threshold_for(2) == 1.5 * 3.5  # two: the mean of the two worst
    assert c.threshold_for(10) == 1.5 * 2.5  # more than calibrated: the mean of all


# --------------------------------------------------------------------------- any robot, MjSpec

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def arm3(tmp_path_factory):
    path = _robots.write_arm3(tmp_path_factory.mktemp("arm3"))
    return R.load_robot(path, joint_names=("j1", "j2", "j3"), ee_site="tip", travelling_from="j2")


def test_extended_link_built_by_mjspec_is_the_shipped_scene(robot):
    """The stick MjSpec adds to the arm's own file is the hand-written extended scene's."""
    ext, shipped = D.ExtendedLink().body(robot), D.scene_robot("widowx200_extended")
    for f in ("geom_type", "geom_size", "geom_pos", "geom_quat", "geom_bodyid"):
        np.testing.assert_allclose(getattr(ext.model, f), getattr(shipped.model, f), atol=1e-12)
    assert ext.joint_names == shipped.joint_names
    np.testing.assert_array_equal(ext.travelling, shipped.travelling)
    rng = np.random.default_rng(0)
    x = rng.uniform([-0.45, -0.45, 0.0], [0.45, 0.45, 0.84], (256, 3)).astype(np.float32)
    f_ext, f_shipped = R.batched_gt_sdf(ext), R.batched_gt_sdf(shipped)
    for q in R.sample_qpos(robot, 3, 1):
        np.testing.assert_array_equal(f_ext(x, q), f_shipped(x, q))


def test_extended_link_and_broken_motor_on_another_robot(arm3):
    """On a robot written here: the stick starts at the end-effector site and leaves the link
    outwards (MuJoCo's own posed capsule and the exact SDF at its tip are the oracles); a
    motor stuck at the last joint holds it whatever is commanded."""
    L, r = 0.08, 0.006
    ext = D.ExtendedLink(length=L, radius=r).body(arm3)
    g = ext.model.geom("stick").id
    assert ext.model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
    np.testing.assert_allclose(ext.model.geom_size[g][:2], [r, L / 2], atol=1e-7)
    site, body = arm3.ee_site, int(arm3.model.site_bodyid[arm3.ee_site])
    for q in R.sample_qpos(arm3, 3, 2):
        d = R.forward(arm3, q)
        out = d.site_xpos[site] - d.xpos[body]
        out /= np.linalg.norm(out)
        de = R.forward(ext, q)
        np.testing.assert_allclose(de.geom_xpos[g], d.site_xpos[site] + 0.5 * L * out, atol=1e-6)
        beyond = (d.site_xpos[site] + (L + r + 0.02) * out)[None]
        assert abs(R.gt_sdf_numpy(ext, beyond, q)[0] - 0.02) < 1e-5
        assert R.gt_sdf_numpy(arm3, beyond, q)[0] > L  # the intact arm is far from there
    cmd = R.sample_qpos(arm3, 2, 3)
    obs = D.observe(
        D.BrokenMotor("j3", 0.7), cmd, n_points=64, n_off=64, method="exact", robot=arm3
    )
    np.testing.assert_allclose(obs.actual[:, 2], 0.7)
    np.testing.assert_array_equal(obs.actual[:, :2], cmd[:, :2])
    for p, a in zip(obs.points, obs.actual):
        assert np.abs(R.gt_sdf_numpy(arm3, p, a)).max() < 1e-4  # on the body at the ACTUAL angles
    with pytest.raises(ValueError, match="unknown joint"):
        D.make_scenario("broken-motor", "elbow", 10.0, arm3)


# --------------------------------------------------------------------------- the experiment and CLI


def test_damage_experiment_end_to_end_on_the_oracle(robot, gt, tmp_path, capsys):
    """The library's whole experiment (what the CLI calls) with the exact SDF as the model:
    the stuck elbow is detected and named, its angle printed in rounded degrees, and the
    results and figures written."""
    cfg = dataclasses.replace(
        X.PRESETS["small"],
        points=256,
        calib_poses=2,
        detect_poses=3,
        identify_poses=1,
        heldout_poses=1,
        method="exact",
        belief_res=24,
        detect=D.DetectConfig(points=256, margin=10.0),  # the oracle's floor: micrometres
        identify=SMALL,
        hypothesis=D.HypothesisConfig(points=64, off_points=64, coarse_deg=4.0),
    )
    scen = D.make_scenario("broken-motor", "elbow", 30.0, robot)
    res = X.run_damage(gt, robot, scen, cfg, tmp_path, {"model": "exact-gt-sdf"}, progress=False)
    out = capsys.readouterr().out
    assert res["detected"] and res["identified"] == "broken-motor" and res["joint"] == "elbow"
    assert abs(res["angle_deg"] - 30.0) < 2.0 and res["recovery"] is None  # nothing to tune
    assert re.search(r"identify: broken-motor elbow at \d+\.\d°", out), out
    assert not re.search(r"\d\.\d{4,}", out), out  # no raw floats
    assert json.loads((tmp_path / "results.json").read_text())["joint"] == "elbow"
    assert (tmp_path / "belief.png").is_file() and (tmp_path / "resilience.png").is_file()
    assert X.deg(math.radians(30.000000827134)) == "30.0°"


def test_cli_options_come_from_the_configs_with_help():
    """Every option has a help text; stage options reach the nested configs; the preset
    follows the device."""
    p = C.parser(X.PRESETS["cpu"])
    for a in p._actions:
        assert a.help and not a.help.startswith("default"), a.option_strings
    args = p.parse_args(
        "--scenario intact --out o --recover-steps 7 --identify-elites 3 --points 99".split()
    )
    cfg = C.config(args, X.PRESETS["cpu"])
    assert (cfg.recovery.steps, cfg.identify.elites, cfg.points) == (7, 3, 99)
    assert cfg.recovery.lr == X.PRESETS["cpu"].recovery.lr  # the rest stays the preset's
    assert X.default_preset()[0] == ("gpu" if jax.default_backend() == "gpu" else "cpu")
    with pytest.raises(ValueError, match="for --scenario broken-motor"):
        C.main("--scenario extended-link --joint elbow --out o".split())
    with pytest.raises(FileNotFoundError, match="does not exist"):
        C.main("--scenario intact --checkpoint /nonexistent/ckpt --out o".split())
    with pytest.raises(ValueError, match="recover_method"):
        C.main("--scenario intact --recover-method glue --out o".split())


def _cli(*args, cwd=ROOT):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "experiments.damage", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_cli_reads_the_robot_from_the_checkpoint(tmp_path, arm3):
    """A checkpoint trained on another robot is judged on THAT robot, never the default one;
    mistakes end in one `vsm-jax damage: error:` line, exit 2."""
    ckpt.export_model(
        init_params(jax.random.PRNGKey(0), ModelConfig(num_joints=3, **TINY)),
        tmp_path / "m",
        {
            "robot": {"path": arm3.path, "ee_site": "tip", "travelling_from": "j2"},
            "joint_names": list(arm3.joint_names),
        },
    )
    r = _cli("--scenario", "broken-motor", "--joint", "elbow", "--angle", "10", "--checkpoint",
             str(tmp_path / "m"), "--out", str(tmp_path / "o"))  # fmt: skip
    # (mujoco-mjx prints its optional imports' failures at import time: not this command's)
    lines = [x for x in r.stdout.splitlines() if not x.startswith("Failed to import")]
    assert r.returncode == 2, r.stdout + r.stderr
    assert lines[0].startswith("preset cpu: no GPU found"), r.stdout
    assert f"robot: {arm3.path} (the checkpoint's config)" in r.stdout
    err = [x for x in r.stderr.splitlines() if x.startswith("vsm-jax damage: error:")]
    assert len(err) == 1 and "unknown joint 'elbow'" in err[0] and "'j3'" in err[0], r.stderr
    assert "Traceback" not in r.stderr
    ckpt.export_model(
        init_params(jax.random.PRNGKey(0), ModelConfig(num_joints=3, **TINY)),
        tmp_path / "gone",
        {"robot": str(tmp_path / "elsewhere" / "arm.xml"), "joint_names": ["j1", "j2", "j3"]},
    )
    with pytest.raises(FileNotFoundError, match="trained on robot .* pass --robot FILE"):
        C.main(f"--scenario intact --checkpoint {tmp_path / 'gone'} --out o".split())


def test_stuck_slide_joint_is_found_in_millimetres(tmp_path):
    """A slide joint's stuck position: given, searched and reported in millimetres (the
    hinge's degree steps would put 70 mm between grid points); the exact SDF is the model."""
    hinge = '<joint name="j3" axis="0 1 0" range="-1.5 1.5"/>'
    assert hinge in _robots.ARM3
    p = tmp_path / "slide.xml"
    p.write_text(
        _robots.ARM3.replace(hinge, '<joint name="j3" type="slide" axis="1 0 0" range="0 0.06"/>')
    )
    r = R.load_robot(p)
    assert r.display_units == ("deg", "deg", "mm")
    scen = D.make_scenario("broken-motor", "j3", 23.0, r)
    assert abs(scen.angle_rad - 0.023) < 1e-12  # metres
    with pytest.raises(
        ValueError,
        match=r"stuck position 80\.0 mm of 'j3' is outside its limits \[0\.0, 60\.0\] mm",
    ):
        D.make_scenario("broken-motor", "j3", 80.0, r)
    gt = R.make_gt_sdf(r)
    cmd = R.sample_qpos(r, 3, 4)
    cur = D.observe(scen, cmd, n_points=256, n_off=64, method="exact", robot=r, seed=1)
    np.testing.assert_allclose(cur.actual[:, 2], 0.023, atol=1e-7)
    intact = D.observe(
        D.Intact(), R.sample_qpos(r, 2, 9), n_points=256, method="exact", robot=r, seed=2
    )
    dcfg = D.DetectConfig(points=256)
    calib = D.calibrate(gt, intact, dcfg)
    hyp = D.fit_stuck_joint(
        gt, cur, r, calib, D.HypothesisConfig(points=64, off_points=64, coarse_deg=4.0), dcfg
    )
    assert hyp["joint"] == "j3" and hyp["explained"], hyp
    assert abs(hyp["angle_rad"] - 0.023) < 5e-4, hyp  # metres
    assert abs(hyp["angle_deg"] - 23.0) < 0.5, hyp  # millimetres
    assert X.deg(hyp["angle_rad"], r, "j3").endswith(" mm")
