"""Exact geometry for every geom type against MuJoCo itself: signed distances of boxes,
spheres, capsules, cylinders and ellipsoids against mj_geomDistance, a non-convex mesh against
mj_ray and its analytic shape, surface samples on the surface and uniform in area."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial import cKDTree

from tests import _robots
from vsm_jax.robot import geometry as G

PRIMS = [  # (MJCF geom, type)
    ('type="box" size="0.05 0.03 0.02"', G.BOX),
    ('type="sphere" size="0.04"', G.SPHERE),
    ('type="capsule" size="0.02 0.05"', G.CAPSULE),
    ('type="cylinder" size="0.03 0.04"', G.CYLINDER),
    ('type="ellipsoid" size="0.06 0.035 0.02"', G.ELLIPSOID),
    ('type="ellipsoid" size="0.05 0.05 0.02"', G.ELLIPSOID),  # oblate: two equal axes
]
R_PROBE = 0.004


def _model(geom: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(
        f"""<mujoco><worldbody>
        <geom name="g" {geom} pos="0.01 -0.02 0.03" euler="0.4 -0.3 1.1"/>
        <body name="probe" mocap="true"><geom name="p" type="sphere" size="{R_PROBE}"/></body>
        </worldbody></mujoco>"""
    )


def _local(m, d, x):
    return (x - d.geom_xpos[0]) @ d.geom_xmat[0].reshape(3, 3)


@pytest.mark.parametrize("geom,gtype", PRIMS)
def test_primitive_sdf_matches_mj_geom_distance(geom, gtype):
    """Outside a convex geom, sdf(x) - r is MuJoCo's distance to a probe sphere of radius r."""
    m = _model(geom)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 3))
    x = d.geom_xpos[0] + x / np.linalg.norm(x, axis=1, keepdims=True) * rng.uniform(
        0.07, 0.12, (40, 1)
    )
    sdf = np.asarray(G.geom_sdf(gtype, m.geom_size[0], _local(m, d, x)))
    fromto = np.zeros(6)
    mj = []
    for xi in x:
        d.mocap_pos[0] = xi
        mujoco.mj_kinematics(m, d)
        mj.append(mujoco.mj_geomDistance(m, d, 0, 1, 1.0, fromto))
    np.testing.assert_allclose(sdf - R_PROBE, mj, atol=2e-5)


@pytest.mark.parametrize("geom,gtype", [p for p in PRIMS if p[1] in (G.CYLINDER, G.ELLIPSOID)])
def test_primitive_sdf_inside_and_on_the_surface(geom, gtype):
    """On the surface samples the SDF is 0; inside it is minus the distance to the nearest of
    many surface samples (a brute-force oracle), and its gradient has unit length."""
    m = _model(geom)
    local = G.geom_local_mesh(m, 0)
    rng = np.random.default_rng(1)
    surf = G.project_to_surface(gtype, m.geom_size[0], G.sample_triangles(local, 400_000, rng)[0])
    on = np.asarray(G.geom_sdf(gtype, m.geom_size[0], surf[:512]))
    assert np.abs(on).max() < 2e-6
    inside = surf[:512] * rng.uniform(0.2, 0.95, (512, 1))
    sdf = np.asarray(G.geom_sdf(gtype, m.geom_size[0], inside))
    brute = cKDTree(surf).query(inside)[0]
    assert np.all(sdf < 0)
    np.testing.assert_allclose(-sdf, brute, atol=5e-4)  # brute force is an upper bound
    assert np.all(-sdf <= brute + 1e-6)
    grad = jax.vmap(jax.grad(lambda p: G.geom_sdf(gtype, m.geom_size[0], p)))(jnp.asarray(inside))
    assert np.allclose(np.linalg.norm(np.asarray(grad), axis=1), 1.0, atol=1e-3)


@pytest.fixture(scope="module")
def l_mesh_model(tmp_path_factory):
    folder = tmp_path_factory.mktemp("lmesh")
    _robots.l_prism().export(folder / "l.stl")
    xml = f"""<mujoco><asset><mesh name="l" file="{folder / "l.stl"}"/></asset><worldbody>
      <geom name="g" type="mesh" mesh="l" pos="0.02 0.01 0.05" euler="30 20 -50"/>
      <site name="file_frame" pos="0.02 0.01 0.05" euler="30 20 -50"/>
      </worldbody></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def _mesh_sdf_and_grad(m, d, x):
    """The robot module's mesh SDF (and its x-gradient) on world points."""
    tri, seg = _tri(m, d)
    f = jax.jit(jax.vmap(jax.value_and_grad(lambda p: G._meshes_sdf(tri, seg, 1, p)[0])))
    s, g = f(jnp.asarray(x, jnp.float32))
    return np.asarray(s), np.asarray(g)


