"""The hand-written backward pass of the field and its x-gradient (vsm_jax.fieldgrad), the
training step's core: checked against finite differences and against jax's autodiff."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsm_jax.core import model as M
from vsm_jax.core.fieldgrad import fast_sincos, field_and_grad
from vsm_jax.core.losses import LossConfig, batch_loss

SMALL = M.ModelConfig(coord_width=32, kin_width=32, kin_layers=2, head_width=48, head_layers=3)


@pytest.fixture(scope="module")
def setup():
    p = M.init_params(jax.random.PRNGKey(0), SMALL)
    kx, ka = jax.random.split(jax.random.PRNGKey(1))
    x = jax.random.uniform(kx, (2, 40, 3), minval=-0.3, maxval=0.6)
    a = jax.random.uniform(ka, (2, 4), minval=-2.0, maxval=2.0)
    k = jax.vmap(lambda q: M.kinematic_features(p, q))(a)
    return p, x, a, k


def test_fast_sincos_matches_numpy():
    z = np.linspace(-300, 300, 2_000_001, dtype=np.float32)
    s, c = fast_sincos(jnp.asarray(z))
    assert np.abs(np.asarray(s) - np.sin(z.astype(np.float64))).max() < 3e-7
    assert np.abs(np.asarray(c) - np.cos(z.astype(np.float64))).max() < 3e-7


def test_values_match_the_model_and_finite_differences(setup):
    p, x, a, k = setup
    f, g = field_and_grad(p, x, k)
    s = float(p["norm"]["scale"])
    q = jax.vmap(jax.vmap(M.query_sdf, in_axes=(None, 0, None)), in_axes=(None, 0, 0))
    np.testing.assert_allclose(np.asarray(f) / s, np.asarray(q(p, x, a)), atol=2e-6)
    # g against central differences of query_sdf (metres per metre)
    h = 1e-3
    fd = np.stack(
        [(q(p, x + h * e, a) - q(p, x - h * e, a)) / (2 * h) for e in np.eye(3, dtype=np.float32)],
        -1,
    )
    np.testing.assert_allclose(np.asarray(g), fd, atol=2e-2 * np.abs(fd).max())


def _loss(fn, p, x, a, wf, wg):
    """A nonlinear scalar of (f, g), like the training loss."""
    k = jax.vmap(lambda q: M.kinematic_features(p, q))(a)
    f, g = fn(p, x, k)
    return jnp.sum(wf * f) + jnp.sum(wg * g) + jnp.sum(jnp.sin(3 * g)) + jnp.sum(f**2)


def _autodiff(p, x, k):
    s = p["norm"]["scale"]

    def one(xx, kk):
        v, g = jax.value_and_grad(lambda y: M.sdf_from_features(p, y, kk))(xx)
        return v * s, g

    return jax.vmap(jax.vmap(one, in_axes=(0, None)))(x, k)


def test_parameter_gradients_match_finite_differences_and_autodiff(setup):
    p, x, a, _ = setup
    wf = jax.random.normal(jax.random.PRNGKey(3), x.shape[:2])
    wg = jax.random.normal(jax.random.PRNGKey(4), x.shape)
    grads = jax.grad(lambda net, x, a: _loss(field_and_grad, {**p, "net": net}, x, a, wf, wg),
                     argnums=(0, 1, 2))(p["net"], x, a)  # fmt: skip
    # 1) a directional derivative by central differences along a random direction
    leaves, tree = jax.tree_util.tree_flatten(p["net"])
    keys = jax.random.split(jax.random.PRNGKey(5), len(leaves))
    v = jax.tree_util.tree_unflatten(
        tree, [jax.random.normal(kk, t.shape) * jnp.std(t) for kk, t in zip(keys, leaves)]
    )
    eps = 1e-3

    def at(t):
        net = jax.tree_util.tree_map(lambda w, d: w + t * d, p["net"], v)
        return _loss(field_and_grad, {**p, "net": net}, x, a, wf, wg)

    fd = (at(eps) - at(-eps)) / (2 * eps)
    an = sum(
        jnp.sum(gl * vl)
        for gl, vl in zip(jax.tree_util.tree_leaves(grads[0]), jax.tree_util.tree_leaves(v))
    )
    np.testing.assert_allclose(float(an), float(fd), rtol=2e-2)
    # 2) every leaf, and the gradients in x and a, against jax.grad of jax.grad
    ref = jax.grad(lambda net, x, a: _loss(_autodiff, {**p, "net": net}, x, a, wf, wg),
                   argnums=(0, 1, 2))(p["net"], x, a)  # fmt: skip
    for got, want in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_allclose(
            np.asarray(got), np.asarray(want), atol=1e-5 * float(np.abs(want).max()) + 1e-7
        )


@pytest.mark.parametrize("kind", ["metric", "paper"])
def test_batch_loss_manual_equals_autodiff(setup, kind):
    p, x, a, _ = setup
    rng = np.random.default_rng(0)
    n = rng.normal(size=(2, 20, 3)).astype(np.float32)
    batch = {
        "qpos": a,
        "surf_x": x[:, :20],
        "surf_n": jnp.asarray(n / np.linalg.norm(n, axis=-1, keepdims=True)),
        "free_x": x[:, 20:],
        "obs_x": x[:, 20:],
        "obs_d": jnp.asarray(rng.uniform(0, 0.1, (2, 20)).astype(np.float32)),
    }
    lc = LossConfig(kind=kind)

    def run(impl, compute=(None, None)):
        f = lambda net: batch_loss({**p, "net": net}, lc, batch, compute, impl)  # noqa: E731
        return jax.value_and_grad(f, has_aux=True)(p["net"])

    (l0, t0), g0 = run("autodiff")
    (l1, t1), g1 = run("manual")
    np.testing.assert_allclose(float(l1), float(l0), rtol=1e-5)
    for name in t0:
        np.testing.assert_allclose(float(t1[name]), float(t0[name]), rtol=1e-5, atol=1e-7)
    flat = lambda g: np.concatenate([np.ravel(t) for t in jax.tree_util.tree_leaves(g)])  # noqa: E731
    np.testing.assert_allclose(flat(g1), flat(g0), atol=1e-5 * np.abs(flat(g0)).max())
    # bf16 GEMMs and kept activations + the polynomial sine: the same descent direction
    (_, _), gb = run("manual", ("bfloat16", "fast"))
    c = flat(gb) @ flat(g0) / np.linalg.norm(flat(gb)) / np.linalg.norm(flat(g0))
    assert c > 0.99


def test_bad_input(setup):
    p, x, _, k = setup
    with pytest.raises(ValueError, match="matmul_dtype"):
        field_and_grad(p, x, k, matmul_dtype="float16")
    with pytest.raises(NotImplementedError, match="attached part"):
        field_and_grad({**p, "attached": {}}, x, k)
    with pytest.raises(ValueError, match=r"x \(P, N, 3\)"):
        field_and_grad(p, x[0], k)
    with pytest.raises(ValueError, match="kinematic features"):
        field_and_grad(p, x, k[:1])
    with pytest.raises(ValueError, match="grad_impl"):
        batch_loss(p, LossConfig(), {}, grad_impl="numeric")


@pytest.mark.parametrize(
    "tile",
    [
        {"block_k": None, "col_first": False, "col_sums": False},
        {"block_k": 16, "stages": 2, "block_n": 16, "col_first": True, "col_sums": True},
        {"block_n": 16, "fuse_last": True},
        {
            "block_n": 16,
            "fuse_last": True,
            "wgrad": True,
            "wgrad_block_k": 16,
            "wgrad_block_m": 16,
            "wgrad_block_n": 16,
        },
        {"block_n": 16, "fuse_last": True, "sweeps": True, "sweep_block": 16},
        {"block_n": 16, "fuse_last": True, "fuse_out": True},
        {"block_n": 16, "block_k": 16, "fuse_last": True, "fuse_out": True, "fuse_coord": True},
        {"block_n": 16, "block_k": 16, "fuse_last": True, "fuse_out": True, "ins_first": True},
        {"block_n": 16, "fuse_wgrad": True, "fuse_wgrad_block": 16, "fuse_wgrad_block_n": 16},
        {
            "block_n": 16,
            "block_k": 16,
            "fuse_last": True,
            "fuse_out": True,
            "fuse_coord": True,
            "fuse_wgrad": True,
            "fuse_wgrad_block": 16,
            "fuse_wgrad_block_n": 16,
        },
        {"block_n": 16, "block_k": 16, "fuse_coord": True, "coord_recompute": True},
        {
            "block_n": 16,
            "block_k": 16,
            "fuse_last": True,
            "fuse_out": True,
            "fuse_coord": True,
            "coord_recompute": True,
            "fuse_wgrad": True,
            "fuse_wgrad_block": 16,
            "fuse_wgrad_block_n": 16,
        },
        {
            "block_n": 16,
            "block_k": 16,
            "fuse_last": True,
            "fuse_out": True,
            "fuse_coord": True,
            # a table entry per kind and one for a GEMM shape: other tiles and paddings
            # (40 points a pose to 64 for the 32-point steps) than their neighbours'
            "tiles": (
                ("zbar", 32, 16, None, 4, 1),
                ("mul2:32x48", 16, 16, 16, 4, 2),
                ("coord", 32, 16, 16, 4, 2),
                ("last", 16, None, None, 4, 1),
            ),
        },
    ],
    ids=[
        "one-k-row-first-xla-sums",
        "k-loop-col-first-sums",
        "fused-last-layer",
        "fused-last-and-weight-grads",
        "forward-and-x-sweep-kernels",
        "fused-output-layer",
        "fused-coordinate-and-output-layers",
        "residuals-read-before-the-gemm",
        "weight-grads-in-the-backward-kernels",
        "every-fusion-and-weight-grads-in-kernels",
        "coordinate-sines-formed-again",
        "every-fusion-and-coordinate-sines-formed-again",
        "per-step-tiles",
    ],
)
def test_pallas_epilogue_kernels_match_autodiff(setup, tile):
    """gemm=PallasGemm (each GEMM and its elementwise neighbours in one Pallas kernel; run by
    the interpreter here) against jax.grad of jax.grad, points padded to the kernel's tile;
    with the K dimension in one block, row tiles first and the bias sums left to XLA, and as
    a loop over 16-wide K tiles with 16-column tiles launched column-first and the bias
    gradient's sums taken in the zbar kernel; with the last layer's adjoint in one kernel
    (`fuse_last`: z̄_L and the sums for its bias and the output weights from the GEMM); and
    with each layer's weight gradient summed by its own kernel (`wgrad`: 16 x 16 tiles of the
    32 x 48 and 48 x 48 gradients); and with the forward pass and the x-sweep each one kernel
    over all layers (`sweeps`, 16-point tiles: 40 points a pose padded to 48); and with f and
    d_L from the last forward layer's kernel (`fuse_out`: the row sums of 16-column tiles),
    and the coordinate layer inside the first head layer's kernel too (`fuse_coord`: sin z0
    as the A operand in 16-wide K blocks, its residuals written by the first column tile);
    and with the residual tiles read before the GEMM (`ins_first`); and with both terms of
    each layer's weight gradient summed inside the "mul2"/"last" and "zbar" kernels
    (`fuse_wgrad`: 16-point row tiles walked in splits, 16-column shares), without and with
    the other fusions; and with sin z0 and cos z0 not kept but formed again from x by the
    steps that read them (`coord_recompute`), alone and with every other fusion; and with
    a per-step tile table (`tiles`)."""
    from vsm_jax.kernels.config import KernelConfig
    from vsm_jax.kernels.fused import PallasGemm

    gemm = PallasGemm(KernelConfig(**tile))
    p, x, a, _ = setup
    wf = jax.random.normal(jax.random.PRNGKey(3), x.shape[:2])
    wg = jax.random.normal(jax.random.PRNGKey(4), x.shape)

    def pallas(p, x, k):
        return field_and_grad(p, x, k, gemm=gemm)

    got = jax.value_and_grad(lambda net: _loss(pallas, {**p, "net": net}, x, a, wf, wg))(p["net"])
    ref = jax.value_and_grad(lambda net: _loss(_autodiff, {**p, "net": net}, x, a, wf, wg))(
        p["net"]
    )
    np.testing.assert_allclose(float(got[0]), float(ref[0]), rtol=1e-5)
    for g, r in zip(jax.tree_util.tree_leaves(got[1]), jax.tree_util.tree_leaves(ref[1])):
        np.testing.assert_allclose(np.asarray(g), np.asarray(r), atol=1e-5 * float(np.abs(r).max()))


@pytest.mark.parametrize(
    "fuse_out,recompute",
    [(False, False), (True, False), (True, True)],
    ids=["last", "last-and-out", "last-out-and-coordinate-sines-formed-again"],
)
def test_fused_last_step_in_xla_matches_autodiff(setup, fuse_out, recompute):
    """The "last" step (`XlaGemm(fuse_last=True)`), and with it the "out" step (f and d_L
    from the last forward layer's GEMM), and with those the coordinate layer's sines formed
    again from x where they are read (`coord_recompute`: the "mul0" and "zbar0" steps): the
    same gradients as jax.grad of jax.grad, in f32 and (as a descent direction) with bf16
    GEMMs and residuals."""
    from vsm_jax.core.fieldgrad import XlaGemm

    p, x, a, _ = setup
    wf = jax.random.normal(jax.random.PRNGKey(6), x.shape[:2])
    wg = jax.random.normal(jax.random.PRNGKey(7), x.shape)

    def grads(fg):
        return jax.value_and_grad(lambda net: _loss(fg, {**p, "net": net}, x, a, wf, wg))(p["net"])

    fused = XlaGemm(fuse_last=True, fuse_out=fuse_out, coord_recompute=recompute)
    got = grads(lambda p, x, k: field_and_grad(p, x, k, gemm=fused))
    ref = grads(_autodiff)
    np.testing.assert_allclose(float(got[0]), float(ref[0]), rtol=1e-5)
    for g, r in zip(jax.tree_util.tree_leaves(got[1]), jax.tree_util.tree_leaves(ref[1])):
        np.testing.assert_allclose(np.asarray(g), np.asarray(r), atol=1e-5 * float(np.abs(r).max()))
    bf = grads(lambda p, x, k: field_and_grad(p, x, k, "bfloat16", "bfloat16", gemm=fused))
    flat = lambda g: np.concatenate([np.ravel(t) for t in jax.tree_util.tree_leaves(g)])  # noqa: E731
    c = flat(bf[1]) @ flat(ref[1]) / np.linalg.norm(flat(bf[1])) / np.linalg.norm(flat(ref[1]))
    assert c > 0.99


def test_auto_grad_impl_is_the_hand_written_backward_off_gpu():
    """ "auto" picks the Pallas step only on GPUs with bf16 matmuls: on this CPU (where Pallas
    would run in its interpreter) it is the XLA hand-written backward, and jax.grad of jax.grad
    for a network that backward does not cover; explicit choices stay."""
    from vsm_jax.training.loop import resolve_grad_impl

    bf16 = M.ModelConfig(matmul_dtype="bfloat16")
    assert jax.default_backend() == "cpu"
    assert resolve_grad_impl("auto", bf16) == "manual"
    assert resolve_grad_impl("auto", None) == "manual"
    for gi in ("manual", "fused", "autodiff"):
        assert resolve_grad_impl(gi, bf16) == gi
    # a network field_and_grad does not cover trains through jax.grad of jax.grad
    two = M.ModelConfig(coord_layers=2)
    with pytest.raises(NotImplementedError):
        field_and_grad(M.init_params(jax.random.PRNGKey(0), two), jnp.zeros((1, 4, 3)), None)
    assert resolve_grad_impl("auto", two) == "autodiff"


def test_coordinate_products_run_in_full_f32(setup):
    """The coordinate layer x W_0 (K = 3) and g = d_0 W_0^T (N = 3) in full f32: at XLA's
    default, f32 products run in TF32 on recent GPUs (~1e-3 relative, ~1e-2 rad of phase at
    omega0 = 30). Checked in the step's jaxpr: the coordinate layer is no dot_general (three
    f32 multiply-adds), g's carries Precision.HIGHEST; and x W_0 matches float64."""
    p, x, _, k = setup
    jaxpr = jax.make_jaxpr(lambda x: field_and_grad(p, x, k))(x)

    def eqns(j):  # every equation, inside the custom VJP's and jit's own jaxprs too
        for e in j.eqns:
            yield e
            for v in e.params.values():
                for sub in v if isinstance(v, (tuple, list)) else (v,):
                    inner = getattr(sub, "jaxpr", sub)
                    if hasattr(inner, "eqns"):
                        yield from eqns(inner)

    dots = [e for e in eqns(jaxpr.jaxpr) if e.primitive.name == "dot_general"]

    def three_wide(e):
        return any(v.aval.shape[-1] == 3 for v in e.invars) or e.outvars[0].aval.shape[-1] == 3

    coord = [e for e in dots if three_wide(e)]
    assert len(coord) == 1 and coord[0].outvars[0].aval.shape[-1] == 3  # g = d_0 W_0^T
    assert coord[0].params["precision"] == (jax.lax.Precision.HIGHEST,) * 2
    from vsm_jax.core.fieldgrad import _coord_mm

    w0 = np.asarray(p["net"]["coord_0"]["kernel"], np.float64)
    got = np.asarray(_coord_mm(x, jnp.asarray(w0, jnp.float32)), np.float64)
    want = np.asarray(x, np.float64) @ w0
    np.testing.assert_allclose(got, want, rtol=0, atol=4e-7 * np.abs(want).max())
