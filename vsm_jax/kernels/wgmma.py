"""The self-model's forward pass as one warp-specialised Hopper kernel (Pallas, Mosaic GPU).

Why a second fused kernel (`fused.py` is the Triton one, 8.7e8 points/s on an H100): in
Triton the GEMMs, the sines and the weight loads of a tile run one after another, and the
registers the activations take leave room for one CTA per SM, so nothing overlaps. Here
(the FlashAttention-3 layout):

- a memory warpgroup streams the head's weights through a ring of shared-memory slots by
  TMA, 128 x 128 bf16 chunks in the order they are used, while
- two compute warpgroups, 64 points each, run the layers: the activations are the wgmma A
  operand, in registers but for each hidden layer's last block, which goes to one
  shared-memory buffer (`act_split`); the weights are the B operand in shared memory. Each
  warpgroup has two accumulators (`pipeline`, `schedule`): its next block's GEMMs run on the
  tensor cores while it takes this block's sines (MUFU).

The CTAs are persistent (one per SM, looping over tiles of points), so the weight stream
never drains between tiles; they can run in clusters of two whose memory warpgroups each
load half of every weight chunk into both CTAs' shared memory (TMA multicast, `cluster=2`).
Same arithmetic as `fused.fused_forward`: the 3 -> C coordinate layer in f32 on the FMA
pipes, bf16 GEMMs with f32 accumulation, the hardware sine. Measured
(`tools/gpu_fused_probe.py OUT wgmma:xtw`, 16.8 M points of one pose, docs/speed.md): 1.75e9
points/s on an H100 with one schedule across a CTA's tiles (`default_config`: `cross_tile`
with `cross_wait`), against 1.72e9 for the per-tile schedule in the same run; in an earlier
run the per-tile schedule 1.72e9 against 1.64e9 for the one-accumulator layout with CTA
pairs, and 8.65e8 for the Triton kernel in another; the same error.

Why two accumulators: one warpgroup's GEMMs hide the other's sines only in part while one
accumulator is in flight, and 88 % of them with two (`tools/wgmma_rate.py`, docs/speed.md).
With all the activations in registers ptxas serialises the two accumulators' wgmma groups
(its C7512), which `act_split` removes. Run across tiles, the schedule also keeps the
tensor cores busy through each tile's first and last sines, once it waits for all but its
last GEMM group before the next tile's start (`cross_wait`; without it ptxas serialises
again). `WgmmaConfig` also holds the layouts measured slower, opt-in:
- `cross_tile` without `cross_wait`;
- FlashAttention-3's `pingpong`, also waiting for the GEMM (`pingpong_wait`, `pingpong_early`);
- `resident`: leading weight chunks kept in shared memory;
- `poly`: some sines as an FMA-pipe polynomial;
- `int_pack`: bf16 by integer ops;
- `chunk`: 64-wide chunks and accumulators;
- `relay`: pair releases through the memory warpgroups;
- `smem_act`: all activations in shared memory.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from vsm_jax.core.fieldgrad import body_config
from vsm_jax.core.sine import turn_sin, turn_sin_half
from vsm_jax.kernels.config import WgmmaConfig

_BM = 64  # points per compute warpgroup (the wgmma M)
_CH = 128  # chunk width: weights stream as _CH x _CH tiles, outputs form in _CH columns
_WGS = 2  # compute warpgroups per CTA


def _plan(C: int, H: int, n_hidden: int, ch: int = _CH):
    """The weight chunks (ch x ch) in the order the kernel consumes them: per layer, per
    output column block n, per input row block k."""
    if C % ch or H % ch:
        raise ValueError(f"the Mosaic GPU kernel needs widths that are multiples of {ch}")
    layers = [(C, H)] + [(H, H)] * n_hidden
    return [
        (li, k, n)
        for li, (K, N) in enumerate(layers)
        for n in range(N // ch)
        for k in range(K // ch)
    ]


_INV_2PI = 0.15915494309189535  # radians to turns, for the polynomial sine blocks

_RING = 5  # the default ring's most 32 KB slots
_SMEM = 227 * 1024  # shared memory a CTA may use on Hopper


def _per_32k(ch: int) -> int:
    """ch x ch bf16 chunks in the shared memory of one 128 x 128 chunk (32 KB)."""
    return (_CH // ch) ** 2


def rows(kc: int, kh: int, n_hidden: int):
    """Row offsets in `pack`'s per-pose vectors (rows of the chunk width): the coordinate
    weights w0 (3 x kc rows), the biases b0 (kc), b1 (kh), the hidden layers' (kh each),
    w_out (kh)."""
    r_w0 = [i * kc for i in range(3)]
    r_b = [3 * kc] + [4 * kc + i * kh for i in range(n_hidden + 1)]
    return r_w0, r_b, 4 * kc + (n_hidden + 1) * kh


def blocks(kc: int, kh: int, n_hidden: int):
    """A tile's output blocks in order: (layer, column block n, K chunks, first chunk), the
    chunks numbered as in `_plan`."""
    out, c = [], 0
    for li in range(n_hidden + 1):
        nk = kc if li == 0 else kh
        for n in range(kh):
            out.append((li, n, nk, c))
            c += nk
    return out


def schedule(kc: int, kh: int, n_hidden: int, pipeline: bool):
    """A compute warpgroup's steps for one tile: ("mma", j, k) issues block j's GEMM over its
    K chunk k (one wgmma group); ("done", j, n) waits until at most the n groups issued after
    block j's are in flight, then takes block j's sines. Without pipeline each block's GEMMs
    are followed by its sines. With it, block j accumulates in accumulator j % 2 and each
    GEMM is issued as soon as its input block has its sines and its accumulator is free, so
    the next block's (and the next layer's first) GEMMs run while this block's sines do. The
    chunks are consumed in `_plan`'s order either way (the memory warpgroup's stream)."""
    bl = blocks(kc, kh, n_hidden)
    ops = []
    if not pipeline:
        for j, (_, _, nk, _) in enumerate(bl):
            ops += [("mma", j, k) for k in range(nk)] + [("done", j, 0)]
        return ops
    done, ready, last, groups = set(), set(), {}, 0
    j = k = 0
    while len(done) < len(bl):
        while j < len(bl):
            li, _, nk, _ = bl[j]
            if not ((li == 0 or (li - 1, k) in ready) and (j < 2 or j - 2 in done)):
                break
            ops.append(("mma", j, k))
            groups += 1
            k += 1
            if k == nk:
                last[j], j, k = groups, j + 1, 0
        oldest = min(set(range(len(bl))) - done)
        if oldest not in last:  # cannot happen for the layouts `blocks` makes
            raise AssertionError("schedule: the oldest block has GEMMs not yet issued")
        ops.append(("done", oldest, groups - last[oldest]))
        done.add(oldest)
        ready.add(bl[oldest][:2])
    return ops


def ring_need(
    kc: int, kh: int, n_hidden: int, pipeline: bool, resident: int = 0, cross: bool = False
) -> int:
    """The most streamed chunks a schedule holds at once (issued, not yet freed): a ring of
    fewer slots deadlocks. cross: the schedule run across tiles (`tile_stream`)."""
    bl = blocks(kc, kh, n_hidden)
    if cross:
        steps = stream_ops(kc, kh, n_hidden, 3)
    else:
        steps = [(*o, 0) for o in schedule(kc, kh, n_hidden, pipeline)]
    held = need = 0
    for op, j, k, _ in steps:
        if op == "mma":
            held += bl[j][3] + k >= resident
            need = max(need, held)
        elif op == "done":
            held -= sum(bl[j][3] + i >= resident for i in range(bl[j][2]))
    return need


def tile_stream(kc: int, kh: int, n_hidden: int, wait: bool = False):
    """The two-accumulator schedule run across a CTA's tiles (`WgmmaConfig.cross_tile`), as
    (first, steady, last) lists of (op, j, k, d) steps, d the tile they belong to (0 this
    one, 1 the next): `first` starts tile 0 (its coordinate layer, ("coord", 0, 0, 0), and
    the GEMMs of its block 0), `steady` is the rest of a tile with the next tile's start
    moved before its last block's sines, which then wait with the next tile's block-0
    groups left in flight, so the tensor cores have that work while the coordinate layer's
    and the last block's sines run; `last` is the rest of the CTA's last tile. wait
    (`cross_wait`): the next tile's start first waits for all but one GEMM group in flight,
    ("wait", 0, 1, 0). None where the last block shares block 0's accumulator (an odd count
    of blocks)."""
    ops = schedule(kc, kh, n_hidden, True)
    nb = len(blocks(kc, kh, n_hidden))
    n0 = 0
    while ops[n0][:2] == ("mma", 0):
        n0 += 1
    head, rest = ops[:n0], ops[n0:]
    if nb % 2 or rest[-1][:2] != ("done", nb - 1):
        return None
    first = [("coord", 0, 0, 0)] + [(*o, 0) for o in head]
    _, j, n = rest[-1]
    steady = (
        [(*o, 0) for o in rest[:-1]]
        + ([("wait", 0, 1, 0)] if wait else [])
        + [("coord", 0, 0, 1)]
        + [(*o, 1) for o in head]
        + [("done", j, n + n0, 0)]
    )
    return first, steady, [(*o, 0) for o in rest]


def stream_ops(kc: int, kh: int, n_hidden: int, n_tiles: int, wait: bool = False):
    """`tile_stream`'s steps for n_tiles tiles in a row, as (op, j, k, tile)."""
    first, steady, last = tile_stream(kc, kh, n_hidden, wait)
    out = [(op, j, k, d) for op, j, k, d in first]
    for t in range(n_tiles):
        out += [(op, j, k, t + d) for op, j, k, d in (steady if t + 1 < n_tiles else last)]
    return out


