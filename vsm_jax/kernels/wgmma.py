"""The self-model's forward pass as one warp-specialised Hopper kernel (Pallas, Mosaic GPU).

Why a second fused kernel (`fused.py` is the Triton one, 8.7e8 points/s on an H100): in
Triton the GEMMs, the sines and the weight loads of a tile run one after another, and the
registers the activations take leave room for one CTA per SM, so nothing overlaps. Here
(the FlashAttention-3 layout):

- a memory warpgroup streams the head's weights through a ring of shared-memory slots by
  TMA, 128 x 128 bf16 chunks in the order they are used, while
- two compute warpgroups, 64 points each, run the layers: the activations stay in
  registers as the wgmma A operand, the weights are the B operand in shared memory, and
  while one warpgroup waits on its tensor-core work the other takes its sines (MUFU).

The CTAs are persistent (one per SM, looping over tiles of points), so the weight stream
never drains between tiles. Same arithmetic as `fused.fused_forward`: the 3 -> C coordinate
layer in f32 on the FMA pipes, bf16 GEMMs with f32 accumulation, the hardware sine. Measured
(`tools/gpu_fused_probe.py OUT wgmma:5`, 16.8 M points of one pose, docs/speed.md): 1.53e9
points/s on an H100 against 8.65e8 for the Triton kernel in the same call, the same error.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from vsm_jax.core.fieldgrad import body_config

_BM = 64  # points per compute warpgroup (the wgmma M)
_CH = 128  # chunk width: weights stream as _CH x _CH tiles, outputs form in _CH columns
_WGS = 2  # compute warpgroups per CTA


def _plan(C: int, H: int, n_hidden: int):
    """The weight chunks in the order the kernel consumes them: per layer, per output
    column block n, per input row block k."""
    if C % _CH or H % _CH:
        raise ValueError(f"the Mosaic GPU kernel needs widths that are multiples of {_CH}")
    layers = [(C, H)] + [(H, H)] * n_hidden
    return [
        (li, k, n)
        for li, (K, N) in enumerate(layers)
        for n in range(N // _CH)
        for k in range(K // _CH)
    ]


_MAX_SLOTS = 6  # 6 x 32 KB of weights + ~25 KB of x, vectors and output: 227 KB of smem


def rows(kc: int, kh: int, n_hidden: int):
    """Row offsets in `pack`'s per-pose vectors (rows of _CH): the coordinate weights w0 (3 x
    kc rows), the biases b0 (kc), b1 (kh), the hidden layers' (kh each), w_out (kh)."""
    r_w0 = [i * kc for i in range(3)]
    r_b = [3 * kc] + [4 * kc + i * kh for i in range(n_hidden + 1)]
    return r_w0, r_b, 4 * kc + (n_hidden + 1) * kh


def default_slots(C: int, H: int, n_hidden: int) -> int | None:
    """The largest ring that divides a tile's chunks (so slots repeat from tile to tile) and
    holds an output block's K chunks at once (each block waits on all of them before it frees
    any); None where no ring fits."""
    n, need = len(_plan(C, H, n_hidden)), max(C, H) // _CH
    fits = [s for s in range(need, min(5, _MAX_SLOTS) + 1) if n % s == 0]
    return max(fits) if fits else None


def supports(params: dict) -> bool:
    """Whether the kernel covers this network: `fused.fold`'s (one coordinate layer, no
    attached part) with coordinate and head widths of 128 or 256 (wider layers hold more
    activation blocks in registers than the compute warpgroups have) and a weight ring that
    fits (`default_slots`)."""
    try:
        cfg = body_config(params)
    except NotImplementedError:
        return False
    C, H = cfg.coord_width, cfg.head_width
    if C not in (128, 256) or H not in (128, 256):
        return False
    return default_slots(C, H, cfg.head_layers - 1) is not None


def pack(folded: dict):
    """The kernel's operands from `fused.fold`'s weights: the bf16 chunks stacked in their
    order of use, and per pose the small f32 vectors as rows of _CH (one TMA box a pose)."""
    C, H = folded["w1"].shape
    hidden = folded["hidden"]
    ws = [folded["w1"]] + [w for w, _ in hidden]
    chunks = jnp.stack(
        [
            ws[li][k * _CH : (k + 1) * _CH, n * _CH : (n + 1) * _CH]
            for li, k, n in _plan(C, H, len(hidden))
        ]
    ).astype(jnp.bfloat16)
    P = folded["b1"].shape[0]
    rows = lambda v: jnp.broadcast_to(v, (P, v.shape[-1])).reshape(P, -1, _CH)  # noqa: E731
    vec = jnp.concatenate(
        [rows(folded["w0"][i]) for i in range(3)]
        + [rows(folded["b0"]), rows(folded["b1"])]
        + [rows(b) for _, b in hidden]
        + [rows(folded["w_out"])],
        axis=1,
    )
    r = vec.shape[1]
    vec = jnp.pad(vec, ((0, 0), (0, -r % 8), (0, 0)))  # TMA boxes: rows in multiples of 8
    return chunks, vec


