"""Training: the jitted multi-step (from `training.step`), device-resident data, sharding, loop.

The whole dataset lives on the device(s) (replicated); each step draws its poses and points
there, so the host only launches `steps_per_call` steps at a time (`lax.scan`) and logs.
Data parallelism: the pose axis of every batch is sharded over a 1-D mesh of all devices
(`jax.sharding`); params and optimizer state are replicated and XLA inserts the gradient
all-reduce. Multi-host runs call `jax.distributed.initialize()` first (see `maybe_init_distributed`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from vsm_jax.core.fieldgrad import XlaGemm
from vsm_jax.core.losses import LossConfig, batch_loss
from vsm_jax.core.model import (
    ModelConfig,
    config_from_params,
    init_params,
    model_domain,
    with_domain,
)
from vsm_jax.data.locks import directory_lock
from vsm_jax.data.store import split_rows
from vsm_jax.kernels.config import KernelConfig
from vsm_jax.kernels.fused import PallasGemm, pallas_width
from vsm_jax.robot.description import load_robot
from vsm_jax.training import checkpoint as ckpt
from vsm_jax.training.step import TrainState, make_update_step, scan_steps

GRAD_IMPLS = ("auto", "manual", "fused", "autodiff")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 2000  # optimizer steps in total
    batch_poses: int = 8  # poses per step (paper: 32); divisible by the device count
    surface_points: int = 1024  # observed surface points per pose (paper: 4800)
    offsurface_points: int = 1024  # off-surface points per pose (paper: 4800)
    lr: float = 3e-4  # peak learning rate (paper: 5e-5 constant)
    schedule: str = "cosine"  # "cosine" (warm-up + cosine decay) or "constant" (paper)
    warmup_steps: int = 100  # steps of linear warm-up before the cosine decay
    steps_per_call: int = 50  # steps per host call, run in lax.scan
    # steps a scan iteration runs (lax.scan's unroll): the loop's per-iteration work (its
    # condition, read back by the host) once per this many steps, one flat graph between.
    # Measured slower on an H200 (5 steps unrolled: 4.90 against 3.88-3.97 ms a step, one run)
    scan_unroll: int = 1
    val_every: int = 500  # steps between validation losses
    ckpt_every: int = 1000  # steps between checkpoints (and one at the end)
    seed: int = 0  # fixes the initialisation and the batches (and a collected dataset)
    # "manual": the field and x-gradient with a hand-written backward pass (vsm_jax.fieldgrad;
    # the same gradients, fewer HBM passes); "fused": the same with Pallas GEMM + epilogue
    # kernels (GPU); "autodiff": jax.grad of jax.grad; "auto": fused on GPUs with bf16
    # matmuls and power-of-two widths (the fastest measured step), else manual.
    grad_impl: str = "auto"
    kernel: KernelConfig = KernelConfig()  # the Pallas kernels' tiles (grad_impl "fused")
    gemm_out_f32: bool = False  # "manual": the backward GEMMs write f32 (fieldgrad.XlaGemm)
    # Adam on one flattened vector of all the weights (optax.flatten): a few large update
    # kernels instead of a few per weight array
    adam_flat: bool = False
    adam_mu_dtype: str | None = None  # Adam's first moment's dtype ("bfloat16"; None: f32)

    def __post_init__(self):
        # a bad value fails here, before any data is loaded or step compiled
        for name in (
            "steps",
            "batch_poses",
            "surface_points",
            "offsurface_points",
            "steps_per_call",
            "scan_unroll",
            "val_every",
            "ckpt_every",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a whole number >= 1; got {v!r}")
        if not isinstance(self.warmup_steps, (int, np.integer)) or self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be a whole number >= 0; got {self.warmup_steps!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a finite number > 0; got {self.lr!r}")
        if self.schedule not in ("cosine", "constant"):
            raise ValueError(f"schedule must be 'cosine' or 'constant'; got {self.schedule!r}")
        if self.grad_impl not in GRAD_IMPLS:
            raise ValueError(
                f"grad_impl must be one of {', '.join(map(repr, GRAD_IMPLS))}; got {self.grad_impl!r}"
            )


def gemm_step(cfg: TrainConfig, grad_impl: str):
    """The GEMM + elementwise step of the hand-written backward for a resolved grad_impl."""
    if grad_impl == "fused":
        return PallasGemm(cfg.kernel)
    return XlaGemm(cfg.gemm_out_f32, cfg.kernel.fuse_last, cfg.kernel.fuse_out)


def resolve_grad_impl(grad_impl: str, model_cfg: ModelConfig | None) -> str:
    """The implementation "auto" stands for here: fused on GPUs (over several, each runs the
    kernels on its own poses: losses.batch_loss), not on CPU (Pallas would run in its
    interpreter); jax.grad of jax.grad for networks the hand-written backward does not cover
    (more than one coordinate layer)."""
    if grad_impl not in ("auto", "manual", "fused", "autodiff"):
        raise ValueError(
            f"grad_impl must be 'auto', 'manual', 'fused' or 'autodiff'; got {grad_impl!r}"
        )
    if grad_impl != "auto":
        return grad_impl
    m = model_cfg or ModelConfig()
    if m.coord_layers != 1:  # the hand-written backward covers the paper's one coordinate layer
        return "autodiff"
    fused = (
        jax.default_backend() == "gpu"
        and m.matmul_dtype == "bfloat16"
        and pallas_width(m.head_width)
        and pallas_width(m.coord_width)
    )
    return "fused" if fused else "manual"


def make_optimizer(cfg: TrainConfig):
    if cfg.schedule == "constant":
        lr = cfg.lr
    elif cfg.schedule == "cosine":
        lr = optax.warmup_cosine_decay_schedule(
            0.0,
            cfg.lr,
            min(cfg.warmup_steps, max(cfg.steps - 1, 1)),
            max(cfg.steps, 2),
            end_value=cfg.lr * 0.02,
        )
    else:
        raise ValueError(f"schedule must be 'cosine' or 'constant'; got {cfg.schedule!r}")
    if cfg.adam_mu_dtype not in (None, "float32", "bfloat16"):
        raise ValueError(
            f"adam_mu_dtype must be None, 'float32' or 'bfloat16'; got {cfg.adam_mu_dtype!r}"
        )
    opt = optax.adam(lr, mu_dtype=cfg.adam_mu_dtype and jnp.dtype(cfg.adam_mu_dtype))
    return optax.flatten(opt) if cfg.adam_flat else opt


def data_mesh(devices=None) -> jax.sharding.Mesh:
    devices = np.asarray(devices if devices is not None else jax.devices())
    return jax.sharding.Mesh(devices.reshape(-1), ("data",))


def maybe_init_distributed() -> bool:
    """Multi-host: initialise jax.distributed when its environment is set (explicit
    coordinator variables, or a cluster JAX auto-detects such as SLURM)."""
    if os.environ.get("JAX_COORDINATOR_ADDRESS") or os.environ.get("SLURM_NTASKS", "1") not in (
        "",
        "1",
    ):
        jax.distributed.initialize()
        return True
    return False


def _replicate(x, mesh):
    """A replicated global array, built the same way on one host or many."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, NamedSharding(mesh, P()), lambda idx: x[idx])


