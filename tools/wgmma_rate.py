"""The tensor cores' rate for the forward kernel's GEMM phase on its own (Pallas, Mosaic GPU):
one persistent CTA an SM whose compute warpgroups repeat, ITERS times, what a warpgroup does
for one 64-point output block of `kernels.wgmma` (the bf16 GEMM over K = 256, two 128-row
weight chunks in shared memory, f32 accumulators) and then wait for it (wgmma.wait_group 0),
with nothing else: no weight stream, no sines. It separates what the tensor cores give a
schedule from what the schedule loses, e.g. whether one warpgroup with one accumulator at a
time (the ping-pong's alternation) can keep them busy, or needs a second warpgroup's or a
second accumulator's GEMMs beside it.

    python3 tools/wgmma_rate.py OUT_DIR [ITERS]     # -> OUT_DIR/wgmma_rate.jsonl

Each configuration: WGS compute warpgroups a CTA (1, 2), CHAINS accumulators a warpgroup
(independent dependency chains, issued interleaved before the wait), N output columns a
block (128, the kernel's; 256), the A operand from registers (the kernel's) or shared memory.
Two more kinds time the MUFU the same way: `sin`, each warpgroup taking the sines of a
64 x 128 f32 block in registers (a block's sines in the kernel) SIN_PER_MMA x ITERS times;
and `mix`, one
warpgroup's GEMMs beside the other's sines, which says whether the two overlap at all when
they come from different warps of the same SMSPs (the premise of every schedule that
alternates them).
"""

import json
import os
import sys
import time

import jax
import jax.numpy as jnp
from jax import lax

_BM, _K, _CH = 64, 256, 128
# (kind, warpgroups, chains, N, A in shared memory)
CONFIGS = [
    ("mma", 1, 1, 128, False),
    ("mma", 2, 1, 128, False),
    ("mma", 1, 2, 128, False),
    ("mma", 2, 2, 128, False),
    ("mma", 1, 1, 256, False),
    ("mma", 2, 1, 256, False),
    ("mma", 1, 1, 128, True),
    ("mma", 2, 1, 128, True),
    ("mma", 1, 2, 128, True),
    ("sin", 1, 1, 128, False),
    ("sin", 2, 1, 128, False),
    ("mix", 2, 1, 128, False),  # warpgroup 0 the GEMMs (1 chain), warpgroup 1 the sines
    ("mix", 2, 1, 128, True),
    ("mix", 2, 2, 128, False),
]
# sine blocks a GEMM block (in `sin` and `mix`, so their times compare): a GEMM block of the
# kernel's (64 x 256 x 128) is, by count, ~2.5x the MUFU time of its sines (64 x 128)
SIN_PER_MMA = 2


