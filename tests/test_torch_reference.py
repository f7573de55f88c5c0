"""The PyTorch reference of the paper's recipe (the speed baseline) against our JAX model and
loss: same weights and batch give the same field, x-gradient, loss terms and parameter
gradient. Skipped where torch is not installed (it is not a dependency of vsm_jax)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsm_jax.core.losses import LossConfig, batch_loss
from vsm_jax.core.model import ModelConfig, init_params, query_sdf

torch = pytest.importorskip("torch")
from vsm_jax.bench import torch_reference as TR  # noqa: E402


def _batch(params, rng, B=2, S=24, F=24, J=4):
    """One batch in metres/radians (ours) and the same in normalised units (torch's)."""
    n = rng.normal(size=(B, S, 3))
    metric = {
        "qpos": rng.uniform(-2, 2, (B, J)).astype(np.float32),
        "surf_x": rng.uniform([-0.3, -0.3, 0.1], [0.3, 0.3, 0.7], (B, S, 3)).astype(np.float32),
        "surf_n": (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32),
        "free_x": rng.uniform([-0.45, -0.45, 0], [0.45, 0.45, 0.84], (B, F, 3)).astype(np.float32),
    }
    metric["obs_x"], metric["obs_d"] = metric["free_x"], np.zeros((B, F), np.float32)
    nm = params["norm"]
    c, s, sa = (np.asarray(nm[k]) for k in ("center", "scale", "angle_scale"))
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float32))  # noqa: E731
    normed = {
        "qpos": t(metric["qpos"] * sa),
        "surf_x": t((metric["surf_x"] - c) * s),
        "surf_n": t(metric["surf_n"]),
        "free_x": t((metric["free_x"] - c) * s),
    }
    return metric, normed


def test_parameter_count_is_the_papers():
    assert TR.num_params(TR.make_model()) == 248_321
    assert TR.num_params(TR.make_model(TR.RefConfig(num_joints=6))) == 248_321 + 2 * 128


def test_siren_init_bounds():
    m = TR.make_model(seed=3)
    assert m.coord.linear.weight.abs().max() <= 1 / 3
    assert m.kin[0].linear.weight.abs().max() <= 1 / 4
    b = np.sqrt(6 / 256) / 30
    assert m.head[1].linear.weight.abs().max() <= b
    assert m.head[1].linear.weight.abs().max() > 0.9 * b  # uniform over the whole range
    assert m.out.weight.abs().max() <= b


@pytest.mark.parametrize("kin_omega0", [None, 3.0])
def test_matches_jax_model_and_loss(kin_omega0):
    torch.set_default_dtype(torch.float32)
    params = init_params(jax.random.PRNGKey(1), ModelConfig(kin_omega0=kin_omega0))
    model = TR.make_model(TR.RefConfig(kin_omega0=kin_omega0))
    TR.load_jax_params(model, params)
    metric, normed = _batch(params, np.random.default_rng(0))

    # field: torch works in normalised units, ours in metres (f_n = f * scale)
    terms, f, g = TR.loss_terms(model, normed)
    scale = float(params["norm"]["scale"])
    x = np.concatenate([metric["surf_x"], metric["free_x"]], 1)
    ours = jax.vmap(lambda xs, a: jax.vmap(lambda p: query_sdf(params, p, a))(xs))(
        x, metric["qpos"]
    )
    np.testing.assert_allclose(f.detach().numpy(), np.asarray(ours) * scale, atol=2e-5)
    gx = jax.vmap(lambda xs, a: jax.vmap(jax.grad(lambda p: query_sdf(params, p, a)))(xs))(
        x, metric["qpos"]
    )
    np.testing.assert_allclose(g.detach().numpy(), np.asarray(gx), rtol=1e-4, atol=1e-4)

    # loss terms and total: our paper loss is the same function
    cfg = LossConfig(kind="paper")
    total, ours_terms = batch_loss(params, cfg, {k: jnp.asarray(v) for k, v in metric.items()})
    for k in TR.WEIGHTS:
        np.testing.assert_allclose(
            float(terms[k].detach()), float(ours_terms[k]), rtol=2e-4, atol=1e-6
        )
    loss = TR.total_loss(terms)
    np.testing.assert_allclose(float(loss.detach()), float(total), rtol=2e-4)

    # parameter gradient (through the x-gradient) of the head's middle layer and the kin branch
    loss.backward()

    def jl(net):
        return batch_loss(
            {"net": net, "norm": params["norm"]},
            cfg,
            {k: jnp.asarray(v) for k, v in metric.items()},
        )[0]

    gj = jax.grad(jl)(params["net"])
    for name, lin in (("head_1", model.head[1].linear), ("kin_2", model.kin[2].linear)):
        want = np.asarray(gj[name]["kernel"]).T
        got = lin.weight.grad.numpy()
        assert np.linalg.norm(got - want) <= 2e-3 * np.linalg.norm(want), name


def test_train_step_reduces_loss():
    model = TR.make_model(seed=0)
    batch = TR.random_batch(2, 64, seed=1)
    step = TR.make_train_step(model, lr=1e-4)
    first = float(step(batch))
    for _ in range(15):
        last = float(step(batch))
    assert np.isfinite(last) and last < first


def test_load_rejects_other_architecture():
    params = init_params(jax.random.PRNGKey(0), ModelConfig(head_width=128, head_layers=2))
    with pytest.raises(ValueError):
        TR.load_jax_params(TR.make_model(), params)
