"""Collect the self-modeling dataset: `python -m experiments.collect --out DIR [options]`.

Samples uniform random joint angles within the limits (the four moved joints; wrist_rotate
held at 0), renders the five depth cameras, fuses them into P points with normals per pose
plus M off-surface samples, and writes shards atomically. Rerunning with the same --out
resumes an interrupted run (complete shards are validated and kept).
"""

from __future__ import annotations

import argparse
import sys


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.collect",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, help="dataset directory (created; resumed if it exists)")
    p.add_argument("--poses", type=int, default=10000, help="number of poses (paper: 10,000)")
    p.add_argument("--width", type=int, default=640, help="depth image width (D435i: 640)")
    p.add_argument("--height", type=int, default=480, help="depth image height (D435i: 480)")
    p.add_argument(
        "--backend",
        choices=("mjx", "opengl"),
        default="mjx",
        help="mjx: JAX ray casting (CPU/GPU, no OpenGL); opengl: MuJoCo's renderer (reference)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="fixes the poses, the sampling and the 90/5/5 split"
    )
    p.add_argument("--points", type=int, default=8192, help="surface points per pose (P)")
    p.add_argument("--off-points", type=int, default=4096, help="off-surface samples per pose (M)")
    p.add_argument("--shard-size", type=int, default=500, help="poses per shard file")
    p.add_argument(
        "--batch",
        type=int,
        default=None,
        help="poses per device call (default: by resolution and device)",
    )
    p.add_argument(
        "--robot",
        default="widowx200",
        help="scene name (widowx200, widowx200_extended) or MJCF path",
    )
    p.add_argument(
        "--noise", action="store_true", help="simulate depth noise and per-camera extrinsic error"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def main(argv=None) -> None:
    a = parse_args(argv)
    from vsm_jax.data.pipeline import collect

    try:
        out = collect(
            a.out,
            robot=a.robot,
            poses=a.poses,
            width=a.width,
            height=a.height,
            backend=a.backend,
            seed=a.seed,
            points=a.points,
            off_points=a.off_points,
            shard_size=a.shard_size,
            batch=a.batch,
            noise=a.noise,
            progress=not a.no_progress,
        )
    except (ValueError, OSError) as e:
        sys.exit(f"collect: error: {e}")
    print(f"dataset in {out}")


if __name__ == "__main__":
    main()
