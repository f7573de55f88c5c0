"""MJX depth of a robot against its exact geometry, on this machine's device.

    python tools/depth_check.py ROBOT_FILE [--poses 4] [--size 80x60] [--out FILE.json]

Renders random poses with `make_mjx_depth`, back-projects every pixel that lands on the robot
(above the floor, inside the scene box) and takes the exact signed distance of those points
(`make_gt_sdf`): a right depth puts them on the surface (|SDF| ~ 0). Done twice: with the
renderer's f32 products and with the device's default matmul precision (TF32 on NVIDIA GPUs
since Ampere), which shows what f32 buys for mesh robots.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("robot")
    p.add_argument("--poses", type=int, default=4)
    p.add_argument("--size", default="80x60")
    p.add_argument("--out")
    a = p.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from vsm_jax import data
    from vsm_jax.robot import cameras as camlib
    from vsm_jax.robot.description import load_robot, robot_cameras, sample_qpos
    from vsm_jax.robot.geometry import gt_sdf_numpy
    from vsm_jax.robot.kinematics import full_qpos

    try:
        w, h = (int(v) for v in a.size.lower().split("x"))
    except ValueError:
        p.error(f"--size must be WIDTHxHEIGHT, e.g. 80x60; got {a.size!r}")
    if a.poses < 1:
        p.error(f"--poses must be >= 1; got {a.poses}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the part of the robot below its floor
        try:
            rob = load_robot(a.robot)
        except (OSError, ValueError) as e:  # a missing or unreadable robot file
            p.error(str(e))
    cams = robot_cameras(rob, w, h)
    rig = data.stack_cameras(cams)
    qs = sample_qpos(rob, a.poses, seed=5)
    full = jnp.asarray(full_qpos(rob, qs), jnp.float32)
    lo, hi = np.asarray(rob.scene_box.lo), np.asarray(rob.scene_box.hi)
    rec = {"robot": a.robot, "device": jax.devices()[0].device_kind, "size": a.size}
    for mode in ("f32", "device default"):
        orig = jax.default_matmul_precision
        if mode != "f32":  # the renderer as it would be without its precision context
            jax.default_matmul_precision = lambda _p: contextlib.nullcontext()
        try:
            fn = jax.jit(jax.vmap(data.make_mjx_depth(rob.model, rig)))
            depth = np.asarray(fn(full))
        finally:
            jax.default_matmul_precision = orig
        errs = []
        for i in range(a.poses):
            for c, cam in enumerate(cams):
                d = depth[i, c]
                with jax.default_matmul_precision("highest"):  # only the depth is under test
                    pts = np.asarray(camlib.backproject(jnp.asarray(d), cam))[np.isfinite(d)]
                keep = (pts[:, 2] > rob.floor_z + 0.01) & np.all((pts > lo) & (pts < hi), axis=1)
                if keep.any():
                    errs.append(np.abs(gt_sdf_numpy(rob, pts[keep], qs[i])))  # padded: one compile
        e = np.concatenate(errs) if errs else np.zeros(0)
        rec[mode] = {
            "points": int(e.size),
            "median_abs_sdf_mm": float(np.median(e) * 1e3) if e.size else None,
            "p90_abs_sdf_mm": float(np.percentile(e, 90) * 1e3) if e.size else None,
            "over_5mm": float(np.mean(e > 5e-3)) if e.size else None,
        }
        print(mode, rec[mode], flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(rec, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
