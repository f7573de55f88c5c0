"""The robot's exact geometry in JAX against MuJoCo itself: the hinge-chain and MJX geom
posers against mj_kinematics, and the exact SDF against mj_geomDistance; any robot file
(a six-joint STL arm among props, a URDF) loaded with defaults derived from the file."""

import json
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from tests import _robots
from vsm_jax.core.box import SceneBox
from vsm_jax.robot import cameras as camlib
from vsm_jax.robot import geometry as G
from vsm_jax.robot.description import (
    ee_position,
    forward,
    load_robot,
    make_chain_fk,
    make_geom_poser,
    make_gt_sdf,
    mujoco_sphere_distance,
    robot_cameras,
    robot_record,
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


# --------------------------------------------------------------------------- any robot by path


@pytest.fixture(scope="module")
def arm_file(tmp_path_factory):
    return _robots.write_arm(tmp_path_factory.mktemp("arm"))


@pytest.fixture(scope="module")
def arm(arm_file):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the part of the arm below its floor
        return load_robot(arm_file)


def test_defaults_come_from_the_file(arm):
    m = arm.model
    assert arm.joint_names == ("j1", "j2", "j3", "j4", "j5", "j6")  # not the props' joints
    np.testing.assert_allclose(
        arm.lower[[0, 1, 3, 5]], [-np.pi, -np.pi / 2, -np.pi, -0.02], atol=1e-6
    )
    np.testing.assert_allclose(arm.upper[[0, 1, 3, 5]], [np.pi, np.pi / 2, np.pi, 0.02], atol=1e-6)
    bodies = {arm.body_name(b) for b in arm.geom_body}
    assert bodies == {"base", "link1", "link2", "link3", "link4", "finger"}
    names = {m.geom(g).name for g in range(m.ngeom)}
    assert "table" not in names and m.nbody == 7  # props and the world's box are gone
    types = set(m.geom_type[arm.geom_ids].tolist())
    assert types == {G.MESH, G.CYLINDER, G.ELLIPSOID}
    # travelling: the body of the third moved joint (link3) and below
    assert {arm.body_name(b) for b in arm.travelling_bodies} == {"link3", "link4", "finger"}
    assert arm.ee_name == "tip"  # the deepest body's site
    assert arm.camera_names == camlib.PAPER_RIG and arm.source["cameras"] == "rig"
    assert "vsm_floor" in names and arm.floor_z <= 0 and arm.floor_z > -1e-3


def test_generated_box_and_rig_see_the_whole_robot(arm):
    box = arm.scene_box
    assert box.lo[2] == pytest.approx(arm.floor_z)
    lo, hi = G.geometry_bounds(arm, sample_qpos(arm, 64, seed=9))
    assert np.all(lo[:2] > np.array(box.lo[:2])) and np.all(hi < np.array(box.hi))
    corners = np.array(
        [
            [x, y, z]
            for x in (box.lo[0], box.hi[0])
            for y in (box.lo[1], box.hi[1])
            for z in (box.lo[2], box.hi[2])
        ]
    )
    for cam in robot_cameras(arm, 160, 120):
        uv, z = (np.asarray(a) for a in camlib.project(jnp.asarray(corners, jnp.float32), cam))
        assert np.all(z > 0)
        assert np.all((uv >= -0.5) & (uv <= np.array([159.5, 119.5])))
    top = robot_cameras(arm, 160, 120)[-1]
    assert np.allclose(np.asarray(top.T_base_cam)[:3, 2], [0, 0, -1], atol=1e-9)


def test_mjx_depth_of_the_mesh_arm_matches_opengl(arm):
    """MJX ray casting of a robot with geom pairs MJX cannot collide (cylinder against mesh),
    its rays cast in chunks that do not divide the image, against MuJoCo's renderer."""
    from vsm_jax import data
    from vsm_jax.robot.kinematics import full_qpos

    cams = robot_cameras(arm, 40, 30)[:2]
    qpos = full_qpos(arm, sample_qpos(arm, 1, seed=3))[0]
    rig = data.stack_cameras(cams)
    q = jnp.asarray(qpos, jnp.float32)
    a = np.asarray(jax.jit(data.make_mjx_depth(arm.model, rig, ray_chunk=173))(q))
    whole = np.asarray(jax.jit(data.make_mjx_depth(arm.model, rig, ray_chunk=40 * 30))(q))
    np.testing.assert_allclose(a, whole, rtol=0, atol=1e-6)  # the chunks keep every pixel's place
    gl = data.GLDepth(arm.model, cams)
    try:
        b = gl(qpos)
    finally:
        gl.close()
    both = np.isfinite(a) & np.isfinite(b)
    assert both.sum() > 100
    assert np.mean(np.isfinite(a) != np.isfinite(b)) < 0.03  # silhouette pixels only
    assert np.median(np.abs(a[both] - b[both])) < 2e-3  # OpenGL's tessellated cylinder ring
    with pytest.raises(ValueError, match="ray_chunk"):
        data.make_mjx_depth(arm.model, rig, ray_chunk=0)


def test_ray_chunks_bound_the_depth_memory(arm):
    """Casting a camera's rays in chunks bounds the (ray, triangle) table: XLA's own memory
    analysis of the compiled depth shrinks with the chunk."""
    from vsm_jax import data
    from vsm_jax.robot.kinematics import full_qpos

    rig = data.stack_cameras(robot_cameras(arm, 64, 48)[:1])
    q = jnp.asarray(full_qpos(arm, sample_qpos(arm, 1, seed=0))[0], jnp.float32)

    def temp_bytes(chunk):
        fn = jax.jit(data.make_mjx_depth(arm.model, rig, ray_chunk=chunk))
        return fn.lower(q).compile().memory_analysis().temp_size_in_bytes

    whole, eighth = temp_bytes(64 * 48), temp_bytes(64 * 48 // 8)
    assert eighth < 0.3 * whole, (eighth, whole)


def _dot_precisions(jaxpr) -> list:
    out = []
    for e in jaxpr.eqns:
        if e.primitive.name == "dot_general":
            out.append(e.params.get("precision"))
        for v in e.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    out += _dot_precisions(inner)
    return out


def test_depth_and_ground_truth_ask_for_f32_products(arm):
    """Every matrix product of the MJX depth and the exact SDF of a mesh robot asks for full
    f32: a GPU's default TF32 rounds a mesh's triangles, seen from a metre away, to ~0.5 mm."""
    from vsm_jax import data
    from vsm_jax.robot.kinematics import full_qpos

    rig = data.stack_cameras(robot_cameras(arm, 8, 6)[:1])
    q = jnp.asarray(full_qpos(arm, sample_qpos(arm, 1, seed=0))[0], jnp.float32)
    render = data.make_mjx_depth(arm.model, rig)
    depth = jax.make_jaxpr(render)(q).jaxpr
    sdf = jax.make_jaxpr(make_gt_sdf(arm))(jnp.zeros(3), q[jnp.asarray(arm.qpos_adr)]).jaxpr
    cfg = data.ObserveConfig(points=32, off_points=16, ref_points=32)
    obs = jax.make_jaxpr(lambda d: data.observe_depth(d, rig, jax.random.key(0), cfg))(
        jnp.full((1, 6, 8), 1.0)
    ).jaxpr
    for name, jaxpr in (("depth", depth), ("sdf", sdf), ("observe", obs)):
        precisions = _dot_precisions(jaxpr)
        assert precisions, name  # the meshes' projections, the back-projection are products
        highest = jax.lax.Precision.HIGHEST
        ok = [all(x == highest for x in (p if isinstance(p, tuple) else (p,))) for p in precisions]
        assert all(ok), (name, set(precisions))


def test_overrides(arm_file):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = load_robot(arm_file, joints="j2,j3", ee="link4", travelling="link2", cameras="rig")
    assert r.joint_names == ("j2", "j3")
    assert {r.body_name(b) for b in r.travelling_bodies} == {"link2", "link3", "link4", "finger"}
    q = sample_qpos(r, 3, seed=1)
    d = forward(r, q[0])
    ee_body = mujoco.mj_name2id(r.model, mujoco.mjtObj.mjOBJ_BODY, "link4")
    np.testing.assert_allclose(ee_position(r, q[0]), d.xpos[ee_body], atol=1e-6)
    fk = jax.jit(make_chain_fk(r))
    for qi in q:  # the chain FK follows MuJoCo through the held joints and the slide joint
        np.testing.assert_allclose(fk(jnp.asarray(qi))[2], ee_position(r, qi), atol=2e-6)
    box = ((-0.6, -0.6, 0.0), (0.6, 0.6, 0.9))
    r2 = load_robot(arm_file, scene_box=box, root_body="link1")
    assert r2.scene_box == SceneBox.of(box) and "base" not in {
        r2.body_name(b) for b in r2.geom_body
    }


def test_chain_fk_with_slide_and_two_joints_per_body(arm):
    fk = jax.jit(make_chain_fk(arm))
    for q in sample_qpos(arm, 4, seed=3):
        d = forward(arm, q)
        pos, rot, ee = fk(jnp.asarray(q))
        np.testing.assert_allclose(pos, d.geom_xpos[arm.geom_ids], atol=3e-6)
        np.testing.assert_allclose(
            np.asarray(rot).reshape(-1, 9), d.geom_xmat[arm.geom_ids], atol=3e-6
        )
        np.testing.assert_allclose(ee, d.site_xpos[arm.ee_site], atol=3e-6)


def test_record_reloads_the_same_robot(arm):
    rec = robot_record(arm)
    assert json.loads(json.dumps(rec)) == rec
    r = load_robot(rec)
    assert r.joint_names == arm.joint_names and r.scene_box == arm.scene_box
    assert r.ee_name == arm.ee_name and r.camera_names == arm.camera_names
    np.testing.assert_array_equal(r.geom_ids, arm.geom_ids)
    with pytest.raises(ValueError, match="no longer matches"):
        load_robot({**rec, "upper": [1.0] * 6})


def test_urdf_with_package_paths_and_visual_geometry(tmp_path):
    r = load_robot(_robots.write_urdf(tmp_path))
    assert r.joint_names == ("shoulder", "spin")
    np.testing.assert_allclose([r.lower[1], r.upper[1]], [-np.pi, np.pi])  # continuous
    assert all(r.model.geom_type[g] == G.MESH for g in r.geom_ids)  # the visual meshes
    assert len(r.geom_ids) == 3  # one per link: collision copies dropped
    assert r.source["ee"] == "tool_link"  # a fixed link kept as a body


ERRORS = [
    (dict(joints="j1,nope"), ValueError, "joint 'nope' not in"),
    (dict(joints="prop_free"), ValueError, "free joint"),
    (dict(root_body="nobody"), ValueError, "'nobody' is not a body"),
    (dict(ee="nothing"), ValueError, "neither a site nor a body"),
    (dict(scene_box="0,0,0,0.05,0.05,0.05"), ValueError, "robot larger than the scene box"),
    (dict(scene_box="0,0,0,1,1"), ValueError, "six numbers|two finite"),
    (dict(cameras="missing.json"), FileNotFoundError, "cameras file"),
    (dict(cameras="file"), ValueError, "no world-fixed camera"),
]


@pytest.mark.parametrize("kw,exc,match", ERRORS)
def test_bad_input_is_one_clear_error(arm_file, kw, exc, match):
    txt = arm_file.read_text().replace("<freejoint/>", '<freejoint name="prop_free"/>')
    f = arm_file.with_name("arm_named.xml")
    f.write_text(txt)
    with pytest.raises(exc, match=match) as e:
        load_robot(f, **kw)
    assert "\n" not in str(e.value)


def test_bad_files_are_one_clear_error(tmp_path, arm_file):
    (tmp_path / "meshes").mkdir()
    f = _robots.write_arm(tmp_path)
    (tmp_path / "meshes" / "l3.stl").unlink()
    with pytest.raises(FileNotFoundError, match="mesh file 'l3.stl'"):
        load_robot(f)
    still = tmp_path / "still.xml"
    still.write_text('<mujoco><worldbody><body><geom size="0.1"/></body></worldbody></mujoco>')
    with pytest.raises(ValueError, match="no movable joint"):
        load_robot(still)
    ball = tmp_path / "ball.xml"
    ball.write_text(
        '<mujoco><worldbody><body><joint name="b" type="ball"/><geom size="0.1"/></body>'
        "</worldbody></mujoco>"
    )
    with pytest.raises(ValueError, match="ball joint"):
        load_robot(ball, joints=["b"])
    with pytest.raises(FileNotFoundError, match="not found"):
        load_robot(tmp_path / "nope.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body><geom type='box'/>")
    with pytest.raises(ValueError, match="could not load"):
        load_robot(bad)