def default_slots(C: int, H: int, n_hidden: int, ch: int = _CH) -> int | None:
    """The default config's ring for this network (`check_config`), or None where none fits."""
    try:
        return check_config(C, H, n_hidden, WgmmaConfig(chunk=ch))
    except ValueError:
        return None


def check_config(C: int, H: int, n_hidden: int, cfg: WgmmaConfig) -> int:
    """The ring's slots for this network under cfg, or a ValueError naming what does not fit:
    the ring must hold what the schedule keeps in flight (`ring_need`; fewer deadlock), and
    the ring, the resident chunks and the buffers must fit shared memory (`smem_bytes`).
    Without cfg.slots: the largest ring of at most 5 x 32 KB that fits, preferring one that
    divides a tile's streamed chunks (its slots are then constants); another takes its slots
    in turn across tiles (`ring_slot`)."""
    ch = cfg.chunk
    n_chunks = len(_plan(C, H, n_hidden, ch))
    kc, kh = C // ch, H // ch
    n_sine = kc + len(blocks(kc, kh, n_hidden))
    if any(b >= n_sine for b in cfg.poly):
        raise ValueError(
            f"poly={cfg.poly}: this network has {n_sine} sine blocks (0..{n_sine - 1}: the "
            f"coordinate layer's {kc}, then the head's)"
        )
    if cfg.resident >= n_chunks:
        raise ValueError(
            f"resident={cfg.resident}: a tile uses {n_chunks} weight chunks, so at most "
            f"{n_chunks - 1} can stay resident"
        )
    streamed = n_chunks - cfg.resident
    if cfg.cross_tile and tile_stream(kc, kh, n_hidden) is None:
        raise ValueError(
            "cross_tile: this network's last output block shares the first's accumulator "
            f"({len(blocks(kc, kh, n_hidden))} blocks a tile, an odd count)"
        )
    need = ring_need(kc, kh, n_hidden, cfg.pipeline, cfg.resident, cfg.cross_tile)
    what = f"resident={cfg.resident}, smem_act={cfg.smem_act}, chunk={ch}"
    if cfg.slots is None:
        fit = [
            s
            for s in range(need, _RING * _per_32k(ch) + 1)
            if smem_bytes(C, H, n_hidden, cfg, s) <= _SMEM
        ]
        if not fit:
            raise ValueError(
                f"{what}: no weight ring of the {need} slots the schedule keeps in flight fits "
                f"the {_SMEM // 1024} KB of shared memory a CTA has beside the other buffers"
            )
        even = [s for s in fit if streamed % s == 0]
        return max(even or fit)
    slots = cfg.slots
    if slots < need:
        raise ValueError(
            f"slots={slots}: the weight ring must hold the {need} streamed chunks that the "
            f"schedule keeps in flight"
        )
    used = smem_bytes(C, H, n_hidden, cfg, slots)
    if used > _SMEM:
        raise ValueError(
            f"slots={slots}, {what}: the weight ring and the buffers take {used // 1024} KB "
            f"of shared memory, more than the {_SMEM // 1024} KB a CTA has"
        )
    return slots


