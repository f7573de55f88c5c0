"""The shipped model's held-out report (`vsm_jax.heldout.travelling_report`, 20 test poses of
its 10,000-pose dataset, seed 0) recomputed without the dataset: the test poses are regenerated
from the dataset's seed (`data.pose_qpos`, `data.make_split`), and the measurement is the same
`metrics.per_link_sdf` against MuJoCo's exact geometry. Prints one JSON row per model dir.

    PYTHONPATH=. .venv/bin/python results/distill_kw3/heldout.py DIR [DIR ...]
"""

import json
import sys

import numpy as np

import vsm_jax
from vsm_jax import data, metrics
from vsm_jax import robot as R
from vsm_jax.mesh import model_field

robot = R.load_robot()
N, SEED, POSES = 10000, 0, 20
q = data.pose_qpos(robot, SEED, data.make_split(N, SEED)["test"][:POSES])
wrong = R.sample_qpos(robot, POSES, np.random.default_rng(SEED + 1))
for d in sys.argv[1:]:
    p = vsm_jax.load_checkpoint(d)
    rows = [
        metrics.per_link_sdf(lambda qq: model_field(p, qq), robot, q[k], wrong[k], 4000, 4000, seed=k)[
            "travelling"
        ]
        for k in range(POSES)
    ]

    def mm(key):
        return float(np.nanmedian([r[key] for r in rows]) * 1e3)

    print(json.dumps({"model": d, "poses": POSES, "surface_mm": mm("surface_abs_sdf"),
                      "surface_wrong_mm": mm("surface_abs_sdf_wrong_pose"),
                      "offsurface_mm": mm("off_surface_abs_err"),
                      "offsurface_wrong_mm": mm("off_surface_abs_err_wrong_pose")}), flush=True)
