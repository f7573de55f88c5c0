"""Device-side profiling: where the time of the train step, the query and the collection goes.
Writes top kernels by total GPU time (from a jax.profiler perfetto trace) and stage timings."""

import glob
import gzip
import json
import os
import sys
import time
from collections import defaultdict

import jax
import jax.numpy as jnp
import numpy as np

OUT = os.environ.get("OUT", "/tmp/out")


def top_kernels(fn, label, n=14):
    d = f"/tmp/prof_{label}"
    jax.block_until_ready(fn())
    jax.block_until_ready(fn())
    with jax.profiler.trace(d, create_perfetto_trace=True):
        for _ in range(3):
            jax.block_until_ready(fn())
    f = glob.glob(f"{d}/**/*perfetto_trace.json.gz", recursive=True)
    if not f:
        print(label, "no trace found")
        return
    ev = json.load(gzip.open(f[0]))
    ev = ev["traceEvents"] if isinstance(ev, dict) else ev
    tot = defaultdict(float)
    for e in ev:
        if e.get("ph") == "X" and "dur" in e and e.get("pid") is not None:
            tot[(e.get("pid"), e["name"])] += e["dur"]
    by_pid = defaultdict(float)
    for (pid, _), v in tot.items():
        by_pid[pid] += v
    print(f"== {label}: per-process-track totals (us, 3 calls): {dict(by_pid)}")
    # host tracks: those with Python frames ("$file:line") on them (the runtime's thunks,
    # command buffers and graph launches run there too); the rest are the GPU's streams
    host_pids = {pid for pid, name in tot if name.startswith("$")}
    dev = {k: v for k, v in tot.items() if k[0] not in host_pids}
    gemm = sum(
        v
        for k, v in dev.items()
        if any(t in k[1] for t in ("gemm", "nvjet", "cutlass", "sm90", "dot"))
    )
    print(f"   device kernels: {sum(dev.values()) / 3:.1f} us/call, of which GEMMs {gemm / 3:.1f}")
    # by kind: the Pallas kernels (named epilogue_<step> and weight_grad by kernels.fused),
    # cuBLAS / cutlass GEMMs, XLA's own fusions (and Triton GEMM fusions), the rest
    kinds = defaultdict(float)
    others = {}
    for key, us in dev.items():
        name = key[1]
        low = name.lower()
        if (
            "epilogue_" in low
            or "weight_grad" in low
            or "mosaic" in low
            or low.startswith("kernel")
        ):
            kinds["pallas"] += us
        elif any(t in low for t in ("gemm", "nvjet", "cutlass", "sm90", "xmma", "cublas")):
            kinds["cublas/cutlass gemm"] += us
        elif "fusion" in low or "triton" in low:
            kinds["xla fusion"] += us
        else:
            kinds["other"] += us
            others[key] = us
    print(
        "   by kind (us/call): " + ", ".join(f"{k} {v / 3:.1f}" for k, v in sorted(kinds.items()))
    )
    rows = sorted(dev.items(), key=lambda kv: -kv[1])[:n]
    for (pid, name), us in rows:
        print(f"  {us / 3:10.1f} us/call  pid={pid}  {name[:110]}")
    # what "other" holds (copies, memsets, unnamed kernels), largest first
    print(f"   other: {len(others)} kernels; the largest:")
    for (pid, name), us in sorted(others.items(), key=lambda kv: -kv[1])[:10]:
        print(f"  {us / 3:10.1f} us/call  pid={pid}  {name[:110]}")


