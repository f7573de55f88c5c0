"""Recover: fine-tune the self-model on new observations of the changed body (`recover`).

From the pretrained model, or for a broken motor from its repair `clamp_params`; targets
focused on where the observations disagree with the starting model, a truncated
distillation towards it at random poses, optional frozen layers, and a validation split of
the new observations that selects and stops (the held-out changed poses are only logged).
The step is `training.step.make_update_step`'s, as in training.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vsm_jax.core.losses import LossConfig, pose_loss_terms
from vsm_jax.core.model import pose_field, query_sdf
from vsm_jax.resilience.detect import (
    DetectConfig,
    batched,
    is_params,
    jitted,
    observation_errors,
    summary_error,
)
from vsm_jax.resilience.observe import Observation
from vsm_jax.robot import description as R
from vsm_jax.training import checkpoint as ckpt
from vsm_jax.training.step import init_state, make_update_step, scan_steps


@dataclasses.dataclass(frozen=True)
class RecoverConfig:
    steps: int = 3000  # most fine-tuning steps
    batch_poses: int = 8  # new-observation poses per step
    surface_points: int = 1024  # observed surface points per pose and step
    offsurface_points: int = 1024  # free-space points per pose and step
    lr: float = 1e-4  # peak learning rate (Adam)
    schedule: str = "constant"  # after the warm-up: "constant" or "cosine" (to 2% at `steps`)
    warmup_steps: int = 0  # linear lr warm-up: fresh Adam moments on a SIREN can jolt the field
    steps_per_call: int = 50  # steps per host call, run in lax.scan
    eval_every: int = 100  # steps between validation / held-out errors (the recovery curve)
    patience: int = 4  # stop after this many evaluations without `min_rel_gain` improvement
    min_rel_gain: float = 0.02  # relative improvement that counts for `patience`
    target_m: float | None = None  # stop as soon as the validation error reaches this (metres)
    max_seconds: float | None = None  # stop once fine-tuning has run this long (wall clock)
    seed: int = 0  # validation split and batches
    # Which layers move: prefixes of the net's layer names ("coord", "kin", "head", "out");
    # None: all. The others keep their pretrained weights.
    trainable: tuple | None = None  # prefixes of the layers that move (None: all)
    # Distillation towards the starting model (the robot's own pretrained self-model, or its
    # clamp_joint repair): at `distill_poses` random poses per step, `distill_points` points
    # (half uniform in the scene box, half near where the body is seen) the student's SDF is
    # pulled to the teacher's with a truncated L1 (|f - f_t| beyond `distill_clip` metres costs
    # no more), so a real local change (a stick) is free to depart from it while the rest of
    # the field stays where it was. Weight on the normalised-units term, as the losses' weights.
    distill_weight: float = 0.0  # weight of the distillation towards the starting model (0: off)
    distill_poses: int = 8  # random poses per step of the distillation
    distill_points: int = 1024  # points per distillation pose
    distill_clip: float = 0.01  # metres: |f - f_start| beyond this costs no more
    # New observations kept apart for model selection and early stopping (never the held-out
    # changed poses): the params returned are those of the best validation error.
    val_poses: int = 0  # new observations kept apart to select and stop (0: none)
    # Overrides of the loss weights (LossConfig field, value), e.g. (("w_normal", 0.0),):
    # the observed normals of a low-resolution cloud are noisier than the training data's.
    loss_weights: tuple = ()  # (LossConfig field, value) pairs replacing the loss's weights
    # Change-focused targets: a new observation's point keeps its observed target only where
    # the starting model disagrees with it by more than this (metres: |f| at surface points,
    # |f - d| at free-space samples); elsewhere the target is the starting model's own value
    # there, so the fine-tuning fits the change and not the observations' noise. None: off.
    residual_tau: float | None = None  # metres: change-focused targets (None: off)
    # Adam's epsilon: well above the typical gradient's scale, weights that the change barely
    # involves (tiny, noisy gradients) are not moved by a full lr each step as plain Adam does.
    adam_eps: float = 1e-8  # Adam's epsilon


def clamp_params(params: dict, joint_index: int, angle_rad: float) -> dict:
    """`clamp_joint` as weights: the first kinematic layer's input row of the joint is folded
    into its bias at the stuck angle (sin(w0 (W a + b)) with a_j fixed), so the network no
    longer reads that joint's command. Exact; a starting point for fine-tuning."""
    net = dict(params["net"])
    k0 = dict(net["kin_0"])
    W = jnp.asarray(k0["kernel"])
    a_n = jnp.float32(angle_rad) * params["norm"]["angle_scale"]
    k0["bias"] = jnp.asarray(k0["bias"]) + a_n * W[joint_index]
    k0["kernel"] = W.at[joint_index].set(0.0)
    net["kin_0"] = k0
    return {**params, "net": net}


