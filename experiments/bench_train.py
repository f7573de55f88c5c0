"""`python -m experiments.bench_train` = `vsm-jax bench train` (vsm_jax/bench/train.py)."""

from vsm_jax.cli.bench import entrypoint

if __name__ == "__main__":
    import sys

    entrypoint(["train", *sys.argv[1:]])
