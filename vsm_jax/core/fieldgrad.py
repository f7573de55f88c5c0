"""The field and its x-gradient with a hand-written backward pass: the training step's core.

The loss needs f and g = grad_x f at every point, and training needs the parameter gradient
of a loss of both. `jax.grad` of `jax.grad` gets there by differentiating the x-gradient's
own backward pass: XLA then runs tens of elementwise kernels over every 256-wide activation
(sine, cosine, their products and the second-order terms, each a pass over HBM), and those
passes, not the GEMMs, set the step time on a GPU (README, Speed).

Here the forward computes f and g in one reverse sweep and keeps, per layer, sin z, cos z,
the sweep's pre-product e and its product d = cos z * e (optionally in bf16); the VJP is
written out below. Per layer that is 4 GEMMs of the point batch (forward, x-sweep, and the
two adjoint sweeps) plus 2 for the weight gradient, and a handful of elementwise passes
that XLA fuses around them (or, with the Pallas GEMM step, that run inside the GEMM kernels).

Layers in folded form (omega0 in the weights, x normalised): layer 0 is the coordinate layer
z0 = x W0 + b0 (3 -> C); head layers i = 1..L: z_i = h_{i-1} W_i + b_i with b_1 the pose's
share q = omega0 (b + k W_k) of the first head layer (kinematic features k); h_i = sin z_i;
f = h_L w + b_out. The x-sweep: d_L = cos z_L * w, e_{i-1} = d_i W_i^T, d_{i-1} = cos z_{i-1}
* e_{i-1}, g = d_0 W0^T.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from vsm_jax.core.model import config_from_params
from vsm_jax.core.parts import PART_KEY
from vsm_jax.core.sine import fast_sincos, sincos

_F32 = jax.lax.Precision.HIGHEST  # the coordinate products: true f32, not TF32


def _mm(a, w, dt, out=jnp.float32):  # (P, N, K) @ (K, M)
    return jnp.einsum("pnk,km->pnm", a.astype(dt), w.astype(dt), preferred_element_type=out)


def _coord_mm(a, w):
    """a (P, N, 3) @ w (3, C) as three f32 multiply-adds: exact f32 (a GPU's f32 GEMM runs in
    TF32 by default, ~1e-2 rad of phase at omega0 = 30), and elementwise, so XLA fuses it into
    its consumers; as a K = 3 GEMM it wrote its f32 output to HBM for them to read back."""
    return a[..., 0:1] * w[0] + a[..., 1:2] * w[1] + a[..., 2:3] * w[2]


def _wgrad(a, b, dt):  # sum over poses and points of a^T b: (K, M)
    return jnp.einsum("pnk,pnm->km", a.astype(dt), b.astype(dt), preferred_element_type=jnp.float32)


# The four GEMM + elementwise steps of the sweeps, named by their elementwise part:
#   "sincos"  forward layer      z = h W + b       -> (sin z, cos z)
#   "out"     the last forward layer and the output layer's two vector products, fused
#             (`fuse_out`, on in the gpu preset): z_L = h W_L + b_L -> (sin z_L, cos z_L,
#             d_L = cos z_L w) and f's share sin z_L . w over the step's columns; ins
#             carries w = w_out
#   "mul"     x-sweep            e = d W^T         -> (e, cos z_prev * e)
#   "mul2"    first adjoint      d̄ = ē W           -> (c̄ = d̄ e, ē' = d̄ cos z)
#   "zbar"    second adjoint     h̄ = z̄ W^T         -> z̄' = h̄ cos z - c̄ sin z
#   "last"    the last layer's first adjoint and the start of the second, fused
#             (`fuse_last`, on in the gpu preset): d̄ = ē W_L -> z̄_L = w (f̄ cos z_L -
#             d̄ sin z_L), with the sums
#             over each pose's points of z̄_L (bias gradient) and of d̄ cos z_L + f̄ sin z_L
#             (output weights' gradient); b carries w = w_out, ins (cos z_L, sin z_L, f̄)
# In XLA each is a GEMM and a fusion around it (the GEMM's output goes to HBM and back); with
# gemm=PallasGemm() each is one Pallas kernel that applies `epilogue` to the accumulator on
# chip (vsm_jax.kernels.fused.mm_epilogue). Activations are (P, N, width); b is (M,) or per pose (P, M).
# The weight gradients are sums over all points of a^T b (K = the point batch): XLA GEMMs, or,
# with a gemm that has a `wgrad(pairs, dt)` (the Pallas kernels' `wgrad_sum`), one call a
# layer over both of its pairs.
#   "mul0", "zbar0"  the x-sweep's and the second adjoint's steps into the coordinate layer
#             with its sin z0 and cos z0 formed again from x (`coord_recompute`): ins[0] is
#             (x, W0, b0), which the step turns into z0 = x W0 + b0 for the epilogue, instead
#             of the c0 (and s0) tiles a forward step wrote
N_OUT = {"sincos": 2, "out": 3, "mul": 2, "mul2": 2, "zbar": 1, "last": 1, "mul0": 2, "zbar0": 1}
COORD_KINDS = ("mul0", "zbar0")


def _sincos_exact(z):
    return jnp.sin(z), jnp.cos(z)


def epilogue(kind, acc, ins, sincos=None, vecs=()):
    """The elementwise part of step `kind` on the f32 GEMM result acc; ins are the tiles it
    reads (residuals), sincos the (sin, cos) function of the forward step, vecs the column
    vectors it reads ("last", "out": w_out). "last" returns z̄_L and the output weights'
    gradient term, whose sums over points the caller takes (the second is not stored); "out"
    returns sin z, cos z, d = cos z w and the row sums of sin z w (f's share of these columns)."""
    f32 = jnp.float32
    if kind == "out":
        h, c = epilogue("sincos", acc, (), sincos)
        (w,) = vecs
        return h, c, c * w, jnp.sum(h * w, axis=-1)
    if kind == "last":
        c, h, fb = (t.astype(f32) for t in ins)
        (w,) = vecs
        return w * (fb * c - acc * h), acc * c + fb * h
    if kind == "sincos":
        return (sincos or _sincos_exact)(acc)
    if kind == "mul":
        return acc, ins[0].astype(f32) * acc
    if kind == "mul0":  # ins[0] is z0 (f32): cos z0 formed here, not read
        return acc, (sincos or _sincos_exact)(ins[0])[1] * acc
    if kind == "zbar0":  # ins (z0, c̄0): sin z0 and cos z0 formed here, not read
        s, c = (sincos or _sincos_exact)(ins[0])
        return (acc * c - ins[1].astype(f32) * s,)
    if kind == "mul2":
        return acc * ins[0].astype(f32), acc * ins[1].astype(f32)
    if kind == "zbar":
        c, cb, h = (t.astype(f32) for t in ins)
        return (acc * c - cb * h,)
    raise ValueError(f"unknown step {kind!r}")


@dataclasses.dataclass(frozen=True)
class XlaGemm:
    """The sweeps' GEMM + elementwise steps in XLA: a GEMM and a fusion around it. A frozen
    (hashable) value, passed to `field_and_grad` as `gemm`; the Pallas version with the same
    call is `vsm_jax.kernels.fused.PallasGemm`.

    out_f32: the backward GEMMs (x-sweep e, adjoints d̄ and h̄) write their outputs in f32
    rather than the residual dtype. Off by default: f32 accumulation inside the GEMM and half
    the HBM bytes out and back in for bf16; only the forward pre-activations z stay f32 (|z| of
    several rad: bf16 would cost ~1e-2 rad of phase)."""

    out_f32: bool = False
    fuse_last: bool = False  # the "last" step: z̄_L and its sums from the GEMM in one pass
    fuse_out: bool = False  # the "out" step: f and d_L from the last layer's GEMM
    # sin z0 and cos z0 not kept: the steps that read them form them again from x ("mul0",
    # "zbar0")
    coord_recompute: bool = False

    def __call__(self, kind, a, w, b, ins, dt, rdt, sine):
        if kind == "last":  # b is w_out; ins (cos z_L, sin z_L, f̄ (P, N))
            acc = _mm(a, w, dt)
            z, gw = epilogue(kind, acc, (ins[0], ins[1], ins[2][..., None]), vecs=(b,))
            return z.astype(rdt), jnp.sum(z, axis=1), jnp.sum(gw, axis=1)
        if kind == "out":  # ins (w_out,); f (P, N) f32
            acc = _mm(a, w, dt) + (b[:, None, :] if b.ndim == 2 else b)
            *hcd, f = epilogue(kind, acc, (), lambda z: sincos(z, sine), vecs=ins)
            return (*(t.astype(rdt) for t in hcd), f)
        if kind in COORD_KINDS:  # (x, W0, b0) -> z0, fused by XLA into the epilogue
            x, w0, b0 = ins[0]
            ins = (_coord_mm(x, w0) + b0, *ins[1:])
        out = jnp.float32 if (kind == "sincos" or self.out_f32) else rdt
        acc = _mm(a, w, dt, out).astype(jnp.float32)
        if b is not None:
            acc = acc + (b[:, None, :] if b.ndim == 2 else b)
        outs = epilogue(kind, acc, ins, lambda z: sincos(z, sine))
        return tuple(t.astype(rdt) for t in outs)


def _step(kind, a, w, b, ins, dt, rdt, sine, gemm):
    """One step: epilogue(a @ w (+ b), *ins), outputs in the residual dtype. A gemm may return
    z̄'s sums over each pose's points (P, M) after the "zbar" output, for the bias gradient,
    which otherwise the backward pass takes itself."""
    return gemm(kind, a, w, b, ins, dt, rdt, sine)


def _forward(ws, bs, w_out, x, dt, rdt, sine, gemm):
    """f (P, N), g (P, N, 3) and the residuals. ws[i] (K_i, M_i); bs[i] (M_i,) or, for the
    first head layer, (P, M_1). A gemm with a `forward` (the Pallas kernels' sweeps) runs
    it all in its own kernels."""
    if getattr(gemm, "forward", None) is not None:
        return gemm.forward(ws, bs, w_out, x, dt, rdt)
    f32 = jnp.float32
    n_sc = len(ws) - 1 if getattr(gemm, "fuse_out", False) else len(ws)
    coord = getattr(gemm, "coord", None) if n_sc > 1 else None
    recompute = getattr(gemm, "coord_recompute", False)
    if coord is not None:  # layers 0 and 1 in one step: sin z0 not read back from HBM
        s0, c0, s1, c1 = coord(x, ws[0], bs[0], ws[1], bs[1], dt, rdt)
        hs, cs = [s0, s1], [c0, c1]
    else:
        # the coordinate layer (K = 3) in full f32, as the Pallas kernels take it on the FMA
        # pipes: x's phase needs the precision
        s, c = sincos(_coord_mm(x, ws[0]) + bs[0], sine)
        hs, cs = [s.astype(rdt)], [c.astype(rdt)]
    for w, b in zip(ws[len(hs) : n_sc], bs[len(hs) : n_sc]):
        s, c = _step("sincos", hs[-1], w, b, (), dt, rdt, sine, gemm)
        hs.append(s)
        cs.append(c)
    if n_sc < len(ws):  # f and d_L from the last layer's accumulator: h_L, c_L not read back
        s, c, d, f = _step("out", hs[-1], ws[-1], bs[-1], (w_out,), dt, rdt, sine, gemm)
        hs.append(s)
        cs.append(c)
    else:
        f = jnp.einsum("pnm,m->pn", hs[-1].astype(f32), w_out)
        d = (cs[-1].astype(f32) * w_out).astype(rdt)
    es, ds = [], [d]
    for i in range(len(ws) - 1, 0, -1):
        if i == 1 and recompute:  # cos z0 from x in the step
            e, d = _step("mul0", d, ws[1].T, None, ((x, ws[0], bs[0]),), dt, rdt, sine, gemm)
        else:
            e, d = _step("mul", d, ws[i].T, None, (cs[i - 1],), dt, rdt, sine, gemm)
        es.insert(0, e)
        ds.insert(0, d)
    g = jnp.einsum("pnm,km->pnk", d.astype(f32), ws[0], precision=_F32)  # full f32 too
    if recompute:  # not kept: the backward forms them again from x
        hs[0] = cs[0] = None
    return f, g, (hs, cs, es, ds)


def _field_grad_fwd(ws, bs, w_out, b_out, x, dt, rdt, sine, gemm):
    f, g, res = _forward(ws, bs, w_out, x, dt, rdt, sine, gemm)
    return (f + b_out, g), (ws, bs, w_out, x, res)


def _field_grad_bwd(dt, rdt, sine, gemm, saved, cot):
    ws, bs, w_out, x, (hs, cs, es, ds) = saved
    f_bar, g_bar = cot
    L = len(ws) - 1
    f32 = lambda t: t.astype(jnp.float32)  # noqa: E731
    gw = [None] * (L + 1)
    gb = [None] * (L + 1)
    # gw_i = ē_{i-1}^T d_i + h_{i-1}^T z̄_i: two XLA GEMMs, or (gemm.wgrad) one kernel a
    # layer once both pairs exist
    wgrad = getattr(gemm, "wgrad", None)
    pairs = [[] for _ in range(L + 1)]
    # a gemm with fuse_wgrad forms both terms in the "mul2"/"last" and "zbar" kernels that
    # hold their operands, and returns each after the step's outputs
    fw = getattr(gemm, "fuse_wgrad", False)
    fuse_last = getattr(gemm, "fuse_last", False)
    if fw:
        wgrad = None

    # Adjoint of the x-sweep, from g back to d_L: d̄_0 = ḡ W0, then per layer
    # c̄_i = d̄_i e_i (kept for the second sweep) and ē_i = d̄_i c_i, d̄_{i+1} = ē_i W_{i+1}.
    d_bar = _coord_mm(g_bar, ws[0])  # fused into c̄_0 and ē_0 below: d̄_0 not in HBM
    gw[0] = jnp.einsum("pnk,pnm->km", g_bar, f32(ds[0]))  # g = d_0 W0^T
    c_bar = [(d_bar * f32(es[0])).astype(rdt)]
    recompute = cs[0] is None  # sin z0, cos z0 formed again from x where they are read
    if recompute:  # XLA fuses them into their consumers here: z0 not in HBM
        h0, c0 = sincos(_coord_mm(x, ws[0]) + bs[0], sine)
        hs, cs = [h0, *hs[1:]], [c0, *cs[1:]]
    e_bar = (d_bar * f32(cs[0])).astype(rdt)
    for i in range(L):
        if fw and (i + 1 < L or fuse_last):
            pass  # the term comes from the step below (or "last")
        elif wgrad is None:
            gw[i + 1] = _wgrad(e_bar, ds[i + 1], dt)
        else:
            pairs[i + 1].append((e_bar, ds[i + 1]))
        if i + 1 < L:
            cb, e_bar, *gwt = _step(
                "mul2", e_bar, ws[i + 1], None, (es[i + 1], cs[i + 1]), dt, rdt, sine, gemm
            )
            c_bar.append(cb)
            if gwt:
                gw[i + 1] = gwt[0]
    gbo = jnp.sum(f_bar)
    if fuse_last:
        # d̄_L, c̄_L = d̄_L w_out, z̄_L and the sums for gb_L and gw_out in one step: d̄_L
        # (f32) never reaches HBM
        z_bar, z_sum, gwo_sum, *gwt = _step(
            "last", e_bar, ws[L], w_out, (cs[L], hs[L], f_bar), dt, rdt, sine, gemm
        )
        if gwt:
            gw[L] = gwt[0]
        gwo = jnp.sum(gwo_sum, axis=0)
    else:
        d_bar = _mm(e_bar, ws[L], dt)  # d_L = c_L w_out: w_out is a vector, no epilogue
        c_bar_L = (d_bar * w_out).astype(rdt)
        gwo = jnp.einsum("pnm->m", d_bar * f32(cs[L])) + jnp.einsum("pn,pnm->m", f_bar, f32(hs[L]))
        # Adjoint of the forward pass, from f (and every c̄_i) back to x.
        h_bar = f_bar[..., None] * w_out
        z_bar = (h_bar * f32(cs[L]) - f32(c_bar_L) * f32(hs[L])).astype(rdt)
        z_sum = None  # z̄'s sums over each pose's points, where the step returned them
    for i in range(L, -1, -1):
        zf = f32(z_bar)
        if z_sum is None:
            z_sum = jnp.sum(zf, axis=1)
        gb[i] = z_sum if bs[i].ndim == 2 else jnp.sum(z_sum, axis=0)
        if i > 0:
            if fw:
                pass  # h_{i-1}^T z̄_i comes from the step below
            elif wgrad is None:
                gw[i] = gw[i] + _wgrad(hs[i - 1], z_bar, dt)
            else:
                gw[i] = wgrad(pairs[i] + [(hs[i - 1], z_bar)], dt)
            if i == 1 and recompute:  # sin z0 and cos z0 from x in the step
                kind, ins = "zbar0", ((x, ws[0], bs[0]), c_bar[0])
            else:
                kind, ins = "zbar", (cs[i - 1], c_bar[i - 1], hs[i - 1])
            z_bar, *rest = _step(kind, z_bar, ws[i].T, None, ins, dt, rdt, sine, gemm)
            if fw:
                *rest, gwt = rest
                gw[i] = gw[i] + gwt
            z_sum = rest[0] if rest else None
        else:
            gw[0] = gw[0] + jnp.einsum("pnk,pnm->km", x, zf)
            x_bar = jnp.einsum("pnm,km->pnk", zf, ws[0])
    return gw, gb, gwo, gbo, x_bar


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6, 7, 8))
def _field_grad(ws, bs, w_out, b_out, x, dt, rdt, sine, gemm):
    f, g, _ = _forward(ws, bs, w_out, x, dt, rdt, sine, gemm)
    return f + b_out, g


