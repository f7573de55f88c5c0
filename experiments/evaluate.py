"""Evaluate a self-model like the paper: meshes, Chamfer-L1 vs baselines, per-link SDF.

    python -m experiments.evaluate --checkpoint runs/default [--data data/widowx200]
        [--grid 256] [--poses 20] [--out runs/default/eval]
    python -m experiments.evaluate --sdf-source gt --grid 128 --poses 5   # the exact-SDF oracle

Writes results.json, fig4a_chamfer.png (ours vs nearest neighbour vs random), fig4b_meshes.png
(predicted vs ground truth, six test poses), fig5_interpolation.png and one .ply per figure
pose under --out.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def _log(msg: str) -> None:
    print(msg, flush=True)


def _load_config(ckpt: Path) -> dict:
    for p in (ckpt / "config.json", ckpt.parent / "config.json"):
        if p.is_file():
            return json.loads(p.read_text())
    return {}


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


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--checkpoint", type=Path, help="run / exported model directory (load_checkpoint)"
    )
    ap.add_argument(
        "--data", type=Path, help="dataset directory (default: config.json's 'dataset')"
    )
    ap.add_argument("--robot", default="widowx200", help="robot scene name or MJCF path")
    ap.add_argument(
        "--grid", type=int, default=256, help="grid points along the box's longest side"
    )
    ap.add_argument(
        "--poses", type=int, default=20, help="test poses evaluated (0: the whole test split)"
    )
    ap.add_argument(
        "--sdf-poses",
        type=int,
        default=None,
        help="poses for the per-link SDF metrics (default all)",
    )
    ap.add_argument(
        "--samples", type=int, default=100_000, help="surface samples per mesh (paper: 100k)"
    )
    ap.add_argument(
        "--min-component",
        type=float,
        default=1.0,
        help="keep mesh components with >= this fraction of the largest's faces (1: paper)",
    )
    ap.add_argument(
        "--sdf-source",
        choices=("model", "gt"),
        default="model",
        help="'gt' evaluates the exact SDF through the same pipeline (an oracle)",
    )
    ap.add_argument(
        "--bf16", action="store_true", help="bfloat16 matmuls for the model's grid evaluation"
    )
    ap.add_argument(
        "--out", type=Path, help="output directory (default: <checkpoint>/eval or runs/eval_gt)"
    )
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from vsm_jax.evaluation import figures as viz
    from vsm_jax.evaluation import mesh as M
    from vsm_jax.evaluation import metrics as metrics
    from vsm_jax.robot.description import load_robot

    if args.sdf_source == "model" and args.checkpoint is None:
        ap.error("--checkpoint is required unless --sdf-source gt")
    config = _load_config(args.checkpoint) if args.checkpoint else {}
    robot = load_robot(args.robot)
    data_dir = args.data or (Path(config["dataset"]) if config.get("dataset") else None)
    if (
        data_dir is not None
        and not Path(data_dir).exists()
        and config.get("dataset_meta")
        and not args.data
    ):
        data_dir = None  # the run's dataset is gone (e.g. trained on another machine)
    if data_dir is not None:
        if not Path(data_dir).exists():
            sys.exit(f"dataset {data_dir} not found (pass --data)")
        from vsm_jax.data.pipeline import load_dataset

        dataset = load_dataset(data_dir)
        _log(f"dataset {data_dir}: {len(dataset.qpos)} poses")
    elif config.get("dataset_meta"):
        dm = config["dataset_meta"]
        _log(
            f"dataset not on disk: its {dm['num_poses']} poses and split rebuilt from seed {dm['seed']}; "
            "exact-mesh metrics only"
        )
        dataset = metrics.poses_only_dataset(robot, int(dm["num_poses"]), int(dm["seed"]))
    else:
        _log("no dataset: synthetic poses (9000 train / 100 test), exact-mesh metrics only")
        dataset = metrics.synthetic_dataset(robot, 9000, 100, args.seed)
    scene_box = config.get("scene_box") or metrics.dataset_scene_box(dataset)
    if isinstance(scene_box, dict):
        scene_box = (scene_box["min"], scene_box["max"])

    if args.sdf_source == "gt":
        field_fn = lambda q: M.gt_field(robot, q)  # noqa: E731
        out = args.out or Path("runs/eval_gt")
    else:
        import vsm_jax

        params = vsm_jax.load_checkpoint(args.checkpoint)
        dtype = "bfloat16" if args.bf16 else "float32"
        field_fn = lambda q: M.model_field(params, q, dtype)  # noqa: E731
        out = args.out or args.checkpoint / "eval"
    out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    res = metrics.evaluate_field(
        field_fn,
        dataset,
        robot,
        resolution=args.grid,
        n_poses=args.poses or None,
        n_samples=args.samples,
        n_sdf_poses=args.sdf_poses,
        scene_box=scene_box,
        seed=args.seed,
        min_component=args.min_component,
        log=_log,
    )
    res.update(
        sdf_source=args.sdf_source,
        checkpoint=str(args.checkpoint) if args.checkpoint else None,
        dataset=str(data_dir) if data_dir else None,
        seconds=time.perf_counter() - t0,
        command=" ".join(
            ["python -m experiments.evaluate", *(argv if argv is not None else sys.argv[1:])]
        ),
    )
    (out / "results.json").write_text(json.dumps(res, indent=1))
    s = res["summary"]
    for m in ("ours", "nearest", "random"):
        line = ", ".join(
            f"{k} {v['mean'] * 1e3:.2f} / {v['median'] * 1e3:.2f} mm" for k, v in s[m].items()
        )
        _log(f"{m:8s} chamfer-L1 mean / median: {line}")
    tr = s["sdf"].get("travelling", {})
    if tr:
        _log(
            "travelling links: median |SDF| at surface {:.2f} mm (wrong pose {:.2f}); off-surface |err| "
            "{:.2f} mm (wrong pose {:.2f})".format(
                *(
                    tr[k] * 1e3
                    for k in (
                        "surface_abs_sdf",
                        "surface_abs_sdf_wrong_pose",
                        "off_surface_abs_err",
                        "off_surface_abs_err_wrong_pose",
                    )
                )
            )
        )
    _log(f"wrote {out / 'results.json'}")
    if args.no_figures:
        return

    source = "exact SDF (oracle)" if args.sdf_source == "gt" else "self-model"
    viz.bar_chart(
        _bars(res),
        "Chamfer-L1 (mm)",
        f"{source} vs baselines, {len(res['test_indices'])} test poses",
        path=out / "fig4a_chamfer.png",
    )
    qpos = np.asarray(dataset.qpos, np.float32)
    test = res["test_indices"][:6]
    pred_imgs, gt_imgs, labels = [], [], []
    for k, i in enumerate(test):
        m = M.extract_mesh(
            field_fn(qpos[i]), scene_box, args.grid, min_component=args.min_component
        )
        if k == 0:
            M.export_mesh(m, out / f"pose_{i}.ply")
        pred_imgs.append(viz.render_meshes([m], size=(320, 320)))
        gt_imgs.append(viz.render_robot(robot, qpos[i], size=(320, 320)))
        c = res["per_pose"][k]["ours"]["exact"]
        labels.append(f"test #{i}: {c['chamfer'] * 1e3:.1f} mm" if c else f"test #{i}")
    viz.image_grid(
        [pred_imgs, gt_imgs],
        ["predicted", "ground truth"],
        labels,
        f"{source}: predicted vs ground-truth meshes (grid {args.grid})",
        out / "fig4b_meshes.png",
    )
    rng = np.random.default_rng(args.seed + 5)
    a, b = qpos[rng.choice(res["test_indices"], 2, replace=False)]
    steps = np.linspace(0.0, 1.0, 6)
    strip_p, strip_g = [], []
    for t in steps:
        q = ((1 - t) * a + t * b).astype(np.float32)
        strip_p.append(
            viz.render_meshes(
                [
                    M.extract_mesh(
                        field_fn(q), scene_box, args.grid, min_component=args.min_component
                    )
                ],
                size=(320, 320),
            )
        )
        strip_g.append(viz.render_robot(robot, q, size=(320, 320)))
    viz.image_grid(
        [strip_p, strip_g],
        ["predicted", "ground truth"],
        [f"t = {t:.1f}" for t in steps],
        f"{source}: interpolation between two test poses",
        out / "fig5_interpolation.png",
    )
    _log(f"wrote figures under {out}")


if __name__ == "__main__":
    main()