def clamp_joint(params: dict, joint_index: int, angle_rad: float) -> Callable:
    """The zero-training repair of a broken motor once identified: an SDF function that feeds
    the model the stuck angle instead of the command for that joint."""

    def sdf(x, a):
        return query_sdf(params, x, jnp.asarray(a).at[joint_index].set(angle_rad))

    return sdf


def _update_mask(net: dict, trainable, frozen_joints) -> dict:
    """1/0 per weight: the layers that move and, for a clamped joint, a zero kin_0 input row."""

    def layer_mask(name, leaves):
        on = trainable is None or any(name.startswith(t) for t in trainable)
        m = {k: jnp.full(jnp.shape(v), 1.0 if on else 0.0) for k, v in leaves.items()}
        if name == "kin_0" and frozen_joints:
            m["kernel"] = m["kernel"].at[jnp.asarray(frozen_joints)].set(0.0)
        return m

    return {name: layer_mask(name, leaves) for name, leaves in net.items()}


def _lr_schedule(cfg: RecoverConfig):
    warm = max(int(cfg.warmup_steps), 0)
    if cfg.schedule == "constant":
        after = optax.constant_schedule(cfg.lr)
    elif cfg.schedule == "cosine":
        after = optax.cosine_decay_schedule(cfg.lr, max(cfg.steps - warm, 1), alpha=0.02)
    else:
        raise ValueError(f"schedule must be 'constant' or 'cosine'; got {cfg.schedule!r}")
    if not warm:
        return after
    return optax.join_schedules([optax.linear_schedule(0.0, cfg.lr, warm), after], [warm])


def _poses_field(params, angles, x):
    """The model's SDF at each pose's points: angles (n, J), x (n, P, 3) -> (n, P) metres."""
    return jax.vmap(lambda a, xi: pose_field(params, a)(xi))(angles, x)


