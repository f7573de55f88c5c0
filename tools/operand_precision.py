"""The forward field's error against the f32 model for the GEMMs' operand types, in float64
numpy: the shipped model at one pose, its weights and activations rounded to bf16, f16 or
e4m3 (fp8, a per-column scale for the weights) before each head GEMM, f32-exact elsewhere,
and f16 with the sines of chosen layers by the f16-pair polynomial (`core.sine.turn_sin_half`).
Runs on a CPU in about a minute; the kernels' own errors come from the GPU probe.

    python tools/operand_precision.py [POINTS] [--json OUT]
"""

import argparse
import json

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np

import vsm_jax as V
from vsm_jax.core import model as M
from vsm_jax.core.fieldgrad import folded_layers
from vsm_jax.core.sine import turn_sin_half


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("points", nargs="?", type=int, default=200_000)
    ap.add_argument("--json", help="write the table as JSON here")
    a = ap.parse_args()
    if a.points < 1:
        ap.error(f"POINTS must be at least 1, got {a.points}")
    params = V.load_pretrained()
    q = jnp.asarray([0.3, -0.2, 0.5, 0.1], jnp.float32)  # the GPU probe's pose
    k = np.asarray(M.kinematic_features(params, q)).reshape(1, -1)
    ws, bs, wo, bo = jax.tree.map(np.asarray, folded_layers(params, jnp.asarray(k)))
    n = params["norm"]
    scale = float(np.asarray(n["scale"]))
    rng = np.random.default_rng(0)
    x = rng.uniform([-0.45, -0.45, 0], [0.45, 0.45, 0.84], (a.points, 3))
    xn = (x - np.asarray(n["center"], np.float64)) * scale

    def rnd(t, dt, per_col=False):
        if dt is None:
            return t
        if dt == "e4m3":  # scaled to e4m3's largest finite value, 448
            m = np.abs(t).max(axis=0, keepdims=True) if per_col else 1.0
            return (t * (448 / m)).astype(ml_dtypes.float8_e4m3fn).astype(np.float64) * (m / 448)
        return t.astype(dt).astype(np.float64)

    def field(act=None, wdt=None, fp8=(), poly=()):
        """fp8: head layers (1..) in e4m3; poly: layers (0..) whose sines are turn_sin_half."""

        def sine(z, i):
            if i in poly:
                return turn_sin_half((z / (2 * np.pi)).astype(np.float32)).astype(np.float64)
            return np.sin(z)

        h = sine(xn @ ws[0].astype(np.float64) + bs[0], 0)
        for i in range(1, len(ws)):
            b = bs[i][0] if bs[i].ndim == 2 else bs[i]
            w = ws[i].astype(np.float64)
            if i in fp8:
                z = rnd(h, "e4m3") @ rnd(w, "e4m3", per_col=True) + b
            else:
                z = rnd(h, act) @ rnd(w, wdt) + b
            h = sine(z, i)
        return h @ wo + bo

    ref = field()
    bf, f16 = ml_dtypes.bfloat16, np.float16
    rows = {
        "bf16": dict(act=bf, wdt=bf),
        "f16": dict(act=f16, wdt=f16),
        "f16, layer 2's sines by the f16-pair polynomial": dict(act=f16, wdt=f16, poly=(2,)),
        "f16, every sine by the f16-pair polynomial": dict(act=f16, wdt=f16, poly=(0, 1, 2, 3)),
        "bf16, layers 2 and 3 in e4m3": dict(act=bf, wdt=bf, fp8=(2, 3)),
        "e4m3 every head layer": dict(act=bf, wdt=bf, fp8=(1, 2, 3)),
    }
    out = []
    print(f"{a.points} points, one pose; |field - f32 field| in mm")
    for name, kw in rows.items():
        e = np.abs(field(**kw) - ref) / scale * 1e3
        r = dict(operands=name, max_mm=float(e.max()), median_mm=float(np.median(e)))
        r["p99_mm"] = float(np.percentile(e, 99))
        out.append(r)
        print(
            f"  {name:50s} max {r['max_mm']:7.3f}  median {r['median_mm']:.4f}  p99 {r['p99_mm']:.3f}"
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(
                {"points": a.points, "pose": np.asarray(q).tolist(), "rows": out}, f, indent=1
            )


if __name__ == "__main__":
    main()
