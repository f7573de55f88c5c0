"""Device probe for the fused Pallas forward kernel: one configuration per process (so a
hung compile cannot take the rest down), compile timed apart from the steady state, the
error against the XLA model in f32, one JSON line appended to OUT/fused_probe.jsonl.

    python3 tools/gpu_fused_probe.py OUT_DIR {trivial|xla|wgmma[:OPTS]|BLOCK:SPLIT:WARPS:STAGES[:exact|:raw][:f16]} [POINTS]

wgmma's OPTS (`vsm_jax.kernels.config.WgmmaConfig`, changed from its defaults; each record's
`config` names the whole configuration), colon-separated: a number = weight ring
slots, serial = one accumulator and the activations in registers (with
wgmma:serial:cl2:r232 the layout before the two-accumulator default), pp = ping-pong, ppw = the ping-pong alternating after each GEMM's wait, ppe = the
same handing over before the GEMM's last K chunk is done, pipe = two
accumulators (`pipeline`), resN = N resident chunks, rN = N registers a compute thread,
polyA,B,.. = sine blocks A, B, .. by the FMA-pipe polynomial, f16 = float16 operands,
ph = with f16, the polynomial in f16 pairs,
ipack = bf16 by integer rounding, clN = CTAs a cluster (weights multicast), chN = N-wide
weight chunks and output blocks, relay = slot releases relayed between a pair's memory
warpgroups, sa = activations in shared memory (the wgmma A operand), split = a
layer's last block alone there, xt = the two-accumulator schedule across tiles, xtw = the same waiting for all but one
GEMM group before the next tile's start, smsN = N persistent
CTAs (e.g. wgmma:pipe:r240, wgmma:res2:4, wgmma:pipe:poly2,4,6, wgmma:cl2:sms128,
wgmma:ch64:pipe:sa, wgmma:pp:6).
"""

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def steady(fn, *args, reps=10):
    jax.block_until_ready(fn(*args))
    t = time.perf_counter()
    for _ in range(reps):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t) / reps


def median_call(fn, *args, reps=9):
    """Median seconds of single synchronised calls (the spread of `steady`'s mean)."""
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def wgmma_config(what):
    """wgmma[:OPTS] -> a WgmmaConfig (see the module docstring)."""
    from vsm_jax.kernels.config import WgmmaConfig

    kw = {}
    for t in what.split(":")[1:]:
        if t.isdigit():
            kw["slots"] = int(t)
        elif t == "serial":  # one accumulator, the activations in registers
            kw["pipeline"] = kw["act_split"] = False
        elif t == "pp":
            kw["pingpong"] = True
        elif t == "ppw":
            kw["pingpong"] = kw["pingpong_wait"] = True
        elif t == "ppe":
            kw["pingpong"] = kw["pingpong_wait"] = kw["pingpong_early"] = True
        elif t == "pipe":
            kw["pipeline"] = True
        elif t.startswith("res") and t[3:].isdigit():
            kw["resident"] = int(t[3:])
        elif t.startswith("cl") and t[2:].isdigit():
            kw["cluster"] = int(t[2:])
        elif t.startswith("ch") and t[2:].isdigit():
            kw["chunk"] = int(t[2:])
        elif t.startswith("sms") and t[3:].isdigit():
            continue  # the CTA count, read by wgmma_probe
        elif t == "sa":
            kw["smem_act"] = True
        elif t == "split":
            kw["act_split"] = True
        elif t == "xt":
            kw["cross_tile"] = True
        elif t == "xtw":
            kw["cross_tile"] = kw["cross_wait"] = True
        elif t == "relay":
            kw["relay"] = True
        elif t == "ipack":
            kw["int_pack"] = True
        elif t == "f16":  # float16 operands
            kw["operand"] = "float16"
        elif t == "ph":  # the poly blocks' polynomial in f16 pairs (with f16)
            kw["poly_half"] = True
        elif t.startswith("poly") and all(b.isdigit() for b in t[4:].split(",")):
            kw["poly"] = tuple(int(b) for b in t[4:].split(","))
        elif t.startswith("r") and t[1:].isdigit():
            kw["regs"] = int(t[1:])
        else:
            raise ValueError(f"gpu_fused_probe: unknown wgmma option {t!r} in {what!r}")
    return WgmmaConfig(**kw)


def trivial(row):
    from jax.experimental import pallas as pl

    def k(x_ref, o_ref):
        o_ref[...] = x_ref[...] + 1.0

    spec = pl.BlockSpec((128,), lambda i: (i,))
    f = pl.pallas_call(
        k,
        out_shape=jax.ShapeDtypeStruct((1024,), jnp.float32),
        grid=(8,),
        in_specs=[spec],
        out_specs=spec,
    )
    t = time.perf_counter()
    y = jax.block_until_ready(f(jnp.zeros(1024)))
    row.update(ok=bool(jnp.all(y == 1)), s=time.perf_counter() - t)


def xla(md, sn):
    from vsm_jax.core import model as M

    @jax.jit
    def f(params, x, a):
        k = M.kinematic_features(params, a[0], md, sn)
        g = jax.vmap(lambda p: M.sdf_from_features(params, p, k, md, sn))
        n = min(1 << 20, x.shape[1])
        return jax.lax.map(g, x[0].reshape(-1, n, 3)).reshape(1, -1)

    return f


