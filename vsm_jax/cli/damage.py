"""`vsm-jax damage`: detect, identify and recover from damage with a self-model.

    vsm-jax damage --scenario broken-motor --joint wrist_angle --angle 90 --out runs/damage-bm
    vsm-jax damage --scenario extended-link --out runs/damage-ext
    vsm-jax damage --scenario broken-motor --joint elbow --angle 30 --model gt --preset small --out DIR

Writes DIR/results.json (detected, identified, joint, angle, the errors, the recovery curve and
its time), DIR/belief.png (the model's belief before and after recovery beside the true body)
and DIR/resilience.png (detect / identify / recover). The robot is the one the checkpoint was
trained on (its config.json), unless --robot names another file. `--model gt` uses the
robot's exact SDF as a perfect self-model (detect and identify only: it cannot be
fine-tuned). The preset defaults to the device found: "gpu" with a GPU, else "cpu".
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from vsm_jax.cli.common import add_config_args, config_from_args, run
from vsm_jax.resilience import experiment as X
from vsm_jax.resilience.scenarios import SCENARIOS, ExtendedLink, make_scenario

PROG = "vsm-jax damage"
# (nested config field, option prefix) of the stages' configs inside DamageConfig
STAGES = (
    ("detect", "detect-"),
    ("identify", "identify-"),
    ("hypothesis", "stuck-"),
    ("recovery", "recover-"),
    ("part", "part-"),
)


def _preset_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--preset",
        "--size",
        dest="preset",
        choices=sorted(X.PRESETS),
        help="sizes of every stage: cpu (a 2-core CPU), gpu (one H100), small (a 2-core CPU "
        "with --model gt); default: gpu when a GPU is found, else cpu",
    )


def parser(preset: X.DamageConfig) -> argparse.ArgumentParser:
    """The command's options; `preset` supplies the defaults shown in the help."""
    p = argparse.ArgumentParser(
        prog=PROG,
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        allow_abbrev=False,
    )
    p.add_argument(
        "--scenario", required=True, choices=SCENARIOS, help="the damage to simulate and handle"
    )
    p.add_argument("--joint", help="broken-motor: the stuck joint (one of the moved joints)")
    p.add_argument(
        "--angle",
        type=float,
        help="broken-motor: its stuck angle in degrees, a slide joint's position in mm (paper: 90)",
    )
    p.add_argument("--out", required=True, help="output directory (results.json, figures)")
    p.add_argument(
        "--checkpoint",
        help="self-model: an exported model, a training run or one of its steps "
        "(default: the shipped pretrained model)",
    )
    p.add_argument(
        "--model",
        choices=("checkpoint", "gt"),
        default="checkpoint",
        help="checkpoint: the self-model; gt: the robot's exact SDF as a perfect model "
        "(detect and identify only)",
    )
    p.add_argument(
        "--robot",
        help="robot file (MJCF/URDF) or scene name (default: the one the checkpoint was "
        "trained on, from its config.json)",
    )
    p.add_argument(
        "--no-progress", action="store_true", help="no progress bars (they go to stderr)"
    )
    _preset_arg(p)
    add_config_args(p, X.DamageConfig, "", defaults=preset)
    add_config_args(p, ExtendedLink, "stick-")
    for field, prefix in STAGES:
        sub = getattr(preset, field)
        add_config_args(p, type(sub), prefix, defaults=sub)
    return p


def config(args: argparse.Namespace, preset: X.DamageConfig) -> X.DamageConfig:
    """The preset with the options given replacing its fields (stages' configs included)."""
    cfg = config_from_args(args, preset)
    stages = {f: config_from_args(args, getattr(preset, f), pre) for f, pre in STAGES}
    return dataclasses.replace(cfg, **stages)


def main(argv=None) -> dict:
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    _preset_arg(pre)
    known, _ = pre.parse_known_args(argv)
    found, why = X.default_preset()
    name = known.preset or found
    preset = X.PRESETS[name]
    args = parser(preset).parse_args(argv)
    print(f"preset {name}: " + ("chosen by --preset" if known.preset else why))
    if args.scenario != "broken-motor" and (args.joint is not None or args.angle is not None):
        raise ValueError(
            f"--joint and --angle are for --scenario broken-motor, not {args.scenario}"
        )
    cfg = config(args, preset)
    cfg.validate()
    model, robot, info = X.load_model(args.checkpoint, args.model == "gt", args.robot)
    print(f"model: {info['model']}; robot: {robot.path} ({info['robot_from']})")
    stick = config_from_args(args, ExtendedLink(), "stick-")
    scenario = make_scenario(
        args.scenario, args.joint, args.angle, robot, length=stick.length, radius=stick.radius
    )
    results = X.run_damage(model, robot, scenario, cfg, args.out, info, not args.no_progress)
    print(f"wrote {Path(args.out) / 'results.json'}")
    return results


def entrypoint(argv=None) -> None:
    """Entrypoint for `vsm-jax damage` and `python -m experiments.damage`."""
    run(main, PROG, argv)


if __name__ == "__main__":
    entrypoint()
