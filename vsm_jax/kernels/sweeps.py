"""The train step's forward pass and x-sweep as two Pallas (Triton) kernels over all layers.

With one GEMM + epilogue kernel a layer (`fused.mm_epilogue`), every layer's input is read
back from HBM by the next kernel, and XLA makes its own passes for the coordinate layer, the
output f and the sweep's start d_L. Here a program takes a tile of points through all the
layers on chip, as the forward query kernel does, and only writes what the backward pass
keeps (`core.fieldgrad`'s residuals):

- `forward_sweep`: x -> per layer h_i = sin z_i and c_i = cos z_i (bf16), f and d_L = c_L w;
- `x_sweep`: d_L -> per layer e_{i-1} = d_i W_i^T and d_{i-1} = c_{i-1} e_{i-1}, and g = d_0 W_0^T.

Two kernels, not one: the x-sweep reads back the c_i the forward stored, which in one
program would need a barrier between the threads that store them and those that load them.
The GEMMs are bf16 with f32 accumulation in 128-column blocks (one f32 accumulator block
live at a time), the coordinate layer and g on the FMA pipes in f32, the sines the GPU's
hardware sin / cos (MUFU), as in the per-layer kernels. Opt-in (`KernelConfig.sweeps`):
measured slower than the per-layer kernels on an H100 (4.89 against 4.78 ms a step at the
paper batch, one run; docs/speed.md).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from vsm_jax.kernels.config import KernelConfig
from vsm_jax.kernels.triton_ops import coord_tile, mufu, on_gpu, pallas_width


def _blocks(n: int) -> int:
    """Column block of an n-wide layer: 128, or the whole layer where 128 does not divide it
    (only the interpreter takes such widths)."""
    return 128 if n % 128 == 0 else n


def _sincos(z, interpret):
    if interpret:
        return jnp.sin(z), jnp.cos(z)
    return mufu("sin", z), mufu("cos", z)


def _forward_kernel(*refs, n_head: int, dt, interpret: bool):
    x_refs, (w0_ref, b0_ref), rest = refs[:3], refs[3:5], refs[5:]
    w_refs = rest[0 : 2 * n_head : 2]  # head layers: (K, M) weights and their biases
    b_refs = rest[1 : 2 * n_head : 2]
    wo_ref = rest[2 * n_head]
    outs = rest[2 * n_head + 1 :]
    h_out, c_out = outs[: n_head + 1], outs[n_head + 1 : 2 * n_head + 2]
    f_ref, d_ref = outs[2 * n_head + 2 :]
    x = [r[...] for r in x_refs]

    # the coordinate layer (K = 3) in f32 on the FMA pipes: x's phase needs the precision
    C = w0_ref.shape[1]
    cb = _blocks(C)
    h = []
    for j in range(C // cb):
        cols = pl.ds(j * cb, cb)
        s, c = _sincos(coord_tile(x, w0_ref, b0_ref, cols), interpret)
        h_out[0][:, cols] = s.astype(h_out[0].dtype)
        c_out[0][:, cols] = c.astype(c_out[0].dtype)
        h.append(s.astype(dt))
    f = None
    for li in range(n_head):
        w_ref, b_ref = w_refs[li], b_refs[li]
        K, M = w_ref.shape
        kb, mb = _blocks(K), _blocks(M)
        last = li == n_head - 1
        nxt = []  # only the next layer's input blocks stay live, not the c_i
        for j in range(M // mb):
            cols = pl.ds(j * mb, mb)
            acc = b_ref[cols][None, :]
            for i, hi in enumerate(h):
                w = w_ref[pl.ds(i * kb, kb), cols]
                acc = acc + jnp.dot(hi, w, preferred_element_type=jnp.float32)
            s, c = _sincos(acc, interpret)
            s, c = s.astype(h_out[li + 1].dtype), c.astype(c_out[li + 1].dtype)
            h_out[li + 1][:, cols] = s
            c_out[li + 1][:, cols] = c
            if last:  # f = h_L w and the x-sweep's start d_L = c_L w, from the rounded h_L, c_L
                w = wo_ref[cols][None, :]
                t = jnp.sum(s.astype(jnp.float32) * w, axis=1)
                f = t if f is None else f + t
                d_ref[:, cols] = (c.astype(jnp.float32) * w).astype(d_ref.dtype)
            else:
                nxt.append(s.astype(dt))
        h = nxt
    f_ref[...] = f


def _x_sweep_kernel(*refs, n_head: int, dt):
    d_ref = refs[0]
    c_refs = refs[1 : n_head + 1]  # c_0 .. c_{L-1}
    w_refs = refs[n_head + 1 : 2 * n_head + 1]  # W_1 .. W_L, (K_i, M_i)
    w0_ref = refs[2 * n_head + 1]
    outs = refs[2 * n_head + 2 :]
    e_out, d_out, g_out = outs[:n_head], outs[n_head : 2 * n_head], outs[2 * n_head :]
    nt = (((1,), (1,)), ((), ()))  # d W^T: contract d's columns with W's
    M = d_ref.shape[1]
    mb = _blocks(M)
    d = [d_ref[:, pl.ds(j * mb, mb)].astype(dt) for j in range(M // mb)]
    for li in range(n_head - 1, -1, -1):  # e_li = d_{li+1} W_{li+1}^T, d_li = c_li e_li
        w_ref = w_refs[li]
        K, M = w_ref.shape
        kb, mb = _blocks(K), _blocks(M)
        nxt = []
        for j in range(K // kb):
            rows = pl.ds(j * kb, kb)
            acc = None
            for i, di in enumerate(d):
                w = w_ref[rows, pl.ds(i * mb, mb)]
                t = jax.lax.dot_general(di, w, nt, preferred_element_type=jnp.float32)
                acc = t if acc is None else acc + t
            e_out[li][:, rows] = acc.astype(e_out[li].dtype)
            dn = (c_refs[li][:, rows].astype(jnp.float32) * acc).astype(d_out[li].dtype)
            d_out[li][:, rows] = dn
            nxt.append(dn)
        d = [t.astype(dt) for t in nxt]
    # g = d_0 W_0^T (3 outputs) on the FMA pipes, from the stored (rounded) d_0
    C = w0_ref.shape[1]
    cb = _blocks(C)
    for k in range(3):
        g = None
        for j, dj in enumerate(nxt):
            t = jnp.sum(dj.astype(jnp.float32) * w0_ref[k, pl.ds(j * cb, cb)][None, :], axis=1)
            g = t if g is None else g + t
        g_out[k][...] = g


@functools.partial(jax.jit, static_argnames=("cfg", "dt", "interpret"))
def _sweeps(ws, bs, w_out, x, cfg, dt, interpret):
    P, N, _ = x.shape
    bm = cfg.sweep_block
    T = N // bm  # N is padded to the tile by the caller
    n_head = len(ws) - 1
    widths = [w.shape[1] for w in ws]  # C, then the head layers' outputs
    f32 = jnp.float32
    row = pl.BlockSpec((bm,), lambda g: (g,))

    def tile(width):
        return pl.BlockSpec((bm, width), lambda g: (g, 0))

    def full(shape):
        return pl.BlockSpec(shape, lambda g: (0,) * len(shape))

    def call(kernel, name, args, specs, shapes, out_specs):  # one program a tile of points
        kw = {}
        if not interpret:
            from jax.experimental.pallas import triton as plgpu  # a GPU backend's module

            kw["compiler_params"] = plgpu.CompilerParams(num_warps=cfg.sweep_warps, num_stages=1)
        return pl.pallas_call(
            kernel,
            out_shape=shapes,
            grid=(P * T,),
            in_specs=specs,
            out_specs=out_specs,
            interpret=interpret,
            name=name,
            **kw,
        )(*args)

    xr = x.reshape(P * N, 3)
    w0 = jnp.pad(ws[0], ((0, 1), (0, 0)))  # 4 rows: Triton blocks are powers of two
    args = [xr[:, 0], xr[:, 1], xr[:, 2], w0, bs[0]]
    specs = [row, row, row, full(w0.shape), full(bs[0].shape)]
    for w, b in zip(ws[1:], bs[1:]):
        args += [w.astype(dt), b.astype(f32)]
        specs.append(full(w.shape))
        if b.ndim == 2:  # one bias row per pose: tile g lies in pose g // T
            specs.append(pl.BlockSpec((None, b.shape[1]), lambda g: (g // T, 0)))
        else:
            specs.append(full(b.shape))
    args.append(w_out.astype(f32))
    specs.append(full(w_out.shape))
    shapes = [jax.ShapeDtypeStruct((P * N, m), dt) for m in widths] * 2
    shapes += [jax.ShapeDtypeStruct((P * N,), f32), jax.ShapeDtypeStruct((P * N, widths[-1]), dt)]
    out_specs = [tile(m) for m in widths] * 2 + [row, tile(widths[-1])]
    kernel = functools.partial(_forward_kernel, n_head=n_head, dt=dt, interpret=interpret)
    outs = call(kernel, "forward_sweep", args, specs, shapes, out_specs)
    hs, cs = list(outs[: n_head + 1]), list(outs[n_head + 1 : 2 * n_head + 2])
    f, d_last = outs[2 * n_head + 2 :]

    args = [d_last] + cs[:-1] + [w.astype(dt) for w in ws[1:]] + [w0]
    specs = [tile(widths[-1])] + [tile(m) for m in widths[:-1]]
    specs += [full(w.shape) for w in ws[1:]] + [full(w0.shape)]
    shapes = [jax.ShapeDtypeStruct((P * N, m), dt) for m in widths[:-1]] * 2
    shapes += [jax.ShapeDtypeStruct((P * N,), f32)] * 3
    out_specs = [tile(m) for m in widths[:-1]] * 2 + [row] * 3
    kernel = functools.partial(_x_sweep_kernel, n_head=n_head, dt=dt)
    outs = call(kernel, "x_sweep", args, specs, shapes, out_specs)
    es, ds = list(outs[:n_head]), list(outs[n_head : 2 * n_head]) + [d_last]
    g = jnp.stack(outs[2 * n_head :], axis=-1)
    rs = lambda t: t.reshape(P, N, *t.shape[1:])  # noqa: E731
    return (
        rs(f),
        rs(g),
        ([rs(t) for t in hs], [rs(t) for t in cs], [rs(t) for t in es], [rs(t) for t in ds]),
    )


def forward_sweeps(ws, bs, w_out, x, dt, *, cfg: KernelConfig = KernelConfig(), interpret=None):
    """`core.fieldgrad`'s forward pass in two kernels: f (P, N), g (P, N, 3) and the residuals
    (hs, cs, es, ds), each (P, N, width) in dt, for the folded layers ws[i] (K_i, M_i), biases
    bs[i] ((M_i,), or (P, M_1) for the first head layer), output weights w_out (M_L,) at
    normalised points x (P, N, 3). Points are padded to cfg.sweep_block (zero rows, cut off
    after)."""
    if interpret is None:
        interpret = not on_gpu()
    widths = [w.shape[1] for w in ws]
    if not interpret and not all(pallas_width(n) and n >= 128 for n in widths):
        raise ValueError(
            f"the Pallas sweep kernels need layer widths that are powers of two >= 128; got "
            f"{widths}: use KernelConfig(sweeps=False)"
        )
    P, N, _ = x.shape
    pad = -N % cfg.sweep_block
    xp = jnp.pad(x, ((0, 0), (0, pad), (0, 0))) if pad else x
    f, g, res = _sweeps(
        tuple(ws), tuple(bs), w_out, xp.astype(jnp.float32), cfg, jnp.dtype(dt), interpret
    )
    if pad:
        cut = lambda t: t[:, :N]  # noqa: E731
        f, g, res = cut(f), cut(g), tuple([cut(t) for t in r] for r in res)
    return f, g, res


__all__ = ["forward_sweeps"]