def compile_and_check(row, fn, fo, x, params, a):
    """Compile fn(fo, x) (timed apart), run it once, and record its error against the XLA
    model in f32 on the first 1 M points; returns the compiled function."""
    t = time.perf_counter()
    c = fn.lower(fo, x).compile()
    row["compile_s"] = time.perf_counter() - t
    print("compiled", row, flush=True)
    t = time.perf_counter()
    got = jax.block_until_ready(c(fo, x))
    row["first_run_s"] = time.perf_counter() - t
    ref = xla("float32", "exact")(params, x[:, : 1 << 20], a)
    err = np.abs(np.asarray(got[:, : 1 << 20]) - np.asarray(ref))
    row.update(max_err_mm=float(err.max() * 1e3), median_err_mm=float(np.median(err) * 1e3))
    print("error", row, flush=True)
    return c


def wgmma_probe(row, what, params, x, a):
    """The Mosaic GPU kernel (vsm_jax.kernels.wgmma): wgmma[:SLOTS][:pp] (pp: ping-pong). Also
    checks several poses and a point count that is not a multiple of the tile against the
    XLA model; returns the compiled kernel and its operands for the timing."""
    from vsm_jax.kernels import fused as F
    from vsm_jax.kernels import wgmma as W

    kw = dict(cfg=wgmma_config(what))
    sms = [int(t[3:]) for t in what.split(":") if t.startswith("sms") and t[3:].isdigit()]
    if sms:
        kw["num_sms"] = sms[-1]
    row["config"] = repr(kw["cfg"])
    fo = F.fold(params, a, "float32")  # pack rounds to the operand type
    c = compile_and_check(
        row, jax.jit(lambda fo, x: W.wgmma_forward(fo, x, **kw)), fo, x, params, a
    )
    # three poses, 50,001 points each
    rng = np.random.default_rng(1)
    a3 = jnp.asarray(rng.uniform(-1, 1, (3, a.shape[1])).astype(np.float32))
    x3 = jnp.asarray(
        rng.uniform([-0.45, -0.45, 0], [0.45, 0.45, 0.84], (3, 50001, 3)).astype(np.float32)
    )
    g3 = np.asarray(W.wgmma_forward(F.fold(params, a3, "float32"), x3, **kw))
    r3 = np.stack(
        [
            np.asarray(xla("float32", "exact")(params, x3[i : i + 1], a3[i : i + 1]))[0]
            for i in range(3)
        ]
    )
    e3 = np.abs(g3 - r3)
    row.update(
        poses3_max_err_mm=float(e3.max() * 1e3), poses3_median_err_mm=float(np.median(e3) * 1e3)
    )
    return c, fo


def main():
    out_dir, what = sys.argv[1], sys.argv[2]
    row = {"what": what, "device": jax.devices()[0].device_kind, "jax": jax.__version__}
    print("start", what, flush=True)
    if what == "trivial":
        trivial(row)
    else:
        import vsm_jax as V
        from vsm_jax.kernels import fused as F

        params = V.load_pretrained()
        rng = np.random.default_rng(0)
        N = int(float(sys.argv[3])) if len(sys.argv) > 3 else 1 << 24
        lo, hi = [-0.45, -0.45, 0], [0.45, 0.45, 0.84]
        x = jnp.asarray(rng.uniform(lo, hi, (1, N, 3)).astype(np.float32))
        a = jnp.asarray([[0.3, -0.2, 0.5, 0.1]], jnp.float32)
        if what == "xla":
            for md, sn in (("float32", "exact"), ("bfloat16", "fast")):
                row[f"{md}-{sn}_points_per_s"] = N / steady(xla(md, sn), params, x, a, reps=5)
        elif what.startswith("wgmma"):
            c, fo = wgmma_probe(row, what, params, x, a)
        else:
            b, s, w, st, *rest = what.split(":")
            md = "float16" if "f16" in rest else "bfloat16"
            rest = [r for r in rest if r != "f16"]
            sine = {(): True, ("exact",): False, ("raw",): "raw"}[tuple(rest)]
            cfg = dict(
                block=int(b), split=int(s), num_warps=int(w), num_stages=int(st), approx_sine=sine
            )
            fo = F.fold(params, a, md)
            fn = jax.jit(lambda fo, x: F.fused_forward(fo, x, **cfg))
            c = compile_and_check(row, fn, fo, x, params, a)
        if what != "xla":
            t = steady(c, fo, x)
            row.update(s=t, points_per_s=N / t, median_s=median_call(c, fo, x))
            # bf16 GEMM work a point: 2 x (C H + (layers - 1) H^2) FLOP, against the card's
            # dense bf16 peak (989 TFLOP/s on an H100 SXM)
            C, H = fo["w1"].shape
            flop = 2 * (C * H + len(fo["hidden"]) * H * H)
            row.update(gemm_tflops=N / t * flop / 1e12, peak_fraction=N / t * flop / 989e12)
    print(row, flush=True)
    with open(f"{out_dir}/fused_probe.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
