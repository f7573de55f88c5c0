"""Evaluating a self-model like the paper, as `vsm-jax evaluate` does: meshes by marching
cubes, Chamfer-L1 against the nearest-neighbour and random baselines, per-link SDF metrics on
the links that travel, and the figures (Chamfer bars, predicted against true meshes, an
interpolation between two test poses), all written under one output directory.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from vsm_jax.core.box import SceneBox
from vsm_jax.core.model import config_from_params
from vsm_jax.data.store import load_dataset
from vsm_jax.evaluation import figures as viz
from vsm_jax.evaluation import mesh as M
from vsm_jax.evaluation import metrics
from vsm_jax.robot.description import load_robot
from vsm_jax.training import checkpoint as ckpt


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    grid: int = 256  # grid points along the scene box's longest side (paper: 256)
    poses: int = 20  # test poses meshed and scored (0: the whole test split)
    sdf_poses: int | None = None  # poses for the per-link SDF metrics (None: all of them)
    samples: int = 100_000  # surface samples per mesh (paper: 100k)
    # keep mesh components with at least this fraction of the largest's faces (1: the
    # largest only, as the paper)
    min_component: float = 1.0
    sdf_source: str = "model"  # "model", or "gt": the exact SDF through the same pipeline
    bf16: bool = False  # bfloat16 matmuls for the model's grid evaluation
    figures: bool = True  # also the PNG figures and one .ply mesh
    seed: int = 0  # fixes the poses chosen and the samples

    def __post_init__(self):
        if self.grid < 8:
            raise ValueError(f"grid must be >= 8; got {self.grid}")
        if self.poses < 0 or self.samples < 1:
            raise ValueError(
                f"poses must be >= 0 and samples >= 1; got {self.poses}, {self.samples}"
            )
        if self.sdf_poses is not None and self.sdf_poses < 1:
            raise ValueError(f"sdf_poses must be >= 1; got {self.sdf_poses}")
        if not 0.0 < self.min_component <= 1.0:
            raise ValueError(f"min_component must be in (0, 1]; got {self.min_component}")
        if self.sdf_source not in ("model", "gt"):
            raise ValueError(f"sdf_source must be 'model' or 'gt'; got {self.sdf_source!r}")


def _dataset(config: dict, data: Path | None, robot, seed: int, log):
    """The dataset the model is scored on: the one given, else the run's (rebuilt from its
    seed when it is not on this machine: exact-mesh metrics only), else synthetic poses."""
    data_dir = data or (Path(config["dataset"]) if config.get("dataset") else None)
    if data_dir is not None and not data_dir.exists() and config.get("dataset_meta") and not data:
        data_dir = None  # the run's dataset is gone (e.g. trained on another machine)
    if data_dir is not None:
        if not data_dir.exists():
            raise FileNotFoundError(f"dataset {data_dir} not found (pass --data)")
        ds = load_dataset(data_dir)
        if not len(ds.split.get("test", ())):
            raise ValueError(
                f"the test split of {data_dir} is empty ({len(ds.qpos)} poses): evaluation "
                "needs held-out poses (collect more poses, or pass another --data)"
            )
        log(f"dataset {data_dir}: {len(ds.qpos)} poses")
        return ds, data_dir
    if config.get("dataset_meta"):
        dm = config["dataset_meta"]
        log(
            f"dataset not on disk: its {dm['num_poses']} poses and split rebuilt from seed "
            f"{dm['seed']}; exact-mesh metrics only"
        )
        return metrics.poses_only_dataset(robot, int(dm["num_poses"]), int(dm["seed"])), None
    log("no dataset: synthetic poses (9000 train / 100 test), exact-mesh metrics only")
    return metrics.synthetic_dataset(robot, 9000, 100, seed), None


def _scene_box(dataset, robot) -> SceneBox:
    """The dataset's scene box, else (poses-only and synthetic datasets) the robot's."""
    box = getattr(dataset, "scene_box", None)
    meta = getattr(dataset, "meta", None)
    if box is None and isinstance(meta, dict):
        box = meta.get("scene_box")
    return robot.scene_box if box is None else SceneBox.of(box)


def _bars(results: dict) -> dict:
    """groups -> method -> (mean mm, std mm) over test poses."""
    labels = {"ours": "ours", "nearest": "nearest neighbour", "random": "random"}
    kinds = {
        "exact": "whole body\n(exact mesh)",
        "travelling": "travelling links\n(exact mesh)",
        "cloud": "whole body\n(fused cloud)",
    }
    groups: dict = {}
    for kind, glabel in kinds.items():
        for m, mlabel in labels.items():
            vals = [r[m][kind]["chamfer"] for r in results["per_pose"] if r[m].get(kind)]
            vals = np.asarray([v for v in vals if np.isfinite(v)]) * 1e3
            if len(vals):
                groups.setdefault(glabel, {})[mlabel] = (float(vals.mean()), float(vals.std()))
    return groups


def evaluate_run(
    checkpoint: str | Path | None,
    cfg: EvalConfig = EvalConfig(),
    data: str | Path | None = None,
    robot: str | None = None,
    out: str | Path | None = None,
    command: str = "",
    log: Callable[[str], None] = print,
) -> dict:
    """Scores a checkpoint (or, with cfg.sdf_source "gt", the exact SDF as an oracle) and
    writes results.json (and the figures) under `out` (default <checkpoint>/eval or
    runs/eval_gt); returns the results. `robot` (a scene name or an MJCF/URDF path)
    replaces the robot the checkpoint records; without a checkpoint it is the WidowX."""
    if cfg.sdf_source == "model" and checkpoint is None:
        raise ValueError("--checkpoint is required unless --sdf-source gt")
    checkpoint = Path(checkpoint) if checkpoint is not None else None
    if checkpoint is not None and not checkpoint.exists():
        raise FileNotFoundError(f"checkpoint {checkpoint} does not exist")
    if checkpoint is None:
        config, rob = {}, load_robot(robot or ckpt.DEFAULT_ROBOT)
    else:
        config = ckpt.checkpoint_config(checkpoint)
        rob = ckpt.checkpoint_robot(config, robot, f"checkpoint {checkpoint}")
    params = None
    if cfg.sdf_source == "model":
        params = ckpt.load_checkpoint(checkpoint)
        J = config_from_params(params).num_joints
        if J != rob.num_joints:
            raise ValueError(
                f"checkpoint {checkpoint} takes {J} joint angles but robot "
                f"{Path(rob.path).name} moves {rob.num_joints} ({', '.join(rob.joint_names)}): "
                "pass the robot it was trained on"
            )
    dataset, data_dir = _dataset(config, Path(data) if data else None, rob, cfg.seed, log)
    scene_box = config.get("scene_box") or _scene_box(dataset, rob)
    scene_box = SceneBox.of(scene_box)

    if cfg.sdf_source == "gt":
        field_fn = lambda q: M.gt_field(rob, q)  # noqa: E731
        out = Path(out or "runs/eval_gt")
    else:
        dtype = "bfloat16" if cfg.bf16 else "float32"
        field_fn = lambda q: M.model_field(params, q, dtype)  # noqa: E731
        out = Path(out or checkpoint / "eval")
    with ckpt.writing(out):
        out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    res = metrics.evaluate_field(
        field_fn,
        dataset,
        rob,
        resolution=cfg.grid,
        n_poses=cfg.poses or None,
        n_samples=cfg.samples,
        n_sdf_poses=cfg.sdf_poses,
        scene_box=scene_box,
        seed=cfg.seed,
        floor_z=rob.floor_z + metrics.FLOOR_Z,
        min_component=cfg.min_component,
        log=log,
    )
    res.update(
        sdf_source=cfg.sdf_source,
        checkpoint=str(checkpoint) if checkpoint else None,
        dataset=str(data_dir) if data_dir else None,
        seconds=time.perf_counter() - t0,
        command=command,
    )
    path = out / "results.json"
    with ckpt.writing(path):
        path.write_text(json.dumps(res, indent=1))
    res["out"] = str(out)
    if cfg.figures:
        write_figures(res, field_fn, dataset, rob, scene_box, cfg, out)
    return res


def summary_lines(res: dict) -> list[str]:
    s = res["summary"]
    lines = []
    for m in ("ours", "nearest", "random"):
        line = ", ".join(
            f"{k} {v['mean'] * 1e3:.2f} / {v['median'] * 1e3:.2f} mm" for k, v in s[m].items()
        )
        lines.append(f"{m:8s} chamfer-L1 mean / median: {line}")
    tr = s["sdf"].get("travelling", {})
    if tr:
        keys = (
            "surface_abs_sdf",
            "surface_abs_sdf_wrong_pose",
            "off_surface_abs_err",
            "off_surface_abs_err_wrong_pose",
        )
        lines.append(
            "travelling links: median |SDF| at surface {:.2f} mm (wrong pose {:.2f}); "
            "off-surface |err| {:.2f} mm (wrong pose {:.2f})".format(*(tr[k] * 1e3 for k in keys))
        )
    lines.append(f"wrote {Path(res['out']) / 'results.json'}")
    return lines


def write_figures(res, field_fn, dataset, robot, scene_box, cfg: EvalConfig, out: Path) -> None:
    """fig4a_chamfer.png, fig4b_meshes.png (six test poses), fig5_interpolation.png and the
    first figure pose's mesh as .ply."""
    source = "exact SDF (oracle)" if cfg.sdf_source == "gt" else "self-model"
    viz.bar_chart(
        _bars(res),
        "Chamfer-L1 (mm)",
        f"{source} vs baselines, {len(res['test_indices'])} test poses",
        path=out / "fig4a_chamfer.png",
    )
    qpos = np.asarray(dataset.qpos, np.float32)
    view = viz.robot_view(robot)  # predicted and true meshes framed alike

    def mesh(q):
        return M.extract_mesh(field_fn(q), scene_box, cfg.grid, min_component=cfg.min_component)

    pred_imgs, gt_imgs, labels = [], [], []
    for k, i in enumerate(res["test_indices"][:6]):
        m = mesh(qpos[i])
        if k == 0:
            M.export_mesh(m, out / f"pose_{i}.ply")
        pred_imgs.append(viz.render_meshes([m], view=view, size=(320, 320)))
        gt_imgs.append(viz.render_robot(robot, qpos[i], size=(320, 320)))
        c = res["per_pose"][k]["ours"]["exact"]
        labels.append(f"test #{i}: {c['chamfer'] * 1e3:.1f} mm" if c else f"test #{i}")
    viz.image_grid(
        [pred_imgs, gt_imgs],
        ["predicted", "ground truth"],
        labels,
        f"{source}: predicted vs ground-truth meshes (grid {cfg.grid})",
        out / "fig4b_meshes.png",
    )
    if len(res["test_indices"]) >= 2:
        rng = np.random.default_rng(cfg.seed + 5)
        a, b = qpos[rng.choice(res["test_indices"], 2, replace=False)]
        steps = np.linspace(0.0, 1.0, 6)
        qs = [((1 - t) * a + t * b).astype(np.float32) for t in steps]
        viz.image_grid(
            [
                [viz.render_meshes([mesh(q)], view=view, size=(320, 320)) for q in qs],
                [viz.render_robot(robot, q, size=(320, 320)) for q in qs],
            ],
            ["predicted", "ground truth"],
            [f"t = {t:.1f}" for t in steps],
            f"{source}: interpolation between two test poses",
            out / "fig5_interpolation.png",
        )