@functools.partial(jax.jit, static_argnames=("slots", "num_sms", "pingpong"))
def wgmma_forward(
    folded: dict, x, *, slots: int | None = None, num_sms: int | None = None, pingpong: bool = False
):
    """Field f32[P, N] (metres) at x f32[P, N, 3] (metres) for `fused.fold`'s poses. GPU
    (sm_90) only: Mosaic GPU's interpreter (private in jax 0.10) covers neither the
    register A operand nor the layouts this kernel uses, so the CPU tests check its operands
    and its lowering instead.
    slots: weight chunks in flight (32 KB of shared memory each; must divide the chunks of
    a tile and hold an output block's K chunks; None: `default_slots`, 5 for the paper's
    network of 10 chunks). pingpong: alternate the two compute warpgroups by a
    barrier (FlashAttention-3's schedule: one's sines run while the other's GEMM does)
    instead of leaving the interleaving to the warp schedulers."""
    import jax.experimental.pallas as pl
    import jax.experimental.pallas.mosaic_gpu as plgpu

    P, N, _ = x.shape
    if P * N == 0:
        return jnp.zeros((P, N), jnp.float32)
    C, H = folded["w1"].shape
    n_hidden = len(folded["hidden"])
    plan = _plan(C, H, n_hidden)
    n_chunks = len(plan)
    chunks, vec = pack(folded)
    R = vec.shape[1]
    kc, kh = C // _CH, H // _CH
    r_w0, r_b, r_out = rows(kc, kh, n_hidden)
    if slots is None:
        slots = default_slots(C, H, n_hidden)
    if slots is None or n_chunks % slots or not max(kc, kh) <= slots <= _MAX_SLOTS:
        raise ValueError(
            f"slots={slots}: the weight ring must divide the {n_chunks} chunks of a tile, hold "
            f"an output block's {max(kc, kh)} K chunks and fit shared memory (<= {_MAX_SLOTS})"
        )

    tile = _WGS * _BM
    n_pad = -N % tile
    xt = jnp.pad(x, ((0, 0), (0, n_pad), (0, 0))).transpose(0, 2, 1)  # [P, 3, Np]
    xt = jnp.pad(xt, ((0, 0), (0, 5), (0, 0)))  # 8 rows: TMA boxes of whole sublanes
    Np = N + n_pad
    T = Np // tile
    total = P * T
    G = min(num_sms or _num_sms(), total)

    layout = plgpu.Layout.WGMMA
    row_l, col_l = layout.reduce(1), layout.reduce(0)
    tiling = plgpu.TilingTransform((8, 64))
    swizzle = plgpu.SwizzleTransform(128)

    def body(x_ref, vec_ref, w_ref, o_ref, x_smem, v_smem, w_smem, o_smem, bars):
        x_full, v_full, x_free, w_full, w_free, sched = bars
        wg = lax.axis_index("wg")
        sm = lax.axis_index("sm")
        n_tiles = (total - sm + G - 1) // G  # this CTA's tiles: sm, sm + G, ...

        @pl.when(wg < _WGS)
        def _compute():
            plgpu.set_max_registers(232, action="increase")
            rows = pl.ds(wg * _BM, _BM)

            def rendezvous():
                if pingpong:
                    plgpu.barrier_arrive(sched)
                    plgpu.barrier_wait(sched)

            def col(slot, r):  # a row of `vec` as a column-indexed vector, broadcast
                v = plgpu.load(v_smem.at[slot, r], (), layout=col_l)
                return lax.broadcast_in_dim(v, (_BM, _CH), [1])

            def tile_body(i, carry):
                g = sm + i * G
                p, t = g // T, g % T
                s2 = lax.rem(i, 2)
                plgpu.barrier_wait(x_full.at[s2])
                plgpu.barrier_wait(v_full.at[s2])
                xs = [
                    lax.broadcast_in_dim(
                        plgpu.load(x_smem.at[s2, d, rows], (), layout=row_l), (_BM, _CH), [0]
                    )
                    for d in range(3)
                ]
                h = []
                for k in range(kc):  # 3 -> C on the FMA pipes, in f32
                    z = col(s2, r_b[0] + k)
                    for d in range(3):
                        z = z + xs[d] * col(s2, r_w0[d] + k)
                    h.append(jnp.sin(z).astype(jnp.bfloat16))
                c = 0
                out = None
                for li in range(n_hidden + 1):
                    nk = kc if li == 0 else kh
                    new = []
                    for n in range(kh):
                        first = c

                        def mma(acc_ref, first=first, h=h, nk=nk):
                            rendezvous()  # the other warpgroup has issued its GEMM
                            for k in range(nk):
                                plgpu.barrier_wait(w_full.at[(first + k) % slots])
                                plgpu.wgmma(acc_ref, h[k], w_smem.at[(first + k) % slots])
                            rendezvous()  # ... and now takes its sines while this GEMM runs
                            return acc_ref[...]

                        acc = pl.run_scoped(mma, plgpu.ACC((_BM, _CH), jnp.float32))
                        for k in range(nk):
                            plgpu.barrier_arrive(w_free.at[(first + k) % slots])
                        c += nk
                        a = jnp.sin(acc + col(s2, r_b[li + 1] + n))
                        if li < n_hidden:
                            new.append(a.astype(jnp.bfloat16))
                        else:
                            part = jnp.sum(a * col(s2, r_out + n), axis=1)
                            out = part if out is None else out + part
                    h = new
                plgpu.barrier_arrive(x_free.at[s2])
                plgpu.wait_smem_to_gmem(0, wait_read_only=True)  # o_smem's last copy has read it
                o_smem.at[wg][...] = out
                plgpu.commit_smem()
                plgpu.copy_smem_to_gmem(o_smem.at[wg], o_ref.at[p, pl.ds(t * tile + wg * _BM, _BM)])
                return carry

            if pingpong:  # warpgroup 1 runs one rendezvous behind; both pass as many
                pl.when(wg == 1)(rendezvous)
            lax.fori_loop(0, n_tiles, tile_body, 0)
            if pingpong:
                pl.when(wg == 0)(rendezvous)
            plgpu.wait_smem_to_gmem(0)

        @pl.when(wg == _WGS)
        def _memory():
            plgpu.set_max_registers(40, action="decrease")

            def tile_body(i, carry):
                g = sm + i * G
                p, t = g // T, g % T
                s2 = lax.rem(i, 2)

                @pl.when(i >= 2)
                def _():
                    plgpu.barrier_wait(x_free.at[s2])

                plgpu.copy_gmem_to_smem(
                    x_ref.at[p, :, pl.ds(t * tile, tile)], x_smem.at[s2], x_full.at[s2]
                )
                plgpu.copy_gmem_to_smem(vec_ref.at[p], v_smem.at[s2], v_full.at[s2])
                for c in range(n_chunks):
                    slot = c % slots
                    if c >= slots:
                        plgpu.barrier_wait(w_free.at[slot])
                    else:

                        @pl.when(i >= 1)
                        def _(slot=slot):
                            plgpu.barrier_wait(w_free.at[slot])

                    plgpu.copy_gmem_to_smem(w_ref.at[c], w_smem.at[slot], w_full.at[slot])
                return carry

            lax.fori_loop(0, n_tiles, tile_body, 0)

    out = plgpu.kernel(
        body,
        out_type=jax.ShapeDtypeStruct((P, Np), jnp.float32),
        scratch_types=[
            plgpu.SMEM((2, 8, tile), jnp.float32),
            plgpu.SMEM((2, R, _CH), jnp.float32),
            plgpu.SMEM((slots, _CH, _CH), jnp.bfloat16, transforms=(tiling, swizzle)),
            plgpu.SMEM((_WGS, _BM), jnp.float32),
            (
                plgpu.Barrier(num_barriers=2),
                plgpu.Barrier(num_barriers=2),
                plgpu.Barrier(num_arrivals=_WGS, num_barriers=2),
                plgpu.Barrier(num_barriers=slots),
                plgpu.Barrier(num_arrivals=_WGS, num_barriers=slots),
                plgpu.Barrier(num_arrivals=_WGS),
            ),
        ],
        grid=(G,),
        grid_names=("sm",),
        num_threads=_WGS + 1,
        thread_name="wg",
        compiler_params=plgpu.CompilerParams(approx_math=True),
    )(xt, vec, chunks)
    return out[:, :N] + folded["b_out"][0]


def _num_sms() -> int:
    d = jax.devices()[0]
    return int(getattr(d, "core_count", 0) or 132)
