"""Training: the jitted scanned step, sharding, checkpoints and resume (issue 3)."""

import dataclasses
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tests._synth import make_synth
from vsm_jax.core.losses import LossConfig
from vsm_jax.core.model import ModelConfig
from vsm_jax.robot import description as R
from vsm_jax.training import checkpoint as ckpt
from vsm_jax.training import loop as T
from vsm_jax.training.step import init_state, make_update_step, scan_steps

TINY = ModelConfig(coord_width=32, kin_width=32, kin_layers=2, head_width=32, head_layers=2)
CFG = T.TrainConfig(
    steps=40,
    batch_poses=2,
    surface_points=64,
    offsurface_points=64,
    lr=1e-3,
    steps_per_call=20,
    val_every=20,
    ckpt_every=20,
)
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def synth():
    return make_synth(R.load_robot(), n_poses=5, n_points=256, n_off=256)


def test_training_drives_loss_down(synth, tmp_path):
    cfg = dataclasses.replace(
        CFG,
        steps=300,
        batch_poses=3,
        surface_points=128,
        offsurface_points=128,
        steps_per_call=50,
        ckpt_every=300,
    )
    _, hist = T.train(synth, tmp_path, cfg, TINY, LossConfig(kind="metric"), progress=False)
    first, last = hist[0], hist[-1]
    assert last["loss"] < 0.5 * first["loss"]
    assert last["surface"] < 0.02  # normalised units (x 0.45 m): under 9 mm
    assert last["observed"] < 0.7 * first["observed"]
    assert "val_loss" in last and np.isfinite(last["val_loss"])
    assert (tmp_path / "model" / "params.npz").is_file() and (tmp_path / "300").is_dir()


def test_resume_continues_the_same_run(synth, tmp_path):
    full, _ = T.train(synth, tmp_path / "a", CFG, TINY, progress=False)
    # "Killed" after step 20: same config, stopped by the host callback.
    T.train(
        synth, tmp_path / "b", CFG, TINY, progress=False, callback=lambda step, p, r: step >= 20
    )
    resumed, hist = T.train(synth, tmp_path / "b", CFG, TINY, resume=True, progress=False)
    assert [h["step"] for h in hist] == [20, 40]
    assert ckpt.latest_step_dir(tmp_path / "b").name == "40"
    a = jax.tree_util.tree_leaves(full["net"])
    b = jax.tree_util.tree_leaves(resumed["net"])
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)


def test_checkpoint_roundtrip_identical_outputs(synth, tmp_path):
    params, _ = T.train(synth, tmp_path, dataclasses.replace(CFG, steps=20), TINY, progress=False)
    from vsm_jax.core.model import query_sdf

    x, a = np.array([0.1, 0.0, 0.3], np.float32), synth.qpos[0]
    # Bit-identical weights, then the same field: both trees go in as host arrays, since XLA
    # on a CPU may round differently (1 ulp) for device-resident and host inputs.
    host = lambda tree: jax.tree_util.tree_map(np.asarray, tree)  # noqa: E731
    want = host(params)
    for loaded in (
        ckpt.load_checkpoint(tmp_path),
        ckpt.load_checkpoint(tmp_path / "model"),
        ckpt.load_checkpoint(tmp_path / "20"),
    ):
        got = host(loaded)  # the same tree, every leaf's shape, dtype and bits
        jax.tree_util.tree_map(
            lambda g, w: np.testing.assert_array_equal(g, w, strict=True), got, want
        )
        assert float(query_sdf(got, x, a)) == float(query_sdf(want, x, a))


def test_corrupt_step_checkpoint_is_named(synth, tmp_path):
    T.train(synth, tmp_path, dataclasses.replace(CFG, steps=20), TINY, progress=False)
    for f in (tmp_path / "20" / "state").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="20"):
        ckpt.load_checkpoint(tmp_path / "20")


def test_bad_training_input(synth, tmp_path):
    no_off = dataclasses.replace(synth, off_points=None, off_sdf=None)
    with pytest.raises(ValueError, match="off_points"):
        T.train(no_off, tmp_path, CFG, TINY, LossConfig(kind="metric"), progress=False)
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o500)
    if os.access(ro, os.W_OK):  # root ignores permissions: use a path under a file instead
        ro = tmp_path / "file"
        ro.write_text("")
        ro = ro / "sub"
    with pytest.raises(OSError, match="not writable"):
        T.train(synth, ro, CFG, TINY, progress=False)


