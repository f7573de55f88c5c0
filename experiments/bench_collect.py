"""`python -m experiments.bench_collect` = `vsm-jax bench collect` (vsm_jax/bench/collect.py)."""

from vsm_jax.cli.bench import entrypoint

if __name__ == "__main__":
    import sys

    entrypoint(["collect", *sys.argv[1:]])
