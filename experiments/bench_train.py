"""Train-step benchmark at the paper's batch: 32 poses x (4,800 surface + 4,800 off-surface)
= 307,200 points per step, the paper's network, f32 (XLA default precision, TF32 on
Ampere/Hopper), f32 'highest' precision, and bf16 matmuls. Compile time reported apart.

    python -m experiments.bench train [--poses 32 --points 4800 --steps-per-call 10 --loss metric]
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import types

import jax
import numpy as np

from experiments._benchutil import timed, write_json
from vsm_jax.core.losses import LossConfig
from vsm_jax.core.model import PAPER_SCENE_BOX, ModelConfig
from vsm_jax.kernels.config import KernelConfig
from vsm_jax.training import loop as T

# dense bf16 tensor-core peak of an H100 SXM (and an H200: the same chip), TFLOP/s
BF16_PEAK_TFLOPS = 989.0


def step_flop_per_point(m: ModelConfig) -> int:
    """GEMM FLOPs of a train step per point: the head's forward work 2 (C H + (L - 1) H^2)
    six times over (forward, x-sweep, its adjoint, the forward's adjoint, and the two weight
    gradients); the K = 3 coordinate products are left out."""
    return 6 * 2 * (m.coord_width * m.head_width + (m.head_layers - 1) * m.head_width**2)


def fake_dataset(n_poses=64, P=8192, M=8192, J=4, seed=0):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(n_poses, P, 3)).astype(np.float32)
    return types.SimpleNamespace(
        qpos=rng.uniform(-1, 1, (n_poses, J)).astype(np.float32),
        points=rng.uniform(-0.3, 0.3, (n_poses, P, 3)).astype(np.float32) + np.float32([0, 0, 0.4]),
        normals=n / np.linalg.norm(n, axis=-1, keepdims=True),
        off_points=rng.uniform(-0.4, 0.4, (n_poses, M, 3)).astype(np.float32)
        + np.float32([0, 0, 0.42]),
        off_sdf=rng.uniform(-0.01, 0.2, (n_poses, M)).astype(np.float32),
        scene_box=PAPER_SCENE_BOX,
        split={"train": np.arange(n_poses)},
        index=np.arange(n_poses),
        path="<fake>",
    )


def bench_step(model_cfg, cfg, loss_cfg, ds, precision=None):
    mesh = T.data_mesh()
    opt = T.make_optimizer(cfg)
    ctx = jax.default_matmul_precision(precision) if precision else _null()
    with ctx:
        state = T.init_state(jax.random.PRNGKey(0), model_cfg, opt, ds.scene_box, mesh)
        data = T.device_data(ds, mesh)
        step = T.make_train_step(cfg, loss_cfg, opt, mesh, model_cfg)
        holder = {"s": state}

        def call():
            holder["s"], m = step(holder["s"], data)
            return m["loss"]

        first, per_call, loss = timed(call, repeats=5)
    return first, per_call / cfg.steps_per_call, float(np.asarray(loss)[-1])


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.bench train")
    p.add_argument("--poses", type=int, default=32)
    p.add_argument(
        "--points", type=int, default=4800, help="surface points per pose (same off-surface)"
    )
    p.add_argument("--steps-per-call", type=int, default=10)
    p.add_argument("--loss", choices=["metric", "paper"], default="metric")
    p.add_argument(
        "--variants",
        default="default,bf16,bf16-fastsin,autodiff,autodiff-bf16-fastsin",
        help="comma list: 'autodiff' in a name = jax.grad of jax.grad (else the hand-written "
        "backward, vsm_jax.fieldgrad); bf16 = bf16 matmuls (and kept activations); fastsin = "
        "the polynomial sine; pallas = the hand-written backward with Pallas GEMM + epilogue kernels; f32out = the hand-written backward's GEMM outputs in f32; -k64s3w4b64n128 = the Pallas kernels' tiles: K loop tile, stages, warps, points, columns (-k1: K in one block); -cf = column tiles of a row tile launched together; -cs = the bias gradient's sums in the zbar kernel; highest = f32 matmuls at 'highest' precision (no TF32); flatadam = Adam over one flattened vector; mu16 = Adam's first moment in bf16; fuselast = the last layer's adjoint in one Pallas kernel (KernelConfig.fuse_last)",
    )
    p.add_argument("--out", default="bench")
    a = p.parse_args(argv)
    if jax.devices()[0].platform == "cpu" and (a.poses, a.points) == (32, 4800):
        # The paper batch takes seconds a step on a laptop CPU: measure a small one there.
        a.poses, a.points, a.steps_per_call = 2, 512, 2
    cfg = T.TrainConfig(
        batch_poses=a.poses,
        surface_points=a.points,
        offsurface_points=a.points,
        steps_per_call=a.steps_per_call,
        steps=10**6,
    )
    ds = fake_dataset()
    rows = []
    for v in a.variants.split(","):
        mcfg = ModelConfig(
            matmul_dtype="bfloat16" if "bf16" in v else "float32",
            sine="fast" if "fastsin" in v else "exact",
        )
        prec = "highest" if v == "highest" else None
        gi = "autodiff" if "autodiff" in v else "fused" if "pallas" in v else "manual"
        # "f32out": the backward GEMMs' outputs in f32 (A/B)
        vcfg = dataclasses.replace(
            cfg,
            grad_impl=gi,
            gemm_out_f32="f32out" in v,
            # "flatadam": Adam over one flattened vector; "mu16": its first moment in bf16
            adam_flat="flatadam" in v,
            adam_mu_dtype="bfloat16" if "mu16" in v else None,
        )
        # the Pallas kernels' tiles (KernelConfig). A variant without tile parts runs the
        # default; one with any names all of its layout: -k64 K loop tile, s3 stages, w8 warps,
        # b128 points, n128 columns (-k1: K in one block; unnamed numbers: 8 warps, 128 points,
        # columns = points, 3 stages), -cf column tiles of a row launched together, -cs the
        # zbar kernel sums z̄ for the bias gradient (absent: off)
        kt = re.search(r"-k(\d+)(?:s(\d+))?(?:w(\d+))?(?:b(\d+))?(?:n(\d+))?", v)
        if kt or "-cf" in v or "-cs" in v:
            k_, s_, w_, b_, n_ = (int(t) if t else None for t in kt.groups()) if kt else [None] * 5
            kcfg = KernelConfig(
                block_k=64 if k_ is None else None if k_ == 1 else k_,
                stages=s_ or (1 if k_ == 1 else 3),
                num_warps=w_ or 8,
                block=b_ or 128,
                block_n=n_,
                col_first="-cf" in v,
                col_sums="-cs" in v,
            )
            vcfg = dataclasses.replace(vcfg, kernel=kcfg)
        if "fuselast" in v:  # the last layer's adjoint in one kernel (KernelConfig.fuse_last)
            vcfg = dataclasses.replace(
                vcfg, kernel=dataclasses.replace(vcfg.kernel, fuse_last=True)
            )
        try:
            first, step_s, loss = bench_step(mcfg, vcfg, LossConfig(kind=a.loss), ds, prec)
        except Exception as e:  # one variant failing (e.g. a kernel that does not compile)
            print(f"{v:22s} FAILED: {type(e).__name__}: {str(e)[:300]}")
            rows.append({"variant": v, "grad_impl": gi, "error": f"{type(e).__name__}: {e}"[:2000]})
            continue
        pts = a.poses * 2 * a.points
        tflops = pts * step_flop_per_point(mcfg) / step_s / 1e12
        rows.append(
            {
                "variant": v,
                "grad_impl": vcfg.grad_impl,
                "compile_and_first_call_s": first,
                "step_ms": step_s * 1e3,
                "points_per_step": pts,
                "points_per_s": pts / step_s,
                "gemm_tflops": tflops,
                "bf16_peak_fraction": tflops / BF16_PEAK_TFLOPS,
                "loss": loss,
            }
        )
        print(
            f"{v:22s} step {step_s * 1e3:8.2f} ms  {pts / step_s:10.3g} points/s  "
            f"{tflops:6.1f} TFLOP/s ({tflops / BF16_PEAK_TFLOPS:.1%} of bf16 peak)  "
            f"(compile+first {first:.1f} s)"
        )
    write_json("train", {"config": dataclasses.asdict(cfg), "loss": a.loss, "results": rows}, a.out)


if __name__ == "__main__":
    main()
