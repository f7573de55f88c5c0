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
"""

import json
import sys
import time

import jax
import jax.numpy as jnp
from jax import lax

_BM, _K, _CH = 64, 256, 128
# (warpgroups, chains, N, A in shared memory)
CONFIGS = [
    (1, 1, 128, False),
    (2, 1, 128, False),
    (1, 2, 128, False),
    (2, 2, 128, False),
    (1, 1, 256, False),
    (2, 1, 256, False),
    (1, 1, 128, True),
    (2, 1, 128, True),
    (1, 2, 128, True),
]


def rate_kernel(wgs: int, chains: int, n: int, a_in_smem: bool, iters: int, sms: int):
    """A jitted f(w bf16[K, n], a bf16[K // 128, 64, 128]) -> f32[sms, wgs, 64] (row sums
    of the accumulators, so nothing is dead code)."""
    import jax.experimental.pallas as pl
    import jax.experimental.pallas.mosaic_gpu as plgpu

    nk = _K // _CH
    t = dict(transforms=(plgpu.TilingTransform((8, 64)), plgpu.SwizzleTransform(128)))

    def body(w_ref, a_ref, o_ref, b_smem, a_smem, o_smem, bar):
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
            return sum(jnp.sum(acc[...], axis=1) for acc in accs)  # rows, as the kernel's output

        acc_t = plgpu.ACC((_BM, n), jnp.float32)
        s = pl.run_scoped(run, *([acc_t] * chains))
        o_smem.at[wg][...] = s
        plgpu.commit_smem()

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
        ],
        grid=(sms,),
        grid_names=("sm",),
        num_threads=wgs,
        thread_name="wg",
    )
    return jax.jit(f)


def flops(wgs, chains, n, iters, sms):
    return 2.0 * sms * wgs * chains * iters * _BM * _K * n


def main():
    out = sys.argv[1]
    iters = int(sys.argv[2]) if len(sys.argv) > 2 else 4000
    sms = int(getattr(jax.devices()[0], "core_count", 0) or 132)
    key = jax.random.PRNGKey(0)
    import os

    os.makedirs(out, exist_ok=True)
    for wgs, chains, n, sm_a in CONFIGS:
        row = dict(wgs=wgs, chains=chains, n=n, a="smem" if sm_a else "registers", iters=iters)
        row.update(device=jax.devices()[0].device_kind, jax=jax.__version__)
        try:
            w = (jax.random.normal(key, (_K, n)) * 0.01).astype(jnp.bfloat16)
            a = (jax.random.normal(key, (_K // _CH, _BM, _CH)) * 0.01).astype(jnp.bfloat16)
            f = rate_kernel(wgs, chains, n, sm_a, iters, sms)
            jax.block_until_ready(f(w, a))
            ts = []
            for _ in range(5):
                t = time.perf_counter()
                jax.block_until_ready(f(w, a))
                ts.append(time.perf_counter() - t)
            s = sorted(ts)[len(ts) // 2]
            tf = flops(wgs, chains, n, iters, sms) / s / 1e12
            row.update(s=s, tflops=tf, peak_fraction=tf / 989.4)
        except Exception as e:  # noqa: BLE001 - one line a failed configuration
            row["error"] = f"{type(e).__name__}: {str(e)[:300]}"
        print(json.dumps(row), flush=True)
        with open(f"{out}/wgmma_rate.jsonl", "a") as fh:
            fh.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