_field_grad.defvjp(_field_grad_fwd, _field_grad_bwd)


def body_config(params: dict):
    """The network's config, with a clear error where the hand-written field (field_and_grad
    and the fused kernels) does not apply."""
    cfg = config_from_params(params)
    if PART_KEY in params:
        raise NotImplementedError(
            "the hand-written field and the fused kernels cover the body's network, not an "
            "attached part: use query_sdf for recovered models (vsm_jax.attach)"
        )
    if cfg.coord_layers != 1:
        raise NotImplementedError(
            "the hand-written field and the fused kernels support one coordinate layer (the "
            "paper's)"
        )
    return cfg


def folded_layers(params: dict, k):
    """The layers in the folded form of the module docstring, for poses with kinematic
    features k (P, kin_width): weights ws[i] and biases bs[i] with omega0 folded in (bs[1]
    per pose: the first head layer's bias plus the features' share, (P, M)), and the output
    layer's w_out (M,), b_out (); normalised units (x normalised, f in normalised units)."""
    cfg = body_config(params)
    net, om = params["net"], params["norm"]["omega0"]
    C = net["coord_0"]["kernel"].shape[1]
    w1 = net["head_0"]["kernel"] * om
    ws = [net["coord_0"]["kernel"] * om, w1[:C]]
    bs = [net["coord_0"]["bias"] * om, net["head_0"]["bias"] * om + k @ w1[C:]]
    for i in range(1, cfg.head_layers):
        ws.append(net[f"head_{i}"]["kernel"] * om)
        bs.append(net[f"head_{i}"]["bias"] * om)
    return ws, bs, net["out"]["kernel"][:, 0], net["out"]["bias"][0]


