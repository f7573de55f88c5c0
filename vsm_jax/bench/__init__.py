"""Benchmarks (`vsm-jax bench <stage>`) and the building blocks that sit above training and
evaluation: each timed stage has a frozen config and a `run(cfg)` that times it (compile apart
from steady state), writes a JSON under bench/ named after the stage and the machine, and
returns the record; beside them the paper's recipe in PyTorch as a baseline
(`torch_reference`), the end-to-end run from an empty directory to a checkpoint (`e2e`), and
the depth renderers' throughput (`render`)."""
