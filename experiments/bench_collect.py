"""Collection benchmark: `python -m experiments.bench collect [--full] [options]`.

Poses/s of both depth backends at 160x120 and 640x480 (compile timed apart), and with --full
the wall time of the real 10,000-pose 640x480 MJX collection into a temporary directory
(target on one H100: <= 60 s). Writes bench/collect-<machine>.json.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import jax
import numpy as np

from experiments._benchutil import machine_name, write_json
from vsm_jax.data import pipeline as data


def _is_oom(e: Exception) -> bool:
    return "RESOURCE_EXHAUSTED" in str(e) or "out of memory" in str(e).lower()


def bench_backend(robot, backend, width, height, poses, batch, points, off_points) -> dict:
    obs = data.get_observer(robot, width, height, backend, points, off_points)
    t0 = time.perf_counter()
    obs.lower(batch)  # compile only
    compile_s = time.perf_counter() - t0
    q = data.pose_qpos(robot, 0, range(batch))
    idx = np.arange(batch)
    t0 = time.perf_counter()
    jax.block_until_ready(obs(q, idx, 0))  # first call (jit cache fill)
    first_s = time.perf_counter() - t0
    n_calls = max(1, -(-poses // batch))
    t0 = time.perf_counter()
    for _ in range(n_calls):
        out = obs(q, idx, 0)
    jax.block_until_ready(out)
    dt = time.perf_counter() - t0
    return {
        "backend": backend,
        "width": width,
        "height": height,
        "batch": batch,
        "poses_timed": n_calls * batch,
        "compile_s": round(compile_s, 3),
        "first_call_s": round(first_s, 3),
        "steady_s_per_pose": dt / (n_calls * batch),
        "poses_per_s": n_calls * batch / dt,
    }


def bench_full(robot, poses, width, height, batch, points, off_points) -> dict:
    """The real collection, warmed up on a tiny run with the same settings (compile apart)."""
    while True:
        try:
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                data.collect(
                    tmp + "/warm",
                    robot=robot,
                    poses=batch,
                    width=width,
                    height=height,
                    points=points,
                    off_points=off_points,
                    batch=batch,
                    progress=False,
                )
                warm_s = time.perf_counter() - t0
            break
        except Exception as e:  # unattended runs: halve the batch on device OOM
            if not _is_oom(e) or batch == 1:
                raise
            batch //= 2
            print(f"out of device memory; retrying with batch {batch}")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        out = data.collect(
            tmp + "/full",
            robot=robot,
            poses=poses,
            width=width,
            height=height,
            points=points,
            off_points=off_points,
            batch=batch,
            progress=True,
        )
        wall = time.perf_counter() - t0
        ds = data.load_dataset(out)  # the result must be a valid dataset
        size = sum(p.stat().st_size for p in out.glob("shard-*.npz"))
        assert len(ds) == poses
    return {
        "backend": "mjx",
        "width": width,
        "height": height,
        "batch": batch,
        "poses": poses,
        "points": points,
        "off_points": off_points,
        "warmup_compile_s": round(warm_s, 2),
        "wall_s": round(wall, 2),
        "poses_per_s": poses / wall,
        "dataset_bytes": size,
        "target_s": 60.0,
        "meets_target": wall <= 60.0,
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m experiments.bench collect", description=__doc__)
    p.add_argument("--sizes", default="160x120,640x480")
    p.add_argument("--backends", default="mjx,opengl")
    p.add_argument("--poses", type=int, default=8, help="poses timed per backend and size")
    p.add_argument("--batch", type=int, default=None, help="poses per call (default: by device)")
    p.add_argument("--points", type=int, default=8192)
    p.add_argument("--off-points", type=int, default=4096)
    p.add_argument("--full", action="store_true", help="also time the 10,000-pose 640x480 MJX run")
    p.add_argument("--full-poses", type=int, default=10000)
    p.add_argument("--robot", default="widowx200")
    p.add_argument("--out", default="bench")
    a = p.parse_args(argv)
    robot = data._robot(a.robot)
    rows = []
    for size in a.sizes.split(","):
        w, h = (int(v) for v in size.lower().split("x"))
        for be in a.backends.split(","):
            batch = a.batch or min(data.default_batch(w, h), max(1, a.poses))
            r = bench_backend(robot, be, w, h, a.poses, batch, a.points, a.off_points)
            rows.append(r)
            print(
                f"{be:7s} {w}x{h}: {r['poses_per_s']:8.2f} poses/s  (batch {batch}, "
                f"compile {r['compile_s']:.1f} s)"
            )
    record = {"machine_label": machine_name(), "rows": rows}
    if a.full:
        batch = a.batch or data.default_batch(640, 480)
        record["full"] = bench_full(robot, a.full_poses, 640, 480, batch, a.points, a.off_points)
        f = record["full"]
        print(
            f"full {f['poses']} poses 640x480: {f['wall_s']:.1f} s ({f['poses_per_s']:.1f} poses/s), "
            f"warm-up/compile {f['warmup_compile_s']:.1f} s"
        )
    write_json("collect", record, a.out)


if __name__ == "__main__":
    main()
