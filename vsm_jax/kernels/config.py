"""The Pallas training kernels' configuration, a frozen (hashable) value passed to them: jit's
cache sees it, so two configs never share a compiled step."""

from __future__ import annotations

import dataclasses
import json

TILE_FIELDS = ("block", "block_n", "block_k", "num_warps", "stages")  # a `tiles` entry's values


def _num(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _pow2(v) -> bool:  # a Triton block
    return _num(v) and v >= 16 and not v & (v - 1)


def _check_tiles(tiles) -> None:
    if not isinstance(tiles, tuple):
        raise ValueError(f"KernelConfig.tiles must be a tuple of entries, got {tiles!r}")
    for t in tiles:
        ok = isinstance(t, tuple) and len(t) == 6 and isinstance(t[0], str) and t[0]
        ok = ok and _pow2(t[1]) and all(v is None or _pow2(v) for v in t[2:4])
        ok = ok and all(_num(v) and v >= 1 for v in t[4:6])
        if not ok:
            raise ValueError(
                f"KernelConfig.tiles entries are (step, block, block_n, block_k, num_warps, "
                f"stages) with powers of two >= 16 for the blocks (block_n None: as many as "
                f"block, block_k None: K in one block); "
                f"got {t!r}"
            )


def load_tiles(path) -> tuple:
    """The `tiles` table of a `tools/tile_tune.py` record (JSON: {"tiles": [[key, block,
    block_n, block_k, num_warps, stages], ...], ...}), checked; a clear error for a missing,
    corrupt or foreign file."""
    try:
        with open(path) as f:
            rec = json.load(f)
    except OSError as e:
        raise ValueError(f"{path}: cannot read the tile table ({e.strerror or e})") from None
    except json.JSONDecodeError as e:
        raise ValueError(
            f"{path}: not a tile table, invalid JSON ({e.msg}, line {e.lineno})"
        ) from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a tile table, not text (invalid JSON)") from None
    rows = rec.get("tiles") if isinstance(rec, dict) else None
    if not isinstance(rows, list):
        raise ValueError(
            f"{path}: not a tile table (no 'tiles' list; tools/tile_tune.py writes one)"
        )
    tiles = tuple(tuple(r) if isinstance(r, list) else r for r in rows)
    try:
        _check_tiles(tiles)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return tiles


@dataclasses.dataclass(frozen=True)
class KernelConfig:
    """Tiles of the GEMM + epilogue kernels (`kernels.fused.mm_epilogue`). The defaults were the
    fastest train step measured on an H100 (docs/speed.md): 64 x 128 tiles at 4 warps, a K
    loop over 64-wide blocks pipelined over 3 stages, column-first order and column sums."""

    block: int = 64  # points per tile
    block_n: int | None = 128  # output columns per tile (None: block)
    block_k: int | None = 64  # K loop block (None: one block over K)
    num_warps: int = 4
    stages: int = 3  # buffers of the K loop's pipeline
    # the column tiles of a row tile run next to each other, so the second read of that row
    # tile comes from L2 rather than HBM
    col_first: bool = True
    # the "zbar" kernel also sums z̄ over each pose's points for the bias gradient (saves XLA a
    # pass over the output)
    col_sums: bool = True
    # the epilogue's input tiles (residuals) read before the GEMM's K loop rather than after
    # it, so their HBM reads overlap the loop; they then take registers through it.
    # Measured slower on an H200 (4.07 against 3.88-3.97 ms a step with the gpu preset's
    # fusions, one run)
    ins_first: bool = False
    # the last layer's adjoint in one kernel ("last" step of core.fieldgrad): z̄_L and the
    # sums for its bias and the output weights straight from the GEMM, instead of d̄_L in f32
    # through HBM and three XLA passes over it (on in the gpu training preset)
    fuse_last: bool = False
    # the last forward layer's kernel also forms f's share (sin z_L . w_out over its columns)
    # and d_L = cos z_L w_out, the x-sweep's start ("out" step of core.fieldgrad), instead
    # of XLA reading sin z_L and cos z_L back from HBM for them
    fuse_out: bool = False
    # the coordinate layer inside the first head layer's kernel (`kernels.fused.coord_sincos`):
    # x W0 + b0 on the FMA pipes and its sine as the GEMM's A operand, instead of XLA's
    # product, sine and cosine and the kernel's read of sin z0 back from HBM. With fuse_out
    # and fuse_last, 4.68 against 4.88 ms a step on an H100 (fuse_out alone 4.78, this alone
    # 4.87; one run) at the same held-out accuracy; all three are on in the gpu training
    # preset (docs/speed.md)
    fuse_coord: bool = False
    # the coordinate layer's residuals sin z0 and cos z0 not kept: the steps that read them
    # (the x-sweep's and the second adjoint's kernels into layer 0, XLA's first adjoint
    # product) form them again from x (12 bytes a point) and W0, in f32, instead of the
    # coordinate kernel writing two 128-wide bf16 tensors and those steps reading them back
    # (by count ~0.5 GB a step at the paper batch). Measured no faster on an H200 (3.81
    # against 3.81-3.84 ms a step with the gpu preset's fusions, one run)
    coord_recompute: bool = False
    # the weight gradients (sums over all points of a^T b, K = the point batch) in one Pallas
    # kernel a layer (`kernels.fused.wgrad_sum`): both terms of a layer's gradient in one
    # accumulator, the points split over the SMs, instead of two XLA GEMMs a layer with
    # 128- or 256-wide outputs. Its tiles: 128 x 128 at 8 warps, 64 points a step, take 176
    # registers without spills (ptxas for sm_90a, tools/triton_resources.py --wgrad); 128 x
    # 256 tiles take 255 and spill. Measured no faster on an H100 (5.07 against 5.02 ms a
    # step; 4.77 against 4.80 with fuse_last, one run): its 0.58 ms a step is about the HBM
    # time of its reads, where XLA's GEMMs already were
    wgrad: bool = False
    wgrad_block_k: int = 64  # points a step of its loop over each split's points
    wgrad_block_m: int = 128  # rows of the gradient a program
    wgrad_block_n: int = 128  # columns of the gradient a program
    wgrad_warps: int = 8
    wgrad_stages: int = 3
    # each layer's two weight-gradient terms inside the backward kernels that hold their
    # operands (`kernels.fused.mm_epilogue_wgrad`): e_{i-1}^T d_i in the "mul2" ("last")
    # kernel, whose input is e_{i-1} and whose epilogue reads c_i and e_i (c_L), and
    # h_{i-1}^T z̄_i in the "zbar" kernel, whose input is z̄_i and whose epilogue reads
    # h_{i-1}. Each program walks a split of the points with its share of the sum on chip
    # (K x fuse_wgrad_block_n f32), so the weight-gradient GEMMs' ~1.7 GB of reads a step
    # at the paper batch are gone. Measured slower on an H200 (4.89 against 3.77 ms a step
    # with the gpu preset's fusions, one run; 128-point rows 4.49 against 3.81)
    fuse_wgrad: bool = False
    fuse_wgrad_block: int = 64  # points a row tile
    fuse_wgrad_block_n: int = 64  # output columns a program (its gradient share: K x this)
    fuse_wgrad_warps: int = 8
    fuse_wgrad_stages: int = 2
    # the forward pass and the x-sweep each in one kernel over all layers
    # (`kernels.sweeps.forward_sweeps`): a tile's activations stay on chip between layers,
    # and only the residuals the backward keeps are written, instead of a kernel a layer
    # that reads its input back from HBM and XLA's passes for the coordinate layer, f and d_L.
    # Measured slower on an H100 (4.89 against 4.78 ms a step with fuse_last, one run)
    sweeps: bool = False
    sweep_block: int = 64  # points a program
    sweep_warps: int = 4
    # per-step tiles that replace the ones above for one of the train step's GEMM +
    # epilogue kernels: entries (key, block, block_n, block_k, num_warps, stages), key a
    # step's kind ("zbar", "coord" for the coordinate kernel, ...) or kind:KxM for one GEMM
    # shape of it ("zbar:256x128"); block_n None as many columns as points, block_k None K
    # in one block. `tools/tile_tune.py` times each step's kernel alone on the card and
    # writes the fastest as this table (`load_tiles`); the tuned table ran the gpu preset's
    # step no faster on an H200 (3.82 against 3.83-3.89 ms, one run: the defaults are within
    # 5 % of each step's fastest layout)
    tiles: tuple = ()

    def for_step(self, kind: str, k: int, m: int) -> KernelConfig:
        """This config with the tiles that `tiles` names for step `kind` of a K x M GEMM
        (kind:KxM before kind), or itself."""
        table = {t[0]: t[1:] for t in self.tiles}
        hit = table.get(f"{kind}:{k}x{m}", table.get(kind))
        if hit is None:
            return self
        fields = dict(zip(TILE_FIELDS, hit))
        return dataclasses.replace(self, tiles=(), **fields)

    def __post_init__(self):
        _check_tiles(self.tiles)
        for name in (
            "block",
            "num_warps",
            "stages",
            "wgrad_block_k",
            "wgrad_block_m",
            "wgrad_block_n",
            "wgrad_warps",
            "wgrad_stages",
            "fuse_wgrad_block",
            "fuse_wgrad_block_n",
            "fuse_wgrad_warps",
            "fuse_wgrad_stages",
            "sweep_block",
            "sweep_warps",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"KernelConfig.{name} must be a positive integer, got {v!r}")
        for name in (
            "wgrad_block_k",
            "wgrad_block_m",
            "wgrad_block_n",
            "fuse_wgrad_block",
            "fuse_wgrad_block_n",
            "sweep_block",
        ):
            v = getattr(self, name)
            if v < 16 or v & (v - 1):
                raise ValueError(
                    f"KernelConfig.{name} must be a power of two >= 16 (a Triton block), got {v}"
                )


@dataclasses.dataclass(frozen=True)
class WgmmaConfig:
    """The Mosaic GPU forward kernel's schedule (`kernels.wgmma.wgmma_forward`). The defaults
    are the fastest per-tile layout measured on an H100: two accumulators a compute warpgroup
    with each hidden layer's last block as a shared-memory A operand (`act_split`), 240
    registers, unpaired CTAs, 1.72e9 points/s against 1.64e9 for the earlier one-accumulator
    layout with CTA pairs in the same run (docs/speed.md). The kernel's own default
    (`wgmma.default_config`) adds `cross_tile` and `cross_wait` where the network allows. The
    other fields are opt-in variants, to be made defaults only by a measurement on the card."""

    slots: int | None = None  # weight ring slots, 32 KB each (None: wgmma.default_slots)
    # FlashAttention-3's ping-pong: the two compute warpgroups alternate by a barrier
    pingpong: bool = False
    # with pingpong: the second rendezvous after the GEMM's wait instead of after its issue,
    # so the other warpgroup issues its GEMM only once this one's is done (strict
    # alternation on the tensor cores, whatever order they take the two warpgroups'
    # instructions in; the issue-ordered ping-pong measured 0.97x the default, its warps
    # waiting at the rendezvous while the pipes stayed serialised). Measured slower on an H100
    # (1.49e9 against 1.65e9 in one run): one accumulator in flight a warpgroup hides only
    # about half of the other's sines (tools/wgmma_rate.py)
    pingpong_wait: bool = False
    # with pingpong_wait: the hand-over once all but the GEMM's last K-chunk group are done
    # (wgmma.wait_group 1), so the other warpgroup's GEMM is queued behind that last chunk
    # instead of after a round trip through the barrier on an idle tensor pipe. Measured
    # slower on an H100 (1.57e9 against 1.65e9 in one run)
    pingpong_early: bool = False
    # two accumulators a warpgroup: the next output block's GEMMs (and the next layer's, as
    # soon as their input block exists) are issued before this block's sines, so the tensor
    # cores work while the same warpgroup takes its sines. With all activations in registers
    # ptxas serialises its wgmma groups (C7512); with `act_split` it does not
    pipeline: bool = True
    # leading weight chunks (in order of use) loaded once per CTA and kept in shared memory
    # for all its tiles instead of streamed through the ring every tile (fewer L2 reads)
    resident: int = 0
    # registers a compute-warpgroup thread gets by setmaxnreg (the memory warpgroup gets
    # what is left of the launch's 168 x 384: 504 - 2 x regs, at least 24); 240 leaves the
    # default schedule 4 bytes of spills a thread, 232 leaves 56
    regs: int = 240
    # sine blocks whose sines run as a float32 polynomial on the FMA pipes
    # (`core.sine.turn_sin`) instead of the MUFU: 0 .. kc-1 the coordinate layer's 128-column
    # blocks, then kc + j the head's output blocks in `wgmma.blocks` order. A share of the
    # sines on the FMA pipes runs beside the MUFU's (1 MUFU op against ~9 FMA-pipe ops a sine)
    poly: tuple = ()
    # the GEMMs' operands (weight chunks and activations), "bfloat16" or "float16": the same
    # tensor-core rate, and f16's 3 more mantissa bits fit the kernel's values (activations
    # are sines in [-1, 1], the folded weights far inside f16's range); f32 accumulation.
    # float16 puts the field ~7x closer to f32 but measured slower on an H200 (1.65e9
    # against 1.73-1.75e9 points/s through fused_sdf, one run)
    operand: str = "bfloat16"
    # with operand float16: the `poly` blocks' polynomial in f16 pairs (two values an FMA-pipe
    # instruction, `core.sine.turn_sin_half`) after the range reduction in f32, ~6 FMA-pipe
    # instructions a sine instead of ~9. Measured slower on an H200 (1.51e9 points/s on three
    # of the seven sine blocks, 1.68e9 on the coordinate layer's, against 1.78-1.80e9 for the
    # default, one run)
    poly_half: bool = False
    # activations to bf16 by integer rounding (add half an ulp, keep the high 16 bits: ALU
    # ops) instead of the F2FP conversion; rounds half away from zero rather than to even
    int_pack: bool = False
    # CTAs a cluster: 2 runs the CTAs in pairs that take their weight chunks by one multicast
    # copy (each loads half of a chunk into both), half the weight traffic from L2; measured
    # 1.07x the unpaired CTAs with one accumulator, but no faster with the default schedule
    # (1.72e9 either way in one run on an H100), where ptxas spills 176 bytes a thread for
    # the pairs against 4
    cluster: int = 1
    # the width of the weight chunks and of the output blocks, 128 or 64: with 64 an
    # accumulator is 32 registers a thread instead of 64, so the two-accumulator `pipeline`
    # fits the compute warpgroups' registers (at 128, ptxas serialises its wgmma groups for
    # want of registers: C7512 in its report); a tile streams 4x as many chunks of a quarter
    # the size through a ring of 4x the slots. Measured slower on an H100 (7.2-8.9e8 against
    # 1.66e9 in one run): ptxas spills 0.5-1.5 KB a thread of the longer ring's state
    chunk: int = 128
    # pairs only: the compute warpgroups free a slot in their own CTA alone, and the memory
    # warpgroups relay that to the pair (one cluster-barrier arrival each) before refilling
    # it, so the compute path holds no peer addresses (at cluster=2, ptxas spills ~116 bytes
    # a thread there, reloaded beside every wgmma). Measured slower on an H100 (1.44e9
    # against 1.64e9 in one run): ptxas spills more and serialises the wgmma groups
    relay: bool = False
    # the activations in shared memory, the wgmma's A operand there instead of in registers
    # (two buffers a compute warpgroup: a layer's input and its output): frees the registers
    # that the input blocks and the next layer's output blocks hold (64 + 64 a thread), for
    # the two-accumulator `pipeline`; with chunk=64 it fits beside a ring of 8 slots. On an
    # H100 ptxas no longer reports C7512 for that schedule, but it ran at 1.13e9 against
    # 1.67e9 (by estimate, A and B from shared memory take all its bandwidth at 64 wide; at
    # 128 wide only a ring of 2 fits: 1.48e9)
    smem_act: bool = False
    # a hidden layer's last output block kept in one shared-memory buffer a compute warpgroup
    # (the next layer's last K chunk as a shared-memory A operand), its other blocks in
    # registers: with the two-accumulator `pipeline` the registers' peak falls from 224 a
    # thread (two accumulators, the input blocks and the next layer's first block) to 192,
    # beside the ring of 5 (the buffer is 16 KB a warpgroup). The buffer is rewritten only
    # once the GEMMs that read it are done (the layer's last block's wait). ptxas then keeps
    # the two accumulators' groups asynchronous: 1.69e9 points/s on an H100 against 1.54e9
    # for the two accumulators in registers in one run (1.72e9 unpaired in another)
    act_split: bool = True
    # with pipeline: one schedule across a CTA's tiles (`wgmma.tile_stream`): the next
    # tile's coordinate layer and its first GEMMs are issued before this tile's last block's
    # sines, so the tensor cores are not idle through those sines and the coordinate
    # layer's at every tile's start. Measured slower on an H200 (1.49e9 against 1.69e9 in
    # one run): the loop carries the next tile's coordinate block beside both accumulators,
    # and ptxas serialises the wgmma groups again (C7512)
    cross_tile: bool = False
    # with cross_tile: before the next tile's coordinate layer, wait for all but this tile's
    # last GEMM group, so the last layer's register A block is no longer live beside the
    # coordinate layer's f32 values (the plain cross_tile's register peak, where ptxas
    # serialises); the tensor cores keep that last group and then the next tile's first
    # GEMMs through the sines. With cross_tile, the kernel's default where the network allows
    # (`wgmma.default_config`): 1.75e9 points/s against 1.72e9 per tile in one run on an
    # H100, no C7512, 104 bytes of spills a thread (the per-tile schedule: 4)
    cross_wait: bool = False

    def __post_init__(self):
        if not isinstance(self.poly, tuple) or not all(
            isinstance(b, int) and b >= 0 for b in self.poly
        ):
            raise ValueError(
                f"WgmmaConfig.poly must be a tuple of sine-block indices >= 0, got {self.poly!r}"
            )
        if self.operand not in ("bfloat16", "float16"):
            raise ValueError(
                f"WgmmaConfig.operand must be 'bfloat16' or 'float16', got {self.operand!r}"
            )
        if self.int_pack and self.operand != "bfloat16":
            raise ValueError("WgmmaConfig.int_pack rounds to bfloat16: it needs operand='bfloat16'")
        if self.poly_half and self.operand != "float16":
            raise ValueError("WgmmaConfig.poly_half needs operand='float16'")
        if self.relay and self.cluster != 2:
            raise ValueError("WgmmaConfig.relay needs cluster=2 (it relays between CTA pairs)")
        if self.chunk not in (64, 128):
            raise ValueError(f"WgmmaConfig.chunk must be 64 or 128, got {self.chunk!r}")
        if self.cluster not in (1, 2):
            raise ValueError(f"WgmmaConfig.cluster must be 1 or 2, got {self.cluster!r}")
        if self.slots is not None and (not isinstance(self.slots, int) or self.slots < 1):
            raise ValueError(
                f"WgmmaConfig.slots must be a positive integer or None, got {self.slots!r}"
            )
        if not isinstance(self.resident, int) or self.resident < 0:
            raise ValueError(f"WgmmaConfig.resident must be >= 0, got {self.resident!r}")
        if not isinstance(self.regs, int) or self.regs % 8 or not 168 <= self.regs <= 240:
            raise ValueError(
                f"WgmmaConfig.regs must be a multiple of 8 in 168..240, got {self.regs!r}"
            )
        if self.pingpong_wait and not self.pingpong:
            raise ValueError("WgmmaConfig.pingpong_wait needs pingpong=True")
        if self.pingpong_early and not self.pingpong_wait:
            raise ValueError("WgmmaConfig.pingpong_early needs pingpong_wait=True")
        if self.cross_tile and (not self.pipeline or self.smem_act):
            raise ValueError(
                "WgmmaConfig.cross_tile needs pipeline=True and the activations in registers "
                "(smem_act=False: the next tile's coordinate layer would overwrite a buffer "
                "under this tile's last GEMMs)"
            )
        if self.cross_wait and not self.cross_tile:
            raise ValueError("WgmmaConfig.cross_wait needs cross_tile=True")
        if self.act_split and self.smem_act:
            raise ValueError(
                "WgmmaConfig: act_split and smem_act are two layouts of the activations "
                "(act_split is on by default: pass act_split=False with smem_act=True)"
            )
        if self.pingpong and self.pipeline:
            raise ValueError(
                "WgmmaConfig: pingpong and pipeline are two different schedules (pipeline is "
                "on by default: pass pipeline=False with pingpong=True)"
            )