def device_data(dataset, mesh, split: str = "train") -> dict:
    """Puts the arrays training needs on the devices (replicated) with the split's indices."""
    idx = split_rows(dataset, split).astype(np.int32)
    if len(idx) == 0:
        raise ValueError(f"dataset split {split!r} is empty")
    out = {
        "qpos": dataset.qpos,
        "points": dataset.points,
        "normals": dataset.normals,
        "index": idx,
        "box_min": np.asarray(dataset.scene_box[0], np.float32),
        "box_max": np.asarray(dataset.scene_box[1], np.float32),
    }
    if dataset.off_points is not None:
        out["off_points"] = dataset.off_points
        out["off_sdf"] = dataset.off_sdf
    return {k: _replicate(v, mesh) for k, v in out.items()}


def draw_batch(key, data: dict, cfg: TrainConfig, need_observed: bool) -> dict:
    """Random poses of the split and random points of each, drawn on the device."""
    B, S, F = cfg.batch_poses, cfg.surface_points, cfg.offsurface_points
    k1, k2, k3, k4 = jax.random.split(key, 4)
    pose = data["index"][jax.random.randint(k1, (B,), 0, data["index"].shape[0])]
    sidx = jax.random.randint(k2, (B, S), 0, data["points"].shape[1])
    batch = {
        "qpos": data["qpos"][pose],
        "surf_x": data["points"][pose[:, None], sidx],
        "surf_n": data["normals"][pose[:, None], sidx],
        "free_x": jax.random.uniform(k3, (B, F, 3), minval=data["box_min"], maxval=data["box_max"]),
    }
    if need_observed:
        oidx = jax.random.randint(k4, (B, F), 0, data["off_points"].shape[1])
        batch["obs_x"] = data["off_points"][pose[:, None], oidx]
        batch["obs_d"] = data["off_sdf"][pose[:, None], oidx]
    else:
        batch["obs_x"] = batch["free_x"]
        batch["obs_d"] = jnp.zeros((B, F))
    return batch


