"""Benchmark utilities: they live in vsm_jax.bench.util (kept importable here)."""

from vsm_jax.bench.util import fake_dataset, machine_name, timed, write_json

__all__ = ["fake_dataset", "machine_name", "timed", "write_json"]
