"""A fused GPU kernel (Pallas, Triton backend) for the self-model's forward pass.

XLA runs the SIREN head as separate GEMM and sine kernels, so every 256-wide activation goes
to HBM and back between layers (~12 KB a point): the forward pass is memory bound near 3e8
points/s on an H100. Here one program takes a tile of points of one pose through all the
layers on chip: it reads 12 bytes a point and writes 4.

`fused_sdf(params, x, a)` gives the same field as `model.query_sdf` (bf16 matmuls with f32
accumulation, the GPU's hardware sine). On Hopper GPUs it runs `fused_wgmma`'s Mosaic GPU
kernel (2.1x this one in the query bench on an H100); on a machine without a GPU, this
kernel through Pallas' interpreter (slow; used by the tests).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from vsm_jax.core import fieldgrad as FG
from vsm_jax.core import model as M
from vsm_jax.kernels import wgmma
from vsm_jax.kernels.config import KernelConfig
from vsm_jax.kernels.sweeps import forward_sweeps
from vsm_jax.kernels.triton_ops import coord_tile, pallas_width
from vsm_jax.kernels.triton_ops import mufu as _mufu
from vsm_jax.kernels.triton_ops import on_gpu as _on_gpu

_TWO_PI = 2.0 * math.pi


def _sin(z, approx):
    """sin(z). approx: reduce to [-pi, pi] and use the GPU's sin.approx.f32 (MUFU; absolute
    error < 1e-6 there), instead of libdevice's sinf, a long polynomial on the FMA pipes.
    approx == "raw": no reduction (the MUFU's own error grows ~1e-6 per 2 pi of |z|)."""
    if not approx:
        return jnp.sin(z)
    r = z if approx == "raw" else z - _TWO_PI * jnp.floor(z * (1.0 / _TWO_PI) + 0.5)
    return _mufu("sin", r)


def fold(params: dict, a, matmul_dtype: str = "bfloat16") -> dict:
    """The kernel's weights for poses a f32[P, J] (radians), in normalised units, with omega0
    and the normalisation of x folded in; the kinematic branch and its product with the first
    head layer are computed here, once per pose (plain XLA: P x ~50 kFLOP)."""
    FG.body_config(params)  # the network the kernel covers, checked before any work
    k = jax.vmap(lambda q: M.kinematic_features(params, q))(a)  # [P, kin]
    ws, bs, w_out, b_out = FG.folded_layers(params, k)
    n = params["norm"]
    # x_n = (x - c) s: fold into the coordinate layer so the kernel reads metres.
    s = n["scale"]
    w0 = ws[0] * s  # [3, C]
    b0 = bs[0] - (n["center"] * s) @ ws[0]
    # float16: the same tensor-core rate as bf16 with 3 more mantissa bits (activations are in
    # [-1, 1] and the folded weights far inside f16's range)
    dt = {"bfloat16": jnp.bfloat16, "float16": jnp.float16, "float32": jnp.float32}[matmul_dtype]
    return {
        "w0": jnp.pad(w0, ((0, 1), (0, 0))),  # 4 rows: Triton blocks are powers of two
        "b0": b0,
        "w1": ws[1].astype(dt),
        "b1": bs[1],  # [P, H]: the pose's share of the first head layer
        "hidden": [(w.astype(dt), b) for w, b in zip(ws[2:], bs[2:])],
        # the output layer, in metres (the field is scaled by 1/s)
        "w_out": w_out / s,
        "b_out": jnp.reshape(b_out / s, (1,)),
    }


def _layer(h, w_ref, b_ref, split: int, approx, b_row=None):
    """sin(h W + b) with h given as `split_in` column chunks (bf16) and the result as `split`
    chunks: block-matrix products keep one f32 accumulator chunk live at a time and load W in
    (K/split_in x N/split) tiles, which bounds registers and shared memory."""
    k_in = w_ref.shape[0] // len(h)
    n_out = w_ref.shape[1] // split
    out = []
    for j in range(split):
        acc = None
        for i, hi in enumerate(h):
            w = w_ref[pl.ds(i * k_in, k_in), pl.ds(j * n_out, n_out)]
            d = jnp.dot(hi, w, preferred_element_type=jnp.float32)
            acc = d if acc is None else acc + d
        b = (b_ref[pl.ds(j * n_out, n_out)] if b_row is None else b_row[j])[None, :]
        out.append(_sin(acc + b, approx))
    return out


def _kernel(*refs, n_hidden: int, approx, dt, split: int):
    x0_ref, x1_ref, x2_ref, w0_ref, b0_ref, w1_ref, b1_ref = refs[:7]
    hid = refs[7 : 7 + 2 * n_hidden]
    wo_ref, bo_ref, o_ref = refs[7 + 2 * n_hidden :]
    xs = (x0_ref[...], x1_ref[...], x2_ref[...])
    C = w0_ref.shape[1]
    c = C // split
    h = []
    for j in range(split):
        z = coord_tile(xs, w0_ref, b0_ref, pl.ds(j * c, c))
        h.append(_sin(z, approx).astype(dt))
    H = w1_ref.shape[1]
    nb = H // split
    b1 = [b1_ref[pl.ds(j * nb, nb)] for j in range(split)]
    h = [t.astype(dt) for t in _layer(h, w1_ref, None, split, approx, b_row=b1)]
    for i in range(n_hidden):
        h = _layer(h, hid[2 * i], hid[2 * i + 1], split, approx)
        if i < n_hidden - 1:
            h = [t.astype(dt) for t in h]
    out = None
    for j, hj in enumerate(h):
        t = jnp.sum(hj * wo_ref[pl.ds(j * nb, nb)][None, :], axis=1)
        out = t if out is None else out + t
    o_ref[...] = out + bo_ref[0]


@functools.partial(
    jax.jit,
    static_argnames=("block", "num_warps", "num_stages", "interpret", "approx_sine", "split"),
)
def fused_forward(
    folded: dict,
    x,
    *,
    block: int = 128,
    num_warps: int = 8,
    num_stages: int = 1,
    interpret: bool = False,
    approx_sine: bool | str = "raw",
    split: int = 2,
):
    """Field f32[P, N] (metres) at x f32[P, N, 3] (metres) for the folded poses. The defaults
    are the fastest measured on an H100 (`tools/gpu_fused_probe.py`): 128-point tiles, 8
    warps, GEMMs in 2 x 2 blocks (bounds the live registers), the hardware sine without the
    explicit range reduction (8.7e8 vs 7.3e8 points/s, the same max and median error against the f32
    model on an H100). approx_sine=True reduces first; False is
    libdevice's sinf (20x slower)."""
    P, N, _ = x.shape
    n_pad = -N % block
    xp = jnp.pad(x, ((0, 0), (0, n_pad), (0, 0)))
    cols = [xp[..., i] for i in range(3)]
    Np = N + n_pad
    C = folded["w0"].shape[1]
    H = folded["b1"].shape[1]
    hidden = folded["hidden"]
    dt = folded["w1"].dtype

    # A 1-D grid over (pose, tile): CUDA caps the grid's y and z sizes at 65,535.
    T = Np // block
    full = lambda shape: pl.BlockSpec(shape, lambda g: (0,) * len(shape))  # noqa: E731
    row = pl.BlockSpec((None, block), lambda g: (g // T, g % T))
    in_specs = [row, row, row, full((4, C)), full((C,)), full((C, H))]
    in_specs += [pl.BlockSpec((None, H), lambda g: (g // T, 0))]
    args = [*cols, folded["w0"], folded["b0"], folded["w1"], folded["b1"]]
    for w, b in hidden:
        in_specs += [full(w.shape), full(b.shape)]
        args += [w, b]
    in_specs += [full((H,)), full((1,))]
    args += [folded["w_out"], folded["b_out"]]

    kwargs = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        kwargs["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages)
    out = pl.pallas_call(
        functools.partial(
            _kernel,
            n_hidden=len(hidden),
            approx=False if interpret else approx_sine,
            dt=dt,
            split=split,
        ),
        out_shape=jax.ShapeDtypeStruct((P, Np), jnp.float32),
        grid=(P * T,),
        in_specs=in_specs,
        out_specs=row,
        interpret=interpret,
        **kwargs,
    )(*args)
    return out[:, :N]


def _tile_grid(P, T, M, bn, col_first):
    """The (row tile, column tile) grid of the training kernels: (grid, spec, the column
    tile's grid axis), spec(shape, f) a BlockSpec from f(i = row tile, j = column tile).
    col_first: the column tiles of one row tile are neighbours in launch order (grid x runs
    fastest), so the second read of that row tile comes from L2 rather than HBM. CUDA caps
    grid y at 65,535 rows of tiles."""
    col_first = col_first and M > bn and P * T <= 65535
    grid = (M // bn, P * T) if col_first else (P * T, M // bn)

    def spec(shape, f):
        return pl.BlockSpec(shape, (lambda j, i: f(i, j)) if col_first else f)

    return grid, spec, 0 if col_first else 1


def _coord_args(coord, R):
    """A coordinate step's (x, W0, b0) as kernel inputs: x's three coordinates (R,) f32,
    W0 padded to 4 rows (a Triton block) and b0, f32."""
    x, w0, b0 = coord
    x2 = x.reshape(R, 3).astype(jnp.float32)
    w0p = jnp.pad(w0.astype(jnp.float32), ((0, 1), (0, 0)))
    return [x2[:, 0], x2[:, 1], x2[:, 2], w0p, b0.astype(jnp.float32)]


def _hopper() -> bool:
    d = jax.devices()[0]
    return d.platform == "gpu" and str(getattr(d, "compute_capability", "")).startswith("9")


_WGMMA_DTYPES = ("bfloat16", "float16")  # the Mosaic GPU kernel's operand types


def fused_sdf(
    params: dict, x, a, *, matmul_dtype: str = "bfloat16", interpret=None, backend="auto", **kw
):
    """Signed distance (metres) at x f32[N, 3] for one pose a f32[J], or x f32[P, N, 3] for
    poses a f32[P, J]: the self-model's field through the fused kernel. Not differentiable
    (use `model.query_sdf` for gradients). backend: "wgmma" (`fused_wgmma`, Hopper GPUs,
    bf16 or f16 operands, the body network at widths of 128 or 256; 1.75e9 points/s on an
    H100), "triton" (this module's kernel, any GPU, interpreted on the CPU; 8.7e8) or
    "auto": wgmma where it applies, triton elsewhere. matmul_dtype: the GEMMs' operands,
    "bfloat16" or "float16" (the same tensor-core rate; f16's 3 more mantissa bits bring
    the field several times closer to the f32 one), or "float32" (triton only)."""
    if backend not in ("auto", "triton", "wgmma"):
        raise ValueError(f"fused_sdf: backend must be 'auto', 'triton' or 'wgmma', got {backend!r}")
    if matmul_dtype not in (*_WGMMA_DTYPES, "float32"):
        raise ValueError(
            f"fused_sdf: matmul_dtype must be 'bfloat16', 'float16' or 'float32', got "
            f"{matmul_dtype!r}"
        )
    if backend == "auto":
        ok = not interpret and matmul_dtype in _WGMMA_DTYPES and not kw and _hopper()
        backend = "wgmma" if ok and wgmma.supports(params) else "triton"
    x, a = jnp.asarray(x, jnp.float32), jnp.asarray(a, jnp.float32)
    single = x.ndim == 2
    if single:
        x, a = x[None], a[None]
    J = params["net"]["kin_0"]["kernel"].shape[0]
    if x.ndim != 3 or x.shape[-1] != 3 or a.shape != (x.shape[0], J):
        raise ValueError(
            f"fused_sdf takes x (N, 3) metres with a ({J},) radians, or x (P, N, 3) with a "
            f"(P, {J}); got {x.shape} and {a.shape}"
        )
    try:  # NaN / infinite inputs, where the values are known (not under jit)
        M.check_query(params, x, a)
    except jax.errors.TracerArrayConversionError:
        pass
    if backend == "wgmma":
        if not _hopper() or interpret:
            raise ValueError("fused_sdf: the wgmma backend runs on a Hopper GPU only")
        if matmul_dtype not in _WGMMA_DTYPES:
            raise ValueError(
                f"fused_sdf: the wgmma backend multiplies in bfloat16 or float16, not "
                f"{matmul_dtype}"
            )
        fo = fold(params, a, "float32")  # wgmma.pack rounds the weights to the operand type
        cfg = kw.pop("cfg", None)
        if cfg is None:
            cfg = wgmma.default_config(*fo["w1"].shape, len(fo["hidden"]))
            cfg = dataclasses.replace(cfg, operand=matmul_dtype)
        elif cfg.operand != matmul_dtype:
            raise ValueError(
                f"fused_sdf: cfg.operand {cfg.operand!r} and matmul_dtype {matmul_dtype!r} "
                f"disagree (pass the same type to both)"
            )
        out = wgmma.wgmma_forward(fo, x, cfg=cfg, **kw)
        return out[0] if single else out
    if interpret is None:
        interpret = not _on_gpu()
    out = fused_forward(fold(params, a, matmul_dtype), x, interpret=interpret, **kw)
    return out[0] if single else out


@functools.partial(
    jax.jit,
    static_argnames=(
        "kind",
        "out_dtype",
        "block",
        "num_warps",
        "interpret",
        "block_n",
        "block_k",
        "stages",
        "col_first",
        "col_sums",
        "ins_first",
    ),
)
def _mm_epilogue(
    kind,
    a,
    w,
    b,
    ins,
    out_dtype,
    block,
    num_warps,
    interpret,
    block_n=None,
    block_k=None,
    stages=1,
    col_first=False,
    col_sums=False,
    ins_first=False,
):
    P, N, K = a.shape
    M = w.shape[1]
    bm, bn = block, min(block_n or block, M)
    T = N // bm
    grid, spec, _ = _tile_grid(P, T, M, bn, col_first)
    a2 = a.reshape(P * N, K)
    row = spec((bm, K), lambda i, j: (i, 0))
    tile = spec((bm, bn), lambda i, j: (i, j))
    specs, args = [row, spec((K, bn), lambda i, j: (0, j))], [a2, w]
    last = kind == "last"  # b is w_out (read, not added); ins' last entry f̄ is one per point
    out = kind == "out"  # ins is (w_out,): a vector the epilogue reads
    if b is not None:
        if b.ndim == 2:  # one bias row per pose: tile i lies in pose i // T
            specs.append(spec((None, bn), lambda i, j: (i // T, j)))
        else:
            specs.append(spec((bn,), lambda i, j: (j,)))
        args.append(b.astype(jnp.float32))
    if out:
        specs.append(spec((bn,), lambda i, j: (j,)))
        args.append(ins[0].astype(jnp.float32))
    coord = kind in FG.COORD_KINDS  # ins[0] is (x, W0, b0): z0's tile formed in the kernel
    if coord:
        n_c = len(args)
        pts = spec((bm,), lambda i, j: (i,))
        specs += [pts, pts, pts, spec((4, bn), lambda i, j: (0, j)), spec((bn,), lambda i, j: (j,))]
        args += _coord_args(ins[0], P * N)
        ins = ins[1:]
    for t in ins[:-1] if last else () if out else ins:
        specs.append(tile)
        args.append(t.reshape(P * N, M))
    if last:
        specs.append(spec((bm,), lambda i, j: (i,)))
        args.append(ins[-1].reshape(P * N).astype(jnp.float32))
    n_in = len(args)
    n_sums = 2 if last else int(col_sums)

    bk = block_k or K

    def kernel(*refs):
        # ins_first: the epilogue's tiles are read before the GEMM, so their HBM latency
        # overlaps the K loop instead of following it
        if ins_first:
            extra = [r[...] for r in refs[n_in - len(ins) : n_in]]

        # with block_k < K a loop over K that Triton's pipeliner multi-buffers (`stages`): the
        # next operand tiles load while the current ones multiply
        def body(i, acc):
            ks = pl.ds(i * bk, bk)
            a_, w_ = refs[0][:, ks], refs[1][ks, :]
            return acc + jnp.dot(a_, w_, preferred_element_type=jnp.float32)

        if bk == K:
            acc = jnp.dot(refs[0][...], refs[1][...], preferred_element_type=jnp.float32)
        else:
            acc = jax.lax.fori_loop(0, K // bk, body, jnp.zeros((bm, bn), jnp.float32))
        if not ins_first:
            extra = [r[...] for r in refs[n_in - len(ins) : n_in]]
        if coord:  # z0 of this tile, as the coordinate kernel forms it
            xs = tuple(r[...] for r in refs[n_c : n_c + 3])
            extra = [coord_tile(xs, refs[n_c + 3], refs[n_c + 4], pl.ds(0, bn)), *extra]
        vecs = ()
        if last:
            vecs, extra[-1] = (refs[2][...][None, :],), extra[-1][:, None]
        elif b is not None:
            acc = acc + refs[2][...][None, :]
        if out:
            vecs, extra = (extra[0][None, :],), []
        mufu = None if interpret else (lambda z: (_mufu("sin", z), _mufu("cos", z)))
        outs = FG.epilogue(kind, acc, extra, mufu, vecs)
        n_out = FG.N_OUT[kind]
        for r, o in zip(refs[n_in : n_in + n_out], outs):
            r[...] = o.astype(r.dtype)
        # this tile's column sums: of the first output (a bias gradient's share) and, for
        # "last", of the output weights' gradient term
        for r, o in zip(refs[n_in + n_out :], (outs[0], outs[-1])[:n_sums]):
            r[...] = jnp.sum(o, axis=0)
        if out:  # f's share of this tile's columns, one value a point
            refs[-1][...] = outs[-1]

    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        kw["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=stages)
    out_shape = [jax.ShapeDtypeStruct((P * N, M), out_dtype)] * FG.N_OUT[kind]
    out_specs = [tile] * FG.N_OUT[kind]
    for _ in range(n_sums):
        out_shape.append(jax.ShapeDtypeStruct((P * T, M), jnp.float32))
        out_specs.append(spec((None, bn), lambda i, j: (i, j)))
    if out:  # a row of f's shares for each column tile
        out_shape.append(jax.ShapeDtypeStruct((M // bn, P * N), jnp.float32))
        out_specs.append(spec((None, bm), lambda i, j: (j, i)))
    outs = pl.pallas_call(
        kernel,
        out_shape=out_shape,
        grid=grid,
        in_specs=specs,
        out_specs=out_specs,
        interpret=interpret,
        name=f"epilogue_{kind}",  # the step's name in profiles (else all are "kernel")
        **kw,
    )(*args)
    res = tuple(o.reshape(P, N, M) for o in outs[: FG.N_OUT[kind]])
    # per pose: the tiles of pose p are rows p T .. p T + T - 1
    if out:
        return res + (jnp.sum(outs[-1], axis=0).reshape(P, N),)
    res += tuple(o.reshape(P, T, M).sum(axis=1) for o in outs[FG.N_OUT[kind] :])
    return res


def _pad_points(kind, a, ins, block):
    """(pad, a, ins) with a step's point axis padded by zero rows to a multiple of block:
    a, its input tiles ("last": f̄ (P, N) too) and a coordinate step's x; "out"'s ins is
    w_out, a vector. Zero rows add nothing to the sums (a and the adjoints are zero there)."""
    pad = -a.shape[1] % block
    if not pad:
        return 0, a, ins
    padn = lambda t: jnp.pad(t, ((0, 0), (0, pad)) + ((0, 0),) * (t.ndim - 2))  # noqa: E731
    if kind == "out":
        return pad, padn(a), ins
    if kind in FG.COORD_KINDS:
        x, w0, b0 = ins[0]
        return pad, padn(a), ((padn(x), w0, b0), *(padn(t) for t in ins[1:]))
    return pad, padn(a), tuple(padn(t) for t in ins)


def _check_widths(interpret, k, m, fix):
    """The Triton blocks of the Pallas training kernels take layer widths that are powers of
    two >= 16 (the interpreter takes any)."""
    if not interpret and not (pallas_width(k) and pallas_width(m)):
        raise ValueError(
            f"the Pallas training kernels need layer widths that are powers of two >= 16 "
            f"(Triton blocks); got {k} -> {m}: use {fix}"
        )


def mm_epilogue(
    kind: str, a, w, b, ins, out_dtype, *, cfg: KernelConfig = KernelConfig(), interpret=None
):
    """One Pallas kernel for `epilogue(a @ w + b, *ins)` over (P, N, .) activations: the GEMM
    tile's accumulator stays on chip for the elementwise step, which XLA would run as a second
    kernel over the GEMM's output in HBM. a (P, N, K) bf16, w (K, M), b None, (M,) or one row
    per pose (P, M); ins: (P, N, M) tiles the epilogue reads. Points are padded to the tile
    (zero rows, which add nothing to col_sums); cfg: the tiles. With cfg.col_sums the "zbar"
    kernel also returns its output's sums over each pose's points, (P, M) f32, taken in the
    kernel from the f32 values (saves XLA a pass over the output for a bias gradient)."""
    P, N, K = a.shape
    cfg = cfg.for_step(kind, K, w.shape[1])  # a tile table's entry for this step, if any
    block = cfg.block
    col_sums = cfg.col_sums and kind in ("zbar", "zbar0")  # ("last" always returns its two)
    if interpret is None:
        interpret = not _on_gpu()
    _check_widths(interpret, K, w.shape[1], "grad_impl='manual'")
    pad, a, ins = _pad_points(kind, a, tuple(ins), block)
    bk = cfg.block_k if cfg.block_k and K % cfg.block_k == 0 and K > cfg.block_k else None
    outs = _mm_epilogue(
        kind,
        a,
        w,
        b,
        ins,
        out_dtype,
        block,
        cfg.num_warps,
        interpret,
        cfg.block_n,
        bk,
        cfg.stages if bk else 1,
        cfg.col_first,
        col_sums,
        cfg.ins_first,
    )
    if pad:  # the tiles ("out": and f) cut back to the points
        n = FG.N_OUT[kind] + (kind == "out")
        outs = tuple(o[:, :N] for o in outs[:n]) + outs[n:]
    return outs


@functools.partial(
    jax.jit,
    static_argnames=(
        "out_dtype",
        "block",
        "block_n",
        "block_k",
        "num_warps",
        "stages",
        "col_first",
        "interpret",
        "residuals",
    ),
)
def _coord_sincos(
    x,
    w0,
    b0,
    w1,
    b1,
    out_dtype,
    block,
    block_n,
    block_k,
    num_warps,
    stages,
    col_first,
    interpret,
    residuals=True,
):
    P, N, _ = x.shape
    C, M = w1.shape
    bm, bn = block, min(block_n or block, M)
    T = N // bm
    grid, spec, j_axis = _tile_grid(P, T, M, bn, col_first)
    bk = block_k if block_k and C % block_k == 0 and C > block_k else C
    pts = spec((bm,), lambda i, j: (i,))
    full = lambda shape: spec(shape, lambda i, j: (0,) * len(shape))  # noqa: E731
    # x's three coordinates, W0 (padded to 4 rows: a Triton block), b0, W1's column tile and
    # the pose's row of b1
    specs = [pts, pts, pts, full((4, C)), full((C,)), spec((C, bn), lambda i, j: (0, j))]
    specs.append(spec((None, bn), lambda i, j: (i // T, j)))
    args = _coord_args((x, w0, b0), P * N) + [w1, b1]
    sin_cos = (
        (jnp.sin, jnp.cos)
        if interpret
        else (functools.partial(_mufu, "sin"), functools.partial(_mufu, "cos"))
    )

    def kernel(x0_ref, x1_ref, x2_ref, w0_ref, b0_ref, w1_ref, b1_ref, s1_ref, c1_ref, *res):
        xs = (x0_ref[...], x1_ref[...], x2_ref[...])
        z0 = functools.partial(coord_tile, xs, w0_ref, b0_ref)

        def body(k, acc):
            ks = pl.ds(k * bk, bk)
            a_ = sin_cos[0](z0(ks)).astype(w1_ref.dtype)
            return acc + jnp.dot(a_, w1_ref[ks, :], preferred_element_type=jnp.float32)

        acc = jax.lax.fori_loop(0, C // bk, body, jnp.zeros((bm, bn), jnp.float32))
        acc = acc + b1_ref[...][None, :]
        s1_ref[...] = sin_cos[0](acc).astype(s1_ref.dtype)
        c1_ref[...] = sin_cos[1](acc).astype(c1_ref.dtype)

        if not residuals:  # the steps that read sin z0 and cos z0 form them again from x
            return

        # the coordinate layer's residuals, once a row tile: by its first column tile (the
        # same f32 sines as the A operand, so the same bf16 values)
        @pl.when(pl.program_id(j_axis) == 0)
        def _():
            z = z0(pl.ds(0, C))
            res[0][...] = sin_cos[0](z).astype(res[0].dtype)
            res[1][...] = sin_cos[1](z).astype(res[1].dtype)

    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        kw["compiler_params"] = plgpu.CompilerParams(
            num_warps=num_warps, num_stages=stages if bk < C else 1
        )
    tile = spec((bm, bn), lambda i, j: (i, j))
    row0 = spec((bm, C), lambda i, j: (i, 0))
    n_res = 2 if residuals else 0
    s1, c1, *s0c0 = pl.pallas_call(
        kernel,
        out_shape=[jax.ShapeDtypeStruct((P * N, M), out_dtype)] * 2
        + [jax.ShapeDtypeStruct((P * N, C), out_dtype)] * n_res,
        grid=grid,
        in_specs=specs,
        out_specs=[tile, tile] + [row0] * n_res,
        interpret=interpret,
        name="epilogue_coord",
        **kw,
    )(*args)
    s0, c0 = s0c0 or (None, None)
    return tuple(None if t is None else t.reshape(P, N, -1) for t in (s0, c0, s1, c1))


def coord_sincos(
    x,
    w0,
    b0,
    w1,
    b1,
    out_dtype,
    *,
    cfg: KernelConfig = KernelConfig(),
    interpret=None,
    residuals=True,
):
    """The coordinate layer and the first head layer in one Pallas kernel: z0 = x W0 + b0 on
    the FMA pipes in f32, its sine as the GEMM's A operand (never read from HBM), z1 = sin z0
    W1 + b1 (b1 one row per pose, (P, M)); returns (sin z0, cos z0, sin z1, cos z1) in
    out_dtype, x (P, N, 3), points padded to the tile. cfg: the tiles (`mm_epilogue`'s).
    residuals=False: sin z0 and cos z0 are not written (None in their place), for steps that
    form them again from x."""
    if interpret is None:
        interpret = not _on_gpu()
    C, M = w1.shape
    if x.ndim != 3 or x.shape[-1] != 3 or w0.shape != (3, C) or b0.shape != (C,):
        raise ValueError(
            f"coord_sincos takes x (P, N, 3), w0 (3, C), b0 (C,) and w1 (C, M); got x "
            f"{x.shape}, w0 {w0.shape}, b0 {b0.shape}, w1 {w1.shape}"
        )
    P, N, _ = x.shape
    _check_widths(interpret, C, M, "KernelConfig(fuse_coord=False)")
    cfg = cfg.for_step("coord", C, M)
    pad = -N % cfg.block
    xp = jnp.pad(x, ((0, 0), (0, pad), (0, 0))) if pad else x
    outs = _coord_sincos(
        xp.astype(jnp.float32),
        w0.astype(jnp.float32),
        b0.astype(jnp.float32),
        w1,
        jnp.broadcast_to(b1, (P, M)).astype(jnp.float32),
        out_dtype,
        cfg.block,
        cfg.block_n,
        cfg.block_k,
        cfg.num_warps,
        cfg.stages,
        cfg.col_first,
        interpret,
        residuals,
    )
    return tuple(t if t is None else t[:, :N] for t in outs) if pad else outs


def wgrad_splits(chunks: int, tiles: int, num_sms: int) -> tuple[int, int]:
    """(splits, chunks a split) of a weight-gradient sum over `chunks` blocks of points: about
    one program an SM over all (output tile, split) pairs, every split non-empty (the last
    may be shorter)."""
    want = max(1, min(chunks, -(-num_sms // tiles)))
    per = -(-chunks // want)
    return -(-chunks // per), per


@functools.partial(
    jax.jit, static_argnames=("bk", "bm", "bn", "num_warps", "stages", "num_sms", "interpret")
)
def _wgrad_sum(pairs, bk, bm, bn, num_warps, stages, num_sms, interpret):
    R, Ka = pairs[0][0].shape
    Mb = pairs[0][1].shape[1]
    chunks = R // bk
    nt = Mb // bn
    tiles = (Ka // bm) * nt
    splits, per = wgrad_splits(chunks, tiles, num_sms)
    tn = (((0,), (0,)), ((), ()))  # a^T b: contract the point axis of both

    def kernel(*refs):
        # grid x (fastest) runs over the output tiles, so the programs of one split read the
        # same a and b blocks at about the same time and the second read comes from L2
        t, s = pl.program_id(0), pl.program_id(1)
        m, j = t // nt, t % nt
        start = s * per
        n = jnp.minimum(per, chunks - start)
        acc = jnp.zeros((bm, bn), jnp.float32)
        for p in range(len(pairs)):
            a_ref, b_ref = refs[2 * p], refs[2 * p + 1]

            def body(c, acc, a_ref=a_ref, b_ref=b_ref):
                rows = pl.ds((start + c) * bk, bk)
                a, b = a_ref[rows, pl.ds(m * bm, bm)], b_ref[rows, pl.ds(j * bn, bn)]
                return acc + jax.lax.dot_general(a, b, tn, preferred_element_type=jnp.float32)

            # one loop a pair: Triton pipelines each over `stages` buffers
            acc = jax.lax.fori_loop(0, n, body, acc)
        refs[-1][...] = acc

    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        kw["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=stages)
    part = pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((splits, Ka, Mb), jnp.float32),
        grid=(tiles, splits),
        in_specs=[pl.no_block_spec] * (2 * len(pairs)),
        out_specs=pl.BlockSpec((None, bm, bn), lambda t, s: (s, t // nt, t % nt)),
        interpret=interpret,
        name="weight_grad",
        **kw,
    )(*[t for ab in pairs for t in ab])
    return jnp.sum(part, axis=0)


def wgrad_sum(pairs, dt, *, cfg: KernelConfig = KernelConfig(), interpret=None, num_sms=None):
    """sum over pairs (a (P, N, K), b (P, N, M)) of a^T b over all P N points, f32 (K, M): a
    layer's weight gradient in one Pallas kernel. The points are cut into splits, about one
    program an SM over the splits and the output's tiles (cfg.wgrad_block_m x
    cfg.wgrad_block_n), each summing its split's blocks of cfg.wgrad_block_k points on the
    tensor cores; XLA adds the splits' partial sums.
    Inputs are taken in dt (bf16 on the GPU); f32 accumulation throughout."""
    if interpret is None:
        interpret = not _on_gpu()
    shapes = {(a.shape, b.shape) for a, b in pairs}
    (sa, sb), *rest = shapes or {((), ())}
    if rest or len(sa) != 3 or sa[:2] != sb[:2]:
        raise ValueError(
            f"wgrad_sum takes pairs of (P, N, K) and (P, N, M) arrays, all pairs alike; got "
            f"{sorted(shapes)}"
        )
    K, M = sa[2], sb[2]
    bk, bm, bn = cfg.wgrad_block_k, min(cfg.wgrad_block_m, K), min(cfg.wgrad_block_n, M)
    # widths a block does not divide (only the interpreter takes them): one tile across
    bm, bn = (bm if K % bm == 0 else K), (bn if M % bn == 0 else M)
    if not interpret and not (pallas_width(K) and pallas_width(M)):
        raise ValueError(
            f"the Pallas weight-gradient kernel needs layer widths that are powers of two >= "
            f"16 (Triton blocks); got {K} x {M}: use KernelConfig(wgrad=False)"
        )
    R = sa[0] * sa[1]
    pad = -R % bk  # zero rows add nothing

    def rows(t):
        t = t.reshape(R, t.shape[-1]).astype(dt)
        return jnp.pad(t, ((0, pad), (0, 0))) if pad else t

    if num_sms is None:
        num_sms = wgmma._num_sms()
    return _wgrad_sum(
        tuple((rows(a), rows(b)) for a, b in pairs),
        bk,
        bm,
        bn,
        cfg.wgrad_warps,
        cfg.wgrad_stages,
        int(num_sms),
        interpret,
    )


# The backward steps whose kernel can also form a weight-gradient term from tiles it holds:
# "mul2" and "last" take a^T d with d = c e ("mul2": its ins (e, c)) or c_L w_out ("last"),
# the x-sweep's product at the output's columns; "zbar" takes h^T a with h = sin z_prev, its
# third input tile. (gradient rows over a's width, "mul2"/"last"; or over the output's, "zbar")
WGRAD_KINDS = {"mul2": "aT", "last": "aT", "zbar": "Ta", "zbar0": "Ta"}


def _wgrad_operand(kind, extra, vecs, sin):
    """The tile the weight-gradient term multiplies with a (f32): d_i = c_i e_i for "mul2",
    d_L = c_L w_out for "last", h_{i-1} for "zbar", sin z0 for "zbar0" (extra[0] is z0)."""
    if kind == "mul2":
        return extra[0].astype(jnp.float32) * extra[1].astype(jnp.float32)
    if kind == "last":
        return extra[0].astype(jnp.float32) * vecs[0]
    if kind == "zbar0":
        return sin(extra[0])
    return extra[2].astype(jnp.float32)


@functools.partial(
    jax.jit,
    static_argnames=(
        "kind",
        "out_dtype",
        "block",
        "block_n",
        "num_warps",
        "stages",
        "col_sums",
        "num_sms",
        "interpret",
    ),
)
def _mm_epilogue_wgrad(
    kind, a, w, b, ins, out_dtype, block, block_n, num_warps, stages, col_sums, num_sms, interpret
):
    P, N, K = a.shape
    M = w.shape[1]
    bm, bn = block, min(block_n, M)
    R, nt = P * N, M // bn
    chunks = R // bm
    splits, per = wgrad_splits(chunks, nt, num_sms)
    last = kind == "last"
    coord = kind in FG.COORD_KINDS  # ins[0] is (x, W0, b0): z0's tile formed in the kernel
    tn = (((0,), (0,)), ((), ()))  # a^T b: contract the point axis of both
    a2 = a.reshape(R, K)
    full = pl.no_block_spec
    args = [a2, w] + ([b.astype(jnp.float32)] if last else [])
    specs = [full, pl.BlockSpec((K, bn), lambda j, s: (0, j))]
    specs += [pl.BlockSpec((bn,), lambda j, s: (j,))] if last else []
    if coord:
        n_c = len(args)
        args += _coord_args(ins[0], R)
        specs += [full] * 3 + [pl.BlockSpec((4, bn), lambda j, s: (0, j))]
        specs.append(pl.BlockSpec((bn,), lambda j, s: (j,)))
        ins = ins[1:]
    n_ins = len(ins)
    args += [t.reshape(R, M) for t in (ins[:-1] if last else ins)]
    if last:
        args.append(ins[-1].reshape(R).astype(jnp.float32))
    specs += [full] * n_ins
    n_in = len(args)
    n_out = FG.N_OUT[kind]
    n_sums = 2 if last else int(col_sums)
    aT = WGRAD_KINDS[kind] == "aT"
    wg_shape = (K, bn) if aT else (bn, K)

    def kernel(*refs):
        # grid x (fastest) runs over the column tiles, so the programs of one split read the
        # same row tiles of a at about the same time (the second read from L2); each program
        # walks its split's row tiles, keeping its share of the weight gradient on chip
        j, s = pl.program_id(0), pl.program_id(1)
        cols = pl.ds(j * bn, bn)
        start = s * per
        n = jnp.minimum(per, chunks - start)
        w_ = refs[1][...]
        vecs = (refs[2][...][None, :],) if last else ()
        ins_refs = refs[n_in - n_ins : n_in]
        out_refs, sum_refs = refs[n_in : n_in + n_out], refs[n_in + n_out : -1]
        mufu = None if interpret else (lambda z: (_mufu("sin", z), _mufu("cos", z)))
        sin = jnp.sin if interpret else functools.partial(_mufu, "sin")

        def body(c, wg):
            r = start + c
            rows = pl.ds(r * bm, bm)
            a_ = refs[0][rows, :]
            if last:  # the (c_L, s_L) tiles and f̄, one value a point
                extra = [t[rows, cols] for t in ins_refs[:-1]] + [ins_refs[-1][rows][:, None]]
            else:
                extra = [t[rows, cols] for t in ins_refs]
            if coord:  # z0 of this tile, as the coordinate kernel forms it
                xs = tuple(t[rows] for t in refs[n_c : n_c + 3])
                extra = [coord_tile(xs, refs[n_c + 3], refs[n_c + 4], pl.ds(0, bn)), *extra]
            acc = jnp.dot(a_, w_, preferred_element_type=jnp.float32)
            outs = FG.epilogue(kind, acc, extra, mufu, vecs)
            for o_ref, o in zip(out_refs, outs):
                o_ref[rows, cols] = o.astype(o_ref.dtype)
            for o_ref, o in zip(sum_refs, (outs[0], outs[-1])[:n_sums]):
                o_ref[pl.ds(r, 1), cols] = jnp.sum(o, axis=0)[None, :]
            d = _wgrad_operand(kind, extra, vecs, sin).astype(a_.dtype)
            lhs, rhs = (a_, d) if aT else (d, a_)
            return wg + jax.lax.dot_general(lhs, rhs, tn, preferred_element_type=jnp.float32)

        refs[-1][...] = jax.lax.fori_loop(0, n, body, jnp.zeros(wg_shape, jnp.float32))

    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        kw["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=stages)
    out_shape = [jax.ShapeDtypeStruct((R, M), out_dtype)] * n_out
    out_shape += [jax.ShapeDtypeStruct((chunks, M), jnp.float32)] * n_sums
    out_specs = [full] * (n_out + n_sums)
    if aT:
        out_shape.append(jax.ShapeDtypeStruct((splits, K, M), jnp.float32))
        out_specs.append(pl.BlockSpec((None, K, bn), lambda j, s: (s, 0, j)))
    else:
        out_shape.append(jax.ShapeDtypeStruct((splits, M, K), jnp.float32))
        out_specs.append(pl.BlockSpec((None, bn, K), lambda j, s: (s, j, 0)))
    outs = pl.pallas_call(
        kernel,
        out_shape=out_shape,
        grid=(nt, splits),
        in_specs=specs,
        out_specs=out_specs,
        interpret=interpret,
        name=f"epilogue_{kind}_wgrad",
        **kw,
    )(*args)
    res = tuple(o.reshape(P, N, M) for o in outs[:n_out])
    T = N // bm  # per pose: the tiles of pose p are rows p T .. p T + T - 1
    res += tuple(o.reshape(P, T, M).sum(axis=1) for o in outs[n_out:-1])
    return res + (jnp.sum(outs[-1], axis=0),)


def mm_epilogue_wgrad(
    kind: str,
    a,
    w,
    b,
    ins,
    out_dtype,
    *,
    cfg: KernelConfig = KernelConfig(),
    interpret=None,
    num_sms=None,
):
    """`mm_epilogue` for a backward step ("mul2", "last", "zbar", "zbar0") that also returns a
    weight-gradient term summed over all points in f32, from tiles the kernel already holds:
    a^T d for "mul2" (d = e c, its ins (e, c)) and "last" (d = c_L w_out), (K, M); h^T a for
    "zbar" (h its third input tile) and "zbar0" (h = sin z0, formed from x), (M, K), after
    the step's outputs. The programs walk splits of the points (about one an SM over the
    splits and column tiles), each keeping its share of the sum on chip and writing it once;
    XLA adds the splits'. That term's operands then never go through HBM for a separate
    weight-gradient GEMM. Tiles: cfg.fuse_wgrad_block points x cfg.fuse_wgrad_block_n
    columns, K in one block."""
    if kind not in WGRAD_KINDS:
        raise ValueError(f"mm_epilogue_wgrad runs {sorted(WGRAD_KINDS)}, not {kind!r}")
    if interpret is None:
        interpret = not _on_gpu()
    P, N, K = a.shape
    M = w.shape[1]
    _check_widths(interpret, K, M, "KernelConfig(fuse_wgrad=False)")
    block, bn = cfg.fuse_wgrad_block, min(cfg.fuse_wgrad_block_n, M)
    if M % bn:  # only the interpreter takes widths a block does not divide
        bn = M
    pad, a, ins = _pad_points(kind, a, tuple(ins), block)
    if num_sms is None:
        num_sms = wgmma._num_sms()
    outs = _mm_epilogue_wgrad(
        kind,
        a,
        w,
        b,
        ins,
        out_dtype,
        block,
        bn,
        cfg.fuse_wgrad_warps,
        cfg.fuse_wgrad_stages,
        cfg.col_sums and kind in ("zbar", "zbar0"),
        int(num_sms),
        interpret,
    )
    if pad:
        n = FG.N_OUT[kind]
        outs = tuple(o[:, :N] for o in outs[:n]) + outs[n:]
    return outs


@dataclasses.dataclass(frozen=True)
class PallasGemm:
    """The sweeps' GEMM + elementwise steps of `core.fieldgrad.field_and_grad` as Pallas
    kernels (`mm_epilogue`): the accumulator stays on chip for the elementwise step. GPU (on
    the CPU, Pallas' interpreter); a frozen value, so jit's cache sees the tiles."""

    cfg: KernelConfig = KernelConfig()
    interpret: bool | None = None

    @property
    def fuse_last(self) -> bool:  # field_and_grad runs the "last" step (KernelConfig)
        return self.cfg.fuse_last

    @property
    def fuse_out(self) -> bool:  # field_and_grad runs the "out" step (KernelConfig)
        return self.cfg.fuse_out

    @property
    def fuse_wgrad(self) -> bool:  # the backward kernels return weight-gradient terms
        return self.cfg.fuse_wgrad

    @property
    def coord_recompute(self) -> bool:  # sin z0, cos z0 formed again from x where read
        return self.cfg.coord_recompute

    @property
    def coord(self):
        """field_and_grad's coordinate layer and first head layer (`coord_sincos`), or None:
        the coordinate layer in XLA."""
        if not self.cfg.fuse_coord:
            return None

        def run(x, w0, b0, w1, b1, dt, rdt):
            return coord_sincos(
                x,
                w0,
                b0,
                w1.astype(dt),
                b1,
                rdt,
                cfg=self.cfg,
                interpret=self.interpret,
                residuals=not self.cfg.coord_recompute,
            )

        return run

    @property
    def wgrad(self):
        """field_and_grad's weight-gradient sum (`wgrad_sum`), or None: XLA's GEMMs."""
        if not self.cfg.wgrad:
            return None
        return functools.partial(wgrad_sum, cfg=self.cfg, interpret=self.interpret)

    @property
    def forward(self):
        """field_and_grad's forward pass and x-sweep (`kernels.sweeps.forward_sweeps`), or
        None: a kernel a layer."""
        if not self.cfg.sweeps:
            return None

        def fwd(ws, bs, w_out, x, dt, rdt):
            if jnp.dtype(dt) != jnp.dtype(rdt):
                raise ValueError(
                    f"the sweep kernels keep their residuals in the matmul dtype; got "
                    f"matmul {jnp.dtype(dt).name}, residuals {jnp.dtype(rdt).name}"
                )
            return forward_sweeps(ws, bs, w_out, x, dt, cfg=self.cfg, interpret=self.interpret)

        return fwd

    def __call__(self, kind, a, w, b, ins, dt, rdt, sine):
        del sine  # the kernels use the GPU's hardware sine
        if self.cfg.fuse_wgrad and kind in WGRAD_KINDS:
            return mm_epilogue_wgrad(
                kind,
                a.astype(dt),
                w.astype(dt),
                b,
                ins,
                rdt,
                cfg=self.cfg,
                interpret=self.interpret,
            )
        return mm_epilogue(
            kind, a.astype(dt), w.astype(dt), b, ins, rdt, cfg=self.cfg, interpret=self.interpret
        )


__all__ = [
    "KernelConfig",
    "PallasGemm",
    "coord_sincos",
    "fold",
    "fused_forward",
    "fused_sdf",
    "mm_epilogue",
    "mm_epilogue_wgrad",
    "pallas_width",
    "wgrad_sum",
]