_REDUCTION_SCRATCH = 128 * 4 * 4  # Pallas' reserve for cross-warp reductions (CompilerParams)
_ALIGN_SLACK = 1024  # the swizzled buffers' alignment, at most


def smem_bytes(C: int, H: int, n_hidden: int, cfg: WgmmaConfig, slots: int) -> int:
    """The kernel's shared memory under cfg with a ring of `slots`, an upper bound within
    1 KB of what the lowering allocates: two buffers each of x and of the per-pose vectors,
    the ring and resident chunks, the output rows, with `smem_act` two activation buffers a
    compute warpgroup (a layer's input and output), with `act_split` one block's buffer a
    compute warpgroup, the barriers (8 bytes each) and Pallas' reduction scratch."""
    ch = cfg.chunk
    kc, kh = C // ch, H // ch
    r = rows(kc, kh, n_hidden)[2] + kh
    r += -r % 8
    act = _WGS * 2 * max(kc, kh) * _BM * ch * 2 if cfg.smem_act else 0
    act += _WGS * _BM * ch * 2 if cfg.act_split else 0
    tile = _WGS * _BM
    barriers = 8 + 2 * slots + cfg.resident + (slots if cfg.relay else 0)
    data = 2 * 8 * tile * 4 + 2 * r * ch * 4 + (slots + cfg.resident) * ch * ch * 2 + tile * 4
    return data + act + 8 * barriers + _REDUCTION_SCRATCH + _ALIGN_SLACK


