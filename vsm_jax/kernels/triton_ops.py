"""Small pieces the Pallas (Triton) kernels share: where they run, the hardware sine, the
widths their blocks take."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def on_gpu() -> bool:
    return jax.default_backend() == "gpu"


def mufu(op: str, z):
    """The GPU's hardware sin.approx / cos.approx (MUFU) on an f32 tile, by inline PTX."""
    from jax.experimental.pallas import triton as plgpu  # a GPU backend's module

    (out,) = plgpu.elementwise_inline_asm(
        f"{op}.approx.f32 $0, $1;",
        args=[z],
        constraints="=f,f",
        pack=1,
        result_shape_dtypes=[jax.ShapeDtypeStruct(z.shape, jnp.float32)],
    )
    return out


def coord_tile(xs, w0_ref, b0_ref, cols):
    """The coordinate layer x W0 + b0 (K = 3) for a tile of points and the columns `cols`, on
    the FMA pipes in f32: a K = 3 GEMM would waste a tensor-core tile, and bf16 inputs would
    cost ~1e-2 rad of phase at omega0 = 30. xs: the tile's three coordinates, (bm,) each."""
    return (
        xs[0][:, None] * w0_ref[0, cols][None, :]
        + xs[1][:, None] * w0_ref[1, cols][None, :]
        + xs[2][:, None] * w0_ref[2, cols][None, :]
        + b0_ref[cols][None, :]
    )


def pallas_width(n: int) -> bool:
    """Whether a layer width suits the Pallas training kernels (Triton blocks: a power of
    two, at least 16)."""
    return n >= 16 and n & (n - 1) == 0


__all__ = ["coord_tile", "mufu", "on_gpu", "pallas_width"]
