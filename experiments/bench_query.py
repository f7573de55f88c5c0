"""`python -m experiments.bench_query` = `vsm-jax bench query` (vsm_jax/bench/query.py)."""

from vsm_jax.cli.bench import entrypoint

if __name__ == "__main__":
    import sys

    entrypoint(["query", *sys.argv[1:]])