def _make_recover_step(cfg: RecoverConfig, loss_cfg, optimizer, mask, has_teacher: bool):
    """jit(scan of cfg.steps_per_call fine-tuning steps) on a TrainState whose params are
    {"net", "norm"} (only "net" moves); batches drawn on the device."""
    B, S, F = cfg.batch_poses, cfg.surface_points, cfg.offsurface_points
    DP, DX = cfg.distill_poses, cfg.distill_points

    def draw(key, d):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        pose = d["train"][jax.random.randint(k1, (B,), 0, d["train"].shape[0])]
        sidx = jax.random.randint(k2, (B, S), 0, d["points"].shape[1])
        oidx = jax.random.randint(k4, (B, F), 0, d["off_points"].shape[1])
        return {
            "qpos": d["qpos"][pose],
            "surf_x": d["points"][pose[:, None], sidx],
            "surf_n": d["normals"][pose[:, None], sidx],
            "surf_t": d["surf_t"][pose[:, None], sidx],
            "free_x": jax.random.uniform(k3, (B, F, 3), minval=d["lo"], maxval=d["hi"]),
            "obs_x": d["off_points"][pose[:, None], oidx],
            "obs_d": d["off_sdf"][pose[:, None], oidx],
        }

    def distill(params, teacher, key, d):
        """Truncated-L1 distance of the student's field from the teacher's at random poses."""
        k1, k2, k3, k4, k5 = jax.random.split(key, 5)
        a = d["lower"] + jax.random.uniform(k1, (DP, d["lower"].shape[0])) * (
            d["upper"] - d["lower"]
        )
        n_uni = DX // 2
        uni = jax.random.uniform(k2, (DP, n_uni, 3), minval=d["lo"], maxval=d["hi"])
        src = jax.random.randint(k3, (DP, DX - n_uni), 0, d["points"].shape[1])
        srcp = jax.random.randint(k4, (DP, 1), 0, d["points"].shape[0])
        near = d["points"][srcp, src] + 0.02 * jax.random.normal(k5, (DP, DX - n_uni, 3))
        x = jnp.concatenate([uni, near], axis=1)
        fs = _poses_field(params, a, x)
        ft = jax.lax.stop_gradient(_poses_field({**params, "net": teacher}, a, x))
        return jnp.mean(jnp.minimum(jnp.abs(fs - ft), cfg.distill_clip)) * params["norm"]["scale"]

    w = loss_cfg.weights()

    def loss_fn(params, key, teacher, d):
        kb, kd = jax.random.split(key)
        b = draw(kb, d)
        # the training loss terms of each pose, with targets at the surface points: 0, or the
        # starting model's value where it explains the point
        terms = jax.vmap(
            lambda a, sx, sn, st, fx, ox, ot: pose_loss_terms(
                params, loss_cfg, a, sx, sn, fx, ox, ot, surf_t=st
            )
        )(
            b["qpos"],
            b["surf_x"],
            b["surf_n"],
            b["surf_t"],
            b["free_x"],
            b["obs_x"],
            b["obs_d"],
        )
        terms = {k: jnp.mean(v) for k, v in terms.items()}
        total = sum(w[k] * v for k, v in terms.items())
        if has_teacher:
            dl = distill(params, teacher, kd, d)
            total = total + cfg.distill_weight * dl
            terms = {**terms, "distill": dl}
        return total, terms

    step = make_update_step(
        loss_fn, optimizer, has_aux=True, train_key="net", grad_mask=mask, grad_norm=True
    )
    return jax.jit(scan_steps(step, cfg.steps_per_call))