SHARDED = textwrap.dedent("""
    import dataclasses, os, sys, json
    sys.path.insert(0, {root!r})
    import jax, numpy as np
    from tests._synth import make_synth
    from vsm_jax.robot import description as R
    from vsm_jax.training import loop as T
    from vsm_jax.core.losses import LossConfig
    from tests.test_train import TINY, CFG
    assert len(jax.devices()) == 2, jax.devices()
    ds = make_synth(R.load_robot(), n_poses=5, n_points=256, n_off=256)
    opt = T.make_optimizer(CFG)
    # the default step, and the Pallas one (interpreted here), which runs per device under
    # shard_map: its parameter gradients must still be summed over both devices' poses
    for gi, cfg in (("auto", CFG), ("fused", dataclasses.replace(CFG, steps_per_call=3))):
        cfg = dataclasses.replace(cfg, grad_impl=gi)
        out = {{}}
        for n in (1, 2):
            mesh = T.data_mesh(jax.devices()[:n])
            state = T.init_state(jax.random.PRNGKey(0), TINY, opt, ds.scene_box, mesh)
            data = T.device_data(ds, mesh)
            step = T.make_train_step(cfg, LossConfig(), opt, mesh, TINY)
            state, m = step(state, data)
            out[n] = (np.asarray(m["loss"]), [np.asarray(x) for x in jax.tree_util.tree_leaves(state.params)])
        np.testing.assert_allclose(out[1][0], out[2][0], rtol=2e-5)
        for a, b in zip(out[1][1], out[2][1]):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    # and the parameter gradient itself (Adam's updates hide its scale): the Pallas loss's
    # on two devices against one
    from jax.sharding import NamedSharding, PartitionSpec as P
    from vsm_jax.core.losses import batch_loss
    from vsm_jax.kernels.fused import PallasGemm
    m1, m2 = T.data_mesh(jax.devices()[:1]), T.data_mesh()
    params = T.init_state(jax.random.PRNGKey(0), TINY, opt, ds.scene_box, m1).params
    batch = T.draw_batch(jax.random.PRNGKey(5), T.device_data(ds, m1), CFG, True)
    def grad(mesh, b):
        p = jax.device_put(params, NamedSharding(mesh, P()))
        loss = lambda net: batch_loss({{**p, "net": net}}, LossConfig(), b, (None, None), "manual", mesh, PallasGemm())[0]
        return jax.jit(jax.grad(loss))(p["net"])
    g1 = grad(m1, batch)
    g2 = grad(m2, jax.device_put(batch, NamedSharding(m2, P("data"))))
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6 * float(np.abs(a).max()))
    print("SHARDED_OK")
""")


