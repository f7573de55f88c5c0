"""Named training presets as data: one frozen `TrainPreset` per machine class, each the model,
loss and training configs plus the dataset collected when none is given (the collection
stage's preset of the same name, `vsm_jax.data.collect.PRESETS`).

    cpu    fits a 2-core machine in minutes (`make train`)
    paper  the paper's network, batch (32 poses x 9,600 points) and constant lr 5e-5
    gpu    the paper's network and batch, a faster schedule and bf16 matmuls (one GPU)

The command line (`vsm-jax train`) is generated from these dataclasses' fields, so an option
is defined once, by its field and the comment beside it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

from vsm_jax.core.losses import LossConfig
from vsm_jax.core.model import ModelConfig
from vsm_jax.data.collect import PRESETS as COLLECT_PRESETS
from vsm_jax.data.collect import CollectConfig
from vsm_jax.kernels.config import KernelConfig
from vsm_jax.training.loop import TrainConfig


@dataclasses.dataclass(frozen=True)
class TrainPreset:
    model: ModelConfig
    loss: LossConfig
    train: TrainConfig
    collect: CollectConfig  # the dataset collected when none is given (its seed: train.seed)


PRESETS: dict[str, TrainPreset] = {
    "cpu": TrainPreset(
        # the polynomial sine: XLA's CPU sin and cos are the step's largest cost there once
        # the backward is hand-written; the kinematic branch at omega 3 as the shipped model:
        # at the paper's 30, 900 training poses do not generalise to held-out poses.
        # Many poses a step, few points each: the field far from the body is fitted across
        # poses, and at a fixed number of points 128 poses x 64 beat 8 x 1,024 (1-10 cm
        # away, 1,500 steps: 18.0 mm against 28.3; docs/training.md)
        model=ModelConfig(head_width=128, head_layers=2, sine="fast", kin_omega0=3.0),
        loss=LossConfig(kind="metric"),
        train=TrainConfig(
            steps=3500,
            batch_poses=128,
            surface_points=32,
            offsurface_points=32,
            lr=5e-4,
            steps_per_call=50,
            val_every=500,
            ckpt_every=1000,
        ),
        collect=COLLECT_PRESETS["cpu"],
    ),
    "paper": TrainPreset(
        model=ModelConfig(),
        loss=LossConfig(kind="metric"),  # --loss-kind paper: SIREN's loss alone, as the paper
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
        collect=COLLECT_PRESETS["paper"],
    ),
    "gpu": TrainPreset(
        # bf16 matmuls: with grad_impl "auto" that is the Pallas step, at the f32 model's
        # accuracy (1,000 poses, 2,000 steps: 3.1 / 18.9 mm against 2.8 / 18.9 mm;
        # results/train-step-pallas-h200/)
        model=ModelConfig(matmul_dtype="bfloat16"),
        loss=LossConfig(kind="metric"),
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
            # the last layer's adjoint, f and d_L, and the coordinate layer each inside a
            # neighbour's kernel: 4.68 against 4.88 ms a step with fuse_last alone on an
            # H100, 3.82 against 3.85 (and 3.99 without any) on an H200, one run each, at the
            # same accuracy (1,000 poses, 2,000 steps, on the H200: 3.18 / 19.75 mm against
            # 3.18 / 20.27 mm with fuse_last alone; results/fused-kernels/)
            kernel=KernelConfig(fuse_last=True, fuse_out=True, fuse_coord=True),
        ),
        collect=COLLECT_PRESETS["gpu"],
    ),
}


def get_preset(name: str) -> TrainPreset:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(sorted(PRESETS))}")
    return PRESETS[name]


# What defines a collected dataset besides its robot and seed: the sizes always, and the
# rendering settings where they are not the defaults (shards and batches only lay it out).
_DATA_FIELDS = ("poses", "width", "height", "points", "off_points")
_DATA_SETTINGS = ("backend", "noise")


def default_data_dir(
    sizes: CollectConfig, seed: int, robot: str = "widowx200", root: str | Path = "runs"
) -> Path:
    """Where a training collects its dataset when given none: one directory per dataset,
    named by everything that defines it (robot, sizes, seed), so a training with another seed
    or size collects its own instead of finding a different dataset in the way."""
    base = CollectConfig()
    key = {"robot": str(robot), "seed": int(seed), **{k: getattr(sizes, k) for k in _DATA_FIELDS}}
    key.update(
        {k: getattr(sizes, k) for k in _DATA_SETTINGS if getattr(sizes, k) != getattr(base, k)}
    )
    digest = hashlib.sha1(json.dumps(key).encode()).hexdigest()[:8]
    name = Path(str(robot)).stem if str(robot).endswith((".xml", ".urdf")) else str(robot)
    return (
        Path(root) / f"data-{name}-{sizes.poses}p-{sizes.width}x{sizes.height}-seed{seed}-{digest}"
    )
