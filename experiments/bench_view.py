"""Benchmark: the viewer's re-mesh per slider change (the body panel's update).

    python -m experiments.bench view [--checkpoint DIR] [--grids 64 96 128] [--poses 8]

Times `vsm_jax.viewer.views.body_view` (the narrow-band mesher on the learned field, the
exact distance of every vertex to the true surface, the posed true robot) over random
poses, per grid and field precision; the first pose (compile) apart. The interactive
budget is 0.5 s an update on a 2-core CPU. The 1-minute load average is recorded beside
it: on a shared machine it is part of the number.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from experiments._benchutil import write_json
from vsm_jax.robot.description import sample_qpos
from vsm_jax.viewer import views as V


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--checkpoint", help="self-model (default: the shipped one)")
    ap.add_argument("--grids", type=int, nargs="+", default=[64, 96, 128])
    ap.add_argument("--precisions", nargs="+", default=["fast", "exact"])
    ap.add_argument("--poses", type=int, default=8)
    ap.add_argument("--out", default="bench")
    args = ap.parse_args(argv)

    model = V.load_model(args.checkpoint)
    poses = sample_qpos(model.robot, args.poses + 1, 0)
    rows = []
    for precision in args.precisions:
        for grid in args.grids:
            cfg = V.ViewConfig(resolution=grid, precision=precision)
            t0 = time.perf_counter()
            V.body_view(model, poses[0], cfg)
            first = time.perf_counter() - t0
            total, mesher, faces = [], [], []
            for q in poses[1:]:
                t0 = time.perf_counter()
                bv = V.body_view(model, q, cfg)
                total.append(time.perf_counter() - t0)
                mesher.append(bv.seconds)
                faces.append(len(bv.mesh.faces))
            row = {
                "grid": grid,
                "precision": precision,
                "first_s": first,
                "update_s_median": float(np.median(total)),
                "update_s_max": float(np.max(total)),
                "mesher_s_median": float(np.median(mesher)),
                "faces_median": int(np.median(faces)),
                "load_average_1min": os.getloadavg()[0],
            }
            rows.append(row)
            print(
                f"{precision:>5} grid {grid:>3}: update {row['update_s_median']:.3f} s median "
                f"(max {row['update_s_max']:.3f}; mesher {row['mesher_s_median']:.3f}; "
                f"first {first:.2f} s), {row['faces_median']} faces, load {row['load_average_1min']:.1f}"
            )
    write_json(
        "view",
        {"checkpoint": model.source, "poses": args.poses, "budget_s": 0.5, "rows": rows},
        args.out,
    )


if __name__ == "__main__":
    main()
