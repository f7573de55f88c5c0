"""`python -m experiments.collect`: the same as `vsm-jax collect`."""

from vsm_jax.cli.collect import entrypoint

if __name__ == "__main__":
    entrypoint()
