"""A training run end to end, as `vsm-jax train` runs it: the dataset (collected when none is
given, into a directory named by everything that defines it), the training, and the short
held-out report on the links that travel beside a wrong-pose control, written into the run.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

from vsm_jax.data.collect import collect
from vsm_jax.data.store import load_dataset
from vsm_jax.evaluation.heldout import travelling_report
from vsm_jax.robot.description import load_robot
from vsm_jax.training import checkpoint as ckpt
from vsm_jax.training.loop import split_rows, train
from vsm_jax.training.presets import TrainPreset, default_data_dir


def report_split(dataset) -> str | None:
    """The split the held-out report can use: test, else val (a small dataset's test split
    may be empty), else none."""
    for name in ("test", "val"):
        if name in dataset.split and len(split_rows(dataset, name)):
            return name
    return None


def train_run(
    preset: TrainPreset,
    out: str | Path,
    data: str | Path | None = None,
    robot: str = "widowx200",
    resume: bool = False,
    overwrite: bool = False,
    eval_poses: int = 8,
    max_minutes: float | None = None,
    progress: bool = True,
    data_root: str | Path = "runs",
    log: Callable[[str], None] = print,
) -> dict:
    """Trains `preset` into run directory `out` on dataset `data` (collected under
    `data_root` when None) and reports on held-out poses; returns the report with the paths
    of what was written (checkpoint, model, learning curve, metrics)."""
    if eval_poses < 0:
        raise ValueError(f"eval_poses must be >= 0; got {eval_poses}")
    if max_minutes is not None and not (max_minutes > 0):
        raise ValueError(f"max_minutes must be > 0; got {max_minutes}")
    out = Path(out)
    # refuse a used run directory before collecting minutes of data for it
    if ckpt.run_contents(out) and not (resume or overwrite):
        raise FileExistsError(
            f"{out} already holds a training run ({ckpt.describe_run(out)}); pass --resume to "
            "continue it, --overwrite to replace it, or choose another --out"
        )
    t0 = time.perf_counter()
    seed = preset.train.seed
    if data is None:
        c = preset.collect
        data = default_data_dir(c, seed, robot, data_root)
        log(f"no --data given: collecting {c.poses} poses at {c.width}x{c.height} into {data}")
        collect(data, robot=robot, progress=progress, **{**dataclasses.asdict(c), "seed": seed})
    dataset = load_dataset(data)
    split = report_split(dataset) if eval_poses else None
    if eval_poses and split != "test":
        log(
            f"note: the test split of {data} is empty ({len(dataset.qpos)} poses); the final report "
            + (f"uses the {split} split" if split else "is skipped (no held-out poses)")
        )
    model_cfg = dataclasses.replace(preset.model, num_joints=dataset.qpos.shape[1])
    n_train = len(split_rows(dataset, "train"))
    log(
        f"training ({preset.loss.kind} loss) on {data}: {n_train} train poses, "
        f"{preset.train.steps} steps -> {out}"
    )
    t1 = time.perf_counter()
    params, _ = train(
        dataset,
        out,
        preset.train,
        model_cfg,
        preset.loss,
        resume=resume,
        overwrite=overwrite,
        progress=progress,
        log=log,
        max_seconds=max_minutes * 60 if max_minutes else None,
    )
    t2 = time.perf_counter()
    report: dict = {"poses": 0, "split": None}
    if split is not None:
        rob = load_robot(dataset.meta.get("robot") or robot, joint_names=dataset.joint_names)
        report = travelling_report(params, rob, dataset, split, max_poses=eval_poses, seed=seed)
    report.update(
        {
            "train_time_s": t2 - t1,
            "total_time_s": time.perf_counter() - t0,
            "steps": preset.train.steps,
            "loss": preset.loss.kind,
            "dataset": str(data),
            "checkpoint": str(out),
            "model": str(out / "model"),
            "learning_curve": str(out / "learning_curve.png"),
            "metrics": str(out / "heldout_metrics.json"),
        }
    )
    ckpt.atomic_write_json(out / "heldout_metrics.json", report)
    return report


def summary_lines(r: dict, prog: str = "vsm-jax") -> list[str]:
    """What a finished training prints: the held-out table, where everything is, what next."""
    lines = []
    if r.get("split"):
        lines += [
            f"held-out {r['split']} poses, links that travel (forearm onward), millimetres:",
            f"  {'':32s} {'model':>8s} {'wrong pose':>11s}",
            f"  {'median |SDF| at surface points':32s} {r['surface_mm']:8.2f} "
            f"{r['surface_wrong_mm']:11.2f}",
            f"  {'median |error| 1-10 cm away':32s} {r['offsurface_mm']:8.2f} "
            f"{r['offsurface_wrong_mm']:11.2f}",
            f"  ({r['poses']} poses; training {r['train_time_s']:.0f} s, total "
            f"{r['total_time_s']:.0f} s)",
        ]
    else:
        lines.append(f"no held-out poses to report on (training {r['train_time_s']:.0f} s)")
    ck = r["checkpoint"]
    lines += [
        "",
        f"checkpoint      {ck}  (vsm_jax.load_checkpoint({ck!r}))",
        f"learning curve  {r['learning_curve']}",
        f"metrics         {r['metrics']}",
        "next:",
        f"  {prog} evaluate --checkpoint {ck}   # meshes, Chamfer against baselines",
        f"  {prog} plan --checkpoint {ck}       # the three planning tasks",
        f"  {prog} view --checkpoint {ck}       # browse the model",
    ]
    return lines