def test_mesh_sdf_against_mj_ray_and_the_shape(l_mesh_model):
    """A non-convex L prism: inside/outside from containment matches the analytic shape;
    outside, MuJoCo's ray towards the closest point hits at the SDF, and no ray in any
    direction hits closer; magnitudes match the union of the L's two boxes."""
    m = l_mesh_model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    # the L in its file's frame (MuJoCo re-centres the mesh; the site marks the file frame)
    R, t = d.site_xmat[0].reshape(3, 3), d.site_xpos[0]
    w, th, h = 0.04, 0.02, 0.03
    rng = np.random.default_rng(2)
    file_pts = rng.uniform([-0.02, -0.02, -0.02], [0.1, 0.1, 0.05], (3000, 3))
    in_l = ((file_pts[:, 2] > 0) & (file_pts[:, 2] < h)) & (
        (
            (file_pts[:, 0] > 0)
            & (file_pts[:, 0] < 2 * w)
            & (file_pts[:, 1] > 0)
            & (file_pts[:, 1] < th)
        )
        | (
            (file_pts[:, 0] > 0)
            & (file_pts[:, 0] < th)
            & (file_pts[:, 1] > 0)
            & (file_pts[:, 1] < 2 * w)
        )
    )
    world = file_pts @ R.T + t
    sdf, grads = _mesh_sdf_and_grad(m, d, world)
    edge = np.abs(sdf) < 1e-4
    assert np.array_equal((sdf < 0)[~edge], in_l[~edge])

    # union of the L's two boxes, in the file frame: exact outside
    def box(p, lo, hi):
        c, e = (lo + hi) / 2, (hi - lo) / 2
        q = np.abs(p - c) - e
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)

    union = np.minimum(
        box(file_pts, np.array([0, 0, 0]), np.array([2 * w, th, h])),
        box(file_pts, np.array([0, 0, 0]), np.array([th, 2 * w, h])),
    )
    out = ~in_l & (union > 1e-3)
    np.testing.assert_allclose(sdf[out], union[out], atol=2e-6)
    # mj_ray from outside points: towards the closest point (-gradient) it hits at the SDF
    # (where that point is inside a face: a ray aimed at an edge may slip past it), and no
    # ray in any direction hits closer
    L = _robots.l_prism()
    sharp = L.face_adjacency_edges[L.face_adjacency_angles > 1e-3]
    ea, eb = (L.vertices[sharp[:, k]] @ R.T + t for k in (0, 1))
    far_pts, far_sdf, g = world[out][:60], sdf[out][:60], grads[out][:60]
    assert np.allclose(np.linalg.norm(g, axis=1), 1, atol=1e-4)
    geomid = np.zeros(1, np.int32)
    checked = 0
    for p, gi, s in zip(far_pts, g, far_sdf):
        q = p - s * gi
        u = np.clip(np.sum((q - ea) * (eb - ea), 1) / np.sum((eb - ea) ** 2, 1), 0, 1)
        if np.linalg.norm(ea + u[:, None] * (eb - ea) - q, axis=1).min() > 1e-3:
            hit = mujoco.mj_ray(m, d, p, -gi, None, 1, -1, geomid)
            assert abs(hit - s) < 1e-5
            checked += 1
        for v in rng.normal(size=(8, 3)):
            r = mujoco.mj_ray(m, d, p, v / np.linalg.norm(v), None, 1, -1, geomid)
            assert r < 0 or r >= s - 1e-6
    assert checked >= 10


def _tri(m, d):
    tri = G.geom_local_mesh(m, 0).triangles
    posed = tri @ d.geom_xmat[0].reshape(3, 3).T + d.geom_xpos[0]
    pad = (-len(posed)) % G._TRI_CHUNK
    far = np.full((pad, 3, 3), 1e6)
    far[:, 1, 0] += 1
    far[:, 2, 1] += 1
    return (
        jnp.asarray(np.concatenate([posed, far]), jnp.float32),
        jnp.asarray(np.r_[np.zeros(len(posed)), np.ones(pad)], jnp.int32),
    )


def test_surface_samples_are_area_uniform_and_on_the_surface():
    """Samples of a cylinder land on it, split between caps and side by area."""
    m = _model('type="cylinder" size="0.03 0.04"')
    surf = G.project_to_surface(
        G.CYLINDER,
        m.geom_size[0],
        G.sample_triangles(G.geom_local_mesh(m, 0), 40_000, np.random.default_rng(3))[0],
    )
    assert np.abs(np.asarray(G.geom_sdf(G.CYLINDER, m.geom_size[0], surf))).max() < 2e-6
    cap = np.abs(np.abs(surf[:, 2]) - 0.04) < 1e-9
    r, hh = 0.03, 0.04
    assert abs(cap.mean() - 2 * np.pi * r * r / (2 * np.pi * r * r + 2 * np.pi * r * 2 * hh)) < 0.01