def ring_slot(c: int, i, resident: int, streamed: int, slots: int):
    """The ring slot of chunk c (in `_plan`'s order, past the resident ones) in a CTA's tile
    i: the streamed chunks fill the slots in turn across tiles. A constant where the ring
    divides a tile's chunks (the pattern repeats every tile), else computed from i."""
    if streamed % slots == 0:
        return (c - resident) % slots
    return lax.rem(i * streamed + (c - resident), slots)


def ring_fill_waits(c: int, i, resident: int, streamed: int, slots: int):
    """Whether the memory warpgroup's fill of chunk c in tile i must first wait for its slot
    to be freed: every fill past the ring's first `slots` (the slots start empty). True
    where that holds in every tile, else the condition on i."""
    g0 = c - resident
    return True if g0 >= slots else i * streamed + g0 >= slots


def act_buffer(li: int) -> int:
    """The shared-memory activation buffer (`WgmmaConfig.smem_act`) that holds layer li's
    output (li = -1: the coordinate layer): the two alternate, so a layer reads one and
    writes the other."""
    return (li + 1) % 2


def split_block(li: int, n: int, kh: int) -> bool:
    """Whether layer li's output block n (li = -1: the coordinate layer) goes to the
    shared-memory buffer under `WgmmaConfig.act_split`: a hidden layer's last block."""
    return li >= 0 and n == kh - 1


