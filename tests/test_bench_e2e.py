"""The end-to-end run (`vsm_jax.bench.e2e`) at its tiny size: its streamed dataset is the one
`collect` writes, its training loop is the library's (`training.loop.train`, same params),
its checkpoint loads, and bad input is refused."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from vsm_jax import data as D
from vsm_jax.bench import e2e as E
from vsm_jax.training import checkpoint as ckpt
from vsm_jax.training import loop as T


@pytest.mark.slow
def test_tiny_run_matches_collect_and_train(tmp_path):
    cfg = E.CONFIGS["tiny"]
    rec = E.run(cfg, tmp_path / "run", log=lambda *_: None)

    # the record: every stage timed, metrics present and finite
    assert set(rec["stages_s"]) == {
        "startup_s",
        "setup_s",
        "compile_s",
        "collect_s",
        "step_compile_wait_s",
        "to_device_s",
        "train_s",
        "checkpoint_s",
    }
    assert rec["total_s"] >= sum(rec["stages_s"].values()) - 1e-6
    assert 0 < rec["step_compile_s"] < rec["total_s"]
    h = rec["heldout_travelling"]
    for k in ("surface_mm", "surface_wrong_mm", "offsurface_mm", "offsurface_wrong_mm"):
        assert np.isfinite(h[k]) and h[k] > 0
    assert json.loads((tmp_path / "run" / "e2e.json").read_text())["config"] == "tiny"

    # the streamed dataset on disk is what the ordinary collection writes
    mine = D.load_dataset(tmp_path / "run" / "data")
    ref = D.load_dataset(
        D.collect(
            tmp_path / "ref",
            poses=cfg.poses,
            width=cfg.width,
            height=cfg.height,
            points=cfg.points,
            off_points=cfg.off_points,
            shard_size=cfg.shard_size,
            seed=cfg.seed,
            progress=False,
        )
    )
    assert json.loads((tmp_path / "run/data/meta.json").read_text()) == json.loads(
        (tmp_path / "ref/meta.json").read_text()
    )
    for k in ("qpos", "points", "normals", "index", "off_points", "off_sdf"):
        np.testing.assert_allclose(getattr(mine, k), getattr(ref, k), atol=1e-6, err_msg=k)

    # the training loop gives the library loop's params (same init, schedule, batches)
    tcfg = dataclasses.replace(cfg.train, val_every=10**6, ckpt_every=10**6, seed=cfg.seed)
    model_cfg = dataclasses.replace(cfg.model, num_joints=ref.qpos.shape[1])
    want, _ = T.train(ref, tmp_path / "lib", tcfg, model_cfg, cfg.loss, progress=False)
    got = ckpt.load_checkpoint(tmp_path / "run" / "model")
    for a, b in zip(jax.tree_util.tree_leaves(got["net"]), jax.tree_util.tree_leaves(want["net"])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    hist = json.loads((tmp_path / "run" / "history.json").read_text())
    assert hist[-1]["step"] == cfg.train.steps and np.isfinite(hist[-1]["loss"])


def test_refuses_non_empty_directory(tmp_path):
    (tmp_path / "x").write_text("")
    with pytest.raises(ValueError, match="not an empty directory"):
        E.run(E.CONFIGS["tiny"], tmp_path)


@pytest.mark.parametrize(
    "over, match",
    [
        (dict(poses=5), "poses"),
        (dict(schedule="step"), "schedule"),
        (dict(final_lr_frac=2.0), "final_lr_frac"),
    ],
)
def test_config_validation(over, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(E.CONFIGS["tiny"], **over)


def test_linear_schedule_decays_to_final_fraction():
    cfg = dataclasses.replace(E.CONFIGS["tiny"], schedule="linear", final_lr_frac=0.1)
    opt = E.make_optimizer(cfg)  # the schedule is inside optax.adam: read it off the updates
    p = {"w": np.ones(3, np.float32)}
    s = opt.init(p)
    lrs = []
    for _ in range(cfg.train.steps + 1):  # update t uses the rate at step t
        g = {"w": np.ones(3, np.float32)}
        u, s = opt.update(g, s, p)
        lrs.append(-float(u["w"][0]))  # Adam's first step of a constant gradient is -lr
    # warm-up ramps from 0, the peak is reached, the last step's rate is 10 % of the peak
    assert lrs[0] == pytest.approx(0.0, abs=1e-12)
    assert max(lrs) == pytest.approx(cfg.train.lr, rel=1e-3)
    assert lrs[-1] == pytest.approx(0.1 * cfg.train.lr, rel=0.05)