def main():
    from vsm_jax.bench.util import fake_dataset
    from vsm_jax.core.losses import LossConfig
    from vsm_jax.core.model import ModelConfig, init_params, kinematic_features, sdf_from_features
    from vsm_jax.training import loop as T

    what = sys.argv[1:] or ["train", "query", "collect"]
    if "train" in what:
        cfg = T.TrainConfig(
            batch_poses=32,
            surface_points=4800,
            offsurface_points=4800,
            steps_per_call=5,
            steps=10**6,
        )
        mesh = T.data_mesh()
        opt = T.make_optimizer(cfg)
        ds = fake_dataset()
        # KERNEL_CONFIG: a JSON dict of vsm_jax.kernels.config.KernelConfig fields for the
        # Pallas step's kernels
        if os.environ.get("KERNEL_CONFIG"):
            from vsm_jax.kernels.config import KernelConfig

            kcfg = KernelConfig(**json.loads(os.environ["KERNEL_CONFIG"]))
            cfg = T.TrainConfig(**{**cfg.__dict__, "kernel": kcfg})
        # TRAIN_VARIANTS: comma list of matmul_dtype:sine:grad_impl
        variants = os.environ.get(
            "TRAIN_VARIANTS", "float32:exact:manual,bfloat16:fast:manual,float32:exact:autodiff"
        )
        for v in variants.split(","):
            md, sn, gi = v.split(":")
            vcfg = T.TrainConfig(**{**cfg.__dict__, "grad_impl": gi})
            mcfg = ModelConfig(matmul_dtype=md, sine=sn)
            state = {"s": T.init_state(jax.random.PRNGKey(0), mcfg, opt, ds.scene_box, mesh)}
            data = T.device_data(ds, mesh)
            step = T.make_train_step(vcfg, LossConfig(), opt, mesh, mcfg)

            def call(state=state, step=step, data=data):
                state["s"], m = step(state["s"], data)
                return m["loss"]

            top_kernels(call, f"train_{md}_{sn}_{gi}", n=24)
    if "query" in what:
        params = init_params(jax.random.PRNGKey(0))
        x = jax.random.uniform(jax.random.PRNGKey(1), (1 << 22, 3), minval=-0.4, maxval=0.4)
        q = jnp.array([0.3, -0.2, 0.5, 0.1])
        for md in ("float32", "bfloat16"):
            f = jax.jit(
                lambda x, md=md: jax.vmap(
                    lambda p: sdf_from_features(params, p, kinematic_features(params, q, md), md)
                )(x).sum()
            )
            top_kernels(lambda f=f: f(x), f"query_{md}")
    if "collect" in what:
        from vsm_jax.data import get_observer

        be = os.environ.get("COLLECT_BACKEND", "auto")
        for W, H, B, stages in ((640, 480, 32, True), (640, 480, 64, False), (320, 240, 32, True)):
            obs = get_observer("widowx200", W, H, be, 8192, 4096)
            q = np.random.default_rng(0).uniform(-1, 1, (B, 4)).astype(np.float32)
            idx = np.arange(B)
            if stages:
                stage_times(obs, q, f"{W}x{H}_b{B}")  # first: each stage's compile apart
            t = time.perf_counter()
            out = jax.block_until_ready(obs(q, idx, 0))
            first = time.perf_counter() - t
            t = time.perf_counter()
            for _ in range(3):
                out = jax.block_until_ready(obs(q, idx, 0))
            per = (time.perf_counter() - t) / 3
            finite = bool(np.all(np.isfinite(np.asarray(out["points"]))))
            print(
                f"collect {obs.backend} {W}x{H} batch {B}: first {first:.1f} s, steady {per * 1e3:.1f} ms/batch = {B / per:.1f} poses/s; finite={finite}"
            )
            top_kernels(
                lambda obs=obs, q=q, idx=idx: obs(q, idx, 0)["points"],
                f"collect_{obs.backend}_{W}x{H}_b{B}",
                n=16,
            )


def stage_times(obs, q, label):
    """Each stage of the observer over a batch of poses, jitted and vmapped apart (ms a batch)."""
    from vsm_jax.data import observe as O
    from vsm_jax.data import render as R
    from vsm_jax.robot.description import full_qpos

    rig, cfg = R.stack_cameras(obs.cams), obs.cfg
    qf = jnp.asarray(full_qpos(obs.robot, q), jnp.float32)
    render = jax.jit(jax.vmap(R.make_depth(obs.robot.model, rig, obs.backend)))
    keys = jax.random.split(jax.random.key(0), len(q))

    def timed(name, fn, *a):
        f = jax.jit(fn)
        t = time.perf_counter()
        r = jax.block_until_ready(f(*a))
        print(f"  stage {label} {name}: compile and first call {time.perf_counter() - t:.1f} s")
        t = time.perf_counter()
        for _ in range(3):
            r = jax.block_until_ready(f(*a))
        print(f"  stage {label} {name}: {(time.perf_counter() - t) / 3 * 1e3:.2f} ms")
        return r

    V = jax.vmap
    with jax.default_matmul_precision("highest"):
        depth = timed("render", render, qf)
        views = timed("backproject+normals", V(lambda d: O.backproject_views(d, rig)), depth)
        cloud = timed("fuse (incl. coverage)", V(lambda v, d: O.fuse(v, d, rig, cfg)), views, depth)
        timed(
            "coverage",
            V(lambda p, d, m: O._coverage(p.reshape(-1, 3), d, m, rig, cfg)),
            views.points,
            depth,
            views.valid,
        )
        idx = timed("resample", V(lambda c: O.resample_indices(c, 0.3, cfg.points)), cloud)
        ref = timed(
            "resample ref", V(lambda c: c.points[O.resample_indices(c, 0.5, cfg.ref_points)]), cloud
        )
        pts = V(lambda c, i: c.points[i])(cloud, idx)
        off = V(lambda p, k: O.off_surface_samples(p, k, cfg))(pts, keys)
        for m in ("pallas", "matmul"):  # "direct" compiles for minutes on XLA:GPU
            timed(
                f"nearest {m}",
                V(lambda x, r, m=m: O.nearest_distance(x, r, cfg.nn_chunk, m)),
                off,
                ref,
            )
        timed("carve", V(lambda x, d: O.carve_outside(x, d, rig, 0.003)), off, depth)
        timed("observe_depth", V(lambda d, k: O.observe_depth(d, rig, k, cfg)), depth, keys)


if __name__ == "__main__":
    main()
