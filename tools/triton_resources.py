"""Registers, spills and shared memory of the fused kernel for one tile configuration, on a
machine without a GPU: lower the kernel to Triton IR with jax's Triton backend, compile it for
sm_90a with the `triton` PyPI package (in a separate environment: it pins its own LLVM) and
read ptxas' resource report.

    python3 -m venv /tmp/tvenv && /tmp/tvenv/bin/pip install triton
    PYTHONPATH=. .venv/bin/python tools/triton_resources.py 128 2 8 --triton-python /tmp/tvenv/bin/python
"""

import argparse
import subprocess
import tempfile

import jax
import jax.numpy as jnp
from jax._src.pallas.triton import lowering as TL
from jax._src.pallas.triton import pallas_call_registration as R

import vsm_jax
from vsm_jax.kernels import fused as F

COMPILE = r"""
import glob, os, re, subprocess, sys, triton
from triton.backends.compiler import GPUTarget
path, warps = sys.argv[1], int(sys.argv[2])
k = triton.compile(path, target=GPUTarget("cuda", 90, 32), options={"num_warps": warps, "num_stages": int(sys.argv[3])})
open(path + ".ptx", "w").write(k.asm["ptx"])
bin_dir = os.path.dirname(triton.__file__) + "/backends/nvidia/bin/"
ptxas = (glob.glob(bin_dir + "ptxas-blackwell") or glob.glob(bin_dir + "ptxas"))[0]
r = subprocess.run([ptxas, "-v", "--gpu-name=sm_90a", path + ".ptx", "-o", path + ".cubin"],
                   capture_output=True, text=True)
regs = re.findall(r"Used (\d+) registers", r.stdout + r.stderr)
spill = re.findall(r"(\d+) bytes spill stores", r.stdout + r.stderr)
print(f"registers {regs[-1] if regs else '?'}, spill stores {spill[-1] if spill else '?'} bytes, "
      f"shared memory {k.metadata.shared} bytes")
"""


