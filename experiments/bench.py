"""Benchmarks: `python -m experiments.bench {collect,train,query,eval,plan,damage,scaling,torch,e2e,render,view} [args]`.

Each writes a JSON under bench/ named after the stage and the machine (CPU model or GPU card),
reports compile time apart from steady-state time, and prints a short table.
"""

import importlib
import sys

STAGES = (
    "collect",
    "train",
    "query",
    "eval",
    "plan",
    "damage",
    "scaling",
    "torch",
    "e2e",
    "render",
    "view",
)


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in STAGES:
        sys.exit(f"usage: python -m experiments.bench {{{','.join(STAGES)}}} [options]")
    mod = importlib.import_module(f"experiments.bench_{argv[0]}")
    mod.main(argv[1:])


if __name__ == "__main__":
    main()
