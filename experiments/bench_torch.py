"""Our train step beside the paper's recipe in PyTorch (`vsm_jax.bench.torch_reference`), at
the same batch in one process: the PyTorch step in fp32 and in TF32
(torch.backends.cuda.matmul.allow_tf32), ours in its `--preset gpu` arithmetic (bf16 through
the Pallas kernels on a GPU) and in f32 through jax.grad of jax.grad. Both use the paper's loss.
Writes bench/torch-<machine>.json with each step's time and the ratios.

    python -m experiments.bench torch [--poses 32 --points 4800 --steps 20]

PyTorch's batches are made on the device beforehand (its data loading is not timed); ours
draws its batch on the device inside the step, as in training. `--ours-batches 16x4800,...`
also times our default step at other batches (the end-to-end schedule's design).
"""

from __future__ import annotations

import os

# JAX and PyTorch share the GPU here: JAX must not take 75 % of it up front.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import argparse  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402

from experiments._benchutil import write_json  # noqa: E402

OURS = {
    # name -> (matmul dtype, grad impl): the --preset gpu step and the like-for-like f32 one
    "ours-default": ("bfloat16", "auto"),
    "ours-f32-autodiff": ("float32", "autodiff"),
    "ours-f32-manual": ("float32", "manual"),
}


def _parse_batches(text: str) -> list[tuple[int, int]]:
    out = []
    for part in filter(None, text.split(",")):
        try:
            p, n = (int(v) for v in part.lower().split("x"))
        except ValueError:
            raise SystemExit(
                f"--ours-batches: {part!r} is not POSESxPOINTS (e.g. 16x4800)"
            ) from None
        if p < 1 or n < 1:
            raise SystemExit(f"--ours-batches: {part!r} must be positive")
        out.append((p, n))
    return out


def time_ours(name, poses, points, steps, kin_omega0=None) -> dict:
    from vsm_jax.bench.train import bench_step
    from vsm_jax.bench.util import fake_dataset
    from vsm_jax.core.losses import LossConfig
    from vsm_jax.core.model import ModelConfig
    from vsm_jax.training import loop as T

    md, gi = OURS[name]
    spc = max(1, min(steps, 10))
    cfg = T.TrainConfig(
        batch_poses=poses,
        surface_points=points,
        offsurface_points=points,
        steps_per_call=spc,
        steps=10**6,
        grad_impl=gi,
        lr=5e-5,
        schedule="constant",
    )
    mcfg = ModelConfig(matmul_dtype=md, kin_omega0=kin_omega0)
    ds = fake_dataset(n_poses=max(2 * poses, 8), P=max(points, 64), M=max(points, 64))
    first, step_s, loss = bench_step(mcfg, cfg, LossConfig(kind="paper"), ds)
    return {
        "impl": name,
        "grad_impl": T.resolve_grad_impl(gi, mcfg),
        "matmul_dtype": md,
        "poses": poses,
        "points_per_pose": 2 * points,
        "step_ms": step_s * 1e3,
        "compile_and_first_call_s": first,
        "loss": loss,
    }


def time_torch(tf32: bool, poses, points, steps, warmup, device) -> dict:
    import torch

    from vsm_jax.bench import torch_reference as TR

    old = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = tf32
    try:
        model = TR.make_model(device=device, seed=0)
        step = TR.make_train_step(model, lr=5e-5)
        batches = [TR.random_batch(poses, points, device=device, seed=s) for s in range(4)]
        sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
        t0 = time.perf_counter()
        for i in range(warmup):
            loss = step(batches[i % 4])
        sync()
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for i in range(steps):
            loss = step(batches[i % 4])
        sync()
        dt = (time.perf_counter() - t0) / steps
        peak = torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else None
        out = {
            "impl": "torch-tf32" if tf32 else "torch-fp32",
            "torch": torch.__version__,
            "device": torch.cuda.get_device_name() if device == "cuda" else "cpu",
            "params": TR.num_params(model),
            "poses": poses,
            "points_per_pose": 2 * points,
            "step_ms": dt * 1e3,
            "warmup_s": first,
            "loss": float(loss),
            "peak_memory_gib": peak,
        }
    finally:
        torch.backends.cuda.matmul.allow_tf32 = old
        if device == "cuda":
            del model, step, batches
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m experiments.bench torch", description=__doc__)
    p.add_argument("--poses", type=int, default=32)
    p.add_argument("--points", type=int, default=4800, help="surface points a pose (as many off)")
    p.add_argument("--steps", type=int, default=20, help="timed steps of each implementation")
    p.add_argument("--warmup", type=int, default=3, help="PyTorch steps before timing")
    p.add_argument("--ours", default="ours-default,ours-f32-autodiff", help=f"of {sorted(OURS)}")
    p.add_argument("--torch", default="fp32,tf32", help="PyTorch variants: fp32, tf32")
    p.add_argument("--ours-batches", default="", help="more batches for our default step")
    p.add_argument("--out", default="bench")
    a = p.parse_args(argv)
    ours = [v for v in a.ours.split(",") if v]
    bad = [v for v in ours if v not in OURS] + [
        v for v in a.torch.split(",") if v and v not in ("fp32", "tf32")
    ]
    if bad:
        raise SystemExit(f"unknown variant {bad[0]!r}")
    if min(a.poses, a.points, a.steps) < 1 or a.warmup < 0:
        raise SystemExit("--poses, --points and --steps must be positive, --warmup >= 0")
    extra = _parse_batches(a.ours_batches)
    gpu = jax.devices()[0].platform == "gpu"
    rows = []
    for v in ours:
        r = time_ours(v, a.poses, a.points, a.steps)
        rows.append(r)
        print(f"{v:22s} {r['step_ms']:9.2f} ms a step ({r['grad_impl']}, {r['matmul_dtype']})")
    for poses, points in extra:
        r = time_ours("ours-default", poses, points, a.steps)
        r["impl"] = f"ours-default-{poses}x{points}"
        rows.append(r)
        print(f"{r['impl']:22s} {r['step_ms']:9.2f} ms a step")
    try:
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    except ImportError:
        torch = None
        print("torch is not installed: PyTorch reference not timed")
    if torch is not None:
        for v in filter(None, a.torch.split(",")):
            if v == "tf32" and device != "cuda":
                print("tf32: only on a CUDA device; skipped")
                continue
            r = time_torch(v == "tf32", a.poses, a.points, a.steps, a.warmup, device)
            rows.append(r)
            print(f"{r['impl']:22s} {r['step_ms']:9.2f} ms a step ({r['device']})")
    same = [r for r in rows if r["poses"] == a.poses and r["points_per_pose"] == 2 * a.points]
    ratios = {
        f"{t['impl']}/{o['impl']}": t["step_ms"] / o["step_ms"]
        for t in same
        if t["impl"].startswith("torch")
        for o in same
        if o["impl"].startswith("ours")
    }
    for k, v in ratios.items():
        print(f"  {k}: {v:.2f}x")
    rec = {
        "batch": {"poses": a.poses, "surface_points": a.points, "offsurface_points": a.points},
        "loss": "paper",
        "gpu": gpu,
        "results": rows,
        "ratios": ratios,
    }
    write_json("torch", rec, a.out)
    return rec


if __name__ == "__main__":
    main()
