"""Held-out SDF accuracy on the links that travel, beside a wrong-pose control: the short
report the training job prints. The measurement itself is `metrics.per_link_sdf` (true
surface points of the exact geometry, points 1-10 cm away with their exact distance, the same
model queried with a wrong pose), summarised as the median over poses."""

from __future__ import annotations

import numpy as np

from vsm_jax.evaluation import metrics as metrics
from vsm_jax.evaluation.mesh import model_field
from vsm_jax.robot import description as R
from vsm_jax.training.loop import split_rows


def travelling_report(
    params,
    robot: R.Robot,
    dataset,
    split: str = "test",
    max_poses: int = 8,
    seed: int = 0,
    n_points: int = 4000,
) -> dict:
    """Medians in mm over up to `max_poses` poses of `split` (wrong pose: a random one)."""

    idx = split_rows(dataset, split)[:max_poses]
    if len(idx) == 0:
        raise ValueError(f"split {split!r} of {dataset.path} is empty")
    wrong = R.sample_qpos(robot, len(idx), np.random.default_rng(seed + 1))
    box = tuple(tuple(map(float, b)) for b in dataset.scene_box)
    rows = [
        metrics.per_link_sdf(
            lambda q: model_field(params, q),
            robot,
            np.asarray(dataset.qpos[i]),
            wrong[k],
            n_surface=n_points,
            n_off=n_points,
            seed=seed + k,
            scene_box=box,
        )["travelling"]
        for k, i in enumerate(idx)
    ]

    def mm(key):
        v = np.array([r[key] for r in rows], np.float64)
        return float(np.nanmedian(v) * 1e3)

    return {
        "poses": int(len(idx)),
        "split": split,
        "surface_mm": mm("surface_abs_sdf"),
        "surface_wrong_mm": mm("surface_abs_sdf_wrong_pose"),
        "offsurface_mm": mm("off_surface_abs_err"),
        "offsurface_wrong_mm": mm("off_surface_abs_err_wrong_pose"),
    }
