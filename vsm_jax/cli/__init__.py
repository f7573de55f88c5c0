"""Thin command-line entry points: each parses its options (generated from the stage's frozen
config), calls one library function and prints. Reached as `vsm-jax <command>`,
`python -m experiments.<command>` and `make <command>`."""
