"""Query throughput of the self-model: points/s for one pose, forward only and with the
x-gradient, f32 (XLA default precision), f32 'highest', bf16 matmuls, the polynomial sine,
and the fused Pallas kernels (GPU)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from vsm_jax.bench.util import on_gpu, timed, write_json
from vsm_jax.core.model import ModelConfig, init_params, kinematic_features, sdf_from_features
from vsm_jax.kernels.fused import fused_sdf

# variant -> fused_sdf's backend and operand type
FUSED = {
    "fused": ("auto", "bfloat16"),
    "fused-f16": ("auto", "float16"),
    "fused-triton": ("triton", "bfloat16"),
    "fused-triton-f16": ("triton", "float16"),
    "fused-wgmma": ("wgmma", "bfloat16"),
}


@dataclasses.dataclass(frozen=True)
class QueryBenchConfig:
    points: int = 1 << 24  # points per timed call (a CPU: 2^18 unless told)
    chunk: int = 1 << 22  # points per vmapped chunk (lax.map over chunks; a CPU: 2^16)
    # comma list: default, highest, bf16, fastsin, bf16-fastsin, fused (fused_sdf's auto
    # backend), fused-triton, fused-wgmma (the Pallas kernels: GPU only; -f16: float16
    # operands instead of bfloat16)
    variants: str = "default,highest,bf16,fastsin,bf16-fastsin,fused,fused-triton,fused-wgmma"
    out: str = "bench"  # directory of the JSON record


def _row(v, mode, points, first, t):
    return {
        "variant": v,
        "mode": mode,
        "points": points,
        "compile_and_first_call_s": first,
        "seconds": t,
        "points_per_s": points / t,
    }


def run(c: QueryBenchConfig = QueryBenchConfig(), log=print) -> dict:
    points, chunk = c.points, c.chunk
    if not on_gpu() and points == 1 << 24:
        points, chunk = 1 << 18, 1 << 16  # keep the CPU run short
    if points % chunk:
        raise ValueError(f"points ({points}) must be a multiple of chunk ({chunk})")
    params = init_params(jax.random.PRNGKey(0), ModelConfig())
    x = jax.random.uniform(
        jax.random.PRNGKey(1), (points // chunk, chunk, 3), minval=-0.4, maxval=0.4
    )
    q = jnp.array([0.3, -0.2, 0.5, 0.1])
    rows = []
    for v in c.variants.split(","):
        if v in FUSED:
            if not on_gpu():
                log(f"{v}: skipped (the Pallas kernels need a GPU; tests check them on the CPU)")
                continue
            f = jax.jit(
                lambda params, x, q, b=FUSED[v]: fused_sdf(
                    params, x.reshape(1, -1, 3), q[None], backend=b[0], matmul_dtype=b[1]
                ).sum()
            )
            first, t, _ = timed(f, params, x, q, repeats=5)
            log(f"{v:8s} forward   {points / t:10.3g} points/s  ({t * 1e3:.2f} ms)")
            rows.append(_row(v, "forward", points, first, t))
            continue
        md = "bfloat16" if "bf16" in v else "float32"
        sn = "fast" if "fastsin" in v else "exact"

        def fwd(params, x, q, md=md, sn=sn):
            k = kinematic_features(params, q, md, sn)
            f = jax.vmap(lambda c: jax.vmap(lambda p: sdf_from_features(params, p, k, md, sn))(c))
            return jax.lax.map(f, x[:, None])[:, 0].sum()

        def grad(params, x, q, md=md, sn=sn):
            k = kinematic_features(params, q, md, sn)
            g = jax.vmap(jax.value_and_grad(lambda p: sdf_from_features(params, p, k, md, sn)))
            return jax.lax.map(lambda c: jnp.sum(g(c)[1]), x).sum()

        for name, fn in (("forward", fwd), ("with_grad", grad)):
            f = jax.jit(fn)
            if v == "highest":
                with jax.default_matmul_precision("highest"):
                    first, t, _ = timed(f, params, x, q, repeats=5)
            else:
                first, t, _ = timed(f, params, x, q, repeats=5)
            rows.append(_row(v, name, points, first, t))
            log(
                f"{v:8s} {name:9s} {points / t:10.3g} points/s  ({t * 1e3:.2f} ms for {points} "
                f"points; compile+first {first:.1f} s)"
            )
    record = {"results": rows}
    record["path"] = str(write_json("query", record, c.out, log))
    return record
