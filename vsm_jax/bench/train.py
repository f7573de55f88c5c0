"""Train-step benchmark at the paper's batch: 32 poses x (4,800 surface + 4,800 off-surface)
= 307,200 points per step, the paper's network, in several variants (f32 at XLA's default
precision, TF32 on Ampere/Hopper; f32 'highest'; bf16 matmuls; the polynomial sine; the
hand-written backward, jax.grad of jax.grad, the Pallas kernels with their tiles). Compile
time reported apart.

Variant names: 'autodiff' = jax.grad of jax.grad (else the hand-written backward); bf16 =
bf16 matmuls; fastsin = the polynomial sine; pallas = the hand-written backward with Pallas
GEMM + epilogue kernels; f32out = its GEMM outputs in f32; -k64s3w4b64n128 = the Pallas
tiles: K loop tile, stages, warps, points, columns (-k1: K in one block); -cf = column tiles
of a row launched together; -cs = the bias gradient's sums in the zbar kernel; highest = f32
matmuls at 'highest' precision (no TF32); flatadam = Adam over one flattened vector; mu16 =
Adam's first moment in bf16; fuselast = the last layer's adjoint in one Pallas kernel
(KernelConfig.fuse_last); fuseout = f and d_L from the last forward layer's Pallas kernel
(KernelConfig.fuse_out); fusecoord = the coordinate layer inside the first head layer's
Pallas kernel (KernelConfig.fuse_coord); wgrad = each layer's weight gradient in one Pallas kernel
(KernelConfig.wgrad; wgrads4: its loop over 4 stages); sweeps = the forward pass and the
x-sweep each in one kernel over all layers (KernelConfig.sweeps; sweepsb128w8: 128 points a
program on 8 warps); insfirst = the epilogue's residual tiles read before the GEMM
(KernelConfig.ins_first); fusewg = both weight-gradient terms inside the backward kernels
that hold their operands (KernelConfig.fuse_wgrad; fusewgb128n64s3: its row tile, columns and
stages); recoord = sin z0 and cos z0 formed again from x where they are read
(KernelConfig.coord_recompute); unroll = the call's steps unrolled in its scan
(TrainConfig.scan_unroll); tiles = the per-step tiles of a tools/tile_tune.py record
(KernelConfig.tiles, from --tiles FILE). Each row reports its GEMM TFLOP/s and the fraction
of the bf16 peak."""

from __future__ import annotations

import contextlib
import dataclasses
import re

import jax
import numpy as np

from vsm_jax.bench.util import fake_dataset, on_gpu, timed, write_json
from vsm_jax.core.losses import LossConfig
from vsm_jax.core.model import ModelConfig
from vsm_jax.kernels.config import KernelConfig, load_tiles
from vsm_jax.training import loop as T

# dense bf16 tensor-core peak of an H100 SXM (and an H200: the same chip), TFLOP/s
BF16_PEAK_TFLOPS = 989.0


def step_flop_per_point(m: ModelConfig) -> int:
    """GEMM FLOPs of a train step per point: the head's forward work 2 (C H + (L - 1) H^2)
    six times over (forward, x-sweep, its adjoint, the forward's adjoint, and the two weight
    gradients); the K = 3 coordinate products are left out."""
    return 6 * 2 * (m.coord_width * m.head_width + (m.head_layers - 1) * m.head_width**2)


@dataclasses.dataclass(frozen=True)
class TrainBenchConfig:
    poses: int = 32  # poses per step (paper: 32; a CPU measures 2 unless told)
    points: int = 4800  # surface points per pose, as many off-surface (a CPU: 512)
    steps_per_call: int = 10  # steps per timed call (lax.scan)
    loss: str = "metric"  # "metric" or "paper"
    variants: str = "default,bf16,bf16-fastsin,autodiff,autodiff-bf16-fastsin"  # comma list
    out: str = "bench"  # directory of the JSON record
    # a tile table of tools/tile_tune.py, for the variants with "-tiles" in their name
    tiles: str = ""


def bench_step(model_cfg, cfg, loss_cfg, ds, precision=None):
    """(compile + first call s, seconds per step, last loss) of the scanned train step."""
    mesh = T.data_mesh()
    opt = T.make_optimizer(cfg)
    ctx = jax.default_matmul_precision(precision) if precision else contextlib.nullcontext()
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


