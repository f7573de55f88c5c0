"""The fused Pallas forward kernel (vsm_jax.fused), run through Pallas' interpreter on CPU:
the same field as the XLA model (`query_sdf`), for one pose or many, any point count."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsm_jax.core.model import ModelConfig, init_params, query_sdf
from vsm_jax.kernels import fused as fused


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
    with pytest.raises(ValueError, match="NaN"):
        fused.fused_sdf(trained, np.zeros((10, 3)), np.array([0, np.nan, 0, 0]), interpret=True)


# --- the Mosaic GPU kernel (vsm_jax.fused_wgmma): no interpreter exists for its warpgroup
# primitives, so on the CPU we check its operands (the weight chunks and per-pose vectors, read
# in the kernel's documented order) against the model, and that it lowers for CUDA.


def _emulate_wgmma(chunks, vec, x, C, H, n_hidden):
    """The kernel's dataflow in float64 numpy, reading the operands at the kernel's offsets
    (`fused_wgmma.rows`, chunks in `_plan`'s order): x f32[P, N, 3] -> field before the
    output bias."""
    from vsm_jax.kernels.wgmma import _CH, rows

    chunks, vec, x = (np.asarray(t, np.float64) for t in (chunks, vec, x))
    kc, kh = C // _CH, H // _CH
    r_w0, r_b, r_out = rows(kc, kh, n_hidden)
    out = []
    for p in range(x.shape[0]):
        v = vec[p]
        w0 = np.stack([np.concatenate([v[r_w0[d] + k] for k in range(kc)]) for d in range(3)])
        b0 = np.concatenate([v[r_b[0] + k] for k in range(kc)])
        h = np.sin(x[p] @ w0 + b0)
        c = 0
        for li in range(n_hidden + 1):
            nk = kc if li == 0 else kh
            cols = []
            for n in range(kh):
                z = sum(h[:, k * _CH : (k + 1) * _CH] @ chunks[c + k] for k in range(nk))
                cols.append(np.sin(z + v[r_b[li + 1] + n]))
                c += nk
            h = np.concatenate(cols, axis=1)
        w_out = np.concatenate([v[r_out + n] for n in range(kh)])
        out.append(h @ w_out)
    return np.stack(out)


def test_wgmma_operands_reproduce_the_model(trained):
    from vsm_jax.kernels import wgmma as fused_wgmma

    rng = np.random.default_rng(5)
    x = rng.uniform([-0.45, -0.45, 0.0], [0.45, 0.45, 0.84], (2, 300, 3)).astype(np.float32)
    a = rng.uniform(-1.5, 1.5, (2, 4)).astype(np.float32)
    folded = fused.fold(trained, jnp.asarray(a), "float32")
    chunks, vec = fused_wgmma.pack(folded)
    C, H = folded["w1"].shape
    n_hidden = len(folded["hidden"])
    assert chunks.shape == (2 + 4 * n_hidden, 128, 128) and vec.shape[1] % 8 == 0
    got = _emulate_wgmma(chunks, vec, x, C, H, n_hidden) + float(folded["b_out"][0])
    # bf16 weight chunks (the kernel's operands) against the f32 model: sub-millimetre
    err = np.abs(got - np.asarray(_reference(trained, x, a)))
    assert np.median(err) < 3e-4 and err.max() < 3e-3, (np.median(err), err.max())


def test_wgmma_kernel_lowers_for_cuda(trained):
    """Pallas -> Mosaic GPU lowering runs in Python: export for CUDA on this CPU catches API
    drift between jax versions and shape errors, though not ptxas or runtime ones."""
    from jax import export

    from vsm_jax.kernels import wgmma as fused_wgmma

    folded = fused.fold(trained, jnp.zeros((3, 4), jnp.float32))
    f = jax.jit(lambda fo, x: fused_wgmma.wgmma_forward(fo, x, num_sms=132))
    exp = export.export(f, platforms=["cuda"])(
        folded, jax.ShapeDtypeStruct((3, 1001, 3), jnp.float32)
    )
    assert "mosaic_gpu" in exp.mlir_module()
    # rings that would not repeat per tile (3), deadlock (1: an output block waits on 2
    # chunks before it frees any) or overflow shared memory (10)
    for slots in (3, 1, 10):
        with pytest.raises(ValueError, match="weight ring"):
            export.export(
                jax.jit(
                    lambda fo, x, s=slots: fused_wgmma.wgmma_forward(fo, x, slots=s, num_sms=132)
                ),
                platforms=["cuda"],
            )(folded, jax.ShapeDtypeStruct((3, 1001, 3), jnp.float32))


def test_wgmma_backend_choice_and_errors(trained, monkeypatch):
    from vsm_jax.kernels import wgmma as fused_wgmma

    assert fused_wgmma.supports(trained)  # the paper's widths: 128 and 256
    narrow = init_params(jax.random.PRNGKey(0), ModelConfig(head_width=64))
    assert not fused_wgmma.supports(narrow)
    two_coord = init_params(jax.random.PRNGKey(0), ModelConfig(coord_layers=2))
    assert not fused_wgmma.supports(two_coord)
    x, a = np.zeros((10, 3), np.float32), np.zeros(4, np.float32)
    with pytest.raises(ValueError, match="Hopper GPU only"):
        fused.fused_sdf(trained, x, a, backend="wgmma")
    with pytest.raises(ValueError, match="backend must be"):
        fused.fused_sdf(trained, x, a, backend="cuda")
    # auto on a Hopper GPU (faked: the call is recorded, not run): wgmma for the networks it
    # covers, the Triton kernel for the others
    calls = []

    def fake(folded, x, **kw):
        calls.append(folded["w1"].shape)
        return jnp.zeros(x.shape[:2])

    with monkeypatch.context() as m:
        m.setattr(fused, "_hopper", lambda: True)
        m.setattr(fused, "_on_gpu", lambda: True)
        m.setattr(fused_wgmma, "wgmma_forward", fake)
        fused.fused_sdf(trained, x, a)
        assert calls == [(128, 256)]
        six = init_params(jax.random.PRNGKey(0), ModelConfig(head_layers=2))  # 6 chunks
        fused.fused_sdf(six, x, a)
        assert len(calls) == 2 and fused_wgmma.default_slots(128, 256, 1) == 3
        wide = init_params(jax.random.PRNGKey(0), ModelConfig(head_width=512))
        assert not fused_wgmma.supports(wide)
    # auto on a machine without a Hopper GPU: the Triton kernel (interpreted here)
    got = fused.fused_sdf(trained, x[:4] + 0.1, a, block=16)
    ref = _reference(trained, (x[:4] + 0.1)[None], a[None])[0]
    assert np.abs(np.asarray(got) - np.asarray(ref)).max() < 2e-3
