"""Held-out travelling-link report of several checkpoints on the same poses, other and more of
them than the end-to-end run scores, with no dataset on disk: an end-to-end config's test
poses are recomputed from its seed (`data.pose_qpos`, `data.make_split`), and the report needs
only their joint angles and the exact geometry. The test poses the run itself scores (the
first `eval_poses` of its split), on which its candidates were compared, are left out.

    python tools/heldout_poses.py --config gpu-g --poses 100 --also-test-of 10000 \
        --out R.json NAME=CKPT [NAME=CKPT ...]

`--also-test-of N` keeps only the poses that a dataset of N poses with the same seed holds
out as well (pose i's angles depend only on the seed and i): the shipped model's dataset is
10,000 poses of seed 0, so its own training poses are not scored.

CKPT: a run or exported model directory, or `pretrained` (the shipped model). Prints and
writes one report per checkpoint (`evaluation.heldout.travelling_report`, the same metric and
wrong-pose control as `bench e2e`) and the poses' ids.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import types
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "checkpoints", nargs="+", help="NAME=DIR (DIR: a model directory or 'pretrained')"
    )
    p.add_argument("--config", default="gpu-g", help="the bench e2e config whose test poses to use")
    p.add_argument("--poses", type=int, default=200, help="test poses (the first N of the split)")
    p.add_argument("--points", type=int, default=4000, help="surface and off-surface points a pose")
    p.add_argument(
        "--also-test-of",
        type=int,
        default=0,
        metavar="N",
        help="keep only poses in the test split of N poses too (0: no such filter)",
    )
    p.add_argument("--out", help="JSON file to write")
    a = p.parse_args(argv)
    if a.poses < 1 or a.points < 1 or a.also_test_of < 0:
        p.error("--poses and --points must be positive, --also-test-of not negative")
    pairs = []
    for c in a.checkpoints:
        name, sep, path = c.partition("=")
        if not sep or not name or not path:
            p.error(f"checkpoint {c!r} is not NAME=DIR")
        if path != "pretrained" and not Path(path).is_dir():
            p.error(f"checkpoint directory {path} does not exist")
        pairs.append((name, path))

    import vsm_jax.data as D
    from vsm_jax.bench.e2e import CONFIGS
    from vsm_jax.evaluation.heldout import travelling_report
    from vsm_jax.robot.description import load_robot
    from vsm_jax.training import checkpoint as ckpt

    if a.config not in CONFIGS:
        p.error(f"--config must be one of {sorted(CONFIGS)}; got {a.config!r}")
    if a.out and not Path(a.out).resolve().parent.is_dir():
        p.error(f"--out: folder {Path(a.out).parent} does not exist")
    cfg = CONFIGS[a.config]
    rob = load_robot(cfg.robot)
    split = D.make_split(cfg.poses, cfg.seed)
    test = np.asarray(split["test"], np.int64)[cfg.eval_poses :]  # not the run's own
    if a.also_test_of:
        test = np.intersect1d(test, D.make_split(a.also_test_of, cfg.seed)["test"])
    if len(test) < a.poses:
        p.error(f"only {len(test)} poses qualify; --poses {a.poses} asks for more")
    test = test[: a.poses]
    ocfg = D.ObserveConfig(points=cfg.points, off_points=cfg.off_points)
    ds = types.SimpleNamespace(  # what the report reads of a dataset
        path=f"the test split of {a.config}",
        split={"test": test},
        index=test,
        qpos=D.pose_qpos(rob, cfg.seed, test),
        scene_box=(np.asarray(ocfg.box_min), np.asarray(ocfg.box_max)),
    )
    out = {
        "config": a.config,
        "robot": cfg.robot,
        "also_test_of": a.also_test_of,
        "left_out": f"the first {cfg.eval_poses} test poses, which bench e2e scores",
        "pose_ids": test.tolist(),
        "reports": {},
    }
    loaded = {}
    for name, path in pairs:  # every checkpoint loads before any scoring starts
        try:
            loaded[name] = (
                ckpt.load_pretrained() if path == "pretrained" else ckpt.load_checkpoint(path)
            )
        except (OSError, ValueError, KeyError) as e:
            print(f"heldout_poses: error: cannot load {path}: {e}", file=sys.stderr)
            return 2
    for name, path in pairs:
        t = time.perf_counter()
        try:
            rep = travelling_report(
                loaded[name], rob, ds, "test", max_poses=len(test), seed=cfg.seed, n_points=a.points
            )
        except ValueError as e:  # e.g. a checkpoint of another robot's joints
            print(f"heldout_poses: error: {name} ({path}): {e}", file=sys.stderr)
            return 2
        rep["checkpoint"], rep["seconds"] = path, time.perf_counter() - t
        out["reports"][name] = rep
        print(
            f"{name:12s} {rep['poses']} poses: surface {rep['surface_mm']:.2f} mm "
            f"(wrong {rep['surface_wrong_mm']:.0f}), 1-10 cm {rep['offsurface_mm']:.2f} mm "
            f"(wrong {rep['offsurface_wrong_mm']:.0f})",
            flush=True,
        )
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