def test_two_device_sharded_step_equals_one_device():
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu"
    )
    r = subprocess.run(
        [sys.executable, "-c", SHARDED.format(root=str(ROOT))],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert "SHARDED_OK" in r.stdout, r.stdout + r.stderr


def test_update_step_is_sgd_on_what_moves():
    """The one update-step factory against plain gradient descent written out: only
    params[train_key] moves, masked weights stay, the key is split once per step, and
    scan_steps equals the steps one by one."""
    target = jnp.array([1.0, -2.0, 3.0])

    def loss_fn(params, key, scale):  # 0.5 * scale * |w - target|^2, + a key-dependent zero
        w = params["net"]["w"]  # the loss sees all params; only "net" moves
        return 0.5 * scale * jnp.sum((w - target) ** 2) + 0.0 * jax.random.uniform(key), {
            "w0": w[0]
        }

    lr, mask = 0.1, {"w": jnp.array([1.0, 1.0, 0.0])}
    opt = optax.sgd(lr)
    step = make_update_step(
        loss_fn, opt, has_aux=True, train_key="net", grad_mask=mask, grad_norm=True
    )
    params = {"net": {"w": jnp.zeros(3)}, "norm": {"c": jnp.ones(2)}}
    s0 = init_state(params, opt, jax.random.PRNGKey(0), train_key="net")
    s1, m = step(s0, 2.0)
    want = -lr * 2.0 * (0.0 - target) * mask["w"]
    np.testing.assert_allclose(s1.params["net"]["w"], want, rtol=1e-6)
    np.testing.assert_array_equal(s1.params["norm"]["c"], params["norm"]["c"])
    assert int(s1.step) == 1 and float(m["w0"]) == 0.0
    np.testing.assert_allclose(m["loss"], 0.5 * 2.0 * 14.0, rtol=1e-6)
    np.testing.assert_allclose(m["grad_norm"], np.linalg.norm(2.0 * np.array([1.0, 2.0])))
    np.testing.assert_array_equal(s1.rng, jax.random.split(s0.rng)[0])
    s3, ms = jax.jit(scan_steps(step, 3))(s0, 2.0)
    s = s0
    for _ in range(3):
        s, _ = step(s, 2.0)
    np.testing.assert_allclose(s3.params["net"]["w"], s.params["net"]["w"], rtol=1e-6)
    assert ms["loss"].shape == (3,) and int(s3.step) == 3
    for unroll in (2, 3):  # steps unrolled a loop iteration: the same steps and keys
        su, mu = jax.jit(scan_steps(step, 3, unroll))(s0, 2.0)
        np.testing.assert_allclose(su.params["net"]["w"], s.params["net"]["w"], rtol=1e-6)
        np.testing.assert_array_equal(su.rng, s.rng)
        np.testing.assert_allclose(mu["loss"], ms["loss"], rtol=1e-6)


def _same(p, q) -> bool:
    return all(
        np.array_equal(np.asarray(a), np.asarray(b))
        for a, b in zip(jax.tree_util.tree_leaves(p["net"]), jax.tree_util.tree_leaves(q["net"]))
    )


def test_a_run_directory_holds_one_run(synth, tmp_path):
    """A second training into a used directory is refused; --overwrite replaces the old run
    entirely (none of its steps left to be pruned into or loaded), and the directory then
    loads the new run's final model."""
    first, _ = T.train(synth, tmp_path, CFG, TINY, progress=False)  # steps 20, 40
    short = dataclasses.replace(CFG, steps=20, seed=1)
    with pytest.raises(FileExistsError, match="already holds a training run.*--overwrite"):
        T.train(synth, tmp_path, short, TINY, progress=False)
    assert _same(ckpt.load_checkpoint(tmp_path), first)  # the refused run changed nothing
    second, hist = T.train(synth, tmp_path, short, TINY, progress=False, overwrite=True)
    assert [p.name for p in ckpt.step_dirs(tmp_path)] == ["20"] and len(hist) == 1
    assert not _same(first, second)
    for path in (tmp_path, tmp_path / "model", tmp_path / "20"):
        assert _same(ckpt.load_checkpoint(path), second), path
    with pytest.raises(ValueError, match="exclude each other"):
        T.train(synth, tmp_path, short, TINY, progress=False, overwrite=True, resume=True)


def test_resume_refuses_another_network(synth, tmp_path):
    T.train(synth, tmp_path, dataclasses.replace(CFG, steps=20), TINY, progress=False)
    wider = dataclasses.replace(TINY, head_width=48)
    with pytest.raises(ValueError, match="head_width=32, now 48"):
        T.train(synth, tmp_path, CFG, wider, progress=False, resume=True)


def test_pruning_keeps_the_step_just_written(tmp_path):
    """Steps after the one written belong to an abandoned continuation (e.g. a corrupt step
    that resume skipped): they go, the new step stays, then only the newest `keep`."""
    state = {"step": np.int32(0), "w": np.zeros(3, np.float32)}
    for s in (100, 200, 300):
        ckpt.save_state(tmp_path, s, {**state, "step": np.int32(s)})
    ckpt.save_state(tmp_path, 150, {**state, "step": np.int32(150)}, keep=2)
    assert [p.name for p in ckpt.step_dirs(tmp_path)] == ["100", "150"]
    assert int(ckpt.restore_state(tmp_path / "150")["step"]) == 150


def test_training_parameters_are_checked_upfront():
    for bad in (
        dict(steps=0),
        dict(batch_poses=0),
        dict(surface_points=-1),
        dict(lr=float("nan")),
        dict(lr=0.0),
        dict(schedule="linear"),
        dict(grad_impl="fast"),
        dict(steps_per_call=0),
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            dataclasses.replace(CFG, **bad)


def test_a_failed_write_names_the_path(tmp_path, monkeypatch):
    import errno

    from vsm_jax.core.model import init_params

    params = init_params(jax.random.PRNGKey(0), TINY)

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ckpt.np, "savez", full)
    with pytest.raises(OSError, match=f"cannot write {tmp_path / 'm' / 'params.npz'}: No space"):
        ckpt.export_model(params, tmp_path / "m")
    assert not list((tmp_path / "m").glob("*.tmp"))


def test_the_model_domain_travels_in_params(synth, tmp_path):
    params, _ = T.train(synth, tmp_path, dataclasses.replace(CFG, steps=20), TINY, progress=False)
    from vsm_jax.core.model import check_query, model_domain

    robot = R.load_robot()
    for p in (params, ckpt.load_checkpoint(tmp_path), ckpt.load_checkpoint(tmp_path / "model")):
        d = model_domain(p)
        np.testing.assert_array_equal(np.asarray(d["joint_lower"]), robot.lower)
        np.testing.assert_array_equal(np.asarray(d["joint_upper"]), robot.upper)
        np.testing.assert_allclose(np.asarray(d["box_min"]), synth.scene_box[0])
        with pytest.raises(ValueError, match="outside the model's joint box"):
            check_query(p, np.zeros(3) + [0, 0, 0.3], np.degrees(robot.upper) * 0.5)