def cta_count(total: int, sms: int, cluster: int) -> int:
    """The persistent CTAs for `total` tiles on `sms` SMs: one an SM, at most one a tile;
    in clusters of two an even count (a pair takes each weight chunk as one copy, so both of
    its CTAs take equally many tiles), rounded up where the tiles are fewer than the SMs so
    that one round covers them."""
    if cluster == 1:
        return min(sms, total)
    if sms < 2:
        raise ValueError(f"CTA pairs (WgmmaConfig.cluster=2) need at least 2 SMs, got {sms}")
    return max(2, min(sms // 2 * 2, total + total % 2))


def cta_tile(cta, i, ctas: int, total: int):
    """The tile a CTA takes in its round i (CTA c takes c, c + ctas, ...) and whether it stores
    it: past the last tile (the pairs' equal rounds) it recomputes the last tile unstored."""
    g = cta + i * ctas
    return jnp.minimum(g, total - 1), g < total


def cta_rounds(cta, ctas: int, total: int, cluster: int):
    """A CTA's rounds: its share of the tiles, or in clusters the same count for every CTA."""
    return (total - cta + ctas - 1) // ctas if cluster == 1 else (total + ctas - 1) // ctas


def bf16_by_bits(a):
    """float32 -> bfloat16 by integer ops alone (`WgmmaConfig.int_pack`): add half a bf16 ulp
    to the bits and keep the high 16. Sign-magnitude bits make that |a| rounded half away from
    zero, either sign: the F2FP conversion's round-to-nearest-even except at exact ties. For
    finite a (the kernel's sines)."""
    bits = lax.bitcast_convert_type(a, jnp.int32) + 0x8000
    return lax.bitcast_convert_type(
        lax.shift_right_logical(bits, 16).astype(jnp.int16), jnp.bfloat16
    )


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


def pack(folded: dict, ch: int = _CH, dtype=jnp.bfloat16):
    """The kernel's operands from `fused.fold`'s weights: the ch x ch chunks (in the GEMMs'
    operand dtype, bf16 or f16) stacked in their order of use, and per pose the small f32
    vectors as rows of ch (one TMA box a pose)."""
    C, H = folded["w1"].shape
    hidden = folded["hidden"]
    ws = [folded["w1"]] + [w for w, _ in hidden]
    chunks = jnp.stack(
        [
            ws[li][k * ch : (k + 1) * ch, n * ch : (n + 1) * ch]
            for li, k, n in _plan(C, H, len(hidden), ch)
        ]
    ).astype(dtype)
    P = folded["b1"].shape[0]
    rows = lambda v: jnp.broadcast_to(v, (P, v.shape[-1])).reshape(P, -1, ch)  # noqa: E731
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


def default_config(C: int, H: int, n_hidden: int) -> WgmmaConfig:
    """The kernel's schedule for a network when none is given: `WgmmaConfig`'s defaults with
    the schedule run across tiles and its wait (`cross_tile`, `cross_wait`) where the network
    has one (an even block count a tile) and its ring fits; 1.75e9 points/s against 1.72e9
    for the per-tile schedule in one run on an H100 (docs/speed.md)."""
    cross = WgmmaConfig(cross_tile=True, cross_wait=True)
    if tile_stream(C // cross.chunk, H // cross.chunk, n_hidden) is not None:
        try:
            check_config(C, H, n_hidden, cross)
            return cross
        except ValueError:
            pass
    return WgmmaConfig()


@functools.partial(jax.jit, static_argnames=("cfg", "num_sms"))
def wgmma_forward(folded: dict, x, *, cfg: WgmmaConfig | None = None, num_sms: int | None = None):
    """Field f32[P, N] (metres) at x f32[P, N, 3] (metres) for `fused.fold`'s poses. GPU
    (sm_90) only: Mosaic GPU's interpreter (private in jax 0.10) covers neither the
    register A operand nor the layouts this kernel uses, so the CPU tests check its operands,
    its schedule and its lowering instead.
    cfg: the schedule (`kernels.config.WgmmaConfig`; None: `default_config`, the measured
    layout: 5 weight slots for the paper's network of 10 chunks, two accumulators a
    warpgroup, each hidden layer's last block in shared memory, unpaired CTAs, one schedule
    across a CTA's tiles)."""
    import jax.experimental.pallas as pl  # Mosaic GPU: imported only where the kernel is built
    import jax.experimental.pallas.mosaic_gpu as plgpu

    P, N, _ = x.shape
    if P * N == 0:
        return jnp.zeros((P, N), jnp.float32)
    C, H = folded["w1"].shape
    n_hidden = len(folded["hidden"])
    cfg = cfg or default_config(C, H, n_hidden)
    ch = cfg.chunk
    plan = _plan(C, H, n_hidden, ch)
    n_chunks = len(plan)
    slots = check_config(C, H, n_hidden, cfg)
    res = cfg.resident
    odt = jnp.dtype(cfg.operand)
    chunks, vec = pack(folded, ch, odt)
    R = vec.shape[1]
    kc, kh = C // ch, H // ch
    r_w0, r_b, r_out = rows(kc, kh, n_hidden)
    bl = blocks(kc, kh, n_hidden)
    ops = schedule(kc, kh, n_hidden, cfg.pipeline)
    stream = tile_stream(kc, kh, n_hidden, cfg.cross_wait) if cfg.cross_tile else None
    pingpong = cfg.pingpong
    poly = frozenset(cfg.poly)
    poly_sin = turn_sin_half if cfg.poly_half else turn_sin
    relay = cfg.relay
    smem_act = cfg.smem_act
    mem_regs = 504 - 2 * cfg.regs  # the rest of the launch's 168 x 384 registers

    tile = _WGS * _BM
    n_pad = -N % tile
    xt = jnp.pad(x, ((0, 0), (0, n_pad), (0, 0))).transpose(0, 2, 1)  # [P, 3, Np]
    xt = jnp.pad(xt, ((0, 0), (0, 5), (0, 0)))  # 8 rows: TMA boxes of whole sublanes
    Np = N + n_pad
    T = Np // tile
    total = P * T
    cl = cfg.cluster
    G = cta_count(total, num_sms or _num_sms(), cl)

    layout = plgpu.Layout.WGMMA
    row_l, col_l = layout.reduce(1), layout.reduce(0)
    tiling = plgpu.TilingTransform((8, 64))
    swizzle = plgpu.SwizzleTransform(128)

    streamed = n_chunks - res

    def slot_of(c, i):  # streamed chunk c's ring slot in tile i
        return ring_slot(c, i, res, streamed, slots)

    def body(x_ref, vec_ref, w_ref, o_ref, x_smem, v_smem, w_smem, r_smem, o_smem, a_smem, bars):
        x_full, v_full, x_free, w_full, w_free, sched, done, *extra = bars
        r_full = extra.pop(0) if res else None
        pair_free = extra.pop(0) if relay else None
        wg = lax.axis_index("wg")
        sm = lax.axis_index("sm") if cl == 1 else lax.axis_index("sm") * cl + lax.axis_index("cl")
        n_tiles = cta_rounds(sm, G, total, cl)

        def tile_of(i):  # tile i of this CTA: pose, tile within the pose, whether it is stored
            g, stored = cta_tile(sm, i, G, total)
            return g // T, g % T, stored

        def load_weights(c, dst, bar):  # one copy a chunk; a pair's CTAs each load half
            kw = dict(collective_axes="cl") if cl > 1 else {}
            plgpu.copy_gmem_to_smem(w_ref.at[c], dst, bar, **kw)

        def finish():  # a pair's CTAs exit together: neither signals a CTA that has left
            if cl > 1:
                plgpu.barrier_arrive(done)
                plgpu.barrier_wait(done)

        def weights(c, i):  # chunk c's smem ref in tile i, after waiting for it if streamed
            if c < res:
                return r_smem.at[c]
            slot = slot_of(c, i)
            plgpu.barrier_wait(w_full.at[slot])
            return w_smem.at[slot]

        def free(c, i):
            if c >= res:
                plgpu.barrier_arrive(w_free.at[slot_of(c, i)])

        @pl.when(wg < _WGS)
        def _compute():
            plgpu.set_max_registers(cfg.regs, action="increase")
            rows_ = pl.ds(wg * _BM, _BM)

            def rendezvous():
                if pingpong:
                    plgpu.barrier_arrive(sched)
                    plgpu.barrier_wait(sched)

            def col(slot, r, scale=None):  # a row of `vec` as a column vector, broadcast
                v = plgpu.load(v_smem.at[slot, r], (), layout=col_l)
                if scale is not None:  # scaled once a column, before the broadcast
                    v = v * scale
                return lax.broadcast_in_dim(v, (_BM, ch), [1])

            def to_operand(a):  # the next GEMM's A operand (poly_half: already f16)
                return bf16_by_bits(a) if cfg.int_pack else a.astype(odt)

            def head_sine(s2, j, acc, bias_row=None):
                """Block j's sines of acc (+ the bias row, where acc does not hold it yet):
                the MUFU's, or the FMA pipes' polynomial in turns."""
                if kc + j in poly:
                    b = 0.0 if bias_row is None else col(s2, bias_row, _INV_2PI)
                    return poly_sin(acc * _INV_2PI + b)
                return jnp.sin(acc if bias_row is None else acc + col(s2, bias_row))

            def coord_layer(s2):
                plgpu.barrier_wait(x_full.at[s2])
                plgpu.barrier_wait(v_full.at[s2])
                xs = [
                    lax.broadcast_in_dim(
                        plgpu.load(x_smem.at[s2, d, rows_], (), layout=row_l), (_BM, ch), [0]
                    )
                    for d in range(3)
                ]
                h = []
                for k in range(kc):  # 3 -> C on the FMA pipes, in f32
                    sc = _INV_2PI if k in poly else None  # the polynomial's blocks in turns
                    z = col(s2, r_b[0] + k, sc)
                    for d in range(3):
                        z = z + xs[d] * col(s2, r_w0[d] + k, sc)
                    h.append(to_operand(poly_sin(z) if k in poly else jnp.sin(z)))
                if not smem_act:
                    return h
                for k, t in enumerate(h):
                    put(-1, k, t)
                plgpu.commit_smem()  # the warpgroup's stores, visible to its wgmma
                return [operand(0, k) for k in range(kc)]

            def put(li, n, t):  # layer li's output block n into the activation buffers
                a_smem.at[wg, act_buffer(li), n][...] = t

            def operand(li, k):  # layer li's input block k as the wgmma A operand in smem
                return a_smem.at[wg, act_buffer(li - 1), k]

            def keep(li, n, a):  # layer li's output block n as the next layer's A operand
                t = to_operand(a)
                if cfg.act_split and split_block(li, n, kh):
                    # every GEMM reading the buffer (this layer's) is done by this block's wait
                    a_smem.at[wg][...] = t
                    plgpu.commit_smem()  # visible to the next layer's wgmma
                    return a_smem.at[wg]
                if not smem_act:
                    return t
                put(li, n, t)
                plgpu.commit_smem()  # visible to the next layer's wgmma
                return operand(li + 1, n)

            def serial_tile(s2, i):  # one accumulator: each block's GEMMs, then its sines
                h = coord_layer(s2)
                out = None
                for li in range(n_hidden + 1):
                    nk = kc if li == 0 else kh
                    new = []
                    for n in range(kh):
                        first = bl[li * kh + n][3]

                        def mma(acc_ref, first=first, h=h, nk=nk):
                            rendezvous()  # the other warpgroup has issued (or finished) its GEMM
                            for k in range(nk):
                                plgpu.wgmma(acc_ref, h[k], weights(first + k, i))
                            if not cfg.pingpong_wait:
                                rendezvous()  # ... and takes its sines while this GEMM runs
                            elif cfg.pingpong_early and nk > 1:
                                plgpu.wgmma_wait(1)  # all but the last chunk's group done:
                                rendezvous()  # the other's GEMM queues behind that chunk
                            acc = acc_ref[...]  # waits for this GEMM
                            if cfg.pingpong_wait and not (cfg.pingpong_early and nk > 1):
                                rendezvous()  # the other's GEMM starts once this one is done
                            return acc

                        acc = pl.run_scoped(mma, plgpu.ACC((_BM, ch), jnp.float32))
                        for k in range(nk):
                            free(first + k, i)
                        a = head_sine(s2, li * kh + n, acc, r_b[li + 1] + n)
                        if li < n_hidden:
                            new.append(keep(li, n, a))
                        else:
                            part = jnp.sum(a * col(s2, r_out + n), axis=1)
                            out = part if out is None else out + part
                    h = new
                return out

            def run_steps(steps, accs, tiles, h):
                """The two-accumulator schedule's steps (op, j, k, d) on tile d's slot and
                index tiles[d] (d = 1: the next tile, `tile_stream`), A operands in
                h[(d, layer, block)]; returns the output rows of tile 0."""
                out = None
                for op, j, k, d in steps:
                    s2, i = tiles[d]
                    if op == "coord":
                        for kk, t in enumerate(coord_layer(s2)):
                            h[(d, -1, kk)] = t
                        continue
                    if op == "wait":  # at most k groups left in flight
                        plgpu.wgmma_wait(k)
                        continue
                    li, n, nk, first = bl[j]
                    acc = accs[j % 2]
                    if op == "mma":
                        if k == 0:  # the accumulator starts at the block's bias
                            acc[...] = col(s2, r_b[li + 1] + n)
                        plgpu.wgmma(acc, h[(d, li - 1, k)], weights(first + k, i))
                        continue
                    a = head_sine(s2, j, plgpu.wgmma_accumulator_load(acc, wait_n=k))
                    for q in range(nk):
                        free(first + q, i)
                    if li < n_hidden:
                        h[(d, li, n)] = keep(li, n, a)
                    else:
                        part = jnp.sum(a * col(s2, r_out + n), axis=1)
                        out = part if out is None else out + part
                return out

            def pipelined_tile(s2, i):  # two accumulators, `schedule`'s order
                steps = [("coord", 0, 0, 0)] + [(*o, 0) for o in ops]
                acc_t = plgpu.ACC((_BM, ch), jnp.float32)
                return pl.run_scoped(
                    lambda a0, a1: run_steps(steps, (a0, a1), {0: (s2, i)}, {}), acc_t, acc_t
                )

            def store_tile(i, out):  # tile i's output rows to HBM; its x and vectors freed
                p, t, stored = tile_of(i)
                plgpu.barrier_arrive(x_free.at[lax.rem(i, 2)])
                plgpu.wait_smem_to_gmem(0, wait_read_only=True)  # o_smem's last copy has read it
                o_smem.at[wg][...] = out
                plgpu.commit_smem()

                @pl.when(stored)
                def _():
                    plgpu.copy_smem_to_gmem(
                        o_smem.at[wg], o_ref.at[p, pl.ds(t * tile + wg * _BM, _BM)]
                    )

            def tile_body(i, carry):
                s2 = lax.rem(i, 2)
                out = (pipelined_tile if cfg.pipeline else serial_tile)(s2, i)
                store_tile(i, out)
                return carry

            def cross_tiles(acc0, acc1):  # `tile_stream`: one schedule across the tiles
                first, steady, last = stream
                accs, h = (acc0, acc1), {}
                run_steps(first, accs, {0: (0, 0)}, h)
                coord0 = tuple(h[(0, -1, k)] for k in range(kc))

                def body(i, coord):  # tile i, and the start of tile i + 1
                    h = {(0, -1, k): t for k, t in enumerate(coord)}
                    tiles = {0: (lax.rem(i, 2), i), 1: (lax.rem(i + 1, 2), i + 1)}
                    store_tile(i, run_steps(steady, accs, tiles, h))
                    return tuple(h[(1, -1, k)] for k in range(kc))

                coord = lax.fori_loop(0, n_tiles - 1, body, coord0)
                i = n_tiles - 1  # the last tile starts nothing after it
                h = {(0, -1, k): t for k, t in enumerate(coord)}
                store_tile(i, run_steps(last, accs, {0: (lax.rem(i, 2), i)}, h))

            for c in range(res):  # the resident chunks, loaded once
                plgpu.barrier_wait(r_full.at[c])
            if pingpong:  # warpgroup 1 runs one rendezvous behind; both pass as many
                pl.when(wg == 1)(rendezvous)
            if cfg.cross_tile:
                acc_t = plgpu.ACC((_BM, ch), jnp.float32)
                pl.run_scoped(cross_tiles, acc_t, acc_t)
            else:
                lax.fori_loop(0, n_tiles, tile_body, 0)
            if pingpong:
                pl.when(wg == 0)(rendezvous)
            plgpu.wait_smem_to_gmem(0)
            finish()

        @pl.when(wg == _WGS)
        def _memory():
            plgpu.set_max_registers(mem_regs, action="decrease")
            for c in range(res):
                load_weights(c, r_smem.at[c], r_full.at[c])

            def tile_body(i, carry):
                p, t, _ = tile_of(i)
                s2 = lax.rem(i, 2)

                @pl.when(i >= 2)
                def _():
                    plgpu.barrier_wait(x_free.at[s2])

                plgpu.copy_gmem_to_smem(
                    x_ref.at[p, :, pl.ds(t * tile, tile)], x_smem.at[s2], x_full.at[s2]
                )
                plgpu.copy_gmem_to_smem(vec_ref.at[p], v_smem.at[s2], v_full.at[s2])

                def wait_free(slot):  # this CTA's compute warpgroups (relay: and the peer's)
                    plgpu.barrier_wait(w_free.at[slot])
                    if relay:
                        plgpu.barrier_arrive(pair_free.at[slot])
                        plgpu.barrier_wait(pair_free.at[slot])

                for c in range(res, n_chunks):
                    slot = slot_of(c, i)
                    waits = ring_fill_waits(c, i, res, streamed, slots)
                    if waits is True:
                        wait_free(slot)
                    else:
                        pl.when(waits)(functools.partial(wait_free, slot))

                    load_weights(c, w_smem.at[slot], w_full.at[slot])
                return carry

            lax.fori_loop(0, n_tiles, tile_body, 0)
            finish()

    w_t = dict(transforms=(tiling, swizzle))
    # in pairs a slot is refilled (in both CTAs) once the compute warpgroups of both freed it:
    # on a cluster barrier, or (relay) told to the pair by the memory warpgroups
    pair_bar = ()
    if cl > 1 and not relay:
        w_free_bar = plgpu.ClusterBarrier(
            collective_axes=("cl",), num_arrivals=_WGS, num_barriers=slots
        )
    else:
        w_free_bar = plgpu.Barrier(num_arrivals=_WGS, num_barriers=slots)
    if relay:  # one arrival from each CTA's memory warpgroup
        pair_bar = (
            plgpu.ClusterBarrier(collective_axes=("cl",), num_arrivals=1, num_barriers=slots),
        )
    if cl == 1:
        done_bar = plgpu.Barrier()  # unused
        launch = dict(grid=(G,), grid_names=("sm",))
    else:
        done_bar = plgpu.ClusterBarrier(collective_axes=("cl",), num_arrivals=_WGS + 1)
        launch = dict(grid=(G // cl,), grid_names=("sm",), cluster=(cl,), cluster_names=("cl",))
    out = plgpu.kernel(
        body,
        out_type=jax.ShapeDtypeStruct((P, Np), jnp.float32),
        scratch_types=[
            plgpu.SMEM((2, 8, tile), jnp.float32),
            plgpu.SMEM((2, R, ch), jnp.float32),
            plgpu.SMEM((slots, ch, ch), odt, **w_t),
            plgpu.SMEM((res, ch, ch), odt, **w_t) if res else None,
            plgpu.SMEM((_WGS, _BM), jnp.float32),
            plgpu.SMEM((_WGS, 2, max(kc, kh), _BM, ch), odt, **w_t)
            if smem_act
            else plgpu.SMEM((_WGS, _BM, ch), odt, **w_t)
            if cfg.act_split
            else None,
            (
                plgpu.Barrier(num_barriers=2),
                plgpu.Barrier(num_barriers=2),
                plgpu.Barrier(num_arrivals=_WGS, num_barriers=2),
                plgpu.Barrier(num_barriers=slots),
                w_free_bar,
                plgpu.Barrier(num_arrivals=_WGS),
                done_bar,
            )
            + ((plgpu.Barrier(num_barriers=res),) if res else ())
            + pair_bar,
        ],
        **launch,
        num_threads=_WGS + 1,
        thread_name="wg",
        compiler_params=plgpu.CompilerParams(approx_math=True),
    )(xt, vec, chunks)
    return out[:, :N] + folded["b_out"][0]


def _num_sms() -> int:
    d = jax.devices()[0]
    return int(getattr(d, "core_count", 0) or 132)
