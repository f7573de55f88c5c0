"""`python -m experiments.bench_eval` = `vsm-jax bench eval` (vsm_jax/bench/eval.py)."""

from vsm_jax.cli.bench import entrypoint

if __name__ == "__main__":
    import sys

    entrypoint(["eval", *sys.argv[1:]])
