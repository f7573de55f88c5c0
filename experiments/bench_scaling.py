"""`python -m experiments.bench_scaling` = `vsm-jax bench scaling` (vsm_jax/bench/scaling.py)."""

from vsm_jax.cli.bench import entrypoint

if __name__ == "__main__":
    import sys

    entrypoint(["scaling", *sys.argv[1:]])