def make_train_step(
    cfg: TrainConfig,
    loss_cfg: LossConfig,
    optimizer,
    mesh=None,
    model_cfg: ModelConfig | None = None,
):
    """Returns jitted `multi_step(state, data) -> (state, metrics)` running
    `cfg.steps_per_call` optimizer steps in lax.scan; metrics are per-step arrays."""
    need_obs = loss_cfg.kind == "metric"
    compute = (model_cfg.matmul_dtype, model_cfg.sine) if model_cfg is not None else (None, None)
    shard = NamedSharding(mesh, P("data")) if mesh is not None else None
    grad_impl = resolve_grad_impl(cfg.grad_impl, model_cfg)
    gemm = gemm_step(cfg, grad_impl)
    impl = "autodiff" if grad_impl == "autodiff" else "manual"

    def loss_fn(params, key, data):
        batch = draw_batch(key, data, cfg, need_obs)
        if shard is not None:  # shard the pose axis: data parallelism
            batch = jax.lax.with_sharding_constraint(batch, shard)
        return batch_loss(params, loss_cfg, batch, compute, impl, mesh, gemm)

    step = make_update_step(loss_fn, optimizer, has_aux=True, train_key="net")
    unroll = min(cfg.scan_unroll, cfg.steps_per_call)
    return jax.jit(scan_steps(step, cfg.steps_per_call, unroll), donate_argnums=0)


def make_eval_loss(cfg: TrainConfig, loss_cfg: LossConfig, batches: int = 4):
    """Jitted mean loss over a few fixed random batches of a split (validation)."""
    need_obs = loss_cfg.kind == "metric"

    def ev(params, data, key):
        def body(acc, k):
            _, terms = batch_loss(params, loss_cfg, draw_batch(k, data, cfg, need_obs))
            total = sum(loss_cfg.weights()[n] * terms[n] for n in terms)
            return jax.tree_util.tree_map(jnp.add, acc, {"loss": total, **terms}), None

        zero = {
            k: jnp.zeros(())
            for k in ("loss", "surface", "normal", "offsurface", "eikonal", "observed")
        }
        acc, _ = jax.lax.scan(body, zero, jax.random.split(key, batches))
        return jax.tree_util.tree_map(lambda v: v / batches, acc)

    return jax.jit(ev)


def init_state(key, model_cfg: ModelConfig, optimizer, scene_box, mesh=None) -> TrainState:
    pkey, rkey = jax.random.split(key)
    # one compiled init, not one compile per eager op (seconds on a CPU)
    box = tuple(tuple(float(v) for v in b) for b in scene_box)
    params = jax.jit(init_params, static_argnums=(1, 2))(pkey, model_cfg, box)
    state = TrainState(
        params=params,
        opt_state=optimizer.init(params["net"]),
        step=jnp.zeros((), jnp.int32),
        rng=rkey,
    )
    if mesh is not None:
        state = jax.device_put(state, NamedSharding(mesh, P()))
    return state


