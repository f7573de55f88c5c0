"""`vsm-jax collect --robot FILE --out DIR [options]`: collect a robot's depth dataset.

Samples joint angles uniformly within the limits of the moved joints (the rest held at their
reference pose), renders the rig's depth cameras, fuses them into P points with normals per
pose plus M off-surface samples, and writes shards atomically. Rerunning with the same --out
resumes an interrupted run (complete shards are validated and kept). The robot (file, joints,
limits, scene box, cameras) is recorded in DIR/meta.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import warnings

from vsm_jax.cli.common import add_config_args, config_from_args, run
from vsm_jax.data.collect import PRESETS, CollectConfig, collect
from vsm_jax.robot.description import clipping_message, load_robot


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="vsm-jax collect",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, help="dataset directory (created; resumed if it exists)")
    p.add_argument(
        "--robot",
        default="widowx200",
        help="robot file (MJCF or URDF) or a shipped scene (widowx200, widowx200_extended)",
    )
    p.add_argument("--joints", help="moved joints, comma-separated (default: every hinge/slide)")
    p.add_argument("--root-body", help="the robot's root body (default: the tree of the joints)")
    p.add_argument("--ee", help="end-effector site or body (default: the deepest body)")
    p.add_argument("--travelling", help="body whose subtree are the travelling links")
    p.add_argument("--scene-box", help="x0,y0,z0,x1,y1,z1 metres (default: the file's or derived)")
    p.add_argument(
        "--cameras",
        help="cameras JSON (intrinsics + T_base_cam), 'file' or 'rig' (default: the file's "
        "world-fixed cameras, else the paper's five-camera rig)",
    )
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="sizes to start from (default: the options' defaults below)",
    )
    add_config_args(p, CollectConfig)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def main(argv=None) -> None:
    a = parse_args(argv)
    cfg = config_from_args(a, PRESETS[a.preset] if a.preset else CollectConfig())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        robot = load_robot(
            a.robot,
            joints=a.joints,
            root_body=a.root_body,
            ee=a.ee,
            travelling=a.travelling,
            scene_box=a.scene_box,
            cameras=a.cameras,
        )
    box = robot.scene_box
    print(
        f"robot {robot.path}: {robot.num_joints} joints {','.join(robot.joint_names)}; "
        f"scene box {tuple(round(v, 3) for v in box.lo)}..{tuple(round(v, 3) for v in box.hi)} m "
        f"({robot.source['scene_box_from']}); cameras {','.join(robot.camera_names)} "
        f"({robot.source['cameras'] if isinstance(robot.source['cameras'], str) else 'json'})"
    )
    clipped = clipping_message(robot)
    for msg in [str(w.message) for w in caught] + ([clipped] if clipped else []):
        print(f"vsm-jax collect: warning: {msg}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # said above
        out = collect(a.out, robot=robot, progress=not a.no_progress, **dataclasses.asdict(cfg))
    print(f"dataset in {out}")


def entrypoint(argv=None) -> None:
    """Entrypoint for use with pyproject scripts."""
    run(main, "vsm-jax collect", argv)


if __name__ == "__main__":
    entrypoint()
