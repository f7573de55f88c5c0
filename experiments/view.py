"""Shim: `python -m experiments.view` is `vsm-jax view` (vsm_jax/cli/view.py)."""

from vsm_jax.cli.view import entrypoint

entrypoint()
