"""The viewer: its panels' content as pure functions (against MuJoCo's geometry and the camera
model), and the app in a real browser, headless (Debian's chromium through playwright) with
the shipped model: the robot is drawn where MuJoCo puts it, a slider moved through the page
changes the picture where the travelling links are and nowhere else, and one touch-any plan
reports its MuJoCo-verified distance on the page."""

from __future__ import annotations

import json
import math
import socket

import numpy as np
import pytest
import trimesh

from vsm_jax.cli import view as cli_view
from vsm_jax.robot import description as R
from vsm_jax.robot.cameras import project
from vsm_jax.training import checkpoint as ckpt
from vsm_jax.viewer import browser as B
from vsm_jax.viewer import tasks as T
from vsm_jax.viewer import views as V
from vsm_jax.viewer.app import serve


@pytest.fixture(scope="module")
def model():
    return V.load_model()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------- without a browser


def test_body_view_is_the_learned_surface_beside_the_true_robot(model):
    robot = model.robot
    q = np.array([0.4, -0.3, 0.5, 0.3], np.float32)
    bv = V.body_view(model, q, V.ViewConfig(resolution=64, colour_range_mm=5.0))
    assert len(bv.mesh.faces) > 500
    # the colours encode the exact distance (MuJoCo geometry) of each learned vertex
    np.testing.assert_allclose(bv.error_m, R.gt_sdf_numpy(robot, bv.mesh.vertices, q), atol=1e-6)
    assert np.median(np.abs(bv.error_m)) < 3e-3  # the shipped model: ~1 mm
    # control: the same surface against the robot in another pose is far off
    other = R.gt_sdf_numpy(robot, bv.mesh.vertices, np.array([-1.2, 0.6, -0.8, -0.5], np.float32))
    assert np.median(np.abs(other)) > 10 * np.median(np.abs(bv.error_m))
    # outside (red), inside (blue), on the surface (white), saturated at the range
    c = V.error_colours(np.array([0.005, -0.005, 0.0, 0.05]), 5.0).astype(int)
    assert c[0, 0] > c[0, 2] + 50 and c[1, 2] > c[1, 0] + 50
    assert np.all(c[2] > 230) and np.array_equal(c[3], c[0])
    # the true robot is MuJoCo's posed geometry
    tm = trimesh.Trimesh(bv.true_vertices, bv.true_faces, process=False)
    np.testing.assert_allclose(tm.bounds, R.posed_mesh(robot, q).bounds, atol=1e-6)
    assert "+28.6°" in V.pose_table(robot, q) and bv.stats()["faces"] == len(bv.mesh.faces)


def test_frustum_and_projection_agree_with_the_camera_model(model):
    cams = V.rig_cameras(model.robot)
    assert len(cams) == 5
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.6], (200, 3))
    for cam in cams:
        f = V.frustum(cam)
        uv = V.project(pts, f["position"], f["wxyz"], f["fov"], cam.width, cam.height)
        ref, z = project(pts.astype(np.float32), cam)
        # the camera's pixel centres sit at integers, the rasteriser's at +0.5
        np.testing.assert_allclose(uv - 0.5, np.asarray(ref), atol=2e-3)
        assert np.all(np.asarray(z) > 0) and abs(f["aspect"] - 4 / 3) < 1e-9
    # a point behind the camera has no pixel
    c = cams[0]
    f = V.frustum(c)
    behind = f["position"] - 0.5 * np.asarray(c.T_base_cam)[:3, 2]
    assert np.all(np.isnan(V.project(behind[None], f["position"], f["wxyz"], f["fov"], 64, 48)))
    mask = V.footprint(np.array([[3.2, 4.7], [np.nan, 1.0], [500.0, 2.0]]), 10, 8)
    assert mask.sum() == 1 and mask[4, 3]


def test_export_round_trips_with_colours(model, tmp_path):
    q = V.home_pose(model.robot)
    bv = V.body_view(model, q, V.ViewConfig(resolution=48))
    for fmt in ("ply", "glb"):
        path = tmp_path / f"m.{fmt}"
        path.write_bytes(V.export_bytes(bv.mesh, fmt, bv.colours))
        back = trimesh.load(path, force="mesh", process=False)
        assert len(back.faces) == len(bv.mesh.faces)
        np.testing.assert_allclose(
            np.sort(back.vertices, 0), np.sort(bv.mesh.vertices, 0), atol=1e-5
        )
        got = np.asarray(back.visual.vertex_colors)[:, :3]
        np.testing.assert_array_equal(np.sort(got, 0), np.sort(bv.colours, 0))
    with pytest.raises(ValueError, match="ply"):
        V.export_bytes(bv.mesh, "obj")


def test_robot_comes_from_the_checkpoint_config(model, tmp_path):
    assert model.robot.joint_names == ("waist", "shoulder", "elbow", "wrist_angle")
    # a config recorded in another checkout names its own absolute path: the same file here
    other = "/elsewhere/checkout/assets/widowx200/scene_extended.xml"
    rob = ckpt.checkpoint_robot({"robot": other, "joint_names": ["waist", "shoulder"]})
    assert rob.path == str(R.SCENES["widowx200_extended"]) and rob.num_joints == 2
    with pytest.raises(FileNotFoundError, match="nowhere.xml.*pass --robot"):
        ckpt.checkpoint_robot({"robot": "/nowhere.xml"})
    # a config that records no robot is the WidowX's (older checkpoints, the shipped model)
    assert ckpt.checkpoint_robot({}).path == str(R.SCENES["widowx200"])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        V.load_model(tmp_path / "missing")
    # a checkpoint whose joints do not match the robot's
    ck = tmp_path / "ck"
    ck.mkdir()
    (ck / "params.npz").write_bytes((model.directory / "params.npz").read_bytes())
    (ck / "config.json").write_text(json.dumps({"robot": "widowx200", "joint_names": ["waist"]}))
    with pytest.raises(ValueError, match="takes 4 joint angles"):
        V.load_model(ck)


