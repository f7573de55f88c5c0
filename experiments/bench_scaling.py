"""Data-parallel scaling of the train step over the local devices (jax.sharding).

Weak scaling: the paper batch (32 poses x 9,600 points) per device; strong scaling: the paper
batch split across the devices. Reports step time, points/s, efficiency against one device of
the same machine, and checks that a short run's loss curve on n devices matches one device.

    python -m experiments.bench scaling [--poses 32 --points 4800 --steps-per-call 10]
    # CPU smoke test: XLA_FLAGS=--xla_force_host_platform_device_count=4 ... --poses 4 --points 256
NVLink multicast must stay off on shared GPU hosts: NCCL_NVLS_ENABLE=0 is set here.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("NCCL_NVLS_ENABLE", "0")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from experiments._benchutil import timed, write_json  # noqa: E402
from experiments.bench_train import fake_dataset  # noqa: E402
from vsm_jax.core.losses import LossConfig  # noqa: E402
from vsm_jax.core.model import ModelConfig  # noqa: E402
from vsm_jax.training import loop as T  # noqa: E402


def run(n_dev, poses, points, spc, calls=1):
    devs = jax.devices()[:n_dev]
    mesh = T.data_mesh(devs)
    cfg = T.TrainConfig(
        batch_poses=poses,
        surface_points=points,
        offsurface_points=points,
        steps_per_call=spc,
        steps=10**6,
    )
    opt = T.make_optimizer(cfg)
    ds = fake_dataset(n_poses=max(64, poses))
    state = {"s": T.init_state(jax.random.PRNGKey(0), ModelConfig(), opt, ds.scene_box, mesh)}
    data = T.device_data(ds, mesh)
    step = T.make_train_step(cfg, LossConfig(), opt, mesh, ModelConfig())

    def call():
        state["s"], m = step(state["s"], data)
        return m["loss"]

    first, per_call, loss = timed(call, repeats=3)
    return first, per_call / spc, np.asarray(loss)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.bench scaling")
    p.add_argument("--poses", type=int, default=32)
    p.add_argument("--points", type=int, default=4800)
    p.add_argument("--steps-per-call", type=int, default=10)
    p.add_argument("--out", default="bench")
    a = p.parse_args(argv)
    n_all = len(jax.devices())
    counts = [n for n in (1, 2, 4, 8) if n <= n_all]
    rows, base = [], {}
    for mode in ("weak", "strong"):
        for n in counts:
            poses = a.poses * n if mode == "weak" else a.poses
            if poses % n:
                continue
            first, step_s, _ = run(n, poses, a.points, a.steps_per_call)
            pts = poses * 2 * a.points
            if n == 1:
                base[mode] = step_s
            eff = base[mode] / step_s if mode == "weak" else base[mode] / (n * step_s)
            rows.append(
                {
                    "mode": mode,
                    "devices": n,
                    "poses_per_step": poses,
                    "step_ms": step_s * 1e3,
                    "points_per_s": pts / step_s,
                    "efficiency": eff,
                    "compile_and_first_call_s": first,
                }
            )
            print(
                f"{mode:6s} {n} devices: step {step_s * 1e3:8.2f} ms  {pts / step_s:10.3g} points/s  "
                f"efficiency {eff:6.1%}"
            )
    # Same batch on 1 and n devices: the loss curve of a short run must agree.
    curves = {n: run(n, a.poses, a.points, a.steps_per_call)[2] for n in {1, counts[-1]}}
    dev = float(np.max(np.abs(curves[1] - curves[counts[-1]]) / np.abs(curves[1])))
    print(f"loss curve, 1 vs {counts[-1]} devices: max relative difference {dev:.2e}")
    write_json(
        "scaling",
        {"results": rows, "loss_curve_max_rel_diff": dev, "devices_available": n_all},
        a.out,
    )


if __name__ == "__main__":
    main()
