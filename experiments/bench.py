"""`python -m experiments.bench <stage>` = `vsm-jax bench <stage>` (vsm_jax/cli/bench.py)."""

from vsm_jax.cli.bench import entrypoint

if __name__ == "__main__":
    entrypoint()