def run_config(model_cfg: ModelConfig, cfg: TrainConfig, loss_cfg: LossConfig, dataset) -> dict:
    return {
        "model": dataclasses.asdict(model_cfg),
        "train": dataclasses.asdict(cfg),
        "loss": dataclasses.asdict(loss_cfg),
        "scene_box": [
            list(map(float, dataset.scene_box[0])),
            list(map(float, dataset.scene_box[1])),
        ],
        "joint_names": list(dataset.joint_names),
        "dataset": str(dataset.path),
        "dataset_meta": {
            k: dataset.meta.get(k)
            for k in (
                "num_poses",
                "seed",
                "width",
                "height",
                "backend",
                "points_per_pose",
                "off_points_per_pose",
                "noise",
            )
        },
        "robot": dataset.meta.get("robot"),
    }


def joint_box(dataset) -> tuple[np.ndarray, np.ndarray]:
    """The joints' limits (radians) of the robot the dataset was collected on; the range its
    poses span when that robot's file is not here."""
    names = tuple(dataset.joint_names)
    try:
        rob = load_robot(dataset.meta.get("robot") or "widowx200", joint_names=names)
        return np.asarray(rob.lower, np.float32), np.asarray(rob.upper, np.float32)
    except (FileNotFoundError, ValueError, KeyError):
        q = np.asarray(dataset.qpos, np.float32)
        return q.min(axis=0), q.max(axis=0)


def _check_resume_config(out: Path, config: dict) -> None:
    """A run continues with the network and loss it started with (the compute dtype and
    sine may change); anything else is a different run."""
    old = ckpt.read_json(out / "config.json") if (out / "config.json").is_file() else None
    if old is None:
        return
    for part, free in (("model", ("matmul_dtype", "sine")), ("loss", ())):
        for k, v in config[part].items():
            if k in free or k not in old.get(part, {}):
                continue
            if old[part][k] != json.loads(json.dumps(v)):
                raise ValueError(
                    f"--resume: {out} was trained with {part} {k}={old[part][k]!r}, now {v!r}; "
                    "resume with the same settings, or train into another --out"
                )


def train(
    dataset,
    out_dir: str | os.PathLike,
    cfg: TrainConfig = TrainConfig(),
    model_cfg: ModelConfig | None = None,
    loss_cfg: LossConfig = LossConfig(),
    resume: bool = False,
    progress: bool = True,
    log=print,
    init_from: dict | None = None,
    callback=None,
    max_seconds: float | None = None,
    overwrite: bool = False,
) -> tuple[dict, list[dict]]:
    """Trains a self-model on `dataset`; returns (params, history). Checkpoints go to
    out_dir every `ckpt_every` steps and at the end, with the final model exported to
    `out_dir/model`. One run per directory: a directory holding another run is refused unless
    `resume` (continue its newest valid step; a corrupt newer one is skipped, saying so) or
    `overwrite` (remove it first); the directory is locked while training.
    `init_from` starts from existing params (fine-tuning; the architecture is read from
    them); `callback(step, params, record)` runs on the host after every scanned call and
    may return True to stop early (e.g. converged); `max_seconds` stops (and checkpoints)
    once training has run that long."""
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other: continue a run or replace it")
    if max_seconds is not None and not (max_seconds > 0):
        raise ValueError(f"max_seconds must be > 0; got {max_seconds}")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise OSError(f"output directory {out} is not writable: {e}") from e
    with directory_lock(out, "training"):
        return _train(
            dataset,
            out,
            cfg,
            model_cfg,
            loss_cfg,
            resume,
            progress,
            log,
            init_from,
            callback,
            max_seconds,
            overwrite,
        )


