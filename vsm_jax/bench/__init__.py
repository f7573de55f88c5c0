"""Benchmarks (`vsm-jax bench <stage>`): each stage has a frozen config and a `run(cfg)`
that times it (compile apart from steady state), writes a JSON under bench/ named after the
stage and the machine, and returns the record."""
