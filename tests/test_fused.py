"""The fused Pallas forward kernel (vsm_jax.fused), run through Pallas' interpreter on CPU:
the same field as the XLA model (`query_sdf`), for one pose or many, any point count."""

import dataclasses
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsm_jax.core.model import ModelConfig, init_params, kinematic_features, query_sdf
from vsm_jax.kernels import fused as fused
from vsm_jax.kernels.config import WgmmaConfig

# the forward kernel's layout before the two-accumulator default (one accumulator, the
# activations in registers, CTA pairs, 232 registers): most variants below are its variants
_serial = functools.partial(WgmmaConfig, pipeline=False, act_split=False, regs=232, cluster=2)


def _reference(params, x, a):
    return jax.vmap(lambda xx, aa: jax.vmap(lambda p: query_sdf(params, p, aa))(xx))(x, a)


@pytest.fixture(scope="module")
def trained():
    import vsm_jax

    return vsm_jax.load_pretrained()


def test_fused_matches_model_f32_many_poses(trained):
    rng = np.random.default_rng(0)
    # 3 poses x 150 points: not a multiple of the tile, so the padding path runs
    x = rng.uniform([-0.45, -0.45, 0.0], [0.45, 0.45, 0.84], (3, 150, 3)).astype(np.float32)
    a = rng.uniform(-1.5, 1.5, (3, 4)).astype(np.float32)
    got = fused.fused_sdf(trained, x, a, matmul_dtype="float32", interpret=True, block=64)
    assert got.shape == (3, 150)
    np.testing.assert_allclose(got, _reference(trained, x, a), atol=2e-6)  # metres


@pytest.mark.parametrize("split", [1, 2])
def test_fused_bf16_close_to_f32_and_single_pose(trained, split):
    rng = np.random.default_rng(1)
    x = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.6], (200, 3)).astype(np.float32)
    a = np.array([0.4, -0.3, 0.6, -1.0], np.float32)
    got = fused.fused_sdf(trained, x, a, interpret=True, block=64, split=split)
    ref = _reference(trained, x[None], a[None])[0]
    err = np.abs(np.asarray(got) - np.asarray(ref))
    # bf16 operands with f32 accumulation: sub-millimetre against a ~2 mm accurate model
    assert got.shape == (200,) and np.median(err) < 3e-4 and err.max() < 2e-3


def test_fused_float16_operands_closer_to_f32(trained):
    """matmul_dtype="float16" in the Triton kernel: weights and activations rounded to f16
    instead of bf16 (the same f32 accumulation) put the field several times closer to the
    f32 model's."""
    rng = np.random.default_rng(2)
    x = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.6], (200, 3)).astype(np.float32)
    a = np.array([0.4, -0.3, 0.6, -1.0], np.float32)
    ref = np.asarray(_reference(trained, x[None], a[None])[0])
    err = {
        md: np.abs(np.asarray(fused.fused_sdf(trained, x, a, matmul_dtype=md, interpret=True,
                                              block=64)) - ref)
        for md in ("bfloat16", "float16")
    }  # fmt: skip
    med = {k: float(np.median(e)) for k, e in err.items()}
    assert med["float16"] < med["bfloat16"] / 4, med
    assert err["float16"].max() < err["bfloat16"].max() / 3, err


def test_fused_other_widths_and_depths():
    cfg = ModelConfig(
        coord_width=32, kin_width=16, kin_layers=2, head_width=64, head_layers=2, kin_omega0=3.0
    )
    params = init_params(jax.random.PRNGKey(3), cfg)
    x = jax.random.uniform(jax.random.PRNGKey(4), (2, 40, 3), minval=-0.4, maxval=0.4)
    a = jnp.array([[0.1, 0.2, -0.3, 0.4], [1.0, -1.0, 0.5, 0.0]])
    got = fused.fused_sdf(params, x, a, matmul_dtype="float32", interpret=True, block=16)
    np.testing.assert_allclose(got, _reference(params, x, a), atol=2e-6)


def test_fused_bad_shapes(trained):
    with pytest.raises(ValueError, match="fused_sdf takes"):
        fused.fused_sdf(trained, np.zeros((10, 2)), np.zeros(4), interpret=True)
    with pytest.raises(ValueError, match="fused_sdf takes"):
        fused.fused_sdf(trained, np.zeros((2, 10, 3)), np.zeros((3, 4)), interpret=True)
    with pytest.raises(ValueError, match="NaN"):
        fused.fused_sdf(trained, np.zeros((10, 3)), np.array([0, np.nan, 0, 0]), interpret=True)
    with pytest.raises(ValueError, match="matmul_dtype must be"):
        fused.fused_sdf(trained, np.zeros((10, 3)), np.zeros(4), matmul_dtype="float64")


# --- the Mosaic GPU kernel (vsm_jax.fused_wgmma): no interpreter exists for its warpgroup
# primitives, so on the CPU we check its operands (the weight chunks and per-pose vectors, read
# in the kernel's documented order) against the model, and that it lowers for CUDA.


def _emulate_wgmma(
    chunks,
    vec,
    x,
    C,
    H,
    n_hidden,
    pipeline=False,
    poly=(),
    ch=128,
    smem_act=False,
    act_split=False,
    cross=False,
    cross_wait=False,
    operand=None,
    poly_half=False,
):
    """The kernel's dataflow in float64 numpy, reading the operands at the kernel's offsets
    (`wgmma.rows`, chunks in `_plan`'s order) and taking its steps in `wgmma.schedule`'s
    order, the poses one after another like a CTA's tiles: x f32[P, N, 3] -> field before
    the output bias. It fails where the schedule reads an input block before its sines,
    reuses an accumulator before its block is done or takes a block's sines before its GEMM
    groups have completed (wgmma.wait_group semantics: all but the n most recent groups).
    poly: the sine blocks taken by the float32 polynomial (`WgmmaConfig.poly`), evaluated
    here in float32 numpy like the kernel's FMA pipes. ch: the chunk and output-block width
    (`WgmmaConfig.chunk`). smem_act: the activations in the kernel's two shared-memory
    buffers (`wgmma.act_buffer`); act_split: each hidden layer's last block in the one buffer
    (`wgmma.split_block`); either way read from there, and it fails where a GEMM reads a
    block that the layer before (of the same tile) did not write, or a block is overwritten
    while a GEMM reading it is in flight. cross: the two-accumulator schedule run across the
    tiles (`wgmma.stream_ops`), accumulators and GEMM groups carried from tile to tile;
    cross_wait: with its wait before the next tile's start (`WgmmaConfig.cross_wait`).
    operand: the dtype the activations are rounded to for the next GEMM (the kernel's
    operand type; None: not rounded); poly_half: the polynomial in float16 numpy
    (`WgmmaConfig.poly_half`)."""
    from vsm_jax.core.sine import turn_sin, turn_sin_half
    from vsm_jax.kernels.wgmma import (
        _INV_2PI,
        act_buffer,
        blocks,
        rows,
        schedule,
        split_block,
        stream_ops,
    )

    def sine(z, block):
        if block not in poly:
            s = np.sin(z)
        else:
            s = (turn_sin_half if poly_half else turn_sin)((z * _INV_2PI).astype(np.float32))
        return s.astype(operand or np.float64).astype(np.float64)

    chunks, vec, x = (np.asarray(t, np.float64) for t in (chunks, vec, x))
    kc, kh = C // ch, H // ch
    r_w0, r_b, r_out = rows(kc, kh, n_hidden)
    bl = blocks(kc, kh, n_hidden)
    P = x.shape[0]
    if cross:
        steps = stream_ops(kc, kh, n_hidden, P, cross_wait)
    else:
        tile = [("coord", 0, 0)] + schedule(kc, kh, n_hidden, pipeline)
        steps = [(*o, p) for p in range(P) for o in tile]
    acc, owner, in_flight, h, bufs = [None, None], [None, None], [], {}, {}
    f = [0.0] * P

    def write(dst, t, li, a):  # (tile, layer, value) into a shared-memory buffer
        assert dst not in [r for _, r in in_flight], f"{dst} overwritten under a GEMM"
        bufs[dst] = (t, li, a)

    for op, j, k, t in steps:
        v = vec[t]
        if op == "coord":
            w0 = np.stack([np.concatenate([v[r_w0[d] + i] for i in range(kc)]) for d in range(3)])
            z0 = x[t] @ w0 + np.concatenate([v[r_b[0] + i] for i in range(kc)])
            for i in range(kc):
                h[(t, -1, i)] = a = sine(z0[:, i * ch : (i + 1) * ch], i)
                if smem_act:
                    write((act_buffer(-1), i), t, -1, a)
            continue
        if op == "wait":  # wgmma.wait_group k
            in_flight = in_flight[len(in_flight) - k :] if k else []
            continue
        li, n, nk, first = bl[j]
        s = j % 2 if pipeline or cross else 0
        bias = v[r_b[li + 1] + n]
        if op == "mma":
            if k == 0:
                assert owner[s] is None, f"accumulator {s} reused before block {owner[s]}"
                owner[s], acc[s] = (t, j), (bias if pipeline or cross else 0.0)
            assert owner[s] == (t, j)
            src = None
            if smem_act:
                src = (act_buffer(li - 1), k)
            elif act_split and split_block(li - 1, k, kh):
                src = "S"
            if src is None:
                a_in = h[(t, li - 1, k)]  # KeyError: no input yet
            else:
                wt, wl, a_in = bufs[src]
                assert (wt, wl) == (t, li - 1), f"block {j} of tile {t} reads {wl} of {wt}"
            acc[s] = acc[s] + a_in @ chunks[first + k]
            in_flight.append(((t, j), src))
            continue
        in_flight = in_flight[len(in_flight) - k :] if k else []
        assert (t, j) not in [g for g, _ in in_flight], f"block {j}'s sines before its GEMMs"
        a = sine(acc[s] + (0.0 if pipeline or cross else bias), kc + j)
        owner[s] = None
        if li < n_hidden:
            h[(t, li, n)] = a
            if smem_act:
                write((act_buffer(li), n), t, li, a)
            elif act_split and split_block(li, n, kh):
                write("S", t, li, a)
        else:
            f[t] = f[t] + a @ v[r_out + n]
    return np.stack(f)