def main():
    p = argparse.ArgumentParser()
    p.add_argument("block", type=int)
    p.add_argument("split", type=int)
    p.add_argument("warps", type=int)
    p.add_argument("--triton-python", required=True, help="python of an env with `triton`")
    p.add_argument(
        "--epilogue",
        help="instead of the forward kernel: the training GEMM + epilogue kernel of this kind "
        "(sincos, mul, mul2, zbar, mul0, zbar0; `block` = row tile, K = M = 256)",
    )
    p.add_argument("--block-n", type=int, help="with --epilogue: the column tile (default block)")
    p.add_argument("--block-k", type=int, help="with --epilogue: the K tile of a pipelined loop")
    p.add_argument("--stages", type=int, default=1, help="with --epilogue: pipeline stages")
    p.add_argument("--col-first", action="store_true", help="with --epilogue: column-first grid")
    p.add_argument("--col-sums", action="store_true", help="with --epilogue: column sums out")
    p.add_argument(
        "--wgrad",
        type=int,
        metavar="K",
        help="instead of the forward kernel: the weight-gradient kernel (wgrad_sum) of a K x 256 "
        "layer, two pairs; `block` = its K loop's points, `split` = the gradient rows a "
        "program, --block-n its columns (default 128), --stages its pipeline",
    )
    p.add_argument(
        "--fuse-wgrad",
        metavar="KIND",
        help="instead of the forward kernel: the backward kernel with its weight-gradient term "
        "(mm_epilogue_wgrad: mul2, last, zbar, zbar0) at the paper batch, 256 -> 256; `block` = its "
        "row tile, --block-n its columns (default 64), --stages its pipeline",
    )
    p.add_argument(
        "--sweeps",
        action="store_true",
        help="instead of the forward kernel: the train step's forward and x-sweep kernels "
        "(kernels.sweeps) for the paper's network; `block` = points a program",
    )
    a = p.parse_args()
    params = vsm_jax.load_pretrained()
    folded = F.fold(params, jnp.zeros((1, 4)))
    ttirs = []  # every Triton module lowered, in order
    orig = TL.lower_jaxpr_to_triton_module

    def capture(*args, **kw):
        res = orig(*args, **kw)
        ttirs.append(tempfile.NamedTemporaryFile(suffix=".ttir", delete=False).name)
        with open(ttirs[-1], "w") as f:
            f.write(res.module.operation.get_asm(enable_debug_info=False))
        return res

    R.lowering.lower_jaxpr_to_triton_module = capture
    if a.sweeps:
        from vsm_jax.core import fieldgrad as FG
        from vsm_jax.kernels.sweeps import forward_sweeps

        k = jnp.zeros((32, params["net"]["head_0"]["kernel"].shape[0] - 128))
        ws, bs, w_out, _ = FG.folded_layers(params, k)
        kcfg = F.KernelConfig(sweeps=True, sweep_block=a.block, sweep_warps=a.warps)
        fn = jax.jit(
            lambda ws, bs, w, x: forward_sweeps(
                ws, bs, w, x, jnp.bfloat16, cfg=kcfg, interpret=False
            )
        )
        fn.trace(ws, bs, w_out, jax.ShapeDtypeStruct((32, 9600, 3), jnp.float32)).lower(
            lowering_platforms=("cuda",)
        )
    elif a.fuse_wgrad:
        act = jax.ShapeDtypeStruct((32, 9600, 256), jnp.bfloat16)
        coord = (
            jax.ShapeDtypeStruct((32, 9600, 3), jnp.float32),
            jax.ShapeDtypeStruct((3, 128), jnp.float32),
            jax.ShapeDtypeStruct((128,), jnp.float32),
        )
        kcfg = F.KernelConfig(
            fuse_wgrad=True,
            fuse_wgrad_block=a.block,
            fuse_wgrad_block_n=a.block_n or 64,
            fuse_wgrad_warps=a.warps,
            fuse_wgrad_stages=a.stages,
        )
        last = a.fuse_wgrad == "last"
        b = jax.ShapeDtypeStruct((256,), jnp.float32) if last else None
        if last:
            ins = (act, act, jax.ShapeDtypeStruct((32, 9600), jnp.float32))
        elif a.fuse_wgrad == "zbar0":  # into the 128-wide coordinate layer: (x, W0, b0), c̄0
            ins = (coord, jax.ShapeDtypeStruct((32, 9600, 128), jnp.bfloat16))
        else:
            ins = (act,) * {"mul2": 2, "zbar": 3}[a.fuse_wgrad]
        fn = jax.jit(
            lambda a_, w, b, ins: F.mm_epilogue_wgrad(
                a.fuse_wgrad, a_, w, b, ins, jnp.bfloat16, cfg=kcfg, interpret=False, num_sms=132
            )
        )
        w_ = (256, 128) if a.fuse_wgrad == "zbar0" else (256, 256)
        fn.trace(act, jax.ShapeDtypeStruct(w_, jnp.bfloat16), b, ins).lower(
            lowering_platforms=("cuda",)
        )
    elif a.wgrad:
        act = jax.ShapeDtypeStruct((32, 9600, a.wgrad), jnp.bfloat16)
        out = jax.ShapeDtypeStruct((32, 9600, 256), jnp.bfloat16)
        kcfg = F.KernelConfig(
            wgrad=True,
            wgrad_block_k=a.block,
            wgrad_block_m=a.split,
            wgrad_block_n=a.block_n or 128,
            wgrad_warps=a.warps,
            wgrad_stages=a.stages,
        )
        fn = jax.jit(
            lambda a1, b1, a2, b2: F.wgrad_sum(
                [(a1, b1), (a2, b2)], jnp.bfloat16, cfg=kcfg, interpret=False, num_sms=132
            )
        )
        fn.trace(act, out, act, out).lower(lowering_platforms=("cuda",))
    elif a.epilogue:
        n_in = {"sincos": 0, "mul": 1, "mul2": 2, "zbar": 3, "mul0": 0, "zbar0": 1}[a.epilogue]
        act = jnp.zeros((2, 1024, 256), jnp.bfloat16)
        b = jnp.zeros((2, 256)) if a.epilogue == "sincos" else None
        # a step into the coordinate layer: (x, W0, b0) first, z0 formed in the kernel
        coord = (jnp.zeros((2, 1024, 3)), jnp.zeros((3, 256)), jnp.zeros(256))
        pre = (coord,) if a.epilogue in ("mul0", "zbar0") else ()
        fn = jax.jit(
            lambda a_, w, b, ins: F._mm_epilogue(
                a.epilogue,
                a_,
                w,
                b,
                ins,
                jnp.bfloat16,
                a.block,
                a.warps,
                False,
                a.block_n,
                a.block_k,
                a.stages,
                a.col_first,
                a.col_sums,
            )
        )
        fn.trace(act, jnp.zeros((256, 256), jnp.bfloat16), b, pre + (act,) * n_in).lower(
            lowering_platforms=("cuda",)
        )
    else:
        fn = jax.jit(
            lambda fo, x: F.fused_forward(fo, x, block=a.block, split=a.split, num_warps=a.warps)
        )
        fn.trace(folded, jnp.zeros((1, 4096, 3))).lower(lowering_platforms=("cuda",))
    for ttir in ttirs:
        print(f"block {a.block}, split {a.split}, {a.warps} warps: ", end="", flush=True)
        subprocess.run(
            [a.triton_python, "-c", COMPILE, ttir, str(a.warps), str(a.stages)],
            check=True,
            env={"TRITON_DEFAULT_FP_FUSION": "1", "PATH": "/usr/bin:/bin"},
        )


if __name__ == "__main__":
    main()
