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


def pallas_width(n: int) -> bool:
    """Whether a layer width suits the Pallas training kernels (Triton blocks: a power of
    two, at least 16)."""
    return n >= 16 and n & (n - 1) == 0


__all__ = ["mufu", "on_gpu", "pallas_width"]