def _wgmma_operands(params, seed):
    """Two poses x 300 points in the scene, their folded weights and the kernel's operands."""
    from vsm_jax.kernels import wgmma as W

    rng = np.random.default_rng(seed)
    x = rng.uniform([-0.45, -0.45, 0.0], [0.45, 0.45, 0.84], (2, 300, 3)).astype(np.float32)
    a = rng.uniform(-1.5, 1.5, (2, 4)).astype(np.float32)
    folded = fused.fold(params, jnp.asarray(a), "float32")
    chunks, vec = W.pack(folded)
    C, H = folded["w1"].shape
    return x, a, folded, chunks, vec, C, H, len(folded["hidden"])


def test_wgmma_operands_reproduce_the_model(trained):
    x, a, folded, chunks, vec, C, H, n_hidden = _wgmma_operands(trained, 5)
    assert chunks.shape == (2 + 4 * n_hidden, 128, 128) and vec.shape[1] % 8 == 0
    got = _emulate_wgmma(chunks, vec, x, C, H, n_hidden) + float(folded["b_out"][0])
    # bf16 weight chunks (the kernel's operands) against the f32 model: sub-millimetre
    err = np.abs(got - np.asarray(_reference(trained, x, a)))
    assert np.median(err) < 3e-4 and err.max() < 3e-3, (np.median(err), err.max())