def _train(
    dataset,
    out: Path,
    cfg,
    model_cfg,
    loss_cfg,
    resume,
    progress,
    log,
    init_from,
    callback,
    max_seconds,
    overwrite,
):
    from tqdm.auto import tqdm  # the progress bar's import, only where it is drawn

    if loss_cfg.kind == "metric" and dataset.off_points is None:
        raise ValueError(
            f"loss 'metric' needs off_points/off_sdf in the dataset {dataset.path}; use --loss paper"
        )
    loss_cfg.weights()  # an unknown loss kind fails here
    if init_from is not None:
        model_cfg = config_from_params(init_from, (model_cfg or ModelConfig()).matmul_dtype)
    model_cfg = model_cfg or ModelConfig(num_joints=dataset.qpos.shape[1])
    if model_cfg.num_joints != dataset.qpos.shape[1]:
        raise ValueError(
            f"model has {model_cfg.num_joints} joints, dataset {dataset.qpos.shape[1]}"
        )
    if len(split_rows(dataset, "train")) == 0:
        raise ValueError(f"the train split of {dataset.path} is empty: nothing to train on")
    previous = ckpt.run_contents(out)
    if previous and not resume:
        if not overwrite:
            raise FileExistsError(
                f"{out} already holds a training run ({ckpt.describe_run(out)}); pass --resume "
                "to continue it, --overwrite to replace it, or choose another --out"
            )
        log(f"--overwrite: removing the existing run in {out} ({ckpt.describe_run(out)})")
        ckpt.clear_run(out)
    mesh = data_mesh()
    ndev = mesh.devices.size
    if cfg.batch_poses % ndev:
        raise ValueError(f"batch_poses={cfg.batch_poses} must be divisible by the {ndev} devices")
    spc = min(cfg.steps_per_call, cfg.steps)
    while cfg.steps % spc:  # every host call runs whole scans and lands exactly on cfg.steps
        spc -= 1
    cfg = dataclasses.replace(cfg, steps_per_call=spc)
    optimizer = make_optimizer(cfg)
    state = init_state(jax.random.PRNGKey(cfg.seed), model_cfg, optimizer, dataset.scene_box, mesh)
    if init_from is not None:
        # Copies: the step donates its state, which must not delete the caller's arrays.
        params0 = jax.device_put(
            jax.tree_util.tree_map(lambda v: jnp.array(v, copy=True), init_from),
            NamedSharding(mesh, P()),
        )
        state = state.replace(
            params=params0,
            opt_state=jax.device_put(optimizer.init(params0["net"]), NamedSharding(mesh, P())),
        )
    lower, upper = joint_box(dataset)
    if model_domain(state.params) is None:  # the domain travels in params (check_query)
        state = state.replace(
            params=jax.device_put(
                with_domain(state.params, dataset.scene_box, lower, upper),
                NamedSharding(mesh, P()),
            )
        )
    config = run_config(model_cfg, cfg, loss_cfg, dataset)
    config["joint_limits"] = {"lower": lower.tolist(), "upper": upper.tolist()}
    history: list[dict] = []
    if resume:
        _check_resume_config(out, config)
        found = ckpt.restore_latest_valid(out, target=_as_dict(state), log=log)
        if found is None and ckpt.step_dirs(out):
            raise ValueError(
                f"--resume: no checkpoint step of {out} restores (see above); pass --overwrite "
                "to start the run again"
            )
        if found is None:
            log(f"--resume: no checkpoint in {out}; starting from scratch")
        else:
            restored, last = found
            state = TrainState(**restored)
            hist_path = out / "history.json"
            if hist_path.is_file():
                history = [
                    h for h in ckpt.read_json_list(hist_path) if h["step"] <= int(state.step)
                ]
            log(f"resumed from {last} at step {int(state.step)}")
    ckpt.atomic_write_json(out / "config.json", config)

    data = device_data(dataset, mesh, "train")
    has_val = "val" in dataset.split and len(dataset.split["val"]) > 0
    val_data = device_data(dataset, mesh, "val") if has_val else None
    step_fn = make_train_step(cfg, loss_cfg, optimizer, mesh, model_cfg)
    eval_fn = make_eval_loss(cfg, loss_cfg)
    pts_per_step = cfg.batch_poses * (cfg.surface_points + cfg.offsurface_points)

    start = int(state.step)
    saved = start if resume and start > 0 else None  # the newest step on disk of this run
    bar = tqdm(
        total=cfg.steps, initial=start, disable=not progress, unit="step", dynamic_ncols=True
    )
    t_last, step_last, t0 = time.perf_counter(), start, time.perf_counter()
    while int(state.step) < cfg.steps:
        state, metrics = step_fn(state, data)
        step = int(state.step)
        m = {k: float(v[-1]) for k, v in jax.device_get(metrics).items()}
        if not math.isfinite(m["loss"]):
            kept = (
                f"the last checkpoint (step {saved}) is kept in {out}"
                if saved
                else ("no checkpoint was written")
            )
            raise FloatingPointError(
                f"loss became {m['loss']} at step {step}; {kept}. Try a lower --lr"
            )
        now = time.perf_counter()
        rate = (step - step_last) * pts_per_step / max(now - t_last, 1e-9)
        t_last, step_last = now, step
        rec = {"step": step, "time_s": now - t0, **m, "points_per_s": rate}
        if has_val and (step % cfg.val_every < cfg.steps_per_call or step >= cfg.steps):
            v = jax.device_get(eval_fn(state.params, val_data, jax.random.PRNGKey(1234)))
            rec.update({f"val_{k}": float(x) for k, x in v.items()})
        history.append(rec)
        bar.update(cfg.steps_per_call)
        bar.set_postfix(
            loss=f"{m['loss']:.3g}",
            surf=f"{m['surface']:.2g}",
            eik=f"{m['eikonal']:.2g}",
            obs=f"{m['observed']:.2g}",
            pts_s=f"{rate:.3g}",
            refresh=False,
        )
        stop = bool(callback(step, state.params, rec)) if callback is not None else False
        stop = stop or (max_seconds is not None and now - t0 > max_seconds)
        if stop or step % cfg.ckpt_every < cfg.steps_per_call or step >= cfg.steps:
            ckpt.save_state(out, step, _as_dict(state))
            ckpt.atomic_write_json(out / "history.json", history)
            saved = step
        if stop:
            break
    bar.close()
    params = jax.device_get(state.params)
    ckpt.export_model(params, out / "model", {**config, "step": int(state.step)})
    if history:
        curve = out / "learning_curve.png"
        with ckpt.writing(curve):
            plot_history(history, curve, float(1.0 / np.asarray(params["norm"]["scale"])))
    return params, history


