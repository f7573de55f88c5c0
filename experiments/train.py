"""The main job: train a full-body self-model.

    python -m experiments.train                      # small CPU default: collect, train, report
    python -m experiments.train --preset paper --data DIR --out runs/paper   # the paper's config (GPU)

With no --data it first collects a small dataset (MJX ray casting) under runs/data-<preset>-<poses>.
It ends by printing held-out metrics in mm on the links that travel (forearm onward), beside
the same model queried with a wrong pose as a control.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from vsm_jax.core.losses import LossConfig
from vsm_jax.core.model import ModelConfig
from vsm_jax.training.loop import TrainConfig

# Presets: (model, train, collection) — "cpu" fits a 2-core machine in minutes; "paper" is
# the paper's network and batch (32 poses x 9,600 points) with its lr 5e-5; "gpu" is the
# paper's network and batch with our faster schedule and bf16 matmuls.
PRESETS = {
    "cpu": dict(
        # the polynomial sincos (|error| < 3e-7): XLA's CPU sin and cos are the step's
        # largest cost there once the backward is hand-written (training 68 s instead of 156 s)
        # and the kinematic branch at omega = 3, as the shipped model: at the paper's 30 the
        # 900 training poses do not generalise (held-out surface 4.7 mm, but 5.0 mm with a
        # wrong pose; at 3: 2.7 mm against 82 mm, seventh session)
        model=ModelConfig(head_width=128, head_layers=2, sine="fast", kin_omega0=3.0),
        train=TrainConfig(
            steps=1500,
            batch_poses=8,
            surface_points=512,
            offsurface_points=512,
            lr=3e-4,
            steps_per_call=50,
            val_every=250,
            ckpt_every=500,
        ),
        collect=dict(poses=1000, width=160, height=120, points=2048, off_points=2048),
    ),
    "paper": dict(
        model=ModelConfig(),
        train=TrainConfig(
            steps=200_000,
            batch_poses=32,
            surface_points=4800,
            offsurface_points=4800,
            lr=5e-5,
            schedule="constant",
            steps_per_call=100,
            val_every=2000,
            ckpt_every=10_000,
        ),
        collect=dict(poses=10_000, width=640, height=480, points=8192, off_points=8192),
    ),
    "gpu": dict(
        # bf16 matmuls: with grad_impl "auto" that is the Pallas step (4.9 ms against 8.9 ms for
        # jax.grad of jax.grad in f32 on an H200), at the f32 model's accuracy (1,000 poses,
        # 2,000 steps: 3.1 / 18.9 mm against 2.8 / 18.9 mm; results/train-step-pallas-h200/)
        model=ModelConfig(matmul_dtype="bfloat16"),
        train=TrainConfig(
            steps=20_000,
            batch_poses=32,
            surface_points=4800,
            offsurface_points=4800,
            lr=1e-4,
            schedule="cosine",
            warmup_steps=200,
            steps_per_call=100,
            val_every=2000,
            ckpt_every=5000,
        ),
        collect=dict(poses=10_000, width=640, height=480, points=8192, off_points=8192),
    ),
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m experiments.train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--preset", choices=sorted(PRESETS), default="cpu", help="configuration (default: cpu)"
    )
    p.add_argument(
        "--data", help="dataset directory (default: collect one under runs/data-<preset>-<poses>)"
    )
    p.add_argument("--out", help="run directory for checkpoints (default: runs/<preset>)")
    p.add_argument("--steps", type=int, help="optimizer steps")
    p.add_argument(
        "--resume", action="store_true", help="continue from the latest checkpoint in --out"
    )
    p.add_argument(
        "--loss",
        choices=["metric", "paper"],
        default="metric",
        help="metric: + observed free-space distances (default); paper: SIREN's loss alone",
    )
    p.add_argument("--lr", type=float, help="peak learning rate")
    p.add_argument("--schedule", choices=["cosine", "constant"])
    p.add_argument("--batch-poses", type=int)
    p.add_argument("--surface-points", type=int)
    p.add_argument("--offsurface-points", type=int)
    p.add_argument("--matmul-dtype", choices=["float32", "bfloat16"])
    p.add_argument(
        "--sine",
        choices=["exact", "fast"],
        help="the field's sine: XLA's (exact) or the range-reduced polynomial (fast, |error| < 3e-7)",
    )
    p.add_argument(
        "--grad-impl",
        choices=["auto", "manual", "fused", "autodiff"],
        help="parameter gradients through the hand-written backward of the field and its "
        "x-gradient (manual; fused: its GEMMs and their elementwise neighbours in Pallas "
        "kernels, GPU) or jax.grad of jax.grad (autodiff); auto (default): fused on GPUs "
        "with bf16 matmuls, else manual",
    )
    p.add_argument(
        "--kin-omega0",
        type=float,
        help="the kinematic branch's SIREN frequency (default: omega0 = 30, the paper's)",
    )
    p.add_argument("--poses", type=int, help="poses to collect when --data is not given")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--max-minutes", type=float, help="stop training (with a checkpoint) after this long"
    )
    p.add_argument("--eval-poses", type=int, default=8, help="test poses for the final report")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def build_configs(args):
    pre = PRESETS[args.preset]
    t = pre["train"]
    over = {
        k: v
        for k, v in {
            "steps": args.steps,
            "lr": args.lr,
            "schedule": args.schedule,
            "batch_poses": args.batch_poses,
            "surface_points": args.surface_points,
            "offsurface_points": args.offsurface_points,
            "seed": args.seed,
            "grad_impl": args.grad_impl,
        }.items()
        if v is not None
    }
    t = dataclasses.replace(t, **over)
    m = pre["model"]
    if args.matmul_dtype:
        m = dataclasses.replace(m, matmul_dtype=args.matmul_dtype)
    if args.sine:
        m = dataclasses.replace(m, sine=args.sine)
    if args.kin_omega0 is not None:
        m = dataclasses.replace(m, kin_omega0=args.kin_omega0)
    return m, t, LossConfig(kind=args.loss)


def ensure_data(args) -> Path:
    from vsm_jax.data import pipeline as D

    if args.data:
        return Path(args.data)
    c = dict(PRESETS[args.preset]["collect"])
    if args.poses:
        c["poses"] = args.poses
    out = Path("runs") / f"data-{args.preset}-{c['poses']}"  # one directory per dataset size
    print(
        f"no --data given: collecting {c['poses']} poses at {c['width']}x{c['height']} into {out}"
    )
    D.collect(
        out,
        poses=c["poses"],
        width=c["width"],
        height=c["height"],
        points=c["points"],
        off_points=c["off_points"],
        seed=args.seed,
    )
    return out


def main(argv=None) -> dict:
    args = parse_args(argv)
    from vsm_jax.data import pipeline as D
    from vsm_jax.evaluation.heldout import travelling_report
    from vsm_jax.robot import description as R
    from vsm_jax.training import loop as T

    model_cfg, train_cfg, loss_cfg = build_configs(args)
    t0 = time.perf_counter()
    data_dir = ensure_data(args)
    dataset = D.load_dataset(data_dir)
    out = Path(args.out or Path("runs") / args.preset)
    model_cfg = dataclasses.replace(model_cfg, num_joints=dataset.qpos.shape[1])
    print(
        f"training {args.preset} ({loss_cfg.kind} loss) on {data_dir}: {len(dataset.split['train'])} "
        f"train poses, {train_cfg.steps} steps -> {out}"
    )
    t1 = time.perf_counter()
    params, history = T.train(
        dataset,
        out,
        train_cfg,
        model_cfg,
        loss_cfg,
        resume=args.resume,
        progress=not args.no_progress,
        max_seconds=args.max_minutes * 60 if args.max_minutes else None,
    )
    t2 = time.perf_counter()
    robot = R.load_robot(dataset.meta.get("robot") or "widowx200")
    report = travelling_report(
        params, robot, dataset, split="test", max_poses=args.eval_poses, seed=args.seed
    )
    report.update(
        {
            "train_time_s": t2 - t1,
            "total_time_s": time.perf_counter() - t0,
            "steps": train_cfg.steps,
            "loss": loss_cfg.kind,
            "checkpoint": str(out),
        }
    )
    (out / "heldout_metrics.json").write_text(json.dumps(report, indent=2))
    print_report(report)
    return report


def print_report(r: dict) -> None:
    print("\nheld-out test poses, links that travel (forearm onward), millimetres:")
    print(f"  {'':32s} {'model':>8s} {'wrong pose':>11s}")
    print(
        f"  {'median |SDF| at surface points':32s} {r['surface_mm']:8.2f} {r['surface_wrong_mm']:11.2f}"
    )
    print(
        f"  {'median |error| 1-10 cm away':32s} {r['offsurface_mm']:8.2f} {r['offsurface_wrong_mm']:11.2f}"
    )
    print(
        f"  ({r['poses']} poses; training {r['train_time_s']:.0f} s, total {r['total_time_s']:.0f} s; "
        f"checkpoint {r['checkpoint']})"
    )


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
