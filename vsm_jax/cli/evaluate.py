"""Evaluate a self-model like the paper: meshes, Chamfer-L1 against baselines, per-link SDF.

    vsm-jax evaluate --checkpoint runs/cpu [--data DIR] [--grid 256] [--poses 20] [--out DIR]
    vsm-jax evaluate --sdf-source gt --grid 128 --poses 5      # the exact-SDF oracle

Writes results.json, fig4a_chamfer.png (ours vs nearest neighbour vs random), fig4b_meshes.png
(predicted vs ground truth, six test poses), fig5_interpolation.png and one .ply under --out
(default <checkpoint>/eval).
"""

from __future__ import annotations

import os
import sys

from vsm_jax.cli.common import add_config_args, config_from_args, parser, run
from vsm_jax.evaluation.report import EvalConfig, evaluate_run, summary_lines

PROG = "vsm-jax evaluate"


def build_parser():
    p = parser(PROG, __doc__)
    p.add_argument("--checkpoint", help="run or exported model directory (load_checkpoint)")
    p.add_argument("--data", help="dataset directory (default: the run's, from its config.json)")
    p.add_argument(
        "--robot",
        help="robot file (MJCF or URDF) or shipped scene name (default: the robot the checkpoint "
        "records; widowx200 without a checkpoint)",
    )
    p.add_argument("--out", help="output directory (default: <checkpoint>/eval or runs/eval_gt)")
    add_config_args(
        p,
        EvalConfig,
        defaults=EvalConfig(),
        choices={"sdf_source": ("model", "gt")},
        title="evaluation (EvalConfig)",
    )
    return p


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    a = build_parser().parse_args(argv)
    cfg = config_from_args(a, EvalConfig())
    os.environ.setdefault("MUJOCO_GL", "egl")  # the figures render offscreen
    res = evaluate_run(
        a.checkpoint,
        cfg,
        data=a.data,
        robot=a.robot,
        out=a.out,
        command=" ".join(["vsm-jax evaluate", *argv]),
    )
    print("\n".join(summary_lines(res)))
    return res


def entrypoint(argv=None) -> None:
    """Entrypoint for `vsm-jax evaluate` and `python -m experiments.evaluate`."""
    run(main, PROG, argv)


if __name__ == "__main__":
    entrypoint()
