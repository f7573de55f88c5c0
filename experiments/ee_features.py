"""How well the end-effector head reads the end effector out of a self-model's frozen
kinematic features: the same head recipe on several checkpoints, the same poses.

    python -m experiments.ee_features results/ee_features/models/cpu-kw3 \
        results/ee_features/models/cpu-kw30 assets/pretrained/widowx200

Positions come from MuJoCo's forward kinematics (`ee_dataset`); test poses are disjoint from
the training poses. Error in cm (mean and median Euclidean distance on the test poses).
`--scratch-network 30 3` adds the paper's baseline: the same network (kinematic net + head)
trained from scratch on the same poses.
"""

from __future__ import annotations

import functools
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

import vsm_jax
from vsm_jax import planning as pl
from vsm_jax.cli.common import parser, run
from vsm_jax.core.model import kinematic_features
from vsm_jax.robot.description import load_robot
from vsm_jax.training.checkpoint import writing


def main(argv=None) -> dict:
    p = parser("python -m experiments.ee_features", __doc__)
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--train", type=int, default=20000)
    p.add_argument("--test", type=int, default=2000)
    p.add_argument("--steps", type=int, default=600, help="L-BFGS steps of the head")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument(
        "--scratch-network",
        type=float,
        nargs="*",
        default=[],
        metavar="OMEGA0",
        help="also the paper's baseline: the kinematic net + head trained from scratch, at "
        "these kinematic frequencies",
    )
    p.add_argument("--scratch-steps", type=int, default=10000, help="its Adam steps")
    p.add_argument("--scratch-lr", type=float, default=3e-4)
    p.add_argument("--out", default="results/ee_features/compare.json")
    a = p.parse_args(argv)

    robot = load_robot("widowx200")
    q, ee = pl.ee_dataset(robot, a.train + a.test, seed=a.seed)
    out = {"train_poses": a.train, "test_poses": a.test, "lbfgs_steps": a.steps, "models": {}}
    for ck in a.checkpoints:
        params = vsm_jax.load_checkpoint(ck)
        kin_om = float(params["norm"].get("kin_omega0", params["norm"]["omega0"]))
        f = jax.jit(functools.partial(kinematic_features, params))
        head, info = pl.train_head(f, q[: a.train], ee[: a.train], steps=a.steps)
        err = pl.head_errors(head, f, q[a.train :], ee[a.train :])
        row = {
            "kin_omega0": kin_om,
            "test_mean_cm": float(err.mean() * 100),
            "test_median_cm": float(np.median(err) * 100),
            "train_mean_cm": float(info["train_error_m"]) * 100,
        }
        out["models"][ck] = row
        print(
            f"{ck}: kinematic omega0 {kin_om:g}: test {row['test_mean_cm']:.3f} cm mean "
            f"({row['test_median_cm']:.3f} median), train {row['train_mean_cm']:.3f} cm",
            flush=True,
        )
    for om in a.scratch_network:
        t = time.perf_counter()
        f, head, info = pl.ee_head.train_scratch_network(
            q[: a.train], ee[: a.train], kin_omega0=om, steps=a.scratch_steps, lr=a.scratch_lr
        )
        err = pl.head_errors(head, f, q[a.train :], ee[a.train :])
        row = {
            "kin_omega0": om,
            "test_mean_cm": float(err.mean() * 100),
            "test_median_cm": float(np.median(err) * 100),
            "train_mean_cm": info["train_error_m"] * 100,
            "adam_steps": a.scratch_steps,
            "lr": a.scratch_lr,
            "batch": info["batch"],
            "train_s": time.perf_counter() - t,
        }
        name = f"scratch network (kinematic net + head from scratch, omega0 {om:g})"
        out["models"][name] = row
        print(
            f"{name}: test {row['test_mean_cm']:.3f} cm mean ({row['test_median_cm']:.3f} "
            f"median), train {row['train_mean_cm']:.3f} cm, {row['train_s']:.0f} s",
            flush=True,
        )
    path = Path(a.out)
    with writing(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(out, indent=1))
        os.replace(tmp, path)
    print(f"wrote {path}")
    return out


if __name__ == "__main__":
    run(main, "python -m experiments.ee_features")