def rate_kernel(kind: str, wgs: int, chains: int, n: int, a_in_smem: bool, iters: int, sms: int):
    """A jitted f(w bf16[K, n], a bf16[K // 128, 64, 128]) -> f32[sms, wgs, 64] (row sums
    of the accumulators or of the sines, so nothing is dead code)."""
    import jax.experimental.pallas as pl
    import jax.experimental.pallas.mosaic_gpu as plgpu

    nk = _K // _CH
    t = dict(transforms=(plgpu.TilingTransform((8, 64)), plgpu.SwizzleTransform(128)))

    def body(w_ref, a_ref, o_ref, b_smem, a_smem, o_smem, bar, done):
        wg = lax.axis_index("wg")

        @pl.when(wg == 0)
        def _():
            plgpu.copy_gmem_to_smem(w_ref, b_smem, bar.at[0])
            plgpu.copy_gmem_to_smem(a_ref, a_smem, bar.at[1])

        plgpu.barrier_wait(bar.at[0])
        plgpu.barrier_wait(bar.at[1])
        if a_in_smem:
            a = [a_smem.at[k] for k in range(nk)]
        else:
            a = [plgpu.load(a_smem.at[k], (), layout=plgpu.Layout.WGMMA) for k in range(nk)]

        def run(*accs):
            def step(i, c):
                for k in range(nk):  # the chains interleaved, so no wgmma waits on the last
                    for acc in accs:
                        plgpu.wgmma(acc, a[k], b_smem.at[pl.ds(k * _CH, _CH)])
                plgpu.wgmma_wait(0)  # as the kernel waits before its sines
                return c

            lax.fori_loop(0, iters, step, 0)
            return sum(jnp.sum(acc[...], axis=1) for acc in accs)

        def gemms():
            acc_t = plgpu.ACC((_BM, n), jnp.float32)
            return pl.run_scoped(run, *([acc_t] * chains))

        def sines():  # a block's sines (MUFU), as the kernel takes them, bias add included
            v0 = plgpu.load(a_smem.at[0], (), layout=plgpu.Layout.WGMMA).astype(jnp.float32)
            reps = iters * SIN_PER_MMA
            v = lax.fori_loop(0, reps, lambda i, v: jnp.sin(v + 0.5), v0)
            return jnp.sum(v, axis=1)

        def store(f):
            o_smem.at[wg][...] = f()

        if kind == "mix":  # warpgroup 0 the GEMMs, the other the sines
            pl.when(wg == 0)(lambda: store(gemms))
            pl.when(wg != 0)(lambda: store(sines))
        else:
            store(gemms if kind == "mma" else sines)
        plgpu.commit_smem()
        plgpu.barrier_arrive(done)  # every warpgroup's row stored before the copy
        plgpu.barrier_wait(done)

        @pl.when(wg == 0)
        def _():
            plgpu.copy_smem_to_gmem(o_smem, o_ref.at[lax.axis_index("sm")])
            plgpu.wait_smem_to_gmem(0)

    f = plgpu.kernel(
        body,
        out_type=jax.ShapeDtypeStruct((sms, wgs, _BM), jnp.float32),
        scratch_types=[
            plgpu.SMEM((_K, n), jnp.bfloat16, **t),
            plgpu.SMEM((nk, _BM, _CH), jnp.bfloat16, **t),
            plgpu.SMEM((wgs, _BM), jnp.float32),
            plgpu.Barrier(num_barriers=2),
            plgpu.Barrier(num_arrivals=wgs),
        ],
        grid=(sms,),
        grid_names=("sm",),
        num_threads=wgs,
        thread_name="wg",
        compiler_params=plgpu.CompilerParams(approx_math=True),  # the MUFU sine, as the kernel's
    )
    return jax.jit(f)


def rates(kind, wgs, chains, n, iters, sms, s):
    """Achieved rates of a run of s seconds: bf16 GEMM TFLOP/s (and its fraction of the
    H100's dense peak, 989.4) and sines a second."""
    r = {}
    g = {"mma": wgs, "mix": 1}.get(kind, 0)  # warpgroups doing GEMMs
    if g:
        tf = 2.0 * sms * g * chains * iters * _BM * _K * n / s / 1e12
        r.update(tflops=tf, peak_fraction=tf / 989.4)
    m = {"sin": wgs, "mix": wgs - 1}.get(kind, 0)  # warpgroups taking sines
    if m:
        r["sines_per_s"] = sms * m * iters * SIN_PER_MMA * _BM * _CH / s
    return r


def main():
    if len(sys.argv) not in (2, 3) or (
        len(sys.argv) == 3 and not (sys.argv[2].isdigit() and int(sys.argv[2]) > 0)
    ):
        sys.exit("usage: python3 tools/wgmma_rate.py OUT_DIR [ITERS (a positive integer)]")
    out = sys.argv[1]
    iters = int(sys.argv[2]) if len(sys.argv) > 2 else 4000
    sms = int(getattr(jax.devices()[0], "core_count", 0) or 132)
    key = jax.random.PRNGKey(0)
    os.makedirs(out, exist_ok=True)
    for kind, wgs, chains, n, sm_a in CONFIGS:
        row = dict(
            kind=kind, wgs=wgs, chains=chains, n=n, a="smem" if sm_a else "registers", iters=iters
        )
        row.update(device=jax.devices()[0].device_kind, jax=jax.__version__)
        try:
            w = (jax.random.normal(key, (_K, n)) * 0.01).astype(jnp.bfloat16)
            a = (jax.random.normal(key, (_K // _CH, _BM, _CH)) * 0.01).astype(jnp.bfloat16)
            f = rate_kernel(kind, wgs, chains, n, sm_a, iters, sms)
            jax.block_until_ready(f(w, a))
            ts = []
            for _ in range(5):
                t = time.perf_counter()
                jax.block_until_ready(f(w, a))
                ts.append(time.perf_counter() - t)
            s = sorted(ts)[len(ts) // 2]
            row.update(s=s, **rates(kind, wgs, chains, n, iters, sms, s))
        except Exception as e:  # noqa: BLE001 - one line a failed configuration
            row["error"] = f"{type(e).__name__}: {str(e)[:300]}"
        print(json.dumps(row), flush=True)
        with open(f"{out}/wgmma_rate.jsonl", "a") as fh:
            fh.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
