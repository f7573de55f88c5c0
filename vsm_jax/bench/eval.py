"""Mesh benchmark end to end: grid evaluation, marching cubes, largest component.

Without a checkpoint an untrained model is used: its field is noise everywhere, so the
narrow band covers the whole grid (the worst case); a trained model's band is a few per
cent of it. Compile (first call) is reported apart from the steady state, which cycles
through different poses (no recompile across poses)."""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from vsm_jax.bench.util import on_gpu, write_json
from vsm_jax.core.model import init_params
from vsm_jax.evaluation import mesh as M
from vsm_jax.robot.description import load_robot, sample_qpos
from vsm_jax.training.checkpoint import load_checkpoint


@dataclasses.dataclass(frozen=True)
class EvalBenchConfig:
    checkpoint: str | None = None  # trained model (None: untrained init_params)
    grids: tuple[int, ...] = (128, 256)  # grid resolutions (points along the longest side)
    repeats: int = 3  # steady-state meshes timed per grid (each a new pose)
    bf16: bool = False  # bf16 matmuls in the grid evaluation
    fused: bool = False  # the fused Pallas kernel (GPU)
    sdf_source: str = "model"  # "model", or "gt": the exact SDF
    dense: bool = False  # evaluate every grid point (no narrow band)
    chunk: int | None = None  # points per field call (None: 2^16 CPU, 2^18 GPU)
    out: str = "bench"  # directory of the JSON record


def run(c: EvalBenchConfig = EvalBenchConfig(), log=print) -> dict:
    if c.sdf_source not in ("model", "gt"):
        raise ValueError(f"sdf_source must be 'model' or 'gt'; got {c.sdf_source!r}")
    grids = [int(g) for g in c.grids]
    if not grids or min(grids) < 8:
        raise ValueError(f"grids must be resolutions >= 8; got {c.grids}")
    if c.repeats < 1:
        raise ValueError(f"repeats must be >= 1; got {c.repeats}")
    chunk = c.chunk or (1 << 18 if on_gpu() else 1 << 16)
    rng = np.random.default_rng(0)
    if c.sdf_source == "gt":
        robot = load_robot("widowx200")
        poses = sample_qpos(robot, c.repeats + 1, 0)
        field_fn = lambda q: M.gt_field(robot, q)  # noqa: E731
        source = "exact SDF"
    else:
        if c.checkpoint:
            params = load_checkpoint(c.checkpoint)
            source = f"checkpoint {c.checkpoint}"
        else:
            params = init_params(jax.random.PRNGKey(0))
            source = "untrained init_params"
        J = params["net"]["kin_0"]["kernel"].shape[0]
        # WidowX-like joint ranges; the field's cost does not depend on the pose.
        poses = rng.uniform(-1.5, 1.5, (c.repeats + 1, J)).astype(np.float32)
        dtype = "fused" if c.fused else "bfloat16" if c.bf16 else "float32"
        field_fn = lambda q: M.model_field(params, q, dtype)  # noqa: E731

    rows = []
    for res in grids:
        kw = dict(resolution=res, narrow_band=not c.dense, chunk=chunk)
        t0 = time.perf_counter()
        m = M.extract_mesh(field_fn(poses[0]), timings={}, **kw)
        first = time.perf_counter() - t0
        times, stages = [], []
        for q in poses[1:]:
            t0 = time.perf_counter()
            st: dict = {}
            m = M.extract_mesh(field_fn(q), timings=st, **kw)
            times.append(time.perf_counter() - t0)
            stages.append(st)
        g = M.make_grid(M.PAPER_SCENE_BOX, res)
        row = {
            "grid": res,
            "grid_shape": list(g.shape),
            "points": int(np.prod(g.shape)),
            "first_call_s": first,  # compile + one mesh
            "steady_s_mean": float(np.mean(times)),
            "steady_s_min": float(np.min(times)),
            "stage_s": {k: float(np.mean([s[k] for s in stages])) for k in stages[0]},
            "faces": int(len(m.faces)),
        }
        rows.append(row)
        log(
            f"{res}^3 ({row['points'] / 1e6:.1f}M points): first call {first:.2f} s, steady "
            f"{row['steady_s_mean']:.3f} s (min {row['steady_s_min']:.3f}); stages "
            + ", ".join(f"{k} {v:.3f}" for k, v in row["stage_s"].items())
        )
    # One JSON per variant, so a gt / bf16 / dense run does not overwrite the default one.
    tag = "".join(
        [
            "-gt" if c.sdf_source == "gt" else "",
            "-bf16" if c.bf16 else "",
            "-dense" if c.dense else "",
            "-trained" if c.checkpoint else "",
        ]
    )
    record = {
        "source": source,
        "bf16": c.bf16,
        "narrow_band": not c.dense,
        "chunk": chunk,
        "repeats": c.repeats,
        "results": rows,
    }
    record["path"] = str(write_json("eval" + tag, record, c.out, log))
    return record
