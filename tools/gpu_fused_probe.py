"""Device probe: the fused Pallas forward kernel on a GPU -- accuracy against the XLA model
(f32), then a sweep of tile configurations with the XLA baselines measured in the same run.
    python3 tools/gpu_fused_probe.py OUT_DIR
"""
import itertools, json, sys, time, traceback
import jax, jax.numpy as jnp, numpy as np
import vsm_jax as V
from vsm_jax import fused as F, model as M

out_dir = sys.argv[1]
params = V.load_pretrained()
rng = np.random.default_rng(0)
N = 1 << 24
x = jnp.asarray(rng.uniform([-0.45, -0.45, 0], [0.45, 0.45, 0.84], (1, N, 3)).astype(np.float32))
a = jnp.asarray([[0.3, -0.2, 0.5, 0.1]], jnp.float32)
rec = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "points": N, "rows": []}

def bench(fn, *args, reps=5):
    t = time.perf_counter(); jax.block_until_ready(fn(*args)); first = time.perf_counter() - t
    t = time.perf_counter()
    for _ in range(reps): out = fn(*args)
    jax.block_until_ready(out)
    return first, (time.perf_counter() - t) / reps

# XLA reference in f32 (accuracy oracle) and the XLA baselines
def xla(md, sn):
    @jax.jit
    def f(params, x, a):
        k = M.kinematic_features(params, a[0], md, sn)
        g = jax.vmap(lambda p: M.sdf_from_features(params, p, k, md, sn))
        return jax.lax.map(g, x[0].reshape(-1, 1 << 20, 3)).reshape(1, -1)
    return f
ref = xla("float32", "exact")(params, x[:, : 1 << 20], a)
for md, sn in (("float32", "exact"), ("bfloat16", "fast")):
    first, t = bench(xla(md, sn), params, x, a)
    rec["rows"].append({"impl": f"xla-{md}-{sn}", "s": t, "points_per_s": N / t, "first_s": first})
    print(rec["rows"][-1], flush=True)

fo = F.fold(params, a)
best = None
for block, warps, stages, split in itertools.product((64, 128, 256), (4, 8), (1, 2), (1, 2)):
    cfg = dict(block=block, num_warps=warps, num_stages=stages, split=split)
    try:
        fn = jax.jit(lambda fo, x, cfg=cfg: F.fused_forward(fo, x, **cfg))
        got = fn(fo, x[:, : 1 << 20])
        err = np.abs(np.asarray(got) - np.asarray(ref))
        first, t = bench(fn, fo, x)
        row = {"impl": "fused", **cfg, "s": t, "points_per_s": N / t, "first_s": first,
               "max_err_mm": float(err.max() * 1e3), "median_err_mm": float(np.median(err) * 1e3)}
    except Exception as e:
        row = {"impl": "fused", **cfg, "error": f"{type(e).__name__}: {str(e)[:300]}"}
    rec["rows"].append(row); print(row, flush=True)
    if "s" in row and (best is None or row["s"] < best["s"]):
        best = row
rec["best"] = best
# multi-pose, the paper's batch shape (32 poses x 9600 points; padded to the tile)
if best:
    cfg = {k: best[k] for k in ("block", "num_warps", "num_stages", "split")}
    xs = jnp.asarray(rng.uniform(-0.4, 0.4, (32, 9600, 3)).astype(np.float32))
    As = jnp.asarray(rng.uniform(-1, 1, (32, 4)).astype(np.float32))
    fn = jax.jit(lambda p, x, a: F.fused_sdf(p, x, a, **cfg))
    got = fn(params, xs, As)
    refm = jax.vmap(lambda xx, aa: jax.vmap(lambda p: M.query_sdf(params, p, aa))(xx))(xs, As)
    first, t = bench(fn, params, xs, As)
    rec["multi_pose"] = {"s": t, "points_per_s": 32 * 9600 / t,
                         "max_err_mm": float(jnp.max(jnp.abs(got - refm)) * 1e3)}
    print(rec["multi_pose"])
json.dump(rec, open(f"{out_dir}/fused_probe.json", "w"), indent=1)
