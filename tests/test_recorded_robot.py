"""A checkpoint names the robot it was trained on, and every stage that loads the checkpoint
(evaluation, planning, damage, the viewer) uses that robot, never the WidowX in its place; a
robot file that is gone is a one-line error telling the user to pass --robot."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tests import _robots
from tests._synth import make_synth
from vsm_jax import resilience as D
from vsm_jax.cli import evaluate as cli_evaluate
from vsm_jax.core.model import ModelConfig
from vsm_jax.data.store import load_dataset, write_dataset
from vsm_jax.evaluation import figures as viz
from vsm_jax.evaluation.report import EvalConfig, evaluate_run
from vsm_jax.planning.tasks import load_self_model
from vsm_jax.resilience import experiment as X
from vsm_jax.robot import description as R
from vsm_jax.training import checkpoint as ckpt
from vsm_jax.training import loop as T
from vsm_jax.viewer import tasks as VT
from vsm_jax.viewer import views as V

TINY = ModelConfig(
    num_joints=3, coord_width=16, kin_width=16, kin_layers=2, head_width=16, head_layers=1
)
STEPS = T.TrainConfig(
    steps=4,
    batch_poses=2,
    surface_points=32,
    offsurface_points=32,
    steps_per_call=2,
    val_every=2,
    ckpt_every=2,
)


@pytest.fixture(scope="module")
def arm_run(tmp_path_factory):
    """(robot file, the robot loaded from it, a run trained for a few steps on its dataset)."""
    folder = tmp_path_factory.mktemp("arm3")
    f = _robots.write_arm3(folder)
    robot = R.load_robot(f)
    s = make_synth(robot, n_poses=8, n_points=64, n_off=64)
    data = write_dataset(
        folder / "ds",
        s.qpos,
        s.points,
        s.normals,
        robot.joint_names,
        off_points=s.off_points,
        off_sdf=s.off_sdf,
        split={"train": list(range(6)), "val": [6], "test": [7]},
        scene_box=robot.scene_box,
        extra_meta={"robot": R.robot_record(robot)},
    )
    run = folder / "run"
    T.train(load_dataset(data), run, STEPS, TINY, progress=False, log=lambda *a: None)
    return f, robot, run


def _same_robot(got: R.Robot, want: R.Robot) -> None:
    assert got.joint_names == want.joint_names == ("j1", "j2", "j3")
    np.testing.assert_allclose(got.lower, want.lower)
    np.testing.assert_allclose(got.upper, want.upper)
    np.testing.assert_allclose(got.scene_box.lo, want.scene_box.lo)
    np.testing.assert_allclose(got.scene_box.hi, want.scene_box.hi)
    assert got.model.nbody == want.model.nbody and got.ee_name == want.ee_name


def test_every_stage_loads_the_robot_the_checkpoint_records(arm_run):
    f, robot, run = arm_run
    assert ckpt.checkpoint_config(run)["robot"]["path"] == str(f)
    _same_robot(ckpt.checkpoint_robot(ckpt.checkpoint_config(run)), robot)
    plan = load_self_model(str(run))
    _same_robot(plan.robot, robot)
    np.testing.assert_allclose(np.asarray(plan.scene_box), np.asarray(robot.scene_box), 1e-6)
    view = V.load_model(run)
    _same_robot(view.robot, robot)
    np.testing.assert_allclose(np.asarray(view.scene_box), np.asarray(robot.scene_box), 1e-6)
    _, r, info = X.load_model(run)
    _same_robot(r, robot)
    assert info["robot_from"] == "the checkpoint's config"
    np.testing.assert_allclose(np.asarray(info["scene_box"]), np.asarray(robot.scene_box), 1e-6)
    # a config that records no robot (older checkpoints, the shipped model): the WidowX
    old = ckpt.checkpoint_robot({"joint_names": ["waist", "shoulder"]})
    assert old.path == str(R.SCENES["widowx200"]) and old.joint_names == ("waist", "shoulder")


def test_evaluate_with_no_robot_scores_the_recorded_one(arm_run, tmp_path):
    f, robot, run = arm_run
    cfg = EvalConfig(grid=16, poses=1, samples=500, figures=False)
    res = evaluate_run(run, cfg, out=tmp_path / "eval", log=lambda *a: None)
    box = robot.scene_box
    np.testing.assert_allclose(res["scene_box"], [box.lo, box.hi], atol=1e-6)
    assert res["floor_z"] == pytest.approx(robot.floor_z + 1e-3)
    links = res["per_link_per_pose"][0]["links"]
    assert set(links) <= {robot.body_name(b) for b in range(1, robot.model.nbody)}
    trav = {n for n, v in links.items() if v["travelling"]}
    assert trav == {robot.body_name(b) for b in robot.travelling_bodies} == {"l3"}
    assert len(res["per_pose"][0]["qpos"]) == 3
    # the WidowX given for this 3-joint model is refused, naming both
    with pytest.raises(ValueError, match="takes 3 joint angles .* moves 4"):
        evaluate_run(run, cfg, robot="widowx200", out=tmp_path / "e2", log=lambda *a: None)


def test_a_missing_robot_file_is_one_line_asking_for_robot(arm_run, tmp_path, capsys):
    f, robot, run = arm_run
    ck = tmp_path / "ck"
    shutil.copytree(run / "model", ck)
    moved = tmp_path / "moved" / "arm3.xml"
    moved.parent.mkdir()
    shutil.copy(f, moved)
    cfg = json.loads((ck / "config.json").read_text())
    cfg["robot"]["path"] = str(moved)
    (ck / "config.json").write_text(json.dumps(cfg))
    _same_robot(load_self_model(str(ck)).robot, robot)
    moved.unlink()
    for load in (lambda: load_self_model(str(ck)), lambda: V.load_model(ck)):
        with pytest.raises(FileNotFoundError, match=r"arm3\.xml.* not here: pass --robot FILE"):
            load()
    with pytest.raises(SystemExit) as e:
        cli_evaluate.entrypoint(["--checkpoint", str(ck), "--grid", "16", "--no-figures"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1, err
    assert err[0].startswith("vsm-jax evaluate: error: checkpoint ") and "--robot" in err[0]
    # --robot names the file where it is now
    _same_robot(load_self_model(str(ck), robot=str(f)).robot, robot)


def test_viewer_damage_tab_is_the_model_robots(arm_run):
    f, robot, run = arm_run
    model = V.load_model(run)
    offered, why_not = VT.damage_scenarios(model)
    assert offered == VT.DAMAGE_SCENARIOS and why_not is None
    with pytest.raises(ValueError, match="unknown joint 'elbow'"):
        VT.make_damage("broken-motor", "elbow", 0.5, model.robot)
    scen = VT.make_damage("broken-motor", "j3", 0.5, model.robot)
    cmd = np.array([0.3, -0.4, -1.0], np.float32)
    v, _ = VT.true_damaged_body(scen, cmd, model.robot)
    want = R.posed_mesh(robot, np.array([0.3, -0.4, 0.5], np.float32))  # j3 held at 0.5
    np.testing.assert_allclose(v, np.asarray(want.vertices), atol=1e-5)
    stick = VT.make_damage("extended-link", None, None, model.robot)
    v2, _ = VT.true_damaged_body(stick, cmd, model.robot)
    # the stick leaves the intact body by its length (10 cm) past the end-effector site
    gap = cKDTree(np.asarray(R.posed_mesh(robot, cmd).vertices)).query(v2)[0].max()
    assert 0.08 < gap < 0.12
    assert "l3" in VT.damage_summary(
        {
            "detect": {"score_m": 0.0, "threshold_m": 1.0, "detected": False},
            "diagnosis": {"identified": "none"},
            "scenario": stick,
            "observation": D.Observation(cmd[None], cmd[None], *(None,) * 4, robot.path, "exact"),
            "inferred": cmd,
            "recovery": None,
            "seconds": 0.0,
        },
        model.robot,
    )
    # travelling links that start at no moved joint's body: no stick, said in the panel
    other = R.load_robot(f, joints="j1,j2", travelling="l3")
    offered, why_not = VT.damage_scenarios(V.Model(model.params, {}, other, other.scene_box,
                                                   "x", None))  # fmt: skip
    assert offered == ("broken-motor",) and "extended link" in why_not


def test_figure_camera_frames_the_robot():
    """The paper's box gives the default view; another box is framed alike."""
    wx = viz.robot_view(D.scene_robot("widowx200"))
    np.testing.assert_allclose(wx["lookat"], viz.DEFAULT_VIEW["lookat"], atol=5e-3)
    assert wx["distance"] == pytest.approx(viz.DEFAULT_VIEW["distance"], abs=0.02)
    big = R.load_robot(
        D.scene_robot("widowx200").path, scene_box="-1,-2,0.5,1,2,2.5", box_check=False
    )
    v = viz.robot_view(big)
    np.testing.assert_allclose(v["lookat"], (0.0, 0.0, 0.5 + 0.26 * 2.0))
    assert v["distance"] == pytest.approx(4.4) and v["floor_z"] == big.floor_z
