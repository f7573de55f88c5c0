"""The self-model network, query_sdf, losses and checkpoints (issue 3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

try:
    from jax import enable_x64
except ImportError:  # older jax
    from jax.experimental import enable_x64

from vsm_jax.core.losses import LossConfig, sdf_loss_terms
from vsm_jax.core.model import (
    PAPER_SCENE_BOX,
    ModelConfig,
    check_query,
    init_params,
    model_domain,
    num_params,
    query_sdf,
    query_sdf_checked,
    with_domain,
)
from vsm_jax.training import checkpoint as ckpt

TINY = ModelConfig(coord_width=32, kin_width=32, kin_layers=2, head_width=32, head_layers=2)


@pytest.fixture(scope="module")
def params():
    return init_params(jax.random.PRNGKey(0))


def test_paper_parameter_count(params):
    assert num_params(params) == 248_321


def test_siren_init_statistics(params):
    net = params["net"]
    w0 = np.asarray(net["coord_0"]["kernel"])  # first layer: U(+-1/fan_in)
    assert np.abs(w0).max() <= 1 / 3 + 1e-7 and np.abs(w0).max() > 0.3
    w = np.asarray(net["head_1"]["kernel"])  # hidden: U(+-sqrt(6/fan_in)/omega0)
    bound = np.sqrt(6 / 256) / 30
    assert np.abs(w).max() <= bound + 1e-7
    np.testing.assert_allclose(w.std(), bound / np.sqrt(3), rtol=0.02)
    # SIREN's point: with arcsine-distributed inputs, omega0 * W h is ~N(0, 1) at every layer.
    h = jnp.sin(jax.random.uniform(jax.random.PRNGKey(1), (8192, 256), minval=-np.pi, maxval=np.pi))
    z = np.asarray(30 * (h @ net["head_1"]["kernel"]))
    assert 0.9 < z.std() < 1.1 and abs(z.mean()) < 0.05


def _reference_network(net, x_n, a_n, kin_omega0=30.0):
    """The paper's network written out by hand: concat(C(x), K(a)) -> head -> linear."""

    def layer(h, name, om=30.0):
        return np.sin(
            om * (h @ np.asarray(net[name]["kernel"], np.float64) + np.asarray(net[name]["bias"]))
        )

    c = layer(x_n, "coord_0")
    k = a_n
    for i in range(4):
        k = layer(k, f"kin_{i}", kin_omega0)
    h = np.concatenate([c, k])
    for i in range(3):
        h = layer(h, f"head_{i}")
    return float((h @ np.asarray(net["out"]["kernel"]) + np.asarray(net["out"]["bias"]))[0])


def test_query_sdf_matches_network_on_normalised_inputs(params):
    x = np.array([0.12, -0.05, 0.31])
    a = np.array([0.3, -0.4, 1.0, 0.2])
    n = params["norm"]
    np.testing.assert_allclose(float(n["scale"]), 1 / 0.45, rtol=1e-6)
    x_n = (x - np.array([0.0, 0.0, 0.42])) / 0.45  # scene box centre, largest half-extent
    raw = _reference_network(params["net"], x_n, a / np.pi)
    got = float(query_sdf(params, jnp.asarray(x, jnp.float32), jnp.asarray(a, jnp.float32)))
    np.testing.assert_allclose(got, raw * 0.45, rtol=1e-3, atol=2e-6)


def test_kinematic_branch_frequency_is_its_own():
    """kin_omega0 sets the kinematic net's frequency alone, travels in params["norm"], and
    survives export -> load."""
    p = init_params(jax.random.PRNGKey(5), ModelConfig(kin_omega0=3.0))
    assert float(p["norm"]["kin_omega0"]) == 3.0 and float(p["norm"]["omega0"]) == 30.0
    x = np.array([0.1, 0.2, 0.3])
    a = np.array([0.5, -0.2, 0.1, 0.9])
    x_n = (x - np.array([0.0, 0.0, 0.42])) / 0.45
    raw = _reference_network(p["net"], x_n, a / np.pi, kin_omega0=3.0)
    got = float(query_sdf(p, jnp.asarray(x, jnp.float32), jnp.asarray(a, jnp.float32)))
    np.testing.assert_allclose(got, raw * 0.45, rtol=1e-3, atol=2e-6)
    # hidden kinematic layers are SIREN-initialised for their own frequency
    bound = np.sqrt(6 / 128) / 3.0
    w = np.asarray(p["net"]["kin_1"]["kernel"])
    assert np.abs(w).max() <= bound + 1e-7 and np.abs(w).max() > 0.9 * bound


