"""`vsm-jax view`: the browser viewer of a self-model (viser).

    vsm-jax view                                   # the shipped model on http://127.0.0.1:8080
    vsm-jax view --checkpoint runs/cpu --data runs/data-cpu-1000 --port 8090
    vsm-jax view --data DIR --screenshots docs/img # one PNG per panel through a headless browser

The robot comes from the checkpoint's config (`--robot` overrides it). Open the printed
address in a browser; on a remote machine forward the port (ssh -L 8080:localhost:8080).
"""

from __future__ import annotations

import argparse
import sys

from vsm_jax.cli import common
from vsm_jax.robot.description import MOVED_JOINTS
from vsm_jax.viewer import app, browser
from vsm_jax.viewer import tasks as T
from vsm_jax.viewer import views as V

# The pose the README's screenshots show (radians): the WidowX reaching forward and down;
# another robot is shown at its home pose.
SCREENSHOT_POSE = (0.5, 0.35, 0.45, 0.6)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="vsm-jax view",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--checkpoint", help="run, step or exported model dir (default: shipped model)")
    p.add_argument("--robot", help="scene name or MJCF path (default: the checkpoint's robot)")
    p.add_argument("--data", help="a dataset of the robot: its cameras and fused clouds")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--export-dir", help="also write exported meshes and screenshots here")
    p.add_argument(
        "--screenshots",
        metavar="DIR",
        help="write one PNG per panel to DIR through headless chromium, then exit",
    )
    common.add_config_args(p, V.ViewConfig, "")
    common.add_config_args(p, T.PlanConfig, "plan-")
    common.add_config_args(p, T.DamageConfig, "damage-")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    if not 0 <= args.port < 65536:
        raise ValueError(f"--port must be 0..65535; got {args.port}")
    view = common.config_from_args(args, V.ViewConfig())
    plan = common.config_from_args(args, T.PlanConfig(), "plan-")
    damage = common.config_from_args(args, T.DamageConfig(), "damage-")
    if args.screenshots:
        why = browser.unavailable()
        if why:
            raise FileNotFoundError(f"--screenshots needs a headless browser: {why}")
    viewer = app.serve(
        args.checkpoint,
        robot=args.robot,
        data_dir=args.data,
        host=args.host,
        port=args.port,
        view=view,
        plan=plan,
        damage=damage,
        export_dir=args.export_dir,
        block=not args.screenshots,
    )
    if args.screenshots:
        try:
            rob = viewer.model.robot
            pose = SCREENSHOT_POSE if rob.joint_names == MOVED_JOINTS else None
            paths = browser.panel_screenshots(viewer, args.screenshots, pose=pose)
        finally:
            viewer.stop()
        for name, path in paths.items():
            print(f"{name}: {path}")
    return viewer


def entrypoint(argv=None) -> None:
    common.run(main, "vsm-jax view", argv)


if __name__ == "__main__":
    entrypoint(sys.argv[1:])
