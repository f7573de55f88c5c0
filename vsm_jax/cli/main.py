"""`vsm-jax <command> [options]`: one installed command for every stage."""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "collect": "collect the depth dataset of a robot (MJCF or URDF)",
    "train": "train a self-model on a dataset (collects one when none is given)",
    "evaluate": "meshes, Chamfer and held-out metrics of a checkpoint",
    "plan": "the three planning tasks with a self-model, verified in MuJoCo",
    "damage": "detect, identify and recover from damage",
    "bench": "benchmarks writing JSON under bench/",
    "view": "browser viewer of a self-model",
}


def usage() -> str:
    rows = "\n".join(f"  {k:9s} {v}" for k, v in COMMANDS.items())
    return f"usage: vsm-jax <command> [options]\n\ncommands:\n{rows}\n\n`vsm-jax <command> --help` for its options."


def main(argv=None) -> None:
    """Entrypoint for use with pyproject scripts."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage(), file=sys.stdout if argv else sys.stderr)
        sys.exit(0 if argv else 2)
    cmd, rest = argv[0], argv[1:]
    if cmd not in COMMANDS:
        print(
            f"vsm-jax: error: unknown command {cmd!r}; choose one of {', '.join(COMMANDS)} "
            "(see vsm-jax --help)",
            file=sys.stderr,
        )
        sys.exit(2)
    try:
        mod = importlib.import_module(f"vsm_jax.cli.{cmd}")
    except ModuleNotFoundError as e:
        if e.name != f"vsm_jax.cli.{cmd}":
            raise
        print(f"vsm-jax: error: the {cmd} command is not installed here", file=sys.stderr)
        sys.exit(2)
    mod.entrypoint(rest)


if __name__ == "__main__":
    main()
