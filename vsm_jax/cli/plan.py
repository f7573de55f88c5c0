"""`vsm-jax plan`: the paper's three planning tasks with a self-model, verified in MuJoCo.

    vsm-jax plan --task touch-any --sdf-source gt --out runs/plan-any
    vsm-jax plan --task touch-ee --checkpoint runs/cpu --out runs/plan-ee
    vsm-jax plan --task avoid --out runs/plan-avoid            # the pretrained model

Sizes come from a preset chosen by the device found (gpu or cpu; the first line printed
says which), each overridable by its option. The robot is the one the checkpoint was
trained on. Writes OUT/results.json (targets, answers, MuJoCo's verdicts, summary), prints
the table and saves PNGs of a few solutions (and, for heads trained here, Fig. 6C).
"""

from __future__ import annotations

import argparse

from vsm_jax.cli.common import add_config_args, config_from_args, run
from vsm_jax.planning import tasks

PROG = "vsm-jax plan"


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--task", choices=tasks.TASKS, required=True)
    p.add_argument(
        "--preset",
        choices=sorted(tasks.PRESETS),
        help="sizes (default: gpu where JAX finds a GPU, else cpu)",
    )
    p.add_argument("--targets", help="JSON file: a list of sphere centres [x, y, z] in metres")
    p.add_argument("--checkpoint", help="self-model directory (default: the pretrained model)")
    p.add_argument(
        "--robot",
        help="the robot plans are verified on in MuJoCo: a scene name (widowx200, "
        "widowx200_extended) or an MJCF/URDF path (default: the one the checkpoint records)",
    )
    p.add_argument(
        "--sdf-source",
        choices=("model", "gt"),
        default="model",
        help="gt plans on the exact robot SDF (and exact end-effector kinematics)",
    )
    p.add_argument("--out", default="runs/plan", help="output directory (default runs/plan)")
    p.add_argument(
        "--ee-head",
        help="directory holding ee_head.npz (+ ee_head_scratch.npz, ee_approach_head.npz); "
        "default: the heads shipped with the pretrained model, else ones trained into OUT",
    )
    p.add_argument("--train-ee-head", action="store_true", help="train the heads even if shipped")
    p.add_argument(
        "--scratch-from",
        help="with --train-ee-head: load the from-scratch head from this directory instead of "
        "training it again (it depends on the robot and the poses, not on the self-model)",
    )
    add_config_args(p, tasks.PlanConfig, defaults=tasks.PRESETS["gpu"])
    return p


def main(argv=None) -> dict:
    args = parser().parse_args(argv)
    name, why = (args.preset, "--preset") if args.preset else tasks.device_preset()
    cfg = config_from_args(args, tasks.PRESETS[name])
    print(f"{PROG}: preset {name} ({why}): {tasks.describe(cfg)}", flush=True)
    targets = tasks.read_targets_file(args.targets) if args.targets else None
    model = tasks.load_self_model(args.checkpoint, args.sdf_source, args.robot)
    return tasks.run_task(
        args.task,
        model,
        cfg,
        args.out,
        targets,
        ee_head=args.ee_head,
        train_ee_head=args.train_ee_head,
        scratch_from=args.scratch_from,
    )


def entrypoint(argv=None) -> None:
    """Entrypoint for use with pyproject scripts."""
    run(main, PROG, argv)


if __name__ == "__main__":
    entrypoint()
