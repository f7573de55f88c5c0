"""Meshing: marching cubes on analytic fields, the narrow band, components, export."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsm_jax.core.model import init_params
from vsm_jax.evaluation import mesh as M

CENTRE = np.array([0.05, -0.02, 0.4], np.float32)


def sphere_sdf(x, a):
    return jnp.linalg.norm(x - CENTRE) - a[0]


def two_spheres_sdf(x, a):
    d1 = jnp.linalg.norm(x - jnp.array([-0.2, 0.0, 0.4])) - a[0]
    d2 = jnp.linalg.norm(x - jnp.array([0.25, 0.0, 0.4])) - a[1]
    return jnp.minimum(d1, d2)


@pytest.mark.parametrize("narrow_band", [True, False])
def test_sphere_radius(narrow_band):
    r = 0.15
    m = M.extract_mesh(
        M.sdf_field(sphere_sdf, jnp.array([r])), resolution=64, narrow_band=narrow_band
    )
    h = M.make_grid(M.PAPER_SCENE_BOX, 64).spacing
    radii = np.linalg.norm(m.vertices - CENTRE, axis=1)
    # Vertices are linear interpolations of an exact distance: off by far less than a voxel.
    assert np.abs(radii - r).max() < 0.02 * h + 1e-5
    assert abs(m.area - 4 * np.pi * r**2) / (4 * np.pi * r**2) < 0.01
    tm = m.to_trimesh()
    assert tm.is_watertight and tm.volume > 0  # outward winding
    assert abs(tm.volume - 4 / 3 * np.pi * r**3) / (4 / 3 * np.pi * r**3) < 0.01


def test_narrow_band_matches_dense():
    f = M.sdf_field(sphere_sdf, jnp.array([0.1]))
    grid = M.make_grid(M.PAPER_SCENE_BOX, 48)
    dense, _ = M.evaluate_grid(f, grid, narrow_band=False)
    band, mask = M.evaluate_grid(f, grid, narrow_band=True)
    assert mask.mean() < 0.3
    assert np.array_equal(np.sign(dense), np.sign(band))
    np.testing.assert_allclose(band[mask], dense[mask], atol=1e-6)


def test_grid_isotropic_and_errors():
    g = M.make_grid(M.PAPER_SCENE_BOX, 256)
    assert g.shape[0] == g.shape[1] == 256 and g.shape[2] == 239
    assert np.isclose(g.spacing, 0.9 / 255)
    with pytest.raises(ValueError, match="scene_box"):
        M.make_grid(((0, 0, 0), (1, -1, 1)), 32)
    with pytest.raises(ValueError, match="resolution"):
        M.make_grid(M.PAPER_SCENE_BOX, 4)
    with pytest.raises(ValueError, match="grid"):
        M.marching_cubes(np.zeros((4, 4, 4)), g)


def test_largest_component():
    f = M.sdf_field(two_spheres_sdf, jnp.array([0.1, 0.05]))
    both = M.extract_mesh(f, resolution=64, min_component=0.1)
    one = M.extract_mesh(f, resolution=64)
    assert len(one.faces) < len(both.faces)
    assert np.all(one.vertices[:, 0] < 0)  # the big sphere, on the left
    assert np.any(both.vertices[:, 0] > 0)


def test_export_roundtrip(tmp_path):
    import trimesh

    m = M.extract_mesh(M.sdf_field(sphere_sdf, jnp.array([0.1])), resolution=32)
    for ext in ("ply", "glb"):
        p = M.export_mesh(m, tmp_path / f"s.{ext}")
        back = trimesh.load(p, force="mesh")
        assert len(back.faces) == len(m.faces)
    with pytest.raises(ValueError, match="ply"):
        M.export_mesh(m, tmp_path / "s.txt")


def test_model_field_plumbing():
    params = init_params(jax.random.PRNGKey(0))
    a = jnp.array([0.1, -0.2, 0.3, 0.0])
    f = M.model_field(params, a)
    pts = np.random.default_rng(0).uniform(-0.4, 0.4, (100, 3)).astype(np.float32)
    from vsm_jax.core.model import query_sdf

    want = jax.vmap(query_sdf, in_axes=(None, 0, None))(params, jnp.asarray(pts), a)
    np.testing.assert_allclose(M._eval_points(f, pts, 64), want, atol=1e-5)
    m = M.extract_mesh(f, resolution=16, chunk=4096)
    assert m.vertices.dtype == np.float32
    with pytest.raises(ValueError, match="joint angles"):
        M.model_field(params, jnp.zeros(3))
    with pytest.raises(ValueError, match="matmul_dtype"):
        M.model_field(params, a, "float16")


def test_sample_mesh_on_surface():
    m = M.extract_mesh(M.sdf_field(sphere_sdf, jnp.array([0.1])), resolution=48)
    p = M.sample_mesh(m, 5000, seed=1)
    assert p.shape == (5000, 3)
    assert np.abs(np.linalg.norm(p - CENTRE, axis=1) - 0.1).max() < 2e-3
    with pytest.raises(ValueError, match="empty"):
        M.sample_mesh(M.Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)), 10)
