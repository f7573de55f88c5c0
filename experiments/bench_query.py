"""Query throughput of the self-model: points/s for one pose, forward only and with the
x-gradient, f32 (XLA default precision), f32 'highest' and bf16 matmuls.

    python -m experiments.bench query [--points 16777216 --chunk 4194304]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from experiments._benchutil import timed, write_json
from vsm_jax.core.model import ModelConfig, init_params, kinematic_features, sdf_from_features


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.bench query")
    p.add_argument("--points", type=int, default=1 << 24)
    p.add_argument("--chunk", type=int, default=1 << 22)
    p.add_argument(
        "--variants",
        default="default,highest,bf16,fastsin,bf16-fastsin,fused,fused-triton,fused-wgmma",
    )
    p.add_argument("--out", default="bench")
    a = p.parse_args(argv)
    if jax.devices()[0].platform == "cpu" and a.points == 1 << 24:
        a.points, a.chunk = 1 << 18, 1 << 16  # keep the CPU run short
    params = init_params(jax.random.PRNGKey(0), ModelConfig())
    x = jax.random.uniform(
        jax.random.PRNGKey(1), (a.points // a.chunk, a.chunk, 3), minval=-0.4, maxval=0.4
    )
    q = jnp.array([0.3, -0.2, 0.5, 0.1])
    rows = []
    for v in a.variants.split(","):
        # the Pallas kernels (bf16 GEMMs, hardware sine): fused = fused_sdf's auto backend
        if v in ("fused", "fused-triton", "fused-wgmma"):
            if jax.devices()[0].platform != "gpu":
                print(f"{v}: skipped (the Pallas kernels need a GPU; tests check them on the CPU)")
                continue
            rows.append(_bench_fused(params, x, q, a.points, v))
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

        prec = "highest" if v == "highest" else None
        for name, fn in (("forward", fwd), ("with_grad", grad)):
            f = jax.jit(fn)
            if prec:
                with jax.default_matmul_precision(prec):
                    first, t, _ = timed(f, params, x, q, repeats=5)
            else:
                first, t, _ = timed(f, params, x, q, repeats=5)
            rows.append(
                {
                    "variant": v,
                    "mode": name,
                    "points": a.points,
                    "compile_and_first_call_s": first,
                    "seconds": t,
                    "points_per_s": a.points / t,
                }
            )
            print(
                f"{v:8s} {name:9s} {a.points / t:10.3g} points/s  ({t * 1e3:.2f} ms for {a.points} points; "
                f"compile+first {first:.1f} s)"
            )
    write_json("query", {"results": rows}, a.out)


def _bench_fused(params, x, q, points, v):
    from vsm_jax.kernels.fused import fused_sdf

    backend = {"fused": "auto", "fused-triton": "triton", "fused-wgmma": "wgmma"}[v]
    f = jax.jit(
        lambda params, x, q: fused_sdf(params, x.reshape(1, -1, 3), q[None], backend=backend).sum()
    )
    first, t, _ = timed(f, params, x, q, repeats=5)
    print(
        f"{v:8s} forward   {points / t:10.3g} points/s  ({t * 1e3:.2f} ms; compile+first {first:.1f} s)"
    )
    return {
        "variant": v,
        "mode": "forward",
        "points": points,
        "compile_and_first_call_s": first,
        "seconds": t,
        "points_per_s": points / t,
    }


if __name__ == "__main__":
    main()