def test_wgmma_pipelined_schedule_computes_the_serial_field(trained):
    """The two-accumulator schedule (`WgmmaConfig.pipeline`) takes the same sums in another
    order: the emulation of both agrees to float64 rounding, for the paper's network and
    for narrower and deeper ones; and the ring it needs is what `ring_need` says."""
    from vsm_jax.kernels import wgmma as W

    rng = np.random.default_rng(7)
    x = rng.uniform([-0.45, -0.45, 0.0], [0.45, 0.45, 0.84], (2, 64, 3)).astype(np.float32)
    a = rng.uniform(-1.5, 1.5, (2, 4)).astype(np.float32)
    nets = [
        trained,
        init_params(jax.random.PRNGKey(1), ModelConfig(head_width=128, head_layers=4)),
        init_params(jax.random.PRNGKey(2), ModelConfig(coord_width=256, head_layers=2)),
    ]
    for params in nets:
        folded = fused.fold(params, jnp.asarray(a), "float32")
        chunks, vec = W.pack(folded)
        C, H = folded["w1"].shape
        nh = len(folded["hidden"])
        serial = _emulate_wgmma(chunks, vec, x, C, H, nh, pipeline=False)
        piped = _emulate_wgmma(chunks, vec, x, C, H, nh, pipeline=True)
        np.testing.assert_allclose(piped, serial, rtol=1e-12, atol=1e-12)
        for pipeline in (False, True):  # through the shared-memory buffers, odd depths too
            for layout in ({"smem_act": True}, {"act_split": True}):
                got = _emulate_wgmma(chunks, vec, x, C, H, nh, pipeline, **layout)
                np.testing.assert_allclose(got, serial, rtol=1e-12, atol=1e-12)
        # the two-accumulator schedule across the tiles (`cross_tile`), where it exists: the
        # next tile's start under this one's last block, in registers or split
        if W.tile_stream(C // 128, H // 128, nh) is not None:
            for split, wait in ((False, False), (True, False), (True, True)):
                kw = dict(act_split=split, cross=True, cross_wait=wait)
                got = _emulate_wgmma(chunks, vec, x, C, H, nh, True, **kw)
                np.testing.assert_allclose(got, serial, rtol=1e-12, atol=1e-12)
        # both consume the chunks in the order the memory warpgroup streams them
        bl = W.blocks(C // 128, H // 128, nh)
        for pipeline in (False, True):
            ops = W.schedule(C // 128, H // 128, nh, pipeline)
            order = [bl[j][3] + k for op, j, k in ops if op == "mma"]
            assert order == list(range(len(chunks)))
    # the paper's network: one block's 2 chunks at a time serially, 4 with two accumulators,
    # across tiles too (the last block's 2 and the next tile's first: 3)
    assert W.ring_need(1, 2, 2, False) == 2 and W.ring_need(1, 2, 2, True) == 4
    assert W.ring_need(1, 2, 2, True, resident=2) == 4
    assert W.ring_need(1, 2, 2, True, cross=True) == 4
    # an odd count of blocks a tile: the last shares block 0's accumulator, no cross-tile
    # schedule (a network of 128 columns and 3 layers: 3 blocks)
    assert W.tile_stream(1, 1, 2) is None
    with pytest.raises(ValueError, match="odd count"):
        W.check_config(128, 128, 2, WgmmaConfig(cross_tile=True))


def test_wgmma_emulation_catches_broken_schedules(trained, monkeypatch):
    """The emulation's checks fail on schedules that break the kernel's invariants: the next
    tile's start moved before the accumulator it takes is free, or the split layout's buffer
    rewritten under the GEMMs still reading it (a hidden layer's first block split off)."""
    from vsm_jax.kernels import wgmma as W

    x, a, folded, chunks, vec, C, H, nh = _wgmma_operands(trained, 3)
    first, steady, last = W.tile_stream(1, 2, nh)
    i = steady.index(("coord", 0, 0, 1))
    early = steady[: i - 1] + steady[i : i + 2] + [steady[i - 1]] + steady[i + 2 :]
    monkeypatch.setattr(W, "tile_stream", lambda *_: (first, early, last))
    with pytest.raises(AssertionError, match="accumulator 0 reused"):
        _emulate_wgmma(chunks, vec, x, C, H, nh, True, cross=True)
    monkeypatch.undo()
    monkeypatch.setattr(W, "split_block", lambda li, n, kh: li >= 0 and n == 0)
    with pytest.raises(AssertionError, match="overwritten under a GEMM"):
        _emulate_wgmma(chunks, vec, x, C, H, nh, True, act_split=True)


def test_wgmma_64_wide_chunks_compute_the_same_field(trained):
    """`WgmmaConfig.chunk=64`: the same layers cut into 64 x 64 weight chunks and 64-column
    output blocks, read back from `pack` at `rows`' offsets, give the 128-wide kernel's field in
    both schedules (the same sums in another order); the ring holds 4x the chunks of a
    quarter the size, and each schedule still consumes them in the streamed order."""
    from vsm_jax.kernels import wgmma as W

    x, a, folded, chunks, vec, C, H, nh = _wgmma_operands(trained, 11)
    c64, v64 = W.pack(folded, 64)
    assert c64.shape == (4 * len(chunks), 64, 64) and v64.shape[2] == 64
    # each 128 x 128 chunk is its four 64 x 64 ones
    assert np.array_equal(np.asarray(c64[0]), np.asarray(chunks[0][:64, :64]))
    wide = _emulate_wgmma(chunks, vec, x, C, H, nh)
    for pipeline in (False, True):
        for smem_act in (False, True):
            got = _emulate_wgmma(c64, v64, x, C, H, nh, pipeline, ch=64, smem_act=smem_act)
            np.testing.assert_allclose(got, wide, rtol=1e-10, atol=1e-10)
        if not pipeline:  # the 128-wide blocks through the shared-memory buffers
            got = _emulate_wgmma(chunks, vec, x, C, H, nh, smem_act=True)
            np.testing.assert_allclose(got, wide, rtol=1e-10, atol=1e-10)
        bl = W.blocks(C // 64, H // 64, nh)
        ops = W.schedule(C // 64, H // 64, nh, pipeline)
        assert [bl[j][3] + k for op, j, k in ops if op == "mma"] == list(range(len(c64)))
    assert W.check_config(C, H, nh, _serial(chunk=64)) == 20  # 20 x 8 KB = 5 x 32 KB
    assert W.ring_need(2, 4, 2, True) == 8
    # beside the activation buffers (128 KB): 8 slots of 8 KB, or 2 of 32 KB serially; the
    # two-accumulator schedule at 128 columns needs 4 of 32 KB, which do not fit
    for cfg, slots in (
        (_serial(chunk=64, pipeline=True, smem_act=True), 8),
        (_serial(smem_act=True), 2),
    ):
        assert W.check_config(C, H, nh, cfg) == slots
    for cfg in (
        _serial(pipeline=True, smem_act=True),
        _serial(chunk=64, smem_act=True, slots=10),
    ):
        with pytest.raises(ValueError, match="shared memory|weight ring"):
            W.check_config(C, H, nh, cfg)
    with pytest.raises(ValueError, match="chunk must be 64 or 128"):
        _serial(chunk=32)


def test_turn_sin_against_numpy_sine():
    """The FMA-pipe sine of the Mosaic kernel's `poly` blocks, evaluated in float32 as the
    kernel does, against float64 sin(2 pi t) over the phases the layers reach (|z| up to
    ~300 rad at omega0 = 30)."""
    from vsm_jax.core.sine import turn_sin

    t = np.linspace(-50.0, 50.0, 1_000_001, dtype=np.float32)
    got = turn_sin(t)
    assert got.dtype == np.float32
    err = np.abs(got.astype(np.float64) - np.sin(2 * np.pi * t.astype(np.float64)))
    assert err.max() < 2.6e-4, err.max()
    # the reduction hits every half-turn boundary without a jump
    edges = np.arange(-20, 21, dtype=np.float32) * np.float32(0.5)
    for d in (0.0, 1e-6, -1e-6):
        e = edges + np.float32(d)
        assert np.abs(turn_sin(e) - np.sin(2 * np.pi * e.astype(np.float64))).max() < 2.6e-4


def test_bf16_by_bits_rounds_like_the_conversion():
    """The integer bf16 packing (`WgmmaConfig.int_pack`) against XLA's round-to-nearest-even
    conversion: the same bf16 everywhere but at exact ties, where it is one ulp away from zero."""
    from vsm_jax.kernels.wgmma import bf16_by_bits

    rng = np.random.default_rng(3)
    a = np.concatenate(
        [rng.uniform(-1, 1, 200_000), rng.normal(0, 30, 100_000), [0.0, -0.0, 1.0, -1.0]]
    ).astype(np.float32)
    # exact ties: bf16 values plus half their ulp
    ties = (rng.integers(-(2**15), 2**15, 1000).astype(np.int32) << 16) | 0x8000
    ties = ties[np.isfinite(ties.view(np.float32))].view(np.float32)
    x = np.concatenate([a, ties])
    got = np.asarray(jax.jit(bf16_by_bits)(jnp.asarray(x))).astype(np.float32)
    want = np.asarray(jnp.asarray(x).astype(jnp.bfloat16)).astype(np.float32)
    tie = (x.view(np.int32) & 0xFFFF) == 0x8000
    assert tie.sum() >= 900
    np.testing.assert_array_equal(got[~tie], want[~tie])
    # at ties: away from zero in magnitude, one bf16 ulp (2**16 in the f32 bits) at most
    step = (np.abs(got[tie]).view(np.int32) - np.abs(want[tie]).view(np.int32)) >> 16
    assert set(np.unique(step)) <= {0, 1}


def test_cta_schedule_stores_every_tile_once():
    """The persistent CTAs' tiles (`wgmma.cta_count`, `cta_rounds`, `cta_tile`): every tile is
    stored by exactly one CTA; in clusters of two the CTA count is even and every CTA takes
    the same number of rounds (a pair's weight copies are shared), and where the tiles are
    no more than the SMs one round covers them."""
    from vsm_jax.kernels import wgmma as W

    for total in (1, 2, 3, 64, 65, 131, 132, 133, 1000):
        for sms in (2, 131, 132):
            for cluster in (1, 2):
                G = W.cta_count(total, sms, cluster)
                rounds = [W.cta_rounds(c, G, total, cluster) for c in range(G)]
                stored = []
                for c in range(G):
                    for i in range(rounds[c]):
                        g, keep = W.cta_tile(c, i, G, total)
                        assert 0 <= int(g) < total
                        if bool(keep):
                            stored.append(int(g))
                assert sorted(stored) == list(range(total)), (total, sms, cluster)
                assert G <= sms
                if cluster == 2:
                    assert G % 2 == 0 and len(set(rounds)) == 1
                if total <= sms // 2 * 2:
                    assert max(rounds) == 1, (total, sms, cluster, G)
    with pytest.raises(ValueError, match="at least 2 SMs"):
        W.cta_count(10, 1, 2)


def test_wgmma_ring_slots_fill_and_free_in_turn():
    """`ring_slot`: over a CTA's tiles every slot is filled and freed in turn, so the k-th
    wait on a slot's barrier is the k-th fill, whether or not the ring divides a tile's
    chunks; the memory warpgroup's first `slots` fills find the slots empty."""
    from vsm_jax.kernels import wgmma as W

    cases = ((10, 0, 5), (10, 0, 6), (10, 0, 3), (10, 2, 4), (40, 0, 8), (10, 8, 4), (10, 7, 5))
    for n_chunks, res, slots in cases:  # the last two: a ring longer than a tile's stream
        streamed = n_chunks - res
        seq = [
            int(W.ring_slot(c, i, res, streamed, slots))
            for i in range(7)
            for c in range(res, n_chunks)
        ]
        # the streamed chunks, in order, take the slots round robin: no slot is refilled
        # before the slots-1 others, so a fill never overwrites a chunk still in use by a
        # ring of at least `ring_need` slots
        assert seq == [g % slots for g in range(len(seq))], (n_chunks, res, slots)
        # the fills that wait for a release are those of a slot filled before (a simulation
        # of the ring, against the kernel's condition)
        filled = set()
        for g, (i, c) in enumerate((i, c) for i in range(7) for c in range(res, n_chunks)):
            waits = W.ring_fill_waits(c, i, res, streamed, slots)
            assert bool(waits) == (seq[g] in filled), (n_chunks, res, slots, i, c)
            filled.add(seq[g])
    # a constant where the pattern repeats every tile
    assert isinstance(W.ring_slot(3, jnp.int32(5), 0, 10, 5), int)


def test_wgmma_poly_blocks_keep_the_field(trained):
    """Sine blocks moved to the float32 polynomial (`WgmmaConfig.poly`) keep the kernel's
    field within the bf16 kernel's own error of the f32 model, in both schedules."""
    from vsm_jax.kernels import wgmma as W

    x, a, folded, chunks, vec, C, H, nh = _wgmma_operands(trained, 9)
    ref = np.asarray(_reference(trained, x, a))
    mufu = _emulate_wgmma(chunks, vec, x, C, H, nh)
    for pipeline, poly in ((False, (0, 2, 4)), (True, tuple(range(7)))):
        got = _emulate_wgmma(chunks, vec, x, C, H, nh, pipeline, poly)
        err = np.abs(got + float(folded["b_out"][0]) - ref)
        assert np.median(err) < 3e-4 and err.max() < 3e-3, (poly, np.median(err), err.max())
        # the polynomial's own share: a tenth of a millimetre (a tenfold worse sine fails)
        d = np.abs(got - mufu)
        assert np.median(d) < 1e-4 and d.max() < 4e-4, (poly, np.median(d), d.max())
    with pytest.raises(ValueError, match="sine blocks"):
        W.check_config(C, H, nh, _serial(poly=(7,)))
    with pytest.raises(ValueError, match="poly"):
        _serial(poly=[1])


def test_wgmma_float16_operands_are_closer_to_the_model(trained):
    """float16 operands (`WgmmaConfig.operand`): weight chunks and activations rounded to f16
    instead of bf16 bring the kernel's field several times closer to the f32 model (3 more
    mantissa bits; the values fit f16's range); the f16-pair polynomial (`poly_half`) on
    every sine block keeps it within the bf16 kernel's error."""
    import ml_dtypes

    from vsm_jax.kernels import wgmma as W

    x, a, folded, _, vec, C, H, nh = _wgmma_operands(trained, 11)
    ref = np.asarray(_reference(trained, x, a)) - float(folded["b_out"][0])
    errs = {}
    for name, dt in (("bf16", ml_dtypes.bfloat16), ("f16", np.float16)):
        chunks, _ = W.pack(folded, dtype=dt)
        assert chunks.dtype == dt
        got = _emulate_wgmma(chunks, vec, x, C, H, nh, True, cross=True, operand=dt)
        errs[name] = np.abs(got - ref)
    chunks, _ = W.pack(folded, dtype=np.float16)
    every = tuple(range(C // 128 + 3 * H // 128))
    got = _emulate_wgmma(chunks, vec, x, C, H, nh, True, every, cross=True, operand=np.float16,
                         poly_half=True)  # fmt: skip
    errs["f16-poly-half"] = np.abs(got - ref)
    med = {k: float(np.median(e)) for k, e in errs.items()}
    top = {k: float(e.max()) for k, e in errs.items()}
    assert med["bf16"] < 3e-4 and top["bf16"] < 3e-3, (med, top)  # sub-millimetre (metres)
    assert med["f16"] < med["bf16"] / 4 and top["f16"] < top["bf16"] / 3, (med, top)
    assert med["f16-poly-half"] < med["bf16"] and top["f16-poly-half"] < top["bf16"], (med, top)
    with pytest.raises(ValueError, match="poly_half needs operand"):
        WgmmaConfig(poly_half=True)
    with pytest.raises(ValueError, match="operand must be"):
        WgmmaConfig(operand="float32")
    with pytest.raises(ValueError, match="int_pack"):
        WgmmaConfig(operand="float16", int_pack=True)


def test_turn_sin_half_against_the_sine():
    """The f16-pair polynomial: within 4e-3 of sin(2 pi t) over many turns, a median of
    4e-4 (f32's polynomial: 2.6e-4), in float16."""
    from vsm_jax.core.sine import turn_sin_half

    t = np.linspace(-40, 40, 400_001).astype(np.float32)
    got = turn_sin_half(t)
    assert got.dtype == np.float16
    err = np.abs(got.astype(np.float64) - np.sin(2 * np.pi * t.astype(np.float64)))
    assert err.max() < 4e-3 and np.median(err) < 4e-4, (err.max(), np.median(err))


def _lowered_mlir(f, *args):
    """The last Mosaic GPU module of jitted f exported for CUDA at args, as the lowering
    hands it to its serialiser."""
    from jax import export
    from jax.experimental.mosaic.gpu import core as MC

    texts, orig = [], MC._run_serde_pass

    def grab(module, **kw):
        texts.append(module.operation.get_asm(enable_debug_info=False))
        return orig(module, **kw)

    MC._run_serde_pass = grab
    try:
        export.export(f, platforms=["cuda"])(*args)
    finally:
        MC._run_serde_pass = orig
    assert texts, "the kernel's module was not captured"
    return texts[-1]


def _kernel_mlir(cfg, folded):
    """The forward kernel's MLIR for cfg."""
    from vsm_jax.kernels import wgmma as W

    f = jax.jit(lambda fo, x: W.wgmma_forward(fo, x, cfg=cfg, num_sms=132))
    return _lowered_mlir(f, folded, jax.ShapeDtypeStruct((3, 1001, 3), jnp.float32))


@pytest.mark.parametrize(
    "cfg",
    [
        _serial(pipeline=True),
        _serial(resident=2),
        _serial(pipeline=True, resident=2, regs=240),
        _serial(pipeline=True, poly=(2, 4, 6)),
        _serial(poly=(0, 3), int_pack=True),
        _serial(cluster=1),
        _serial(cluster=1, pipeline=True, resident=2),
        _serial(chunk=64),
        _serial(chunk=64, pipeline=True, poly=(1, 5)),
        _serial(relay=True, pipeline=True),
        _serial(chunk=64, pipeline=True, smem_act=True),
        _serial(smem_act=True),
        WgmmaConfig(),
        WgmmaConfig(cluster=2),
        _serial(act_split=True),
        WgmmaConfig(cross_tile=True),
        WgmmaConfig(cross_tile=True, act_split=False, cluster=2),
        WgmmaConfig(cross_tile=True, cross_wait=True),
        WgmmaConfig(operand="float16"),
        WgmmaConfig(
            cross_tile=True, cross_wait=True, operand="float16", poly=(0, 3), poly_half=True
        ),  # fmt: skip
    ],
    ids=[
        "pipeline",
        "resident2",
        "pipeline-resident2-regs240",
        "pipeline-poly",
        "poly-intpack",
        "unpaired",
        "unpaired-pipeline-resident2",
        "chunk64",
        "chunk64-pipeline-poly",
        "relay-pipeline",
        "chunk64-pipeline-smem-activations",
        "smem-activations",
        "default",
        "default-pairs",
        "serial-split",
        "cross-tile",
        "cross-tile-registers-pairs",
        "cross-tile-wait",
        "float16",
        "cross-tile-wait-float16-poly-half",
    ],
)
def test_wgmma_variants_lower_in_schedule_order(trained, cfg):
    """Each schedule variant lowers for CUDA, and its compute warpgroups commit wgmma groups
    and wait on them in exactly `schedule`'s order (one group a K chunk, wait_group n where
    the schedule takes a block's sines)."""
    import re

    from vsm_jax.kernels import wgmma as W

    folded = fused.fold(trained, jnp.zeros((3, 4), jnp.float32))
    text = _kernel_mlir(cfg, folded)
    got = [
        "C" if m.group(1) == "commit" else f"W{m.group(2)}"
        for m in re.finditer(r"nvvm\.wgmma\.(commit|wait)\.group\.sync\.aligned(?: (\d+))?", text)
    ]
    ch = cfg.chunk
    kc, kh = 128 // ch, 256 // ch
    if cfg.cross_tile:  # tile 0's start, the loop's tile, the last tile: each traced once
        stream = W.tile_stream(kc, kh, 2, cfg.cross_wait)
        steps = [o[:3] for part in stream for o in part if o[0] != "coord"]
    else:
        steps = W.schedule(kc, kh, 2, cfg.pipeline)
    want = ["C" if op == "mma" else f"W{n}" for op, _, n in steps]
    assert got == want
    copies = 2 if cfg.cross_tile else 1  # the tile's code, traced in the loop and after it
    # the MUFU takes the sines of the blocks not given to the polynomial: ch / 2 values a
    # thread a 64 x ch block, per compute warpgroup's code path; the polynomial's range
    # reduction reaches the module unfolded (t + 1.5 * 2**23, then minus it)
    n_sine = kc + 3 * kh
    assert text.count("sin.approx.f32") == copies * ch // 2 * (n_sine - len(cfg.poly))
    assert text.count("arith.constant 0x4B400000 : f32") == copies * 2 * len(cfg.poly)
    # radians to turns: the coordinate block's bias and three weight columns; a head block's
    # accumulator, and its bias where the accumulator does not start at it (serially)
    coord = sum(b < kc for b in cfg.poly)
    head = len(cfg.poly) - coord
    n_scale = text.count("arith.constant 0.159154937 : f32")
    assert n_scale == copies * (4 * coord + (1 if cfg.pipeline else 2) * head)
    # bf16 activations by the F2FP conversion, or by integer ops alone
    assert ("arith.truncf" in text) != cfg.int_pack
    # in clusters of two every weight chunk is one multicast copy, and the pair's CTAs free
    # slots and exit through barriers of both
    n_chunks = (2 + 4 * 2) * (128 // ch) ** 2
    assert text.count("multicast") == (n_chunks if cfg.cluster == 2 else 0)
    assert ("gpu.cluster_block_id" in text) == (cfg.cluster == 2)
    if cfg.cluster == 2:  # a slot waits for 2 warpgroups x 2 CTAs; the exit for 3 x 2
        inits = re.findall(r"nvvm\.mbarrier\.init %\d+, %c(\d+)_i32", text)
        slots = W.check_config(128, 256, 2, cfg)
        if cfg.relay:  # slots freed in the CTA (2 warpgroups), relayed: 1 memory wg x 2 CTAs
            assert inits.count("2") == slots and "4" not in inits and inits.count("6") == 1
        else:
            assert inits.count("4") == slots and inits.count("6") == 1
    # the A operand: registers ({...} after the accumulator's), or a shared-memory descriptor
    mmas = re.findall(r"wgmma\.mma_async\.sync\.aligned\.m64n(\d+)k16[^}]*\}, (\{?)", text)
    assert len(mmas) == copies * n_chunks * ch // 16  # one instruction a K step of 16
    assert {n for n, _ in mmas} == {str(ch)}
    # the operand type, bf16 or f16, in every GEMM; the f16-pair polynomial's arithmetic
    short = {"bfloat16": "bf16", "float16": "f16"}[cfg.operand]
    assert text.count(f"m64n{ch}k16.f32.{short}.{short}") == len(mmas)
    assert ("vector<2xf16>" in " ".join(re.findall(r"arith\.mulf [^\n]*", text))) == cfg.poly_half
    # in shared memory: every A operand (smem_act), or the hidden layers' last K chunk of
    # each output block (act_split: 2 layers x kh blocks x one chunk of ch / 16 steps)
    from_smem = sum(a == "" for _, a in mmas)
    if cfg.smem_act:
        assert from_smem == len(mmas)
    else:
        assert from_smem == (copies * 2 * kh * ch // 16 if cfg.act_split else 0)
    # smem_act: each stored activation block is committed (a proxy fence) before a GEMM
    # reads it: the coordinate layer's, then each hidden layer's output blocks; act_split:
    # each hidden layer's last block; the tile's output rows take one fence in every layout
    fences = 1 + (1 + 2 * kh if cfg.smem_act else 0) + (2 if cfg.act_split else 0)
    assert text.count("nvvm.fence.proxy") == copies * fences
    # relay: the memory warpgroup also waits for the pair's release before each fill
    if cfg.relay:
        plain = _kernel_mlir(dataclasses.replace(cfg, relay=False), folded)
        waits = "nvvm.mbarrier.try_wait"
        assert text.count(waits) == plain.count(waits) + n_chunks
    regs = re.findall(r"nvvm\.setmaxregister (increase|decrease) (\d+)", text)
    assert regs == [("increase", str(cfg.regs)), ("decrease", str(504 - 2 * cfg.regs))]


def test_wgmma_shared_memory_bound_and_default_rings(trained):
    """`smem_bytes`, which `check_config` holds to the 227 KB a CTA has, bounds what the
    lowering allocates (its `dynamic_shared_memory_size`) from above, within 1 KB; the
    default ring is the largest that fits, a divisor of the streamed chunks where one fits."""
    import re

    from vsm_jax.kernels import wgmma as W

    folded = fused.fold(trained, jnp.zeros((3, 4), jnp.float32))
    for cfg in (
        WgmmaConfig(),
        _serial(),
        _serial(smem_act=True),
        _serial(chunk=64, pipeline=True, smem_act=True),
        _serial(relay=True, resident=2),
        _serial(chunk=64, slots=25),
    ):
        text = _kernel_mlir(cfg, folded)
        got = int(re.search(r"dynamic_shared_memory_size %c(\d+)_i32", text).group(1))
        bound = W.smem_bytes(128, 256, 2, cfg, W.check_config(128, 256, 2, cfg))
        assert got <= bound <= got + 1024, (cfg, got, bound)
    # 9 streamed chunks: no ring of 4-5 divides them, so the largest that fits, 5
    assert W.check_config(128, 256, 2, _serial(pipeline=True, resident=1)) == 5
    assert W.check_config(128, 256, 2, _serial(resident=2)) == 4  # 8 streamed: 4 divides


def test_wgmma_pingpong_rendezvous_order(trained):
    """The ping-pong's second rendezvous (an arrive and a wait on the schedule barrier) comes
    between a block's last wgmma commit and its wait on the GEMM (`pingpong`), or after that
    wait (`pingpong_wait`), in each of the tile's 6 output blocks."""
    import re

    folded = fused.fold(trained, jnp.zeros((3, 4), jnp.float32))
    pat = (
        r"nvvm\.wgmma\.commit|nvvm\.wgmma\.wait\.group|nvvm\.mbarrier\.try_wait\.parity"
        r"|mbarrier\.arrive\.release"
    )
    code = {"nvvm.wgmma.commit": "C", "nvvm.wgmma.wait.group": "W"}
    code.update({"nvvm.mbarrier.try_wait.parity": "T", "mbarrier.arrive.release": "A"})
    for wait in (False, True):
        text = _kernel_mlir(_serial(pingpong=True, pingpong_wait=wait), folded)
        seq = "".join(code[m.group(0)] for m in re.finditer(pat, text))
        assert seq.count("CATW") == (0 if wait else 6), seq
        assert seq.count("CWAT") == (6 if wait else 0), seq
    # pingpong_early: in the 4 blocks of two K chunks the hand-over follows a wait for all
    # but the last chunk's group (wait_group 1), and the wait for the whole GEMM follows it;
    # the 2 one-chunk blocks hand over after their whole GEMM as before
    text = _kernel_mlir(_serial(pingpong=True, pingpong_wait=True, pingpong_early=True), folded)
    pat_n = pat.replace(r"wait\.group", r"wait\.group\.sync\.aligned (\d+)")
    seq = "".join(
        code[m.group(0).split(".sync")[0]] + (m.group(1) or "") for m in re.finditer(pat_n, text)
    )
    assert seq.count("CTCW1ATW0") == 4, seq  # T between the C's: the second chunk's wait
    assert seq.count("CW0AT") == 2, seq
    with pytest.raises(ValueError, match="pingpong_wait"):
        _serial(pingpong_wait=True)
    with pytest.raises(ValueError, match="pingpong_early"):
        _serial(pingpong=True, pingpong_early=True)


def test_wgmma_config_rejects_bad_schedules(trained):
    from jax import export

    from vsm_jax.kernels import wgmma as W

    with pytest.raises(ValueError, match="regs"):
        _serial(regs=248)
    with pytest.raises(ValueError, match="two different schedules"):
        _serial(pipeline=True, pingpong=True)
    with pytest.raises(ValueError, match="cluster must be 1 or 2"):
        _serial(cluster=4)
    with pytest.raises(ValueError, match="relay"):
        _serial(relay=True, cluster=1)
    with pytest.raises(ValueError, match="cross_tile needs pipeline"):
        _serial(cross_tile=True)
    with pytest.raises(ValueError, match="cross_tile needs pipeline"):
        WgmmaConfig(cross_tile=True, act_split=False, smem_act=True)
    with pytest.raises(ValueError, match="cross_wait needs cross_tile"):
        WgmmaConfig(cross_wait=True)
    with pytest.raises(ValueError, match="two layouts"):
        WgmmaConfig(smem_act=True)  # the default's act_split beside it
    folded = fused.fold(trained, jnp.zeros((1, 4), jnp.float32))
    # two accumulators hold 4 chunks at once: a ring of 2 would deadlock; 4 + 4 chunks
    # overflow shared memory
    for cfg in (
        _serial(pipeline=True, slots=2),
        _serial(resident=4, slots=4),
    ):
        with pytest.raises(ValueError, match="weight ring"):
            export.export(
                jax.jit(lambda fo, x, c=cfg: W.wgmma_forward(fo, x, cfg=c, num_sms=132)),
                platforms=["cuda"],
            )(folded, jax.ShapeDtypeStruct((1, 256, 3), jnp.float32))
    with pytest.raises(ValueError, match="at most 9 can stay resident"):
        W.check_config(128, 256, 2, _serial(resident=10))


def test_wgmma_kernel_lowers_for_cuda(trained):
    """Pallas -> Mosaic GPU lowering runs in Python: export for CUDA on this CPU catches API
    drift between jax versions and shape errors, though not ptxas or runtime ones."""
    from jax import export

    from vsm_jax.kernels import wgmma as fused_wgmma

    folded = fused.fold(trained, jnp.zeros((3, 4), jnp.float32))
    f = jax.jit(lambda fo, x: fused_wgmma.wgmma_forward(fo, x, num_sms=132))
    exp = export.export(f, platforms=["cuda"])(
        folded, jax.ShapeDtypeStruct((3, 1001, 3), jnp.float32)
    )
    assert "mosaic_gpu" in exp.mlir_module()
    # the default schedule for the other networks the kernel covers (two coordinate blocks;
    # 128-column layers, an odd count of hidden layers), across tiles too
    for mc in (
        ModelConfig(coord_width=256, head_layers=2),
        ModelConfig(head_width=128, head_layers=4),
    ):
        other = fused.fold(init_params(jax.random.PRNGKey(0), mc), jnp.zeros((2, 4), jnp.float32))
        for cfg in (WgmmaConfig(), WgmmaConfig(cross_tile=True)):
            g = jax.jit(lambda fo, x, c=cfg: fused_wgmma.wgmma_forward(fo, x, cfg=c, num_sms=132))
            export.export(g, platforms=["cuda"])(
                other, jax.ShapeDtypeStruct((2, 700, 3), jnp.float32)
            )
    # a ring that does not divide the tile's 10 chunks takes its slots in turn (3, 6);
    # rings that deadlock (1: an output block waits on 2 chunks before it frees any) or
    # overflow shared memory (10) are refused
    base = _kernel_mlir(_serial(), folded).count("arith.remsi")
    for slots in (3, 6):  # a slot computed for each chunk's wait, free and fill
        text = _kernel_mlir(_serial(slots=slots), folded)
        assert text.count("arith.remsi") == base + 3 * 10
    for slots in (1, 10):
        with pytest.raises(ValueError, match="weight ring"):
            export.export(
                jax.jit(
                    lambda fo, x, s=slots: fused_wgmma.wgmma_forward(
                        fo, x, cfg=_serial(slots=s), num_sms=132
                    )
                ),
                platforms=["cuda"],
            )(folded, jax.ShapeDtypeStruct((3, 1001, 3), jnp.float32))


def test_wgmma_default_schedule_runs_across_tiles_where_it_can(trained):
    """Without a cfg the kernel runs `default_config`: for the paper's network (C 128, H 256,
    two hidden layers: an even count of output blocks a tile) the schedule across tiles with
    its wait; for 128-wide layers with two hidden layers (an
    odd count, where `tile_stream` has no schedule) the per-tile one. The lowered module
    without a cfg is the one with that config, and not the per-tile one."""
    from vsm_jax.kernels import wgmma as W

    cross = WgmmaConfig(cross_tile=True, cross_wait=True)
    assert W.default_config(128, 256, 2) == cross
    assert W.default_config(128, 128, 2) == WgmmaConfig()
    folded = fused.fold(trained, jnp.zeros((3, 4), jnp.float32))
    f = jax.jit(lambda fo, x: W.wgmma_forward(fo, x, num_sms=132))
    plain = _lowered_mlir(f, folded, jax.ShapeDtypeStruct((3, 1001, 3), jnp.float32))
    assert plain == _kernel_mlir(cross, folded)
    assert plain != _kernel_mlir(WgmmaConfig(), folded)


def test_wgmma_backend_choice_and_errors(trained, monkeypatch):
    from vsm_jax.kernels import wgmma as fused_wgmma

    assert fused_wgmma.supports(trained)  # the paper's widths: 128 and 256
    narrow = init_params(jax.random.PRNGKey(0), ModelConfig(head_width=64))
    assert not fused_wgmma.supports(narrow)
    two_coord = init_params(jax.random.PRNGKey(0), ModelConfig(coord_layers=2))
    assert not fused_wgmma.supports(two_coord)
    x, a = np.zeros((10, 3), np.float32), np.zeros(4, np.float32)
    with pytest.raises(ValueError, match="Hopper GPU only"):
        fused.fused_sdf(trained, x, a, backend="wgmma")
    with pytest.raises(ValueError, match="backend must be"):
        fused.fused_sdf(trained, x, a, backend="cuda")
    # auto on a Hopper GPU (faked: the call is recorded, not run): wgmma for the networks it
    # covers, the Triton kernel for the others
    calls = []

    def fake(folded, x, **kw):
        calls.append(folded["w1"].shape)
        ops.append((kw["cfg"].operand, folded["w1"].dtype))
        return jnp.zeros(x.shape[:2])

    ops = []

    with monkeypatch.context() as m:
        m.setattr(fused, "_hopper", lambda: True)
        m.setattr(fused, "_on_gpu", lambda: True)
        m.setattr(fused_wgmma, "wgmma_forward", fake)
        fused.fused_sdf(trained, x, a)
        assert calls == [(128, 256)]
        # float16 operands: the same kernel, its operand type set; a cfg that disagrees fails
        fused.fused_sdf(trained, x, a, matmul_dtype="float16")
        # (f32 weights: the kernel's pack rounds them once, to its operand type)
        assert calls[-1] == (128, 256)
        assert ops == [("bfloat16", jnp.float32), ("float16", jnp.float32)]
        with pytest.raises(ValueError, match="disagree"):
            fused.fused_sdf(trained, x, a, matmul_dtype="float16", backend="wgmma",
                            cfg=WgmmaConfig())  # fmt: skip
        del calls[1:]
        six = init_params(jax.random.PRNGKey(0), ModelConfig(head_layers=2))  # 6 chunks
        fused.fused_sdf(six, x, a)
        # 6 chunks, 4 held at once by the two-accumulator default: no ring of 4-5 divides
        # them, so the largest, 5, its slots taken in turn across tiles
        assert len(calls) == 2 and fused_wgmma.default_slots(128, 256, 1) == 5
        wide = init_params(jax.random.PRNGKey(0), ModelConfig(head_width=512))
        assert not fused_wgmma.supports(wide)
    # auto on a machine without a Hopper GPU: the Triton kernel (interpreted here)
    got = fused.fused_sdf(trained, x[:4] + 0.1, a, block=16)
    ref = _reference(trained, (x[:4] + 0.1)[None], a[None])[0]
    assert np.abs(np.asarray(got) - np.asarray(ref)).max() < 2e-3


def test_gpu_tools_configs_parse_and_lower(trained):
    """The GPU jobs' forward-kernel variants (`tools/gpu_speed.py`) parse into configs that fit
    the paper's network, `serial:cl2:r232` is the earlier layout, and the tensor-core rate
    probe (`tools/wgmma_rate.py`) lowers for CUDA with the GEMMs and sines it says it times."""
    import re
    import sys
    from pathlib import Path

    from vsm_jax.kernels import wgmma as W

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    try:
        import gpu_fused_probe
        import gpu_speed
        import wgmma_rate
    finally:
        sys.path.pop(0)
    fwd = [arg for _, kind, arg, _, _ in gpu_speed.VARIANTS if kind == "forward"]
    for arg in (a for a in fwd if a.startswith("wgmma")):
        W.check_config(128, 256, 2, gpu_fused_probe.wgmma_config(arg))
    assert gpu_fused_probe.wgmma_config("wgmma:serial:cl2:r232") == _serial()
    assert gpu_fused_probe.wgmma_config("wgmma") == WgmmaConfig()
    for kind, wgs, chains, n, smem_a in [("mma", 2, 2, 128, False), ("mix", 2, 1, 128, True)]:
        text = _lowered_mlir(
            wgmma_rate.rate_kernel(kind, wgs, chains, n, smem_a, 10, 132),
            jax.ShapeDtypeStruct((256, n), jnp.bfloat16),
            jax.ShapeDtypeStruct((2, 64, 128), jnp.bfloat16),
        )
        # a loop step: chains x 2 K chunks of 128 / 16 instructions; 64 sines a thread
        mmas = re.findall(r"wgmma\.mma_async\.sync\.aligned\.m64n(\d+)k16[^}]*\}, (\{?)", text)
        assert len(mmas) == chains * 2 * 8 and {m for m, _ in mmas} == {str(n)}
        assert {a for _, a in mmas} == ({""} if smem_a else {"{"})  # the A operand's source
        assert text.count("sin.approx.f32") == (64 if kind == "mix" else 0)


@pytest.mark.parametrize("dt", [jnp.float32, jnp.bfloat16])
def test_weight_gradient_kernel_sums_both_pairs(dt):
    """wgrad_sum (one Pallas kernel a layer's weight gradient; the interpreter here) against
    numpy's float64 sums of a^T b over all points: 600 points, not a multiple of the 16-point
    step (zero rows padded), cut into 4 splits of unequal length over 2 row tiles; in bf16
    the inputs are rounded first and the sums still taken in f32."""
    from vsm_jax.kernels.config import KernelConfig

    ks = jax.random.split(jax.random.PRNGKey(5), 4)
    a1, a2 = (jax.random.normal(ks[i], (3, 200, 32)) for i in (0, 1))
    b1, b2 = (jax.random.normal(ks[i], (3, 200, 64)) for i in (2, 3))
    cfg = KernelConfig(wgrad=True, wgrad_block_k=16, wgrad_block_m=16, wgrad_block_n=64)
    assert fused.wgrad_splits(38, 2, 7) == (4, 10)  # 38 steps of 16 points: 10, 10, 10, 8
    got = fused.wgrad_sum([(a1, b1), (a2, b2)], dt, cfg=cfg, interpret=True, num_sms=7)
    r = lambda t: np.asarray(t.astype(dt), np.float64)  # noqa: E731
    ref = np.einsum("pnk,pnm->km", r(a1), r(b1)) + np.einsum("pnk,pnm->km", r(a2), r(b2))
    assert got.shape == (32, 64) and got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), ref, atol=1e-4 * np.abs(ref).max())
    # one pair, whole-width tiles (widths the blocks do not divide), one split
    one = fused.wgrad_sum([(a1[:, :, :24], b1[:, :, :40])], dt, cfg=cfg, interpret=True, num_sms=1)
    ref1 = np.einsum("pnk,pnm->km", r(a1)[:, :, :24], r(b1)[:, :, :40])
    np.testing.assert_allclose(np.asarray(one), ref1, atol=1e-4 * np.abs(ref1).max())
    with pytest.raises(ValueError, match="pairs"):
        fused.wgrad_sum([(a1, b1), (a1[:, :, :16], b1)], dt, cfg=cfg, interpret=True)
    with pytest.raises(ValueError, match="power of two"):
        KernelConfig(wgrad_block_m=48)


def _lowered_triton(f, *args):
    """Jitted f lowered for CUDA at args: the module's text and the Triton IR of each Pallas
    kernel in it, as Pallas' Triton backend builds them."""
    from jax._src.pallas.triton import lowering as TL
    from jax._src.pallas.triton import pallas_call_registration as R

    seen, orig = [], TL.lower_jaxpr_to_triton_module

    def capture(*a, **kw):
        res = orig(*a, **kw)
        seen.append(res.module.operation.get_asm(enable_debug_info=False))
        return res

    R.lowering.lower_jaxpr_to_triton_module = capture
    try:
        text = f.trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    finally:
        R.lowering.lower_jaxpr_to_triton_module = orig
    return text, seen


def test_weight_gradient_kernel_lowers_for_cuda():
    """The weight-gradient kernel at the paper batch lowers through Pallas' Triton backend for
    CUDA: one program per output tile and split (grid x the 2 x 2 tiles of a 256 x 256
    gradient, grid y the splits of 4,800 steps of 64 points over 132 SMs), 8 warps, 3
    stages."""
    from vsm_jax.kernels.config import KernelConfig

    act = jax.ShapeDtypeStruct((32, 9600, 256), jnp.bfloat16)
    f = jax.jit(
        lambda a, b, c, d: fused.wgrad_sum(
            [(a, b), (c, d)],
            jnp.bfloat16,
            cfg=KernelConfig(wgrad=True),
            interpret=False,
            num_sms=132,
        )
    )
    text, seen = _lowered_triton(f, act, act, act, act)
    splits, per = fused.wgrad_splits(4800, 4, 132)
    assert (splits, per) == (33, 146)
    assert 'name = "weight_grad"' in text and "num_warps = 8" in text and "num_stages = 3" in text
    assert "grid_x = 4 : i32" in text and f"grid_y = {splits} : i32" in text
    assert "tensor<33x256x256xf32>" in text
    (ttir,) = seen
    # the a block is transposed into the dot (a^T b), two loops (one a pair), bf16 operands
    assert ttir.count("tt.trans") == 2 and ttir.count("tt.dot") == 2 and ttir.count("scf.for") == 2
    assert "tensor<64x128xbf16>" in ttir


@pytest.mark.parametrize("kind", ["mul2", "last", "zbar"])
def test_backward_kernels_sum_their_weight_gradient_terms(kind):
    """mm_epilogue_wgrad (the interpreter here) against numpy in float64: the step's outputs
    are mm_epilogue's, and its last output is the weight-gradient term over all points of
    the bf16 operands, a^T (e c) for "mul2", a^T (c w_out) for "last" and h^T a for "zbar".
    72 points a pose padded to 80 (zero rows), 10 row tiles of 16 cut into 4 splits of 3, 3,
    3 and 1 over 3 column tiles of 16."""
    from vsm_jax.kernels.config import KernelConfig

    ks = jax.random.split(jax.random.PRNGKey(11), 6)
    bf = jnp.bfloat16
    a = jax.random.normal(ks[0], (2, 72, 32)).astype(bf)
    w = (0.2 * jax.random.normal(ks[1], (32, 48))).astype(bf)
    t = [jax.random.normal(k, (2, 72, 48)).astype(bf) for k in ks[2:5]]
    b = ins = None
    if kind == "mul2":
        ins = (t[0], t[1])
    elif kind == "zbar":
        ins = (t[0], t[1], t[2])
    else:  # (c_L, s_L, f̄) and w_out
        ins, b = (t[0], t[1], jax.random.normal(ks[5], (2, 72))), jnp.linspace(-1.0, 1.0, 48)
    cfg = KernelConfig(block=16, block_n=16, block_k=16, fuse_wgrad=True, fuse_wgrad_block=16,
                       fuse_wgrad_block_n=16)  # fmt: skip
    assert fused.wgrad_splits(10, 3, 12) == (4, 3)
    got = fused.mm_epilogue_wgrad(kind, a, w, b, ins, bf, cfg=cfg, interpret=True, num_sms=12)
    want = fused.mm_epilogue(kind, a, w, b, ins, bf, cfg=cfg, interpret=True)
    assert len(got) == len(want) + 1
    for g, r in zip(got, want):
        np.testing.assert_allclose(np.asarray(g, np.float32), np.asarray(r, np.float32),
                                   atol=1e-2 * float(np.abs(np.asarray(r, np.float32)).max()))  # fmt: skip
    f64 = lambda x: np.asarray(x, np.float64)  # noqa: E731
    rnd = lambda x: f64(jnp.asarray(x, jnp.float32).astype(bf))  # noqa: E731
    if kind == "mul2":
        ref = np.einsum("pnk,pnm->km", f64(a), rnd(f64(t[0]) * f64(t[1])))
    elif kind == "last":
        ref = np.einsum("pnk,pnm->km", f64(a), rnd(f64(t[0]) * f64(b)))
    else:
        ref = np.einsum("pnm,pnk->mk", f64(t[2]), f64(a))
    assert got[-1].shape == ref.shape and got[-1].dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got[-1]), ref, atol=1e-4 * np.abs(ref).max())
    with pytest.raises(ValueError, match="mul2"):
        fused.mm_epilogue_wgrad("mul", a, w, None, (t[0],), bf, cfg=cfg, interpret=True)


def test_backward_kernels_with_weight_gradients_lower_for_cuda():
    """The "mul2" kernel with its weight-gradient term at the paper batch lowers for CUDA:
    a program per column tile of 64 and split (4 x 33 on 132 SMs), 8 warps, 2 stages, one
    loop over the split's row tiles with two products in it (the step's GEMM and a^T d,
    whose a block is transposed), the splits' (33, 256, 256) f32 shares out."""
    from vsm_jax.kernels.config import KernelConfig

    act = jax.ShapeDtypeStruct((32, 9600, 256), jnp.bfloat16)
    w = jax.ShapeDtypeStruct((256, 256), jnp.bfloat16)
    cfg = KernelConfig(fuse_wgrad=True)
    f = jax.jit(
        lambda a, w, e, c: fused.mm_epilogue_wgrad(
            "mul2", a, w, None, (e, c), jnp.bfloat16, cfg=cfg, interpret=False, num_sms=132
        )
    )
    text, seen = _lowered_triton(f, act, w, act, act)
    assert fused.wgrad_splits(4800, 4, 132) == (33, 146)
    assert 'name = "epilogue_mul2_wgrad"' in text
    assert "num_warps = 8" in text and "num_stages = 2" in text
    assert "grid_x = 4 : i32" in text and "grid_y = 33 : i32" in text
    assert "tensor<33x256x256xf32>" in text
    (ttir,) = seen
    assert ttir.count("scf.for") == 1 and ttir.count("tt.dot") == 2 and ttir.count("tt.trans") == 1
    assert "tensor<64x256xbf16>" in ttir and "tensor<256x64xf32>" in ttir


def test_coordinate_sines_formed_again_lower_for_cuda(trained):
    """With coord_recompute (and every other fusion of the gpu preset, and fuse_wgrad), the
    whole step's gradient at the paper batch lowers for CUDA with the coordinate kernel
    writing only layer 1's sin and cos (no 128-wide residuals), and the two steps into layer
    0 as their own kernels: the x-sweep's ("mul0", MUFU cosine of z0 formed from x's three
    columns) and the second adjoint's, with layer 1's weight-gradient term ("zbar0")."""
    from vsm_jax.core.fieldgrad import field_and_grad
    from vsm_jax.kernels.config import KernelConfig

    cfg = KernelConfig(
        fuse_last=True, fuse_out=True, fuse_coord=True, coord_recompute=True, fuse_wgrad=True
    )
    gemm = fused.PallasGemm(cfg, interpret=False)
    k = jnp.zeros((32, trained["net"]["head_0"]["kernel"].shape[0] - 128))

    def loss(net, x):
        f, g = field_and_grad({**trained, "net": net}, x, k, "bfloat16", "bfloat16", gemm=gemm)
        return jnp.sum(f) + jnp.sum(g**2)

    x = jax.ShapeDtypeStruct((32, 9600, 3), jnp.float32)
    text, seen = _lowered_triton(jax.jit(jax.grad(loss)), trained["net"], x)
    calls = {}
    for line in text.splitlines():
        name = re.search(r'name = "(epilogue_\w+)"', line)
        if name:
            ins, outs = line.rsplit(" : (", 1)[1].split("->")
            calls[name.group(1)] = (ins, outs)
    assert {"epilogue_coord", "epilogue_mul0", "epilogue_zbar0_wgrad"} <= set(calls)
    assert "epilogue_mul" in calls and "epilogue_zbar_wgrad" in calls  # the other layers'
    assert calls["epilogue_coord"][1].count("tensor<307200x256xbf16>") == 2
    assert "x128xbf16" not in calls["epilogue_coord"][1]
    # mul0 reads d1 and x's three columns, no 128-wide tile, and writes e0, d0; zbar0 reads
    # z̄1, x and c̄0 and writes z̄0, its column sums and layer 1's term (128 x 256)
    ins, outs = calls["epilogue_mul0"]
    assert ins.count("tensor<307200xf32>") == 3 and "307200x128xbf16" not in ins
    assert outs.count("tensor<307200x128xbf16>") == 2
    ins, outs = calls["epilogue_zbar0_wgrad"]
    assert ins.count("tensor<307200xf32>") == 3 and ins.count("tensor<307200x128xbf16>") == 1
    assert "tensor<307200x128xbf16>" in outs and re.search(r"tensor<\d+x128x256xf32>", outs)


def _epilogue_ttir(kind, cfg, n_ins):
    """The Triton IR of step `kind`'s kernel at the paper batch (256 -> 256, bf16), lowered
    for CUDA."""
    act = jax.ShapeDtypeStruct((32, 9600, 256), jnp.bfloat16)
    w = jax.ShapeDtypeStruct((256, 256), jnp.bfloat16)
    f = jax.jit(
        lambda a, w, *ins: fused.mm_epilogue(
            kind, a, w, None, ins, jnp.bfloat16, cfg=cfg, interpret=False
        )
    )
    _, (ttir,) = _lowered_triton(f, act, w, *[act] * n_ins)
    return ttir


def test_residual_tiles_load_before_the_gemm_with_ins_first():
    """`KernelConfig.ins_first`: the zbar kernel's three residual tiles are loaded before its
    K loop (their loads precede the loop in the Triton IR); by default after it."""
    from vsm_jax.kernels.config import KernelConfig

    for first in (False, True):
        ttir = _epilogue_ttir("zbar", KernelConfig(ins_first=first), 3)
        loop = ttir.index("scf.for")
        # each residual: one load of a 64 x 128 bf16 tile (the K loop's are 64 x 64 and 64 x 128)
        loads = [
            m.start() for m in re.finditer(r"tt\.load %\d+ : tensor<64x128x!tt\.ptr<bf16>>", ttir)
        ]
        before = [i for i in loads if i < loop]
        assert len(before) == (3 if first else 0), (first, len(before), len(loads))


def _kernel_launches(text):
    """(name, grid_x, grid_y, num_stages, num_warps) of each Pallas Triton call in lowered text."""
    pat = (
        r"grid_x = (\d+) : i32, grid_y = (\d+) : i32.*?name = \"(\w+)\", "
        r"num_stages = (\d+) : i32, num_warps = (\d+) : i32"
    )
    return [(n, int(x), int(y), int(st), int(w)) for x, y, n, st, w in re.findall(pat, text)]


def test_tile_table_reaches_each_step_kernel_for_cuda():
    """`KernelConfig.tiles` at the paper batch, lowered for CUDA: the entry for one GEMM shape
    of a step ("zbar:256x256": 128-point, 64-column tiles, 8 warps, 2 stages) sets that
    kernel's grid (307,200 / 128 row tiles, 256 / 64 column tiles) and launch, the same step
    at another shape (256 -> 128) keeps the defaults (64 x 128 tiles, 4 warps, 3 stages), and
    a kind's entry ("coord") sets the coordinate kernel's."""
    from vsm_jax.kernels.config import KernelConfig

    cfg = KernelConfig(
        fuse_coord=True, tiles=(("zbar:256x256", 128, 64, 64, 8, 2), ("coord", 32, 256, 32, 8, 4))
    )
    sd = jax.ShapeDtypeStruct
    act = sd((32, 9600, 256), jnp.bfloat16)

    def zbar(a, w, *ins):
        return fused.mm_epilogue("zbar", a, w, None, ins, jnp.bfloat16, cfg=cfg, interpret=False)

    wide = jax.jit(zbar).trace(act, sd((256, 256), jnp.bfloat16), act, act, act)
    half = sd((32, 9600, 128), jnp.bfloat16)
    narrow = jax.jit(zbar).trace(act, sd((256, 128), jnp.bfloat16), half, half, half)
    coord = jax.jit(
        lambda *o: fused.coord_sincos(*o, jnp.bfloat16, cfg=cfg, interpret=False)
    ).trace(
        sd((32, 9600, 3), jnp.float32),
        sd((3, 128), jnp.float32),
        sd((128,), jnp.float32),
        sd((128, 256), jnp.bfloat16),
        sd((32, 256), jnp.float32),
    )
    got = [
        _kernel_launches(t.lower(lowering_platforms=("cuda",)).as_text())
        for t in (wide, narrow, coord)
    ]
    # column-first order: grid x the column tiles, grid y the row tiles
    assert got[0] == [("epilogue_zbar", 256 // 64, 307200 // 128, 2, 8)]
    assert got[1] == [("epilogue_zbar", 307200 // 64, 1, 3, 4)]  # one column tile: rows in x
    # one column tile of 256 (grid x 1; then the row tiles run first), 32-point rows
    assert got[2] == [("epilogue_coord", 307200 // 32, 1, 4, 8)]


def test_tile_tables_from_files_and_bad_entries(tmp_path):
    """`load_tiles` reads the tuner's record; a missing, corrupt or foreign file and a bad
    entry each fail in one line that names the problem."""
    import json

    from vsm_jax.kernels.config import KernelConfig, load_tiles

    good = tmp_path / "tiles.json"
    good.write_text(json.dumps({"tiles": [["zbar:256x128", 64, 64, None, 4, 1]], "sites": []}))
    assert load_tiles(good) == (("zbar:256x128", 64, 64, None, 4, 1),)
    cfg = KernelConfig(tiles=load_tiles(good))
    assert (
        cfg.for_step("zbar", 256, 128).block_n == 64 and cfg.for_step("zbar", 256, 128).tiles == ()
    )
    assert cfg.for_step("zbar", 256, 256) is cfg
    (tmp_path / "corrupt.json").write_text('{"tiles": [')
    (tmp_path / "foreign.json").write_text('{"results": []}')
    (tmp_path / "bad.json").write_text('{"tiles": [["zbar", 48, 64, 64, 4, 3]]}')
    (tmp_path / "binary.json").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    for name, msg in [
        ("missing.json", "cannot read"),
        ("corrupt.json", "invalid JSON"),
        ("binary.json", "invalid JSON"),
        ("foreign.json", "no 'tiles' list"),
        ("bad.json", "powers of two"),
    ]:
        with pytest.raises(ValueError, match=msg) as e:
            load_tiles(tmp_path / name)
        assert "\n" not in str(e.value) and name in str(e.value)
    for bad in [
        (("zbar", 64, 128, 64, 0, 3),),
        ("zbar", 64, 128, 64, 4, 3),
        (("", 64, 64, 64, 4, 3),),
    ]:
        with pytest.raises(ValueError, match="KernelConfig.tiles"):
            KernelConfig(tiles=bad)


def test_tile_tuner_rejects_layouts_that_differ_from_xla(trained, monkeypatch):
    """tools/tile_tune.py at a small batch (interpreted): it finds the preset's ten step kinds
    and shapes (the counts the step calls them), checks every layout against XLA's form of
    the step, and a layout whose kernel is wrong (its first output scaled by 1.1 here) is
    rejected and never chosen, however fast."""
    import sys
    from pathlib import Path

    from vsm_jax.kernels.fused import PallasGemm
    from vsm_jax.training.presets import get_preset

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    try:
        import tile_tune
    finally:
        sys.path.pop(0)
    broken = (32, 64, 64, 4, 2)
    monkeypatch.setattr(tile_tune, "CANDIDATES", ((64, 128, 64, 4, 3), broken))
    call = PallasGemm.__call__

    def wrong(self, kind, a, w, b, ins, dt, rdt, sine):
        out = call(self, kind, a, w, b, ins, dt, rdt, sine)
        if self.cfg.tiles and tuple(self.cfg.tiles[0][1:]) == broken:
            out = (out[0] * 1.1, *out[1:])
        return out

    monkeypatch.setattr(PallasGemm, "__call__", wrong)
    rec = tile_tune.tune(
        trained,
        get_preset("gpu").train.kernel,
        1,
        64,
        1e9,
        1,
        0.03,
        log=lambda s: None,
        stream_bytes=1 << 20,
    )
    assert rec["stream_gb_per_s"] > 0
    keys = {r["key"]: r["calls"] for r in rec["sites"]}
    assert keys == {
        "coord:128x256": 1,
        "sincos:256x256": 1,
        "out:256x256": 1,
        "mul:256x256": 2,
        "mul:256x128": 1,
        "mul2:128x256": 1,
        "mul2:256x256": 1,
        "last:256x256": 1,
        "zbar:256x256": 2,
        "zbar:256x128": 1,
    }
    for r in rec["sites"]:
        default, other = r["candidates"]
        assert default["ok"] and default["rel_err"] < 0.03, r
        if r["key"].startswith("coord"):  # the coordinate kernel is no PallasGemm call: right
            assert other["ok"]
        else:
            assert not other["ok"] and other["rel_err"] > 0.05, r
            assert (r["best"]["block"], r["best"]["block_n"]) == (64, 128)
    assert len(rec["tiles"]) == 10


def test_output_layer_kernel_lowers_for_cuda():
    """The "out" step's kernel (KernelConfig.fuse_out) at the paper batch lowers through
    Pallas' Triton backend for CUDA: three bf16 tiles out (sin z, cos z, d_L) and a row of
    f's shares per 128-column tile, 2 x 307,200 f32."""
    from vsm_jax.kernels.config import KernelConfig

    act = jax.ShapeDtypeStruct((32, 9600, 256), jnp.bfloat16)
    w = jax.ShapeDtypeStruct((256, 256), jnp.bfloat16)
    vec = jax.ShapeDtypeStruct((256,), jnp.float32)
    f = jax.jit(
        lambda a, w, b, wo: fused.mm_epilogue(
            "out", a, w, b, (wo,), jnp.bfloat16, cfg=KernelConfig(fuse_out=True), interpret=False
        )
    )
    text = f.trace(act, w, vec, vec).lower(lowering_platforms=("cuda",)).as_text()
    assert 'name = "epilogue_out"' in text
    assert text.count("tensor<307200x256xbf16>") >= 4  # a and the three tiles out
    assert "tensor<2x307200xf32>" in text


def test_coordinate_layer_kernel_lowers_for_cuda():
    """The coordinate layer inside the first head layer's kernel (KernelConfig.fuse_coord)
    at the paper batch lowers through Pallas' Triton backend for CUDA: x in, sin and cos of
    both layers out (128 and 256 wide, bf16), the coordinate sines by the MUFU."""
    from vsm_jax.kernels.config import KernelConfig

    sd = jax.ShapeDtypeStruct
    f = jax.jit(
        lambda x, w0, b0, w1, b1: fused.coord_sincos(
            x, w0, b0, w1, b1, jnp.bfloat16, cfg=KernelConfig(fuse_coord=True), interpret=False
        )
    )
    args = (
        sd((32, 9600, 3), jnp.float32),
        sd((3, 128), jnp.float32),
        sd((128,), jnp.float32),
        sd((128, 256), jnp.bfloat16),
        sd((32, 256), jnp.float32),
    )
    text = f.trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    assert 'name = "epilogue_coord"' in text
    assert "sin.approx.f32" in text and "cos.approx.f32" in text
    assert text.count("tensor<307200x256xbf16>") >= 2 and text.count("tensor<307200x128xbf16>") >= 2
    with pytest.raises(ValueError, match="powers of two"):
        fused.coord_sincos(
            jnp.zeros((1, 64, 3)),
            jnp.zeros((3, 96)),
            jnp.zeros(96),
            jnp.zeros((96, 256)),
            jnp.zeros((1, 256)),
            jnp.bfloat16,
            interpret=False,
        )


def test_sweep_kernels_give_the_forward_residuals_and_lower_for_cuda(trained):
    """kernels.sweeps (the train step's forward pass and x-sweep, one kernel each over all
    layers; the interpreter here) against fieldgrad's forward through XLA in f32: f, g and
    every residual, 1,001 points a pose padded to 64. Then both kernels at the paper batch
    lower for CUDA through Pallas' Triton backend: 4,800 programs of 64 points, 4 warps,
    ten 64 x 128 x 128 block GEMMs each (2 + 4 + 4 layer by layer, and back), the MUFU sine
    and cosine in the forward one; bad widths and dtypes are refused."""
    from jax._src.pallas.triton import lowering as TL
    from jax._src.pallas.triton import pallas_call_registration as R

    from vsm_jax.core import fieldgrad as FG
    from vsm_jax.kernels.config import KernelConfig
    from vsm_jax.kernels.sweeps import forward_sweeps

    a = jax.random.uniform(jax.random.PRNGKey(3), (2, 4), minval=-1.5, maxval=1.5)
    x = jax.random.uniform(jax.random.PRNGKey(4), (2, 1001, 3), minval=-0.8, maxval=0.8)
    k = jax.vmap(lambda q: kinematic_features(trained, q))(a)
    ws, bs, w_out, _ = FG.folded_layers(trained, k)
    ref = FG._forward(ws, bs, w_out, x, jnp.float32, jnp.float32, "exact", FG.XlaGemm())
    got = forward_sweeps(ws, bs, w_out, x, jnp.float32, interpret=True)
    for r, g in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)):
        assert r.shape == g.shape
        np.testing.assert_allclose(np.asarray(g), np.asarray(r), atol=2e-5 * float(np.abs(r).max()))

    seen, orig = [], TL.lower_jaxpr_to_triton_module

    def capture(*args, **kw):
        res = orig(*args, **kw)
        seen.append(res.module.operation.get_asm(enable_debug_info=False))
        return res

    cfg = KernelConfig(sweeps=True)
    f = jax.jit(lambda *t: forward_sweeps(*t, jnp.bfloat16, cfg=cfg, interpret=False))
    ws32, bs32, w32, _ = FG.folded_layers(trained, jnp.zeros((32, k.shape[1])))
    R.lowering.lower_jaxpr_to_triton_module = capture
    try:
        text = (
            f.trace(ws32, bs32, w32, jax.ShapeDtypeStruct((32, 9600, 3), jnp.float32))
            .lower(lowering_platforms=("cuda",))
            .as_text()
        )
    finally:
        R.lowering.lower_jaxpr_to_triton_module = orig
    assert 'name = "forward_sweep"' in text and 'name = "x_sweep"' in text
    assert text.count("grid_x = 4800 : i32") == 2 and text.count("num_warps = 4") == 2
    fwd, xs = seen
    assert fwd.count("tt.dot") == 10 and xs.count("tt.dot") == 10
    assert "sin.approx.f32" in fwd and "cos.approx.f32" in fwd and "approx" not in xs
    with pytest.raises(ValueError, match="powers of two >= 128"):
        forward_sweeps(ws[:1] + [ws[1][:, :96]], bs, w_out, x, jnp.bfloat16, interpret=False)
    gemm = fused.PallasGemm(cfg, interpret=True)
    with pytest.raises(ValueError, match="residuals in the matmul dtype"):
        gemm.forward(ws, bs, w_out, x, jnp.bfloat16, jnp.float32)
