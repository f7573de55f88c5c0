"""What every benchmark shares: the machine's name, timing with compile apart, the JSON
record, a synthetic dataset of the training arrays' shapes (the step's cost does not
depend on the values), and a model's random batch."""

from __future__ import annotations

import json
import os
import platform
import time
import types
from pathlib import Path

import jax
import numpy as np

from vsm_jax.core.model import PAPER_SCENE_BOX
from vsm_jax.training.checkpoint import writing


def machine_name() -> str:
    dev = jax.devices()[0]
    if dev.platform == "gpu":
        return dev.device_kind.replace(" ", "-")
    cpu = platform.processor() or "cpu"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"cpu-{os.cpu_count()}core-" + "".join(c if c.isalnum() else "-" for c in cpu)[:40]


def on_gpu() -> bool:
    return jax.devices()[0].platform == "gpu"


def timed(fn, *args, repeats: int = 10, warmup: int = 1):
    """(compile+first-call seconds, steady-state seconds per call, last output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    for _ in range(warmup - 1):
        out = jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = jax.block_until_ready(fn(*args))
    return first, (time.perf_counter() - t0) / repeats, out


def write_json(stage: str, record: dict, out_dir: str | os.PathLike = "bench", log=print) -> Path:
    """Writes `<out_dir>/<stage>-<machine>.json` atomically; returns its path."""
    record = {
        "stage": stage,
        "machine": machine_name(),
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
        **record,
    }
    out = Path(out_dir)
    path = out / f"{stage}-{record['machine']}.json"
    with writing(path):
        out.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(record, indent=2))
        os.replace(tmp, path)
    log(f"wrote {path}")
    return path


def fake_dataset(n_poses=64, P=8192, M=8192, J=4, seed=0):
    """Random arrays of a dataset's shapes (surface points near the robot's region)."""
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(n_poses, P, 3)).astype(np.float32)
    return types.SimpleNamespace(
        qpos=rng.uniform(-1, 1, (n_poses, J)).astype(np.float32),
        points=rng.uniform(-0.3, 0.3, (n_poses, P, 3)).astype(np.float32) + np.float32([0, 0, 0.4]),
        normals=n / np.linalg.norm(n, axis=-1, keepdims=True),
        off_points=rng.uniform(-0.4, 0.4, (n_poses, M, 3)).astype(np.float32)
        + np.float32([0, 0, 0.42]),
        off_sdf=rng.uniform(-0.01, 0.2, (n_poses, M)).astype(np.float32),
        scene_box=PAPER_SCENE_BOX,
        split={"train": np.arange(n_poses)},
        index=np.arange(n_poses),
        path="<fake>",
    )


def model_batch(params: dict, poses: int, points: int, key):
    """Points uniform in a model's scene box (P, N, 3) metres and joint vectors uniform within
    its joint limits (P, J) radians: a batch for the kernel tools' checks and timings."""
    kx, ka = jax.random.split(key)
    n = params["norm"]
    x = jax.random.uniform(kx, (poses, points, 3), minval=n["box_min"], maxval=n["box_max"])
    j = params["net"]["kin_0"]["kernel"].shape[0]
    a = jax.random.uniform(ka, (poses, j), minval=n["joint_lower"], maxval=n["joint_upper"])
    return x, a