def variant_configs(v: str, cfg: T.TrainConfig):
    """(model config, train config, matmul precision) a variant name stands for."""
    mcfg = ModelConfig(
        matmul_dtype="bfloat16" if "bf16" in v else "float32",
        sine="fast" if "fastsin" in v else "exact",
    )
    prec = "highest" if v == "highest" else None
    gi = "autodiff" if "autodiff" in v else "fused" if "pallas" in v else "manual"
    vcfg = dataclasses.replace(
        cfg,
        grad_impl=gi,
        gemm_out_f32="f32out" in v,
        adam_flat="flatadam" in v,
        adam_mu_dtype="bfloat16" if "mu16" in v else None,
        scan_unroll=cfg.steps_per_call if "unroll" in v else 1,
    )
    # a variant without tile parts runs the default KernelConfig; one with any names all of
    # its layout (unnamed numbers: 8 warps, 128 points, columns = points, 3 stages)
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
    # the last layer's adjoint, f and d_L, the coordinate layer: each in its neighbour's kernel;
    # the residual tiles read before the GEMM
    fuse = {
        "fuselast": "fuse_last",
        "fuseout": "fuse_out",
        "fusecoord": "fuse_coord",
        "insfirst": "ins_first",
        "recoord": "coord_recompute",
    }
    on = {field: True for tag, field in fuse.items() if tag in v}
    if on:
        vcfg = dataclasses.replace(vcfg, kernel=dataclasses.replace(vcfg.kernel, **on))
    wg = re.search(r"wgrad(?:s(\d+))?", v)
    if wg:  # the weight gradients in one Pallas kernel a layer (sN: its pipeline's stages)
        kern = dataclasses.replace(vcfg.kernel, wgrad=True)
        if wg.group(1):
            kern = dataclasses.replace(kern, wgrad_stages=int(wg.group(1)))
        vcfg = dataclasses.replace(vcfg, kernel=kern)
    fw = re.search(r"fusewg(?:b(\d+))?(?:n(\d+))?(?:s(\d+))?", v)
    if fw:  # the weight gradients inside the backward kernels (bN points, nN columns, sN stages)
        tiles = ("fuse_wgrad_block", "fuse_wgrad_block_n", "fuse_wgrad_stages")
        kw = {f: int(g) for f, g in zip(tiles, fw.groups()) if g}
        vcfg = dataclasses.replace(
            vcfg, kernel=dataclasses.replace(vcfg.kernel, fuse_wgrad=True, **kw)
        )
    sw = re.search(r"sweeps(?:b(\d+))?(?:w(\d+))?", v)
    if sw:  # the forward pass and the x-sweep each in one kernel (bN points, wN warps)
        kern = dataclasses.replace(vcfg.kernel, sweeps=True)
        if sw.group(1):
            kern = dataclasses.replace(kern, sweep_block=int(sw.group(1)))
        if sw.group(2):
            kern = dataclasses.replace(kern, sweep_warps=int(sw.group(2)))
        vcfg = dataclasses.replace(vcfg, kernel=kern)
    return mcfg, vcfg, prec


def run(c: TrainBenchConfig = TrainBenchConfig(), log=print) -> dict:
    poses, points, spc = c.poses, c.points, c.steps_per_call
    if not on_gpu() and (poses, points) == (32, 4800):
        poses, points, spc = 2, 512, 2  # the paper batch takes seconds a step on a CPU
    cfg = T.TrainConfig(
        batch_poses=poses,
        surface_points=points,
        offsurface_points=points,
        steps_per_call=spc,
        steps=10**6,
    )
    loss_cfg = LossConfig(kind=c.loss)
    loss_cfg.weights()  # an unknown loss kind fails before any compile
    variants = c.variants.split(",")
    table = ()
    if any("-tiles" in v for v in variants):  # a bad table fails before any compile
        if not c.tiles:
            raise ValueError("the -tiles variants need --tiles FILE (a tools/tile_tune.py record)")
        table = load_tiles(c.tiles)
    ds = fake_dataset()
    rows = []
    for v in variants:
        mcfg, vcfg, prec = variant_configs(v, cfg)
        if "-tiles" in v:  # the per-step tiles measured on this card
            vcfg = dataclasses.replace(vcfg, kernel=dataclasses.replace(vcfg.kernel, tiles=table))
        try:
            first, step_s, loss = bench_step(mcfg, vcfg, loss_cfg, ds, prec)
        except Exception as e:  # one variant failing (e.g. a kernel that does not compile)
            log(f"{v:22s} FAILED: {type(e).__name__}: {str(e)[:300]}")
            rows.append({"variant": v, "grad_impl": vcfg.grad_impl, "error": f"{e!r}"[:2000]})
            continue
        pts = poses * 2 * points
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
        log(
            f"{v:22s} step {step_s * 1e3:8.2f} ms  {pts / step_s:10.3g} points/s  "
            f"{tflops:6.1f} TFLOP/s ({tflops / BF16_PEAK_TFLOPS:.1%} of bf16 peak)  "
            f"(compile+first {first:.1f} s)"
        )
    record = {"config": dataclasses.asdict(cfg), "loss": c.loss, "results": rows}
    record["path"] = str(write_json("train", record, c.out, log))
    return record
