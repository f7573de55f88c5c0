"""`python -m experiments.train` = `vsm-jax train` (vsm_jax/cli/train.py)."""

from vsm_jax.cli.train import entrypoint

if __name__ == "__main__":
    entrypoint()
