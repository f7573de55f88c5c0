"""Train a full-body self-model.

    vsm-jax train                                     # the cpu preset: collect, train, report
    vsm-jax train --preset paper --data DIR --out runs/paper   # the paper's config (GPU)

With no --data it first collects a dataset (MJX ray casting) under runs/, in a directory named
by everything that defines it (robot, sizes, seed). A run directory (--out, default
runs/<preset>) holds one run: a used one is refused unless --resume (continue it) or
--overwrite (replace it). It ends with held-out metrics in mm on the links that travel
(forearm onward), beside the same model queried with a wrong pose as a control, and says
where the checkpoint, learning curve and metrics are.
"""

from __future__ import annotations

import dataclasses

import jax

from vsm_jax.cli.common import add_config_args, config_from_args, parser, run
from vsm_jax.core.losses import LossConfig
from vsm_jax.core.model import ModelConfig
from vsm_jax.data.collect import CollectConfig
from vsm_jax.data.render import BACKENDS
from vsm_jax.evaluation.runs import summary_lines, train_run
from vsm_jax.kernels.config import KernelConfig, load_tiles
from vsm_jax.training.loop import GRAD_IMPLS, TrainConfig
from vsm_jax.training.presets import PRESETS, TrainPreset

PROG = "vsm-jax train"


def build_parser():
    p = parser(PROG, __doc__)
    p.add_argument(
        "--preset", choices=sorted(PRESETS), default="cpu", help="configuration (default: cpu)"
    )
    p.add_argument(
        "--data", help="dataset directory (default: collect one under runs/, named by its settings)"
    )
    p.add_argument("--out", help="run directory (default: runs/<preset>)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its newest step"
    )
    mode.add_argument(
        "--overwrite", action="store_true", help="remove the run in --out first and start anew"
    )
    p.add_argument("--robot", default="widowx200", help="robot to collect with when no --data")
    p.add_argument(
        "--max-minutes", type=float, help="stop training (with a checkpoint) after this long"
    )
    p.add_argument(
        "--eval-poses", type=int, default=8, help="held-out poses for the final report (0: none)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    presets = {k: v for k, v in PRESETS.items()}
    add_config_args(
        p,
        ModelConfig,
        skip=("num_joints",),
        defaults={k: v.model for k, v in presets.items()},
        choices={"matmul_dtype": ("float32", "bfloat16"), "sine": ("exact", "fast")},
        title="network (ModelConfig)",
    )
    add_config_args(
        p,
        LossConfig,
        prefix="loss-",
        names={"kind": "loss"},
        defaults={k: v.loss for k, v in presets.items()},
        choices={"kind": ("metric", "paper")},
        title="loss (LossConfig)",
    )
    add_config_args(
        p,
        TrainConfig,
        defaults={k: v.train for k, v in presets.items()},
        choices={"schedule": ("cosine", "constant"), "grad_impl": GRAD_IMPLS},
        title="training (TrainConfig)",
    )
    # the Pallas step's kernel choices (grad-impl fused); its tiles stay the measured defaults
    add_config_args(
        p,
        KernelConfig,
        prefix="kernel-",
        skip=tuple(
            f.name for f in dataclasses.fields(KernelConfig) if f.type not in (bool, "bool")
        ),
        defaults={k: v.train.kernel for k, v in presets.items()},
        title="Pallas train-step kernels, --grad-impl fused (KernelConfig)",
    )
    p.add_argument(
        "--kernel-tiles",
        dest="kernel_tile_table",  # not config_from_args' kernel_tiles: a file, not the table
        metavar="FILE",
        help="per-step tiles of the Pallas kernels measured on this card: the JSON record of "
        "tools/tile_tune.py (KernelConfig.tiles)",
    )
    add_config_args(
        p,
        CollectConfig,
        prefix="collect-",
        skip=("seed",),  # the training's seed
        names={"poses": "poses"},
        defaults={k: v.collect for k, v in presets.items()},
        choices={"backend": BACKENDS},
        title="dataset collected when no --data is given (CollectConfig)",
    )
    return p


def preset_from_args(a) -> TrainPreset:
    pre = PRESETS[a.preset]
    return TrainPreset(
        model=config_from_args(a, pre.model),
        loss=config_from_args(a, pre.loss, "loss-"),
        train=dataclasses.replace(
            config_from_args(a, pre.train),
            kernel=dataclasses.replace(
                config_from_args(a, pre.train.kernel, "kernel-"),
                **({"tiles": load_tiles(a.kernel_tile_table)} if a.kernel_tile_table else {}),
            ),
        ),
        collect=config_from_args(a, pre.collect, "collect-"),
    )


def main(argv=None) -> dict:
    a = build_parser().parse_args(argv)
    preset = preset_from_args(a)
    out = a.out or f"runs/{a.preset}"
    devs = jax.devices()
    t = preset.train
    print(
        f"{PROG}: preset {a.preset} on {len(devs)} {devs[0].platform} device(s) "
        f"({devs[0].device_kind}): {t.steps} steps of {t.batch_poses} poses x "
        f"{t.surface_points}+{t.offsurface_points} points, lr {t.lr:g} -> {out}"
    )
    report = train_run(
        preset,
        out,
        data=a.data,
        robot=a.robot,
        resume=a.resume,
        overwrite=a.overwrite,
        eval_poses=a.eval_poses,
        max_minutes=a.max_minutes,
        progress=not a.no_progress,
    )
    print("\n" + "\n".join(summary_lines(report, "vsm-jax")))
    return report


def entrypoint(argv=None) -> None:
    """Entrypoint for `vsm-jax train` and `python -m experiments.train`."""
    run(main, PROG, argv)


if __name__ == "__main__":
    entrypoint()
