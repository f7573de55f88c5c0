"""Benchmarks: `vsm-jax bench <stage> [options]`, stage one of collect, train, query, eval,
plan, damage, scaling, e2e, torch, render.

Each writes a JSON under bench/ (or --out) named after the stage and the machine (CPU model
or GPU card), reports compile time apart from steady-state time, and prints a short table.
"""

from __future__ import annotations

import importlib
import sys

from vsm_jax.bench import collect as bench_collect
from vsm_jax.bench import eval as bench_eval
from vsm_jax.bench import query as bench_query
from vsm_jax.bench import scaling as bench_scaling
from vsm_jax.bench import train as bench_train
from vsm_jax.cli.common import add_config_args, config_from_args, parser, run

PROG = "vsm-jax bench"

# stage -> (module, its config class, one line)
STAGES = {
    "collect": (
        bench_collect,
        bench_collect.CollectBenchConfig,
        "depth backends' poses/s; --full: 10k poses",
    ),
    "train": (
        bench_train,
        bench_train.TrainBenchConfig,
        "the train step at the paper's batch, by variant",
    ),
    "query": (bench_query, bench_query.QueryBenchConfig, "forward query points/s, by variant"),
    "eval": (bench_eval, bench_eval.EvalBenchConfig, "a mesh end to end (grid, marching cubes)"),
    "scaling": (
        bench_scaling,
        bench_scaling.ScalingBenchConfig,
        "data-parallel scaling over the devices",
    ),
}
# stages whose benchmark lives beside its command's code (own options, own --help)
DELEGATED = {
    "plan": ("experiments.bench_plan", "the three planning tasks, timed"),
    "damage": ("experiments.bench_damage", "damage identification and recovery, timed"),
    "e2e": ("experiments.bench_e2e", "empty directory to a checkpoint, each stage timed"),
    "torch": ("experiments.bench_torch", "our train step beside the PyTorch reference"),
    "render": (
        "experiments.bench_render",
        "closed-form and MJX depth beside MuJoCo Warp's renderer",
    ),
    "view": ("experiments.bench_view", "the viewer's re-mesh per slider change"),
}


def usage() -> str:
    rows = {**{k: v[2] for k, v in STAGES.items()}, **{k: v[1] for k, v in DELEGATED.items()}}
    lines = "\n".join(f"  {k:8s} {v}" for k, v in rows.items())
    return (
        f"usage: {PROG} <stage> [options]\n\nstages:\n{lines}\n\n"
        f"`{PROG} <stage> --help` for its options. JSON records go under bench/ (--out)."
    )


def main(argv=None) -> dict | None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage(), file=sys.stdout if argv else sys.stderr)
        if not argv:
            raise SystemExit(2)
        return None
    stage, rest = argv[0], argv[1:]
    if stage in DELEGATED:
        sys.argv[0] = f"{PROG} {stage}"  # its argparse usage line then names the command
        return importlib.import_module(DELEGATED[stage][0]).main(rest)
    if stage not in STAGES:
        raise ValueError(
            f"unknown stage {stage!r}; choose one of {', '.join([*STAGES, *DELEGATED])}"
        )
    mod, cls, _ = STAGES[stage]
    p = parser(f"{PROG} {stage}", mod.__doc__)
    add_config_args(
        p,
        cls,
        defaults=cls(),
        choices={"sdf_source": ("model", "gt"), "loss": ("metric", "paper")},
        title=f"{stage} benchmark ({cls.__name__})",
    )
    cfg = config_from_args(p.parse_args(rest), cls())
    return mod.run(cfg)


def entrypoint(argv=None) -> None:
    """Entrypoint for `vsm-jax bench` and `python -m experiments.bench`."""
    run(main, PROG, argv)


if __name__ == "__main__":
    entrypoint()
