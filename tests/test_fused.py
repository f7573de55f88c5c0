"""The fused Pallas forward kernel (vsm_jax.fused), run through Pallas' interpreter on CPU:
the same field as the XLA model (`query_sdf`), for one pose or many, any point count."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsm_jax import fused
from vsm_jax.model import ModelConfig, init_params, query_sdf


def _reference(params, x, a):
    return jax.vmap(lambda xx, aa: jax.vmap(lambda p: query_sdf(params, p, aa))(xx))(x, a)


@pytest.fixture(scope="module")
def trained():
    import vsm_jax

    return vsm_jax.load_pretrained()


def test_fused_matches_model_f32_many_poses(trained):
    rng = np.random.default_rng(0)
    # 3 poses x 150 points: not a multiple of the tile, so the padding path runs
    x = rng.uniform([-0.45, -0.45, 0.0], [0.45, 0.45, 0.84], (3, 150, 3)).astype(np.float32)
    a = rng.uniform(-1.5, 1.5, (3, 4)).astype(np.float32)
    got = fused.fused_sdf(trained, x, a, matmul_dtype="float32", interpret=True, block=64)
    assert got.shape == (3, 150)
    np.testing.assert_allclose(got, _reference(trained, x, a), atol=2e-6)  # metres


@pytest.mark.parametrize("split", [1, 2])
def test_fused_bf16_close_to_f32_and_single_pose(trained, split):
    rng = np.random.default_rng(1)
    x = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.6], (200, 3)).astype(np.float32)
    a = np.array([0.4, -0.3, 0.6, -1.0], np.float32)
    got = fused.fused_sdf(trained, x, a, interpret=True, block=64, split=split)
    ref = _reference(trained, x[None], a[None])[0]
    err = np.abs(np.asarray(got) - np.asarray(ref))
    # bf16 operands with f32 accumulation: sub-millimetre against a ~2 mm accurate model
    assert got.shape == (200,) and np.median(err) < 3e-4 and err.max() < 2e-3


def test_fused_other_widths_and_depths():
    cfg = ModelConfig(
        coord_width=32, kin_width=16, kin_layers=2, head_width=64, head_layers=2, kin_omega0=3.0
    )
    params = init_params(jax.random.PRNGKey(3), cfg)
    x = jax.random.uniform(jax.random.PRNGKey(4), (2, 40, 3), minval=-0.4, maxval=0.4)
    a = jnp.array([[0.1, 0.2, -0.3, 0.4], [1.0, -1.0, 0.5, 0.0]])
    got = fused.fused_sdf(params, x, a, matmul_dtype="float32", interpret=True, block=16)
    np.testing.assert_allclose(got, _reference(params, x, a), atol=2e-6)


def test_fused_bad_shapes(trained):
    with pytest.raises(ValueError, match="fused_sdf takes"):
        fused.fused_sdf(trained, np.zeros((10, 2)), np.zeros(4), interpret=True)
    with pytest.raises(ValueError, match="fused_sdf takes"):
        fused.fused_sdf(trained, np.zeros((2, 10, 3)), np.zeros((3, 4)), interpret=True)
