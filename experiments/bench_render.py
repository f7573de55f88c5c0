"""Depth rendering throughput: MJX ray casting (the collection's backend) beside MuJoCo Warp's
batch renderer when `mujoco_warp` and `warp` can be imported, in one process, depth only (no
point-cloud processing), and the two renderers' agreement on a few poses pixel by pixel.

    python -m experiments.bench render [--size 640x480 --poses 2048 --batch 32]

Writes bench/render-<machine>.json; `s_per_10k_poses` is the paper dataset's rendering time
at the measured rate (10,000 poses x the scene's five cameras).
"""

from __future__ import annotations

import argparse
import sys

import jax

from experiments._benchutil import machine_name, write_json
from vsm_jax.bench import render as RB
from vsm_jax.robot.description import load_robot


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m experiments.bench render", description=__doc__)
    p.add_argument("--size", default=None, help="WxH (default 640x480 on a GPU, 64x48 on a CPU)")
    p.add_argument("--poses", type=int, default=None, help="poses timed per backend")
    p.add_argument("--batch", type=int, default=None, help="poses per call")
    p.add_argument("--warp-batch", type=int, default=None, help="worlds per Warp render")
    p.add_argument("--backends", default="mjx,warp")
    p.add_argument("--agree-poses", type=int, default=4, help="poses compared (0: none)")
    p.add_argument("--robot", default="widowx200")
    p.add_argument("--out", default="bench")
    a = p.parse_args(argv)
    gpu = jax.devices()[0].platform == "gpu"
    size = a.size or ("640x480" if gpu else "64x48")
    try:
        w, h = (int(v) for v in size.lower().split("x"))
    except ValueError:
        sys.exit(f"bench render: error: --size must be WxH, e.g. 640x480; got {size!r}")
    poses = a.poses or (2048 if gpu else 4)
    batch = a.batch or (32 if gpu else 2)
    backends = [b for b in a.backends.split(",") if b]
    if any(b not in ("mjx", "warp") for b in backends) or min(poses, batch, w, h) < 1:
        sys.exit("bench render: error: backends are mjx and warp; sizes must be positive")
    robot = load_robot(a.robot)
    rows, notes = [], {}
    why = RB.warp_available()
    for b in backends:
        if b == "warp" and why is not None:
            notes["warp"] = f"not measured: {why}"
            print(f"warp: {notes['warp']}")
            continue
        fn = RB.bench_mjx if b == "mjx" else RB.bench_warp
        bb = batch if b == "mjx" else (a.warp_batch or batch)
        r = fn(robot, w, h, poses, bb)
        rows.append(r)
        print(
            f"{b:5s} {w}x{h}: {r['poses_per_s']:9.1f} poses/s, {r['rays_per_s']:.3g} rays/s, "
            f"{r['s_per_10k_poses']:.1f} s for 10,000 poses (batch {bb}, first call "
            f"{r['compile_and_first_call_s']:.1f} s)"
        )
    rec = {"machine_label": machine_name(), "rows": rows, "notes": notes}
    if "warp" in backends and why is None and a.agree_poses > 0:
        rec["agreement"] = RB.agreement(robot, w, h, a.agree_poses)
        g = rec["agreement"]
        print(
            f"agreement over {g['poses']} poses: hit/miss {g['hit_agreement']:.4f}, |diff| median "
            f"{g['median_abs_diff_m']:.2e} m, max {g['max_abs_diff_m']:.2e} m"
        )
    if len(rows) == 2:
        rec["warp_over_mjx"] = rows[1]["poses_per_s"] / rows[0]["poses_per_s"]
    write_json("render", rec, a.out)
    return rec


if __name__ == "__main__":
    main()
