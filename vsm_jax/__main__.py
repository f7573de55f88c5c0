"""`python -m vsm_jax <command>` = `vsm-jax <command>`."""

from vsm_jax.cli.main import main

main()
