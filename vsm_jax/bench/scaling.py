"""Data-parallel scaling of the train step over the local devices (jax.sharding).

Weak scaling: the paper batch (32 poses x 9,600 points) per device; strong scaling: the paper
batch split across the devices. Reports step time, points/s, efficiency against one device of
the same machine, and checks that a short run's loss curve on n devices matches one device.
CPU smoke test: XLA_FLAGS=--xla_force_host_platform_device_count=4, --poses 4 --points 256.
NVLink multicast stays off on shared GPU hosts (NCCL_NVLS_ENABLE=0 unless set).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np

from vsm_jax.bench.util import fake_dataset, timed, write_json
from vsm_jax.core.losses import LossConfig
from vsm_jax.core.model import ModelConfig
from vsm_jax.training import loop as T


@dataclasses.dataclass(frozen=True)
class ScalingBenchConfig:
    poses: int = 32  # poses per step on one device (weak: per device; strong: in all)
    points: int = 4800  # surface points per pose, as many off-surface
    steps_per_call: int = 10  # steps per timed call (lax.scan)
    out: str = "bench"  # directory of the JSON record


def time_step(n_dev, poses, points, spc):
    """(compile + first call s, seconds per step, losses of one call) on the first n_dev."""
    mesh = T.data_mesh(jax.devices()[:n_dev])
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


def run(c: ScalingBenchConfig = ScalingBenchConfig(), log=print) -> dict:
    os.environ.setdefault("NCCL_NVLS_ENABLE", "0")  # read when NCCL starts, at the first step
    n_all = len(jax.devices())
    counts = [n for n in (1, 2, 4, 8) if n <= n_all]
    rows, base = [], {}
    for mode in ("weak", "strong"):
        for n in counts:
            poses = c.poses * n if mode == "weak" else c.poses
            if poses % n:
                continue
            first, step_s, _ = time_step(n, poses, c.points, c.steps_per_call)
            pts = poses * 2 * c.points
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
            log(
                f"{mode:6s} {n} devices: step {step_s * 1e3:8.2f} ms  {pts / step_s:10.3g} "
                f"points/s  efficiency {eff:6.1%}"
            )
    # Same batch on 1 and n devices: the loss curve of a short run must agree.
    curves = {n: time_step(n, c.poses, c.points, c.steps_per_call)[2] for n in {1, counts[-1]}}
    dev = float(np.max(np.abs(curves[1] - curves[counts[-1]]) / np.abs(curves[1])))
    log(f"loss curve, 1 vs {counts[-1]} devices: max relative difference {dev:.2e}")
    record = {"results": rows, "loss_curve_max_rel_diff": dev, "devices_available": n_all}
    record["path"] = str(write_json("scaling", record, c.out, log))
    return record
