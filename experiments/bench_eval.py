"""Benchmark: a mesh end to end (grid evaluation, marching cubes, largest component).

    python -m experiments.bench eval [--checkpoint DIR] [--grids 128 256] [--repeats 3] [--bf16]
        [--sdf-source model|gt] [--dense]

Without --checkpoint an untrained model is used: its field is noise everywhere, so the
narrow band covers the whole grid (the worst case); a trained model's band is a few per
cent of it. Compile (first call) is reported apart from the steady state, which cycles
through different poses (no recompile across poses).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from experiments._benchutil import write_json

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--checkpoint", help="trained model (default: untrained init_params)")
    ap.add_argument("--grids", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--fused", action="store_true", help="the fused Pallas kernel (GPU)")
    ap.add_argument("--sdf-source", choices=("model", "gt"), default="model")
    ap.add_argument(
        "--dense", action="store_true", help="evaluate every grid point (no narrow band)"
    )
    ap.add_argument(
        "--chunk",
        type=int,
        default=None,
        help="points per field call (default: 2^16 CPU, 2^18 GPU)",
    )
    ap.add_argument("--out", default="bench")
    args = ap.parse_args(argv)

    from vsm_jax.core.model import init_params
    from vsm_jax.evaluation import mesh as M

    gpu = jax.devices()[0].platform == "gpu"
    chunk = args.chunk or (1 << 18 if gpu else 1 << 16)
    rng = np.random.default_rng(0)
    if args.sdf_source == "gt":
        from vsm_jax.robot.description import load_robot, sample_qpos

        robot = load_robot("widowx200")
        poses = sample_qpos(robot, args.repeats + 1, 0)
        field_fn = lambda q: M.gt_field(robot, q)  # noqa: E731
        source = "exact SDF"
    else:
        if args.checkpoint:
            import vsm_jax

            params = vsm_jax.load_checkpoint(args.checkpoint)
            source = f"checkpoint {args.checkpoint}"
        else:
            params = init_params(jax.random.PRNGKey(0))
            source = "untrained init_params"
        J = params["net"]["kin_0"]["kernel"].shape[0]
        # WidowX-like joint ranges; the field's cost does not depend on the pose.
        poses = rng.uniform(-1.5, 1.5, (args.repeats + 1, J)).astype(np.float32)
        dtype = "fused" if args.fused else "bfloat16" if args.bf16 else "float32"
        field_fn = lambda q: M.model_field(params, q, dtype)  # noqa: E731

    rows = []
    for res in args.grids:
        kw = dict(resolution=res, narrow_band=not args.dense, chunk=chunk)
        t0 = time.perf_counter()
        first_t: dict = {}
        m = M.extract_mesh(field_fn(poses[0]), timings=first_t, **kw)
        first = time.perf_counter() - t0
        times, stages = [], []
        for q in poses[1:]:
            t0 = time.perf_counter()
            st: dict = {}
            m = M.extract_mesh(field_fn(q), timings=st, **kw)
            times.append(time.perf_counter() - t0)
            stages.append(st)
        g = M.make_grid(M.PAPER_SCENE_BOX, res)
        row = {
            "grid": res,
            "grid_shape": list(g.shape),
            "points": int(np.prod(g.shape)),
            "first_call_s": first,  # compile + one mesh
            "steady_s_mean": float(np.mean(times)),
            "steady_s_min": float(np.min(times)),
            "stage_s": {k: float(np.mean([s[k] for s in stages])) for k in stages[0]},
            "faces": int(len(m.faces)),
        }
        rows.append(row)
        print(
            f"{res}^3 ({row['points'] / 1e6:.1f}M points): first call {first:.2f} s, steady "
            f"{row['steady_s_mean']:.3f} s (min {row['steady_s_min']:.3f}); stages "
            + ", ".join(f"{k} {v:.3f}" for k, v in row["stage_s"].items()),
            flush=True,
        )
    # One JSON per variant, so a gt / bf16 / dense run does not overwrite the default one.
    tag = "".join(
        [
            "-gt" if args.sdf_source == "gt" else "",
            "-bf16" if args.bf16 else "",
            "-dense" if args.dense else "",
            "-trained" if args.checkpoint else "",
        ]
    )
    write_json(
        "eval" + tag,
        {
            "source": source,
            "bf16": args.bf16,
            "narrow_band": not args.dense,
            "chunk": chunk,
            "repeats": args.repeats,
            "results": rows,
        },
        args.out,
    )


if __name__ == "__main__":
    main()
