"""End to end: from an empty directory to a checkpoint, timed stage by stage, then the held-out
travelling-link report on the test split.

Stages: setup (robot, observer), compile (the observer, the initial state and the train step
start at once in three threads, all known before any data exists; the stage ends when the
observer and the state are ready), collect (closed-form depth, or MJX ray casting for
meshes, while the step goes on compiling;
each batch's arrays go into host memory, and complete shards are written to disk by a
background thread while collection and training go on), step_compile_wait (what the step's
compile took beyond the collection; its own time is the record's `step_compile_s`), train
(the `training.loop` step factory, called through its compiled executable; the host
synchronises only every few calls), checkpoint (the exported model directory that
`load_checkpoint` reads, after the dataset's last shard is written; its flush to disk is
left to the OS).
The report is computed after the clock stops, from the checkpoint read back.

Same data pipeline, network, loss and step as `vsm-jax collect` + `vsm-jax train`; what differs
is the schedule (steps, batch, learning-rate decay: `E2EConfig`) and that nothing waits on
the disk or on validation.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

import vsm_jax.data as D
from vsm_jax.core.losses import LossConfig
from vsm_jax.core.model import ModelConfig
from vsm_jax.evaluation.heldout import travelling_report
from vsm_jax.robot import cameras as camlib
from vsm_jax.robot.description import load_robot, robot_record
from vsm_jax.training import checkpoint as ckpt
from vsm_jax.training import loop as T
from vsm_jax.training.presets import get_preset

# The bar (the shipped model's own held-out report; one H100).
TARGETS = {"total_s": 90.0, "surface_mm": 1.9, "offsurface_mm": 3.4}


@dataclasses.dataclass(frozen=True)
class E2EConfig:
    """One end-to-end recipe. Lengths in metres; the train config's steps, batch and peak lr
    are used, its schedule field is replaced by `schedule` here."""

    name: str
    poses: int = 10_000
    width: int = 640
    height: int = 480
    points: int = 8192  # surface points kept per pose
    off_points: int = 4096  # observed off-surface samples kept per pose
    collect_batch: int | None = None  # poses per observer call (None: data.default_batch)
    shard_size: int = 500
    model: ModelConfig = ModelConfig()
    train: T.TrainConfig = T.TrainConfig()
    loss: LossConfig = LossConfig()
    schedule: str = "cosine"  # warm-up, then "cosine" or "linear" decay to final_lr_frac
    final_lr_frac: float = 0.02
    sync_every: int = 8  # host calls between checks of the loss (the only host syncs)
    eval_poses: int = 20
    eval_points: int = 4000
    seed: int = 0
    robot: str = "widowx200"

    def __post_init__(self):
        if self.poses < 20:
            raise ValueError(f"poses must be >= 20 (a test split is needed); got {self.poses}")
        if min(self.width, self.height, self.points, self.off_points, self.shard_size) < 1:
            raise ValueError("width, height, points, off_points and shard_size must be positive")
        if self.schedule not in ("cosine", "linear"):
            raise ValueError(f"schedule must be 'cosine' or 'linear'; got {self.schedule!r}")
        if not 0.0 <= self.final_lr_frac <= 1.0:
            raise ValueError(f"final_lr_frac must be in [0, 1]; got {self.final_lr_frac}")
        if self.train.steps < 1 or self.train.lr <= 0:
            raise ValueError("train.steps and train.lr must be positive")


def _gpu(steps, batch_poses=32, points=4800, lr=1e-4, fuse_last=False, **kw) -> dict:
    kernel = dataclasses.replace(T.TrainConfig().kernel, fuse_last=fuse_last)
    train = T.TrainConfig(
        kernel=kernel,
        steps=steps,
        batch_poses=batch_poses,
        surface_points=points,
        offsurface_points=points,
        lr=lr,
        warmup_steps=200,
        steps_per_call=100,
    )
    # the shipped model's network and arithmetic of the --preset gpu step: bf16 through the
    # Pallas kernels, kinematic branch at omega = 3
    return dict(model=ModelConfig(matmul_dtype="bfloat16", kin_omega0=3.0), train=train, **kw)


_CPU = get_preset("cpu")

# GPU candidates (one H100 at 4.97 ms a step of the paper batch, README Speed): ~8.6 s of
# collection at 320x240 and 45-55 s of training each (docs/speed.md). The shipped model took
# 21,200 steps of the paper batch at a peak lr of 1e-4 on 9,000 poses at 640x480 (1.88 / 3.38
# mm).
CONFIGS = {
    # the shipped recipe compressed: its batch and lr, half its steps, the decay finished
    "gpu-a": E2EConfig("gpu-a", poses=6000, width=320, height=240, **_gpu(11_000)),
    # a higher peak lr with a linear decay: more progress per step in a short budget
    "gpu-b": E2EConfig(
        "gpu-b", poses=6000, width=320, height=240, schedule="linear", **_gpu(11_000, lr=2e-4)
    ),
    # half the points a pose, about twice the steps: more updates for the same arithmetic
    "gpu-c": E2EConfig(
        "gpu-c", poses=6000, width=320, height=240, **_gpu(20_000, points=2400, lr=1.5e-4)
    ),
    # the same arithmetic a step spread over 8x / 4x the poses (the cpu preset's finding: a
    # step over few poses is a poor gradient of a field fitted across poses), so a higher lr
    "gpu-d": E2EConfig(
        "gpu-d",
        poses=6000,
        width=320,
        height=240,
        **_gpu(11_000, batch_poses=256, points=576, lr=2e-4),
    ),
    "gpu-e": E2EConfig(
        "gpu-e",
        poses=6000,
        width=320,
        height=240,
        **_gpu(11_000, batch_poses=128, points=1200, lr=2e-4),
    ),
    # gpu-d's batch with the step's last GEMM fused ("last" step, 4.77 against 5.00 ms at the
    # paper batch on an H100, `bash tools/gpu_run.sh speed`): the time saved buys steps
    "gpu-f": E2EConfig(
        "gpu-f",
        poses=6000,
        width=320,
        height=240,
        **_gpu(13_000, batch_poses=256, points=576, lr=2e-4, fuse_last=True),
    ),
    # half gpu-d's points a pose at about twice the steps (the step at half the paper batch
    # takes 2.61 against 4.70 ms on an H100, `--stages torch`)
    "gpu-g": E2EConfig(
        "gpu-g",
        poses=6000,
        width=320,
        height=240,
        **_gpu(20_000, batch_poses=256, points=288, lr=2e-4, fuse_last=True),
    ),
    # `make train`: the cpu preset, its dataset and its network, schedule and batch
    "cpu": E2EConfig(
        "cpu",
        poses=_CPU.collect.poses,
        width=_CPU.collect.width,
        height=_CPU.collect.height,
        points=_CPU.collect.points,
        off_points=_CPU.collect.off_points,
        model=_CPU.model,
        loss=_CPU.loss,
        train=_CPU.train,
        eval_poses=8,
    ),
    # seconds on a CPU: the test's and the GPU script's rehearsal
    "tiny": E2EConfig(
        "tiny",
        poses=20,
        width=48,
        height=36,
        points=256,
        off_points=256,
        shard_size=8,
        model=ModelConfig(
            coord_width=32, kin_width=32, kin_layers=2, head_width=64, head_layers=2, sine="fast"
        ),
        train=T.TrainConfig(
            steps=24,
            batch_poses=2,
            surface_points=64,
            offsurface_points=64,
            lr=1e-4,
            warmup_steps=4,
            steps_per_call=4,
        ),
        sync_every=2,
        eval_poses=1,
        eval_points=200,
    ),
}
# the default on a GPU: gpu-g, 69.9 s and 1.75 / 2.65 mm on one H100 (docs/speed.md)
CONFIGS["gpu"] = dataclasses.replace(CONFIGS["gpu-g"], name="gpu")


def make_optimizer(cfg: E2EConfig):
    """Adam with a linear warm-up and a cosine or linear decay to final_lr_frac of the peak."""
    t = cfg.train
    warm = min(t.warmup_steps, max(t.steps - 1, 1))
    end = t.lr * cfg.final_lr_frac
    if cfg.schedule == "cosine":
        lr = optax.warmup_cosine_decay_schedule(0.0, t.lr, warm, max(t.steps, 2), end_value=end)
    else:
        lr = optax.join_schedules(
            [
                optax.linear_schedule(0.0, t.lr, warm),
                optax.linear_schedule(t.lr, end, max(t.steps - warm, 1)),
            ],
            [warm],
        )
    return optax.adam(lr)


def dataset_meta(rob, obs, cfg: E2EConfig, batch_split: dict) -> dict:
    """meta.json of the collected dataset: the keys and values `data.collect` writes."""
    return {
        "format_version": D.FORMAT_VERSION,
        "robot": robot_record(rob),
        "joint_names": list(rob.joint_names),
        "units": dict(D.UNITS),
        "cameras": [c.to_dict() for c in obs.cams],
        "scene_box": {"min": list(obs.cfg.box_min), "max": list(obs.cfg.box_max)},
        "split": batch_split,
        "points_per_pose": int(cfg.points),
        "off_points_per_pose": int(cfg.off_points),
        "num_poses": int(cfg.poses),
        "seed": int(cfg.seed),
        "backend": obs.backend,
        "implementation": obs.implementation,
        "noise": False,
        "shard_size": int(cfg.shard_size),
        "width": int(cfg.width),
        "height": int(cfg.height),
        "observe": dict(dataclasses.asdict(obs.cfg)),
    }


def abstract_device_data(cfg: E2EConfig, n_train: int, num_joints: int, mesh) -> dict:
    """Shapes and shardings of `training.loop.device_data` for this config's dataset, so the
    train step compiles before the data exists."""
    rep = NamedSharding(mesh, P())
    N, Pn, M = cfg.poses, cfg.points, cfg.off_points
    s = lambda shape, dt=jnp.float32: jax.ShapeDtypeStruct(shape, dt, sharding=rep)  # noqa: E731
    return {
        "qpos": s((N, num_joints)),
        "points": s((N, Pn, 3)),
        "normals": s((N, Pn, 3)),
        "index": s((n_train,), jnp.int32),
        "box_min": s((3,)),
        "box_max": s((3,)),
        "off_points": s((N, M, 3)),
        "off_sdf": s((N, M)),
    }


class _ShardWriter:
    """Writes complete shards in one background thread (np.savez + rename, the flush to disk
    left to the OS as `collect` does)."""

    def __init__(self, out: Path):
        self.out, self.pool, self.futures = out, concurrent.futures.ThreadPoolExecutor(1), []

    def submit(self, k: int, arrays: dict):
        self.futures.append(
            self.pool.submit(D.write_shard, self.out / D.shard_name(k), arrays, False)
        )

    def wait(self):
        for f in self.futures:
            f.result()
        self.pool.shutdown(wait=True)


def collect_streaming(obs_call, rob, cfg: E2EConfig, batch: int, writer: _ShardWriter) -> dict:
    """All poses' observations in host memory (pose-id order), shards handed to `writer` as
    they complete. obs_call(q (B, J) f32, index (B,) i32, seed u32) -> dict of device arrays."""
    n = cfg.poses
    q = D.pose_qpos(rob, cfg.seed, np.arange(n))
    host = {
        "points": np.empty((n, cfg.points, 3), np.float32),
        "normals": np.empty((n, cfg.points, 3), np.float32),
        "off_points": np.empty((n, cfg.off_points, 3), np.float32),
        "off_sdf": np.empty((n, cfg.off_points), np.float32),
    }
    seed = jnp.asarray(cfg.seed, jnp.uint32)
    shard_left = {}
    for k in range(-(-n // cfg.shard_size)):
        shard_left[k] = min(cfg.shard_size, n - k * cfg.shard_size)

    def consume(s, m, res):
        res = {key: np.asarray(v)[:m] for key, v in res.items() if key != "depth"}
        if np.any(res["num_observed"] == 0):
            bad = s + int(np.nonzero(res["num_observed"] == 0)[0][0])
            raise RuntimeError(f"pose {bad} produced no observed surface points")
        for key in host:
            if not np.all(res["finite"]) and not np.all(np.isfinite(res[key])):
                raise RuntimeError(f"non-finite {key} in poses {s}..{s + m - 1}")
            host[key][s : s + m] = res[key]
        # shards whose poses are all here go to the writer (a batch may close several)
        for k in range(s // cfg.shard_size, (s + m - 1) // cfg.shard_size + 1):
            lo, hi = k * cfg.shard_size, min((k + 1) * cfg.shard_size, n)
            shard_left[k] -= min(hi, s + m) - max(lo, s)
            if shard_left[k] == 0:
                arrays = {"qpos": q[lo:hi], "index": np.arange(lo, hi, dtype=np.int64)}
                arrays.update({key: host[key][lo:hi] for key in host})
                writer.submit(k, arrays)

    pending = []
    for s in range(0, n, batch):
        m = min(batch, n - s)
        qb = _pad(q[s : s + m], batch)
        ib = _pad(np.arange(s, s + m, dtype=np.int32), batch)
        pending.append((s, m, obs_call(jnp.asarray(qb), jnp.asarray(ib), seed)))  # async
        if len(pending) > 1:  # one batch queued on the device while the host copies the last
            consume(*pending.pop(0))
    for p in pending:
        consume(*p)
    return {"qpos": q, **host}


def _pad(a, n):
    """a padded to n rows with its last row (the padding's results are dropped)."""
    return a if len(a) == n else np.concatenate([a, np.repeat(a[-1:], n - len(a), 0)])


def run(cfg: E2EConfig, out_dir, log=print, startup_s: float = 0.0) -> dict:
    """Runs the recipe into `out_dir` (must be empty or absent): dataset in `out_dir/data`,
    checkpoint in `out_dir/model`. Returns the record (stage times, metrics, config).
    `startup_s`: what the process spent before this call (interpreter start and imports),
    counted in the total the target is judged on."""
    t_start = time.perf_counter()
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"{out} is not an empty directory (the run starts from nothing)")
    data_dir, model_dir = out / "data", out / "model"
    data_dir.mkdir(parents=True)
    times: dict[str, float] = {}
    mark = [time.perf_counter()]

    def stage(name):
        now = time.perf_counter()
        times[name] = now - mark[0]
        mark[0] = now
        log(f"[{cfg.name}] {name}: {times[name]:.2f} s")

    # setup: what needs no compiling (robot, split, mesh, the step's definition)
    rob = load_robot(cfg.robot)
    n_cams = len(camlib.cameras_from_model(rob.model, cfg.width, cfg.height))
    # the observer renders on the device: closed form where the scene allows, else MJX
    backend = "analytic" if D.choose_backend(rob.model) == "analytic" else "mjx"
    faces = D.mesh_faces(rob.model) if backend == "mjx" else 0
    batch = cfg.collect_batch or D.default_batch(cfg.width, cfg.height, n_cams, faces, backend)
    batch = max(1, min(batch, cfg.poses))
    split = D.make_split(cfg.poses, cfg.seed)
    mesh = T.data_mesh()
    if cfg.train.batch_poses % mesh.devices.size:
        raise ValueError(
            f"batch_poses={cfg.train.batch_poses} must be divisible by the {mesh.devices.size} devices"
        )
    model_cfg = dataclasses.replace(cfg.model, num_joints=rob.num_joints)
    spc = min(cfg.train.steps_per_call, cfg.train.steps)
    while cfg.train.steps % spc:  # whole scans that land exactly on the step count
        spc -= 1
    tcfg = dataclasses.replace(cfg.train, steps_per_call=spc, seed=cfg.seed)
    optimizer = make_optimizer(dataclasses.replace(cfg, train=tcfg))
    ocfg = D.ObserveConfig(points=cfg.points, off_points=cfg.off_points)  # the observer's
    box = (np.asarray(ocfg.box_min, np.float32), np.asarray(ocfg.box_max, np.float32))
    rep = NamedSharding(mesh, P())
    # jitted: one compile instead of one per eager op of the initialisers (the same values)
    init = jax.jit(lambda k: T.init_state(k, model_cfg, optimizer, box), out_shardings=rep)
    step_fn = T.make_train_step(tcfg, cfg.loss, optimizer, mesh, model_cfg)
    abstract = abstract_device_data(cfg, len(split["train"]), rob.num_joints, mesh)
    stage("setup_s")

    # the observer, the initial state and the train step at once (XLA compiles off the GIL);
    # the step compiles from shapes alone, so its compile goes on while the data is collected
    def build_observer():
        o = D.get_observer(rob, cfg.width, cfg.height, backend, cfg.points, cfg.off_points)
        return o, o.lower(batch)

    key = jax.random.PRNGKey(cfg.seed)

    def compile_step():
        t = time.perf_counter()
        exe = step_fn.lower(jax.eval_shape(init, key), abstract).compile()
        return exe, time.perf_counter() - t

    pool = concurrent.futures.ThreadPoolExecutor(3)
    writer = _ShardWriter(data_dir)
    try:
        f_obs = pool.submit(build_observer)
        f_init = pool.submit(lambda: jax.block_until_ready(init(key)))
        f_step = pool.submit(compile_step)
        (obs, obs_exe), state = f_obs.result(), f_init.result()
        if obs.cfg != ocfg:  # the normalisation was built from this config's scene box
            raise RuntimeError(f"observer config {obs.cfg} differs from {ocfg}")
        meta = dataset_meta(rob, obs, cfg, split)
        D.write_meta(data_dir, meta)
        stage("compile_s")  # the observer and the initial state

        arrays = collect_streaming(obs_exe, rob, cfg, batch, writer)
        stage("collect_s")
        step_exe, step_compile_s = f_step.result()
        stage("step_compile_wait_s")  # what the step's compile took beyond the collection
        ds = D.Dataset(
            data_dir,
            meta,
            arrays["qpos"],
            arrays["points"],
            arrays["normals"],
            np.arange(cfg.poses, dtype=np.int64),
            arrays["off_points"],
            arrays["off_sdf"],
            {k: np.asarray(v, np.int64) for k, v in split.items()},
        )
        data = T.device_data(ds, mesh, "train")
        jax.block_until_ready(data)
        stage("to_device_s")

        n_calls = tcfg.steps // spc
        metrics, history = [], []
        for c in range(n_calls):
            state, m = step_exe(state, data)
            metrics.append(m)
            if (c + 1) % cfg.sync_every == 0 or c == n_calls - 1:
                # the loss of an earlier call: a sync that keeps the queue short and finite
                last = float(np.asarray(metrics[max(0, c - 1)]["loss"])[-1])
                if not math.isfinite(last):
                    raise FloatingPointError(f"loss became {last} by step {(c + 1) * spc}")
        jax.block_until_ready(state)
        stage("train_s")
        for c, m in enumerate(jax.device_get(metrics)):
            history.append({"step": (c + 1) * spc, **{k: float(v[-1]) for k, v in m.items()}})
        if not all(math.isfinite(h["loss"]) for h in history):
            raise FloatingPointError("the loss became non-finite during training")

        params = jax.device_get(state.params)
        config = T.run_config(model_cfg, tcfg, cfg.loss, ds)
        config["e2e"] = {
            "name": cfg.name,
            "schedule": cfg.schedule,
            "final_lr_frac": cfg.final_lr_frac,
        }
        ckpt.export_model(params, model_dir, config)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        writer.wait()  # every shard written (not fsynced) before the clock stops
    ckpt.atomic_write_json(out / "history.json", history)
    stage("checkpoint_s")
    total = time.perf_counter() - t_start

    # after the clock: the report, from the checkpoint read back
    t0 = time.perf_counter()
    loaded = ckpt.load_checkpoint(model_dir)
    report = travelling_report(
        loaded,
        rob,
        ds,
        split="test",
        max_poses=cfg.eval_poses,
        seed=cfg.seed,
        n_points=cfg.eval_points,
    )
    eval_s = time.perf_counter() - t0
    record = {
        "config": cfg.name,
        "stages_s": {"startup_s": float(startup_s), **times},
        "step_compile_s": float(step_compile_s),  # overlaps compile_s and collect_s
        "total_s": float(startup_s) + total,
        "total_to_checkpoint_s": total,
        "eval_s": eval_s,
        "heldout_travelling": report,
        "steps": tcfg.steps,
        "train_step_ms": times["train_s"] / tcfg.steps * 1e3,
        "points_per_step": tcfg.batch_poses * (tcfg.surface_points + tcfg.offsurface_points),
        "collect_poses_per_s": cfg.poses / times["collect_s"],
        "collect_batch": int(batch),
        "final_loss": history[-1] if history else None,
        "targets": TARGETS,
        "meets": {
            "total_s": float(startup_s) + total <= TARGETS["total_s"],
            "surface_mm": report["surface_mm"] <= TARGETS["surface_mm"],
            "offsurface_mm": report["offsurface_mm"] <= TARGETS["offsurface_mm"],
        },
        "recipe": _jsonable(dataclasses.asdict(cfg)),
        "checkpoint": str(model_dir),
        "dataset": str(data_dir),
    }
    ckpt.atomic_write_json(out / "e2e.json", record)
    return record


def _jsonable(x):
    return json.loads(json.dumps(x, default=str))