def plot_history(history: list[dict], path, scale_m: float) -> None:
    """Learning curve PNG: training loss and the validation split's mean on-surface |SDF| and
    observed off-surface error (mm) against wall-clock seconds. `scale_m` converts the
    normalised loss units to metres (the run's scene box's largest half-extent, 1 / the
    params' norm scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [h["time_s"] for h in history]
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(10, 3.6))
    a0.semilogy(t, [h["loss"] for h in history], lw=1)
    a0.set(xlabel="wall-clock (s)", ylabel="training loss", title="loss")
    val = [h for h in history if "val_surface" in h]
    if val:
        tv = [h["time_s"] for h in val]
        a1.plot(
            tv,
            [h["val_surface"] * scale_m * 1e3 for h in val],
            "o-",
            label="mean |SDF| at surface points",
        )
        if any(h.get("val_observed", 0) for h in val):
            a1.plot(
                tv,
                [h["val_observed"] * scale_m * 1e3 for h in val],
                "s-",
                label="mean |f - d_obs| off surface",
            )
        a1.set_yscale("log")
        a1.legend()
    a1.set(xlabel="wall-clock (s)", ylabel="mm (validation split)", title="validation")
    for a in (a0, a1):
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _as_dict(state: TrainState) -> dict:
    return {
        "params": state.params,
        "opt_state": state.opt_state,
        "step": state.step,
        "rng": state.rng,
    }
