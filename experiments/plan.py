"""`python -m experiments.plan` = `vsm-jax plan` (the three planning tasks)."""

from vsm_jax.cli.plan import entrypoint

if __name__ == "__main__":
    entrypoint()