def test_gradients_match_finite_differences(params):
    with enable_x64():
        p64 = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), params)
        x = jnp.array([0.1, 0.05, 0.3], jnp.float64)
        a = jnp.array([0.2, -0.3, 0.5, 0.1], jnp.float64)
        gx, ga = jax.grad(query_sdf, argnums=(1, 2))(p64, x, a)
        h = 1e-6
        for i in range(3):
            e = jnp.zeros(3, jnp.float64).at[i].set(h)
            fd = (query_sdf(p64, x + e, a) - query_sdf(p64, x - e, a)) / (2 * h)
            np.testing.assert_allclose(float(gx[i]), float(fd), rtol=1e-5, atol=1e-8)
        for j in range(4):
            e = jnp.zeros(4, jnp.float64).at[j].set(h)
            fd = (query_sdf(p64, x, a + e) - query_sdf(p64, x, a - e)) / (2 * h)
            np.testing.assert_allclose(float(ga[j]), float(fd), rtol=1e-5, atol=1e-8)


def test_jit_vmap_grad_finite_at_edge_cases(params):
    xs = jnp.array(
        [[0, 0, 0.42], [0.45, 0.45, 0.84], [-0.45, -0.45, 0.0], [3.0, -3.0, 5.0], [0, 0, 0]],
        jnp.float32,
    )
    a_lim = jnp.array([np.pi, 1.9722, -1.6232, 1.7453], jnp.float32)
    f = jax.jit(jax.vmap(query_sdf, in_axes=(None, 0, None)))
    g = jax.jit(jax.vmap(jax.grad(query_sdf, argnums=(1, 2)), in_axes=(None, 0, None)))
    assert np.all(np.isfinite(np.asarray(f(params, xs, a_lim))))
    gx, ga = g(params, xs, a_lim)
    assert np.all(np.isfinite(np.asarray(gx))) and np.all(np.isfinite(np.asarray(ga)))
    # The kinematic branch is evaluated once per pose, not once per point.
    jaxpr = jax.make_jaxpr(jax.vmap(query_sdf, in_axes=(None, 0, None)))(params, xs, a_lim)
    kin_dots = [
        e
        for e in jaxpr.jaxpr.eqns
        if e.primitive.name == "dot_general" and e.outvars[0].aval.shape == (128,)
    ]
    assert len(kin_dots) >= 3  # unbatched (128,) outputs: K(a) computed on the pose alone


def test_sphere_sdf_loss_is_near_its_minimum():
    r, scale = 0.1, 1 / 0.45
    rng = np.random.default_rng(0)
    d = rng.normal(size=(512, 3))
    n = d / np.linalg.norm(d, axis=1, keepdims=True)
    surf = jnp.asarray(r * n, jnp.float32)
    free = jnp.asarray(rng.uniform(-0.45, 0.45, (512, 3)), jnp.float32)
    obs_d = jnp.linalg.norm(free, axis=-1) - r

    def sphere(radius):
        return lambda x: jnp.sqrt(jnp.sum(x * x)) - radius

    for kind in ("metric", "paper"):
        cfg = LossConfig(kind=kind)
        w = cfg.weights()

        def total(f, cfg=cfg, w=w):
            t = sdf_loss_terms(f, cfg, surf, jnp.asarray(n, jnp.float32), free, free, obs_d, scale)
            return sum(w[k] * float(v) for k, v in t.items()), t

        best, t = total(sphere(r))
        assert (
            float(t["surface"]) < 1e-6 and float(t["normal"]) < 1e-6 and float(t["eikonal"]) < 1e-5
        )
        worse, _ = total(sphere(r + 0.01))
        assert worse > best + 10


def test_bad_query_input_raises(params):
    with pytest.raises(ValueError, match="shape"):
        check_query(params, np.zeros(2), np.zeros(4))
    with pytest.raises(ValueError, match="shape"):
        check_query(params, np.zeros(3), np.zeros(5))
    with pytest.raises(ValueError, match="shape"):
        check_query(params, np.zeros(1), np.zeros(4))  # would broadcast to three coordinates
    with pytest.raises(ValueError, match="NaN"):
        check_query(params, np.zeros(3), np.array([0, np.nan, 0, 0.0]))
    with pytest.raises(ValueError, match="NaN"):
        check_query(params, np.array([0.0, np.inf, 0.2]), np.zeros(4))
    for bad in (np.array([True, False, True]), np.zeros(3, np.complex64), np.array(["a"] * 3)):
        with pytest.raises(ValueError, match="real numbers"):
            check_query(params, bad, np.zeros(4))


LIMITS = (np.array([-3.14, -1.88, -1.88, -1.75]), np.array([3.14, 1.97, 1.62, 2.15]))


@pytest.fixture(scope="module")
def bounded():
    return with_domain(init_params(jax.random.PRNGKey(1), TINY), PAPER_SCENE_BOX, *LIMITS)


