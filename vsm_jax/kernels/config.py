"""The Pallas training kernels' configuration, a frozen (hashable) value passed to them: jit's
cache sees it, so two configs never share a compiled step."""

from __future__ import annotations

import dataclasses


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

    def __post_init__(self):
        for name in ("block", "num_warps", "stages"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"KernelConfig.{name} must be a positive integer, got {v!r}")
