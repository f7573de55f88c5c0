"""Shared benchmark helpers: machine naming, timing with compile separated, JSON output."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import jax


def machine_name() -> str:
    dev = jax.devices()[0]
    if dev.platform == "gpu":
        return dev.device_kind.replace(" ", "-")
    cpu = platform.processor() or "cpu"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"cpu-{os.cpu_count()}core-" + "".join(c if c.isalnum() else "-" for c in cpu)[:40]


def timed(fn, *args, repeats: int = 10, warmup: int = 1):
    """(compile+first-call seconds, steady-state seconds per call, last output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    for _ in range(warmup - 1):
        out = jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = jax.block_until_ready(fn(*args))
    return first, (time.perf_counter() - t0) / repeats, out


def write_json(stage: str, record: dict, out_dir: str | os.PathLike = "bench") -> Path:
    record = {
        "stage": stage,
        "machine": machine_name(),
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
        **record,
    }
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{stage}-{record['machine']}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, path)
    print(f"wrote {path}")
    return path
