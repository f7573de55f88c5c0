"""`python -m experiments.damage`: the `vsm-jax damage` command (vsm_jax/cli/damage.py)."""

from vsm_jax.cli.damage import entrypoint

if __name__ == "__main__":
    entrypoint()