def field_and_grad(
    params: dict,
    x,
    k,
    matmul_dtype: str = "float32",
    residual_dtype: str = "float32",
    sine: str = "exact",
    gemm=XlaGemm(),
):
    """The self-model's field in normalised units, f (P, N), and its x-gradient g (P, N, 3)
    (dimensionless: the scale is isotropic, so it is also the metric gradient) at x (P, N, 3)
    metres for poses with kinematic features k (P, kin_width). Differentiable in params, x
    and k by the hand-written VJP above; the same values as `jax.value_and_grad` of
    `model.sdf_from_features` (times the scale). matmul_dtype / residual_dtype: "float32" or
    "bfloat16" for the point-batch GEMMs' inputs and the kept activations. gemm: the sweeps'
    GEMM + elementwise step, a frozen callable (`XlaGemm`, or the Pallas kernels'
    `vsm_jax.kernels.fused.PallasGemm`)."""
    cfg = body_config(params)
    dts = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
    if (
        matmul_dtype not in dts
        or residual_dtype not in dts
        or sine not in ("exact", "fast")
        or not callable(gemm)
    ):
        raise ValueError(
            f"matmul_dtype/residual_dtype must be float32 or bfloat16, sine exact or fast and "
            f"gemm a GEMM step (XlaGemm() or kernels.fused.PallasGemm()); got {matmul_dtype!r}, "
            f"{residual_dtype!r}, {sine!r}, {gemm!r}"
        )
    if x.ndim != 3 or x.shape[-1] != 3 or k.shape != (x.shape[0], cfg.kin_width):
        raise ValueError(
            f"field_and_grad takes x (P, N, 3) metres and kinematic features k (P, "
            f"{cfg.kin_width}); got {x.shape} and {k.shape}"
        )
    ws, bs, w_out, b_out = folded_layers(params, k)
    n = params["norm"]
    x_n = (x - n["center"]) * n["scale"]
    return _field_grad(
        ws, bs, w_out, b_out, x_n, dts[matmul_dtype], dts[residual_dtype], sine, gemm
    )


__all__ = ["XlaGemm", "fast_sincos", "field_and_grad"]
