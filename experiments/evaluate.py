"""`python -m experiments.evaluate` = `vsm-jax evaluate` (vsm_jax/cli/evaluate.py)."""

from vsm_jax.cli.evaluate import entrypoint

if __name__ == "__main__":
    entrypoint()