def test_cli_bad_input_is_one_line(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        cli_view.entrypoint(["--checkpoint", str(tmp_path / "nope")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]
    with pytest.raises(SystemExit):
        cli_view.entrypoint(["--resolution", "3"])
    assert "resolution" in capsys.readouterr().err


def test_path_frames_are_even_in_joint_space():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]])
    f = T.path_frames(path, 5)
    np.testing.assert_allclose(f[0], path[0]) and np.testing.assert_allclose(f[-1], path[-1])
    steps = np.linalg.norm(np.diff(f, axis=0), axis=1)
    np.testing.assert_allclose(steps, 1.0, atol=1e-6)  # 4 units of arc in 4 equal steps
    assert T.path_frames(path[:1], 3).shape == (3, 2)


# --------------------------------------------------------------------------- in a browser

BROWSER = B.unavailable()


def _surface_mask(robot, q, cam, travelling: bool | None, dilate: int):
    """Pixels under the true robot's surface at q (all of it, or its travelling or static
    links), from MuJoCo's geometry and the browser's own camera."""
    pts, body = R.sample_surface(robot, q, 30000, seed=1)
    moving = set(robot.geom_body[robot.travelling].tolist())
    sel = np.ones(len(pts), bool)
    if travelling is not None:
        sel = np.isin(body, list(moving)) == travelling
    uv = V.project(pts[sel], cam["position"], cam["wxyz"], cam["fov"], cam["width"], cam["height"])
    return V.footprint(uv, cam["width"], cam["height"], dilate)


@pytest.mark.skipif(BROWSER is not None, reason=f"no headless browser: {BROWSER}")
def test_viewer_in_a_headless_browser(model):
    robot = model.robot
    viewer = serve(
        port=_free_port(),
        block=False,
        verbose=False,
        view=V.ViewConfig(resolution=64),
        plan=T.PlanConfig(inits=64, iters=100, frames=4),
    )
    try:
        with B.open_page(viewer.url) as page:
            before = B.settled_image(viewer, page).astype(int)
            cam = B.client_camera(viewer)
            assert before.shape[:2] == (cam["height"], cam["width"])
            q0 = viewer.pose()
            bg = np.median(before[:20].reshape(-1, 3), axis=0)  # the sky above the arm
            drawn = np.abs(before - bg).max(-1) > 15  # lit top faces come close to white
            body = _surface_mask(robot, q0, cam, None, 0)
            assert body.sum() > 3000, "the robot should fill a good part of the view"
            assert drawn[body].mean() > 0.95, "pixels under the true robot should show it"
            # control: where the arm would be with the waist turned, only the floor grid
            turned = q0.copy()
            turned[robot.joint_names.index("waist")] = 2.5
            away = _surface_mask(robot, turned, cam, True, 0) & ~_surface_mask(
                robot, q0, cam, None, 4
            )
            assert away.sum() > 1000 and drawn[away].mean() < 0.35

            # The elbow to its upper limit, through the page's keyboard.
            B.press_slider(page, "elbow", "End")
            j = robot.joint_names.index("elbow")
            B.wait_text(page, f"elbow {math.degrees(robot.upper[j]):+.1f}°", 60)
            after = B.settled_image(viewer, page).astype(int)
            q1 = viewer.pose()
            assert q1[j] == pytest.approx(robot.upper[j]) and np.allclose(np.delete(q1, j), 0)
            changed = np.abs(after - before).max(-1) > 40
            moving = _surface_mask(robot, q0, cam, True, 6) | _surface_mask(robot, q1, cam, True, 6)
            static = _surface_mask(robot, q0, cam, False, 0) & ~moving
            assert changed.sum() > 2000, "moving the elbow should change the picture"
            assert changed[moving].sum() > 0.9 * changed.sum(), "changes off the travelling links"
            # the learned surface of the static links is itself pose-dependent, a little
            assert changed[static].mean() < 0.1, "the static links should barely change"

            # One touch-any plan; its MuJoCo-verified distance appears on the page.
            B.open_tab(page, "Plan")
            B.click_button(page, "Plan")
            text = B.wait_text(page, "true distance (MuJoCo)", 90)
            res = viewer.last["plan"]
            assert res["task"] == "touch-any"
            assert f"{1e3 * res['true_distance_m']:.1f} mm" in text
            # independent of MuJoCo's distance query: the exact SDF at the sphere's centre
            gap = R.gt_sdf_numpy(robot, res["target"][None], res["qpos"])[0] - res["radius"]
            assert res["true_distance_m"] == pytest.approx(gap, abs=1e-3)
            assert abs(res["true_distance_m"]) < 0.01, "the plan should touch the sphere"
    finally:
        viewer.stop()