def test_check_query_holds_the_model_to_its_domain(bounded):
    x, a = np.array([0.1, 0.0, 0.3]), np.array([0.3, -0.2, 0.5, 0.1])
    check_query(bounded, x, a)  # inside both boxes
    check_query(bounded, np.array(PAPER_SCENE_BOX[1]), LIMITS[0])  # on the faces
    check_query(bounded, np.stack([x, x]), np.stack([a, a]))  # batched
    with pytest.raises(ValueError, match=r"joint 2 angle 30 rad .*\[-1.88, 1.62\].*degrees"):
        check_query(bounded, x, np.array([0.3, -0.2, 30.0, 0.1]))
    with pytest.raises(ValueError, match=r"joint 0 angle 3.3 rad is outside"):
        check_query(bounded, x, np.array([3.3, 0, 0, 0]))
    with pytest.raises(ValueError, match=r"x \(0.1, 0, -0.15\) m is outside the model's scene"):
        check_query(bounded, np.array([0.1, 0.0, -0.15]), a)
    with pytest.raises(ValueError, match="scene box"):
        check_query(bounded, np.stack([x, [0.6, 0, 0.3]]), a)
    # params without a domain (fresh from init_params) are checked for shape and values only
    check_query(init_params(jax.random.PRNGKey(1), TINY), np.array([0.1, 0.0, -0.15]), a * 100)


def test_query_sdf_stays_pure_and_the_checked_path_runs_under_checkify(bounded):
    from jax.experimental import checkify

    x, a = jnp.array([0.1, 0.0, 0.3]), jnp.array([0.3, -0.2, 0.5, 0.1])
    # query_sdf: unchecked, jit-able, NaN in -> NaN out (no host callback, no error)
    assert np.isnan(float(jax.jit(query_sdf)(bounded, x.at[0].set(jnp.nan), a)))
    checked = checkify.checkify(jax.jit(query_sdf_checked))
    err, d = checked(bounded, x, a)
    assert err.get() is None
    assert float(d) == float(jax.jit(query_sdf)(bounded, x, a))  # the same computation
    for xx, aa, msg in (
        (x.at[1].set(jnp.nan), a, "x contains NaN"),
        (x, a.at[2].set(30.0), "outside the model's joint box"),
        (x.at[2].set(-0.2), a, "outside the model's scene box"),
    ):
        err, _ = checked(bounded, xx, aa)
        assert err.get() is not None and msg in err.get(), msg
        with pytest.raises(Exception, match=msg):
            err.throw()
    # batched under vmap: the failing element is found
    xs = jnp.stack([x, x.at[0].set(0.9)])
    err, ds = checkify.checkify(jax.jit(jax.vmap(query_sdf_checked, (None, 0, None))))(
        bounded, xs, a
    )
    assert ds.shape == (2,) and "scene box" in err.get()
    with pytest.raises(ValueError, match="vmap for batches"):
        query_sdf_checked(bounded, xs, a)
    assert (
        model_domain(bounded) is not None
        and model_domain(init_params(jax.random.PRNGKey(0))) is None
    )


def test_export_load_identical_outputs(tmp_path):
    p = init_params(jax.random.PRNGKey(3), TINY)
    ckpt.export_model(p, tmp_path / "m", {"note": "test"})
    q = ckpt.load_checkpoint(tmp_path / "m")
    x, a = jnp.array([0.1, 0.0, 0.2]), jnp.array([0.1, 0.2, 0.3, 0.4])
    # Bit-identical weights, then the same field on host arrays for both (XLA on a CPU may
    # round device-resident and host inputs 1 ulp apart).
    p, q = (jax.tree_util.tree_map(np.asarray, t) for t in (p, q))
    jax.tree_util.tree_map(lambda u, v: np.testing.assert_array_equal(u, v, strict=True), p, q)
    assert float(query_sdf(p, x, a)) == float(query_sdf(q, x, a))


def test_missing_and_corrupt_checkpoints(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ckpt.load_checkpoint(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no params.npz"):
        ckpt.load_checkpoint(tmp_path / "empty")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "params.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="corrupt"):
        ckpt.load_checkpoint(bad)
    p = init_params(jax.random.PRNGKey(3), TINY)
    p["net"]["out"]["bias"] = p["net"]["out"]["bias"] * np.nan
    ckpt.export_model(p, tmp_path / "nan")
    with pytest.raises(ValueError, match="non-finite"):
        ckpt.load_checkpoint(tmp_path / "nan")


def test_fast_sine_matches_sine_and_model_outputs(params):
    from vsm_jax.core.sine import fast_sin

    x = np.linspace(-300, 300, 200_001).astype(np.float32)
    assert (
        np.abs(
            np.asarray(fast_sin(jnp.asarray(x)), np.float64) - np.sin(x.astype(np.float64))
        ).max()
        < 3e-7
    )
    pts = jax.random.uniform(jax.random.PRNGKey(2), (256, 3), minval=-0.4, maxval=0.4) + jnp.array(
        [0, 0, 0.42]
    )
    a = jnp.array([0.5, -0.2, 0.3, 0.1])
    f = jax.vmap(query_sdf, in_axes=(None, 0, None, None, None))
    exact = np.asarray(f(params, pts, a, "float32", "exact"))
    for md, tol in (("float32", 1e-5), ("bfloat16", 3e-3)):
        got = np.asarray(f(params, pts, a, md, "fast"))
        assert np.abs(got - exact).max() < tol * max(1.0, np.abs(exact).max() / 0.01), md