def recover(
    params: dict,
    train_obs: Observation,
    heldout: Observation,
    out_dir,
    robot: R.Robot,
    cfg: RecoverConfig = RecoverConfig(),
    detect_cfg: DetectConfig = DetectConfig(),
    loss_kind: str | None = None,
    progress: bool = False,
    log=print,
    frozen_joints: tuple = (),
    scene_box=None,
    callback=None,
    config: dict | None = None,
) -> dict:
    """Fine-tunes the self-model on observations of the changed body (at the commanded angles).

    `params` is where fine-tuning starts and what the distillation term keeps it close to:
    the pretrained model, or for an identified broken motor `clamp_params(...)` (then pass
    `frozen_joints=(j,)` so the stuck joint's command stays unread). `cfg.val_poses` of the
    new observations are kept apart: their error picks the returned params and stops
    training (patience). The held-out changed poses' error (`summary_error`) is only logged,
    every `eval_every` steps: it is never used for training or selection. `out_dir` (or
    None) receives the recovered model; free-space points are drawn in `scene_box` (the
    model's; default the robot's); `callback(point)` sees each point of the curve as it is logged (progress);
    `config` (the starting checkpoint's: its robot, scene box) is recorded beside the export.
    Returns {"params", "curve", "time_s", "steps", ...}."""
    if not is_params(params):
        raise ValueError("recover needs self-model params to fine-tune (not a fixed SDF function)")
    if len(train_obs) == 0 or len(heldout) == 0:
        raise ValueError("recover needs at least one training and one held-out observation")
    if train_obs.off_points is None and loss_kind == "metric":
        raise ValueError("loss 'metric' needs observed free-space samples (off_points)")
    if not 0 <= cfg.val_poses < len(train_obs):
        raise ValueError(
            f"val_poses={cfg.val_poses} must leave training poses of the {len(train_obs)} observations"
        )
    for j in frozen_joints:
        if not 0 <= int(j) < robot.num_joints:
            raise ValueError(f"frozen joint index {j} out of range for {robot.num_joints} joints")
    scene_box = robot.scene_box if scene_box is None else scene_box
    kind = loss_kind or ("metric" if train_obs.off_points is not None else "paper")
    loss_cfg = LossConfig(kind=kind, **dict(cfg.loss_weights))
    n = len(train_obs)
    perm = np.random.default_rng(cfg.seed).permutation(n)
    val_idx, tr_idx = np.sort(perm[: cfg.val_poses]), np.sort(perm[cfg.val_poses :])
    val = train_obs.take(val_idx) if cfg.val_poses else None

    copy = lambda t: jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), t)  # noqa: E731
    net0, norm = copy(params["net"]), params["norm"]
    teacher = copy(params["net"])
    frozen = tuple(sorted(int(j) for j in frozen_joints))
    mask = _update_mask(net0, cfg.trainable, frozen)
    optimizer = optax.adam(_lr_schedule(cfg), eps=cfg.adam_eps)
    offp = train_obs.off_points
    d = {
        "train": jnp.asarray(tr_idx, jnp.int32),
        "qpos": jnp.asarray(train_obs.commands),
        "points": jnp.asarray(train_obs.points),
        "normals": jnp.asarray(train_obs.normals),
        "off_points": jnp.asarray(offp if offp is not None else train_obs.points),
        "off_sdf": jnp.asarray(
            train_obs.off_sdf if offp is not None else np.zeros(train_obs.points.shape[:2])
        ),
        "lo": jnp.asarray(scene_box[0], jnp.float32),
        "hi": jnp.asarray(scene_box[1], jnp.float32),
        "lower": jnp.asarray(robot.lower, jnp.float32),
        "upper": jnp.asarray(robot.upper, jnp.float32),
    }
    d["surf_t"] = jnp.zeros(train_obs.points.shape[:2], jnp.float32)
    changed = None
    if cfg.residual_tau is not None:
        f_s, f_o = fields_at(params, train_obs.commands, train_obs.points, d["off_points"])
        keep_s = np.abs(f_s) <= cfg.residual_tau  # the starting model explains these points
        keep_o = np.abs(f_o - np.asarray(d["off_sdf"])) <= cfg.residual_tau
        d["surf_t"] = jnp.asarray(np.where(keep_s, f_s, 0.0), jnp.float32)
        d["off_sdf"] = jnp.asarray(np.where(keep_o, f_o, np.asarray(d["off_sdf"])), jnp.float32)
        changed = {"surface": float(1 - keep_s.mean()), "free_space": float(1 - keep_o.mean())}
    spc = max(1, math.gcd(cfg.steps_per_call, cfg.eval_every))
    scfg = dataclasses.replace(cfg, steps_per_call=spc)
    step_fn = jitted(
        ("recover", scfg, loss_cfg, frozen, jax.tree_util.tree_structure(net0)),
        lambda: _make_recover_step(scfg, loss_cfg, optimizer, mask, cfg.distill_weight > 0),
    )  # the cached step holds its optimizer and mask: keyed by everything they depend on

    eval_s = [0.0]  # host time spent on the logged errors (not fine-tuning)

    def point(step, p, t, **kw):
        te = time.perf_counter()
        e = observation_errors(p, heldout, detect_cfg)
        out = {
            "step": int(step),
            "time_s": t,
            "error_m": summary_error(e),
            "surface_m": float(np.mean(e["mean"])),
            "tail_m": float(np.mean(e["tail"])),
            **({"off_m": float(np.mean(e["off"]))} if "off" in e else {}),
        }
        if val is not None:
            out["val_error_m"] = summary_error(observation_errors(p, val, detect_cfg))
        eval_s[0] += time.perf_counter() - te
        return {**out, **kw}

    curve = [point(0, {"net": net0, "norm": norm}, 0.0)]
    eval_s[0] = 0.0
    # Selection and stopping: the validation error when there is a validation split, else the
    # training loss (stopping only); the held-out changed poses never decide anything.
    sel = "val_error_m" if val is not None else "loss"
    score = lambda c: c.get(sel, math.inf)  # noqa: E731
    best = (score(curve[0]), 0, jax.device_get(net0))
    net = net0
    state = init_state(
        {"net": net0, "norm": norm}, optimizer, jax.random.PRNGKey(cfg.seed), train_key="net"
    )
    t0 = time.perf_counter()
    step, first_call_s = 0, None
    while step < cfg.steps:
        state, m = step_fn(state, teacher, d)
        net = state.params["net"]
        step += spc
        last = {k: float(v[-1]) for k, v in jax.device_get(m).items()}
        if first_call_s is None:
            first_call_s = time.perf_counter() - t0  # includes the compile
        out_of_time = cfg.max_seconds is not None and time.perf_counter() - t0 > cfg.max_seconds
        if not math.isfinite(last["loss"]):
            raise FloatingPointError(f"recovery loss became {last['loss']} at step {step}")
        if step % cfg.eval_every and step < cfg.steps and not out_of_time:
            continue
        curve.append(point(step, {"net": net, "norm": norm}, time.perf_counter() - t0, **last))
        if callback is not None:
            callback(curve[-1])
        if progress:
            log(f"recover step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in curve[-1].items()))
        if score(curve[-1]) < best[0]:
            best = (score(curve[-1]), step, jax.device_get(net))
        if val is not None and cfg.target_m is not None and score(curve[-1]) <= cfg.target_m:
            break
        best_before = min(score(c) for c in curve[: -cfg.patience] or curve[:1])
        recent = min(score(c) for c in curve[-cfg.patience :])
        if len(curve) > cfg.patience and recent > best_before * (1 - cfg.min_rel_gain):
            break
        if out_of_time:
            break
    time_s = time.perf_counter() - t0
    if val is None:
        best = (None, step, jax.device_get(net))
    chosen = {"net": best[2], "norm": jax.device_get(norm)}
    if out_dir is not None:
        meta = {**(config or {}), "recover": dataclasses.asdict(cfg)}
        ckpt.export_model(chosen, Path(out_dir) / "model", meta)
    at = next(c for c in reversed(curve) if c["step"] == best[1])
    return {
        "params": chosen,
        "curve": curve,
        "time_s": time_s,
        "eval_s": eval_s[0],
        "first_call_s": first_call_s,
        "steps_per_call": spc,
        "steps": curve[-1]["step"],
        "loss_kind": kind,
        "selected_by": "validation split of the new observations"
        if val is not None
        else "none (last)",
        "selected_step": best[1],
        "selected_error_m": at["error_m"],
        "final_error_m": curve[-1]["error_m"],
        "best_error_m": min(c["error_m"] for c in curve),
        "val_poses": [int(i) for i in val_idx],
        "changed_fraction": changed,
    }


def fields_at(params, angles, *clouds):
    """The model's SDF (numpy) at each pose's points, for several (n, P, 3) point sets, in
    padded chunks of 8 poses."""
    fn = jitted(("fields", "params"), lambda: jax.jit(_poses_field))
    f = functools.partial(fn, params)
    return [batched(f, [np.asarray(angles, np.float32), np.asarray(c)], 8) for c in clouds]
