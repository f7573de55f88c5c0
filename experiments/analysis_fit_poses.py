"""How well the cpu preset's network fits the field away from the body as the number of
training poses grows: train on the first N training poses of a dataset, then compare the
field with the exact distance at those poses' own stored off-surface samples.

    python -m experiments.analysis_fit_poses DATA N [STEPS]      # e.g. N = 8, 100, 900

Prints, for three of the fitted poses, the median |model - exact| (mm) in bands of exact
distance 0-1, 1-3, 3-10 and 10-100 cm. The cpu preset's network, 8 poses x (512 + 512)
points a step at lr 3e-4, STEPS (default 1500) steps.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile

import numpy as np

from vsm_jax.core.losses import LossConfig
from vsm_jax.core.model import ModelConfig
from vsm_jax.data.store import load_dataset, split_rows
from vsm_jax.evaluation import mesh as M
from vsm_jax.robot import description as R
from vsm_jax.training.loop import TrainConfig, train

BANDS = ((0.0, 0.01), (0.01, 0.03), (0.03, 0.1), (0.1, 1.0))


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    data, n = argv[0], int(argv[1])
    steps = int(argv[2]) if len(argv) > 2 else 1500
    ds = load_dataset(data)
    rob = R.load_robot(ds.meta["robot"], joint_names=ds.joint_names)
    rows = list(split_rows(ds, "train"))[:n]
    ids = [int(ds.index[r]) for r in rows] if ds.index is not None else rows
    ds = dataclasses.replace(ds, split={**ds.split, "train": ids})
    model = ModelConfig(
        num_joints=ds.qpos.shape[1], head_width=128, head_layers=2, sine="fast", kin_omega0=3.0
    )
    cfg = TrainConfig(steps=steps, batch_poses=8, surface_points=512, offsurface_points=512)
    with tempfile.TemporaryDirectory() as out:
        params, _ = train(ds, out, cfg, model, LossConfig(), progress=False, log=lambda *a: None)
    for r in rows[:3]:
        q = np.asarray(ds.qpos[r])
        x = np.asarray(ds.off_points[r], np.float32)
        exact = M._eval_points(M.gt_field(rob, q), x, 4096)
        err = np.abs(M._eval_points(M.model_field(params, q), x, 4096) - exact)
        bands = [
            f"{100 * lo:g}-{100 * hi:g} cm {np.median(err[(exact >= lo) & (exact < hi)]) * 1e3:.1f}"
            for lo, hi in BANDS
        ]
        print(f"pose {r}: " + ", ".join(bands) + " mm")


if __name__ == "__main__":
    main()
