"""The commands as a user meets them: runs that cannot overwrite each other, bad options and
files refused upfront with one line naming the problem, a corrupt newest checkpoint skipped
on --resume, and a training that ends saying where its results are.

Commands run in subprocesses (exit codes and messages as a shell sees them) on one tiny
dataset of exact geometry (no rendering) with a tiny network and a few steps; they share one
persistent compilation cache, so only the first training compiles."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests._synth import make_synth
from vsm_jax.data.collect import PRESETS as COLLECT_PRESETS
from vsm_jax.data.locks import directory_lock
from vsm_jax.data.store import write_dataset
from vsm_jax.robot import description as R
from vsm_jax.training import checkpoint as ckpt
from vsm_jax.training.presets import PRESETS, default_data_dir

ROOT = Path(__file__).resolve().parent.parent
TINY = [
    "--steps", "4", "--steps-per-call", "2", "--ckpt-every", "2", "--val-every", "2",
    "--batch-poses", "2", "--surface-points", "32", "--offsurface-points", "32",
    "--coord-width", "16", "--kin-width", "16", "--kin-layers", "2", "--head-width", "16",
    "--head-layers", "1", "--no-progress", "--eval-poses", "1",
]  # fmt: skip


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cache = tmp_path_factory.mktemp("jax-cache")
    return dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        JAX_COMPILATION_CACHE_DIR=str(cache),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="-1",
        PYTHONPATH=str(ROOT),
    )


def vsm(env, *args, cwd=ROOT, timeout=300):
    r = subprocess.run(
        [sys.executable, "-m", "vsm_jax.cli.main", *map(str, args)],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return r.returncode, r.stdout, r.stderr


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """8 poses of exact geometry; 6 train, 2 val and an empty test split (a small dataset)."""
    s = make_synth(R.load_robot(), n_poses=8, n_points=64, n_off=64)
    out = tmp_path_factory.mktemp("data") / "ds"
    write_dataset(
        out,
        s.qpos,
        s.points,
        s.normals,
        s.joint_names,
        robot="widowx200",
        off_points=s.off_points,
        off_sdf=s.off_sdf,
        split={"train": list(range(6)), "val": [6, 7], "test": []},
    )
    return out


@pytest.fixture(scope="module")
def run(env, data, tmp_path_factory):
    """One finished training run (the tests below copy it before changing it)."""
    out = tmp_path_factory.mktemp("runs") / "run"
    rc, so, se = vsm(env, "train", "--data", data, "--out", out, *TINY)
    assert rc == 0, so + se
    assert "warp" not in so + se  # mujoco-mjx's messages about its optional GPU renderer
    return out, so


def test_training_on_a_small_dataset_reports_on_what_exists_and_says_what_next(run):
    out, so = run
    # the empty test split is noticed before training; the report uses the val split
    assert "test split" in so and "empty" in so and "val split" in so
    assert so.index("empty") < so.index("held-out val poses")
    assert json.loads((out / "heldout_metrics.json").read_text())["split"] == "val"
    for what in ("checkpoint", "learning curve", "metrics"):
        assert what in so
    for path in (out, out / "learning_curve.png", out / "heldout_metrics.json"):
        assert str(path) in so and path.exists()
    for cmd in ("evaluate", "plan", "view"):
        assert f"vsm-jax {cmd} --checkpoint {out}" in so


def test_a_used_run_directory_is_refused(env, data, run):
    out, _ = run
    before = sorted(p.name for p in out.iterdir())
    rc, so, se = vsm(env, "train", "--data", data, "--out", out, *TINY)
    assert rc == 2
    assert se.startswith("vsm-jax train: error: ") and len(se.strip().splitlines()) == 1
    assert f"{out} already holds a training run" in se and "--resume" in se and "--overwrite" in se
    assert sorted(p.name for p in out.iterdir()) == before


def test_bad_training_options_are_refused_upfront(env, data, tmp_path, capsys):
    out = tmp_path / "r"
    rc, so, se = vsm(env, "train", "--data", data, "--out", out, *TINY, "--steps", "0")
    assert rc == 2, so + se
    assert se == "vsm-jax train: error: steps must be a whole number >= 1; got 0\n"
    # the others in this process (the same entry point, without a second interpreter start)
    from vsm_jax.cli import train as train_cli

    for args, message in (
        (["--lr", "nan"], "lr must be a finite number > 0; got nan"),
        (["--batch-poses", "0"], "batch_poses must be a whole number >= 1; got 0"),
        (["--max-minutes", "0"], "max_minutes must be > 0; got 0.0"),
        (["--steps", "x"], "argument --steps: invalid int value: 'x'"),
        (["--resume", "--overwrite"], "argument --overwrite: not allowed with argument --resume"),
        (["--kernel-tiles", str(tmp_path / "none.json")], "cannot read the tile table"),
        (["--kernel-tiles", str(data / "meta.json")], "not a tile table (no 'tiles' list"),
    ):
        with pytest.raises(SystemExit) as e:
            train_cli.entrypoint(["--data", str(data), "--out", str(out), *TINY, *args])
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.startswith("vsm-jax train: error: ") and message in err
        assert len(err.strip().splitlines()) == 1
    assert not out.exists()  # refused before anything was written


def test_resume_skips_a_corrupt_newest_step(env, data, run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(run[0], out)
    for f in (out / "4" / "state").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    rc, so, se = vsm(env, "train", "--data", data, "--out", out, "--resume", *TINY)
    assert rc == 0, so + se
    assert "checkpoint step 4 is unusable" in so and f"resumed from {out / '2'} at step 2" in so
    assert ckpt.restore_state(out / "4")["step"] == 4  # step 4 written again, valid
    assert [h["step"] for h in json.loads((out / "history.json").read_text())] == [2, 4]


def test_a_locked_run_directory_is_refused(env, data, tmp_path):
    out = tmp_path / "busy"
    with directory_lock(out, "a test holding it"):
        rc, so, se = vsm(env, "train", "--data", data, "--out", out, *TINY)
    assert rc == 2, so + se
    assert f"vsm-jax train: error: {out} is in use by another process" in se
    assert f"pid {os.getpid()}" in se
    assert not (out / "config.json").exists()


def test_evaluate_on_a_corrupt_config_names_the_file(env, run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(run[0], out)
    (out / "config.json").write_text('{"model": {')
    rc, so, se = vsm(env, "evaluate", "--checkpoint", out)
    assert rc == 2, so + se
    assert se.startswith(f"vsm-jax evaluate: error: {out / 'config.json'} is not valid JSON")
    assert len(se.strip().splitlines()) == 1


def test_help_exits_zero_and_names_the_command(env, capsys):
    r = subprocess.run(
        [sys.executable, "-m", "experiments.bench", "--help"],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0 and r.stdout.startswith("usage: vsm-jax bench <stage>"), r.stderr
    assert "scaling" in r.stdout and "plan" in r.stdout
    rc, so, se = vsm(env, "train", "--help")
    assert rc == 0 and so.startswith("usage: vsm-jax train"), se
    # the help shows each preset's own value (the cpu preset's kinematic omega0 is 3)
    assert "--kin-omega0" in so and "cpu 3.0" in " ".join(so.split())
    from vsm_jax.cli import bench, main

    for argv, first in ((["nope"], "vsm-jax: error: unknown command 'nope'"), ([], "usage:")):
        with pytest.raises(SystemExit) as e:
            main.main(argv)
        assert e.value.code == 2 and capsys.readouterr().err.startswith(first)
    with pytest.raises(SystemExit) as e:
        bench.entrypoint(["train", "--help"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("usage: vsm-jax bench train")
    # a -tiles variant without its table fails before any compile, in one line
    with pytest.raises(SystemExit) as e:
        bench.entrypoint(["train", "--variants", "bf16-pallas-tiles", "--out", "/nonexistent"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "the -tiles variants need --tiles FILE" in err, err
    assert len(err.strip().splitlines()) == 1


def test_import_prints_nothing(env):
    r = subprocess.run(
        [sys.executable, "-c", "import vsm_jax, vsm_jax.data.collect"],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0 and r.stdout == "" and "warp" not in r.stderr, r.stdout + r.stderr


def test_default_dataset_directory_is_keyed_by_what_defines_the_data():
    c = PRESETS["cpu"].collect
    # one definition of the collected sizes: the collection stage's preset of the same name
    for name, pre in PRESETS.items():
        assert pre.collect is COLLECT_PRESETS[name]
    assert (c.poses, c.width, c.height, c.points, c.off_points) == (1000, 160, 120, 2048, 2048)
    d0 = default_data_dir(c, 0)
    same = dataclasses.replace(c, shard_size=100, batch=8)  # laid out otherwise: the same data
    assert d0 == default_data_dir(same, 0)
    others = {
        default_data_dir(c, 1),
        default_data_dir(dataclasses.replace(c, poses=500), 0),
        default_data_dir(dataclasses.replace(c, points=1024), 0),
        default_data_dir(dataclasses.replace(c, noise=True), 0),
        default_data_dir(c, 0, robot="widowx200_extended"),
    }
    assert d0 not in others and len(others) == 5
    assert d0.parent == Path("runs") and "seed0" in d0.name


def test_a_full_disk_names_the_path(data, tmp_path, monkeypatch, capsys):
    from vsm_jax.cli import train as train_cli

    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ckpt.json, "dump", full)
    out = tmp_path / "r"
    with pytest.raises(SystemExit) as e:
        train_cli.entrypoint(["--data", str(data), "--out", str(out), *TINY])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert err.startswith("vsm-jax train: error: ") and len(err.strip().splitlines()) == 1
    assert f"cannot write {out / 'config.json'}: No space left on device" in err
    assert not list(out.glob("config.json*"))  # no half-written file left behind


def test_directory_lock_is_exclusive_and_released(tmp_path):
    from vsm_jax.data.locks import DirectoryLocked

    with directory_lock(tmp_path / "d", "collecting"):
        with pytest.raises(
            DirectoryLocked, match=rf"in use by another process \(pid {os.getpid()} collecting"
        ):
            with directory_lock(tmp_path / "d"):
                pass
    with directory_lock(tmp_path / "d"):  # released on exit, the lock file reused
        assert (tmp_path / "d" / ".lock").is_file()
