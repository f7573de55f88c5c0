"""The sine of the SIREN layers: XLA's, or a polynomial one built of multiply/add/round/select
that XLA fuses into neighbouring elementwise work (`sine="fast"`). The Pallas kernels use the
GPU's hardware sine instead (vsm_jax.kernels)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

SINES = ("exact", "fast")


def fast_sin(x):
    """sin(x) from x = k pi + r, |r| <= pi/2 (three-part Cody-Waite pi), odd Taylor series to
    r^11: |error| < 2e-7 for |x| < 300, built of plain multiply/add/round/select."""
    k = jnp.round(x * (1.0 / math.pi))
    r = x - k * 3.140625
    r = r - k * 9.67502593994140625e-4
    r = r - k * 1.509957990978376432e-7
    r2 = r * r
    p = -2.5052108e-08
    p = p * r2 + 2.7557319e-06
    p = p * r2 - 1.9841270e-04
    p = p * r2 + 8.3333333e-03
    p = p * r2 - 1.6666667e-01
    s = r + r * r2 * p
    return jnp.where((k.astype(jnp.int32) & 1) == 1, -s, s)


def fast_sincos(x):
    """(sin x, cos x) sharing one range reduction: x = n pi/2 + r, |r| <= pi/4 (three-part
    Cody-Waite pi/2), Taylor polynomials to r^9 / r^10: |error| < 3e-7 for |x| < 300, plain
    multiply/add/round/select that XLA fuses into the neighbouring elementwise work."""
    n = jnp.round(x * (2.0 / math.pi))
    r = x - n * 1.5703125
    r = r - n * 4.837512969970703125e-4
    r = r - n * 7.549789948768648e-8
    r2 = r * r
    s = 2.7557319e-06
    s = s * r2 - 1.9841270e-04
    s = s * r2 + 8.3333333e-03
    s = s * r2 - 1.6666667e-01
    s = r + r * r2 * s
    c = -2.7557319e-07
    c = c * r2 + 2.4801587e-05
    c = c * r2 - 1.3888889e-03
    c = c * r2 + 4.1666667e-02
    c = c * r2 - 0.5
    c = 1.0 + r2 * c
    q = n.astype(jnp.int32) & 3
    sin = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    cos = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    return sin, cos


def sin(x, sine: str):
    return fast_sin(x) if sine == "fast" else jnp.sin(x)


def sincos(z, sine: str):
    return fast_sincos(z) if sine == "fast" else (jnp.sin(z), jnp.cos(z))


# sin(2 pi r) = r P(r^2) on |r| <= 1/2, odd minimax of degree 7 (fitted by Lawson's iteration
# in float64): |error| < 2.6e-4, an eighth of the bf16 rounding it is followed by in the GEMM
# kernels. Highest power first.
TURN_SIN_COEFFS = (-56.08685302734375, 77.93052673339844, -41.09375, 6.2786359786987305)
_ROUND = 12582912.0  # 1.5 * 2**23: t + _ROUND - _ROUND is t rounded to an integer (|t| < 2**22)


def turn_sin(t):
    """sin(2 pi t) for t in turns, of float32 multiply/add alone (no special-function unit, no
    rounding instruction): t - round(t) by the 1.5 * 2**23 trick, then the odd polynomial.
    |error| < 2.6e-4 for |t| < 2**21. The Mosaic GPU kernel gives some of its sines to this so
    that the FMA pipes take a share of the MUFU's work (`WgmmaConfig.poly`). For that kernel
    and numpy only: XLA's simplifier folds (t + c) - c to t, so under jit it returns garbage;
    the kernel's LLVM keeps IEEE order (contraction is its only fast-math flag)."""
    r = t - ((t + _ROUND) - _ROUND)
    s = r * r
    c = TURN_SIN_COEFFS
    p = c[0] * s + c[1]
    p = p * s + c[2]
    p = p * s + c[3]
    return p * r


def turn_sin_half(t):
    """sin(2 pi t) for t in turns, as `turn_sin` but with the polynomial in float16 (t float32
    in, float16 out): the range reduction t - round(t) stays in f32 (|t| of a few turns
    would lose its fraction in f16's 11 bits), then the odd polynomial runs on f16 pairs, two
    values an FMA-pipe instruction. |error| < 4e-3 for |t| < 2**21, a median of 3.4e-4: at
    worst twice the bf16 rounding of a sine, in the median a sixth of it (f16 rounding of
    the intermediate terms). For the Mosaic GPU kernel's float16 operands
    (`WgmmaConfig.poly_half`) and numpy; like `turn_sin`, not under XLA's jit."""
    r = (t - ((t + _ROUND) - _ROUND)).astype(jnp.float16)
    s = r * r
    c = [np.float16(v) for v in TURN_SIN_COEFFS]
    p = c[0] * s + c[1]
    p = p * s + c[2]
    p = p * s + c[3]
    return p * r
