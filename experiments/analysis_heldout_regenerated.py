"""A model's held-out report (`vsm_jax.evaluation.heldout.travelling_report`: 20 test poses of the
shipped model's 10,000-pose dataset, seed 0) recomputed without the dataset on disk: the
report reads only the poses, so their angles are regenerated from the dataset's seed
(`data.pose_qpos`, `data.make_split`). Prints one JSON row per model directory.

    python -m experiments.analysis_heldout_regenerated DIR [DIR ...]

results/distill_kw3/heldout.jsonl is `... results/pretrained-kw30 results/distill_kw3/model`.
"""

import argparse
import json
import types

import numpy as np

import vsm_jax
from vsm_jax.core.model import PAPER_SCENE_BOX
from vsm_jax.data import pipeline as data
from vsm_jax.evaluation.heldout import travelling_report
from vsm_jax.robot import description as R

N, SEED, POSES = 10000, 0, 20


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.analysis_heldout_regenerated")
    p.add_argument("dirs", nargs="+", metavar="DIR", help="model or run directories")
    dirs = p.parse_args(argv).dirs
    robot = R.load_robot()
    split = {k: np.asarray(v, np.int64) for k, v in data.make_split(N, SEED).items()}
    poses = types.SimpleNamespace(  # the fields of data.Dataset the report reads
        path="the shipped model's dataset (regenerated poses)",
        index=np.arange(N),
        split=split,
        qpos=data.pose_qpos(robot, SEED, np.arange(N)),
        scene_box=PAPER_SCENE_BOX,
    )
    for d in dirs:
        rep = travelling_report(
            vsm_jax.load_checkpoint(d), robot, poses, max_poses=POSES, seed=SEED
        )
        print(json.dumps({"model": d, **rep}), flush=True)


if __name__ == "__main__":
    main()
