"""A rigid part attached to a link: the structured recovery of a topology change.

An unstructured fine-tune of the conditional field, from ~50 observations, fits the new part at
the poses it saw and not between them (docs/resilience.md). The change this models is the
one a topology change is: a rigid part carried by one of the links. The recovered field is

    F'(x, a) = min(F(x, a), G(R_l(a)^T (x - o_l(a))))

with F the frozen self-model, (R_l, o_l) the frame of link l and G a union of K capsules in
that frame (7 numbers each). The frames come from a **frame head** on the self-model's frozen
kinematic features, trained like Task 2's end-effector head (`planning.ee_head.train_head`) on
the robot's forward kinematics: for every moved link, the positions of its origin and of two
points `FRAME_SPAN` along its x and y axes (smooth targets; Gram-Schmidt turns them into a
rotation). So the recovered model is still the self-model's params, one pytree: `query_sdf`
and everything built on it (planners, meshes, detection) evaluate the part with the body.

Fitting (`fit_part`) is cheap, because the frames at the observed commands are computed once:
the surface points the frozen model puts in free space (F > `tau`) are carried into each
link's frame; in the right link's frame they form one rigid cluster. Per link and K, capsules are
seeded from k-means + PCA of that cluster, then refined by Adam on the recovery metric itself
(mean |F'| at all observed surface points + mean |F' - d| at the observed free-space samples).
The validation observations choose the link and K, or no part at all.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax
from scipy.cluster.vq import kmeans2
from scipy.spatial import cKDTree

from vsm_jax.core.model import config_from_params, kinematic_features, sdf_at_points
from vsm_jax.core.parts import (
    capsules_sdf,
    check_frame_head,
    frames_from_points,
    head_frames,
    with_part,
)
from vsm_jax.planning.ee_head import _features, apply_head, train_head
from vsm_jax.resilience.detect import DetectConfig, observation_errors, summary_error
from vsm_jax.robot.description import forward, sample_qpos
from vsm_jax.training import checkpoint as ckpt
from vsm_jax.training.step import init_state, make_update_step, scan_steps

FRAME_SPAN = 0.1  # metres between a frame's origin and its two axis points (head targets)


# --------------------------------------------------------------------------- frames


def link_bodies(robot) -> list[int]:
    """The body each moved joint turns (its child link), in joint order."""
    m = robot.model
    return [int(m.jnt_bodyid[m.joint(name).id]) for name in robot.joint_names]


def frame_targets(robot, q, bodies=None, span: float = FRAME_SPAN) -> np.ndarray:
    """(N, L * 9): per link, its origin and the points span along its x and y axes (metres),
    from MuJoCo's kinematics at joint angles q (N, J)."""
    bodies = link_bodies(robot) if bodies is None else bodies
    d = mujoco.MjData(robot.model)
    out = []
    for qi in np.asarray(q, np.float64).reshape(-1, robot.num_joints):
        forward(robot, qi, d)
        rows = []
        for b in bodies:
            o, r = d.xpos[b], d.xmat[b].reshape(3, 3)
            rows += [o, o + span * r[:, 0], o + span * r[:, 1]]
        out.append(np.concatenate(rows))
    return np.asarray(out, np.float32)


def link_head(head: dict, link: int) -> dict:
    """The frame head restricted to one link's 9 outputs (what a fitted part stores)."""
    sl = slice(9 * link, 9 * link + 9)
    out = {k: v for k, v in head.items() if k != "activation"}
    out.update(
        w2=head["w2"][:, sl], b2=head["b2"][sl], y_mean=head["y_mean"][sl], y_std=head["y_std"][sl]
    )
    return out


def train_frame_head(
    features_fn, robot, n: int = 20000, n_test: int = 2000, steps: int = 600, seed: int = 0
):
    """A frame head for every moved link on frozen features: (head, report). Sin hidden layer
    of 128 (36 outputs for 4 links), variable projection + L-BFGS as the end-effector head.
    The report gives the test error of the frame points and the implied rotation error."""

    q = sample_qpos(robot, n + n_test, seed)
    y = frame_targets(robot, q)
    t0 = time.perf_counter()
    head, info = train_head(features_fn, q[:n], y[:n], steps=steps, hidden=128, seed=seed)
    train_s = time.perf_counter() - t0
    feats = _features(features_fn, jnp.asarray(q[n:]))
    pred = np.asarray(jax.vmap(lambda f: apply_head(head, f))(feats))
    err = np.linalg.norm((pred - y[n:]).reshape(n_test, -1, 3, 3), axis=-1)  # (N, L, 3)
    R_pred = np.asarray(jax.vmap(lambda f: head_frames(head, f)[0])(feats))
    R_true = np.asarray(jax.vmap(lambda t: frames_from_points(t.reshape(-1, 3, 3))[0])(y[n:]))
    cos = (np.einsum("nlij,nlij->nl", R_pred, R_true) - 1.0) / 2.0
    rot = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    bodies = link_bodies(robot)
    return head, {
        **info,
        "train_s": train_s,
        "links": [robot.body_name(b) for b in bodies],
        "span_m": FRAME_SPAN,
        "num_test": n_test,
        "test_origin_error_m": err[..., 0].mean(0).tolist(),
        "test_point_error_m": float(err.mean()),
        "test_rotation_error_deg": rot.mean(0).tolist(),
    }


# --------------------------------------------------------------------------- the part


@dataclasses.dataclass(frozen=True)
class PartConfig:
    tau: float = 0.01  # metres: observed surface points with F > tau are "unexplained"
    max_capsules: int = 3  # K = 1..max_capsules are fitted per link
    steps: int = 400  # Adam steps per (link, K)
    lr: float = 1e-3  # metres per step at the start (Adam: about one lr per step), cosine to 1 %
    clip: float = 0.05  # per-point errors truncated here (a few wild points cannot dominate)
    min_points: int = 20  # fewer unexplained points than this: nothing to attach
    min_rel_gain: float = 0.02  # a part must lower the validation error this much to be kept
    seed: int = 0  # k-means seeding of the capsules


def _kmeans(p, k, seed):
    if k == 1:
        return np.zeros(len(p), np.int64)
    _, lab = kmeans2(p.astype(np.float64), k, seed=seed, minit="++")
    return lab


def _dense(p, radius: float = 0.015):
    """The half of local points p (n, 3) with the most neighbours within `radius`: in the
    right link's frame a rigid part's points from every pose pile up; stray misses of the
    frozen model (a different place at each pose) do not."""
    if len(p) < 8:
        return p
    count = cKDTree(p).query_ball_point(p, radius, return_length=True)
    return p[count >= np.median(count)]


def _seed_capsules(p, k, seed):
    """Capsules from k-means + PCA of local points p (n, 3) (their dense half): axis the
    principal direction, ends at the 2nd/98th percentiles, radius the median distance to it."""
    p = _dense(p)
    lab = _kmeans(p, k, seed)
    A, B, Rr = [], [], []
    for c in range(k):
        q = p[lab == c] if np.any(lab == c) else p
        mu = q.mean(0)
        u = np.linalg.svd(q - mu, full_matrices=False)[2][0]
        s = (q - mu) @ u
        lo, hi = np.percentile(s, [2, 98])
        rad = np.linalg.norm((q - mu) - s[:, None] * u, axis=-1)
        r = max(float(np.median(rad)), 1e-3)
        A.append(mu + lo * u)
        B.append(mu + hi * u)
        Rr.append(r)
    return np.asarray(A, np.float32), np.asarray(B, np.float32), np.asarray(Rr, np.float32)


@functools.cache
def _field_fns():
    feats = jax.jit(jax.vmap(kinematic_features, in_axes=(None, 0)))
    field = jax.jit(jax.vmap(sdf_at_points, in_axes=(None, 0, 0)))  # (params, x, k) per pose
    frames = jax.jit(jax.vmap(head_frames, in_axes=(None, 0)))
    return feats, field, frames


def _features_and_fields(params, obs, chunk: int = 8):
    """Per observation: kinematic features at the commands and the frozen field at its surface
    and free-space points."""
    feats, field, _ = _field_fns()
    base = with_part(params, None)
    k = feats(base, jnp.asarray(obs.commands, jnp.float32))
    n = len(obs.commands)

    def at(x):
        return np.concatenate(
            [
                np.asarray(field(base, x[i : i + chunk], k[i : i + chunk]))
                for i in range(0, n, chunk)
            ]
        )

    return k, at(obs.points), at(obs.off_points)


def _local(R, o, x):
    """Points x (n, P, 3) into frames (R (n, 3, 3), o (n, 3))."""
    return jnp.einsum("npi,nij->npj", x - o[:, None], R)


def _objective(clip):
    def loss(theta, ps, fs, po, fo, do):
        a, b, r = theta["a"], theta["b"], jnp.maximum(theta["r"], 1e-3)
        gs = capsules_sdf(a, b, r, ps)
        go = capsules_sdf(a, b, r, po)
        es = jnp.minimum(jnp.abs(jnp.minimum(fs, gs)), clip)
        eo = jnp.minimum(jnp.abs(jnp.minimum(fo, go) - do), clip)
        return jnp.mean(es) + jnp.mean(eo)

    return loss


@functools.cache
def _refiner(clip: float, steps: int, lr: float):
    """jit(Adam refinement of capsules): one compile per (config, K), not per link."""
    loss = _objective(clip)
    # cosine from lr (big moves first: a seed radius can be off by centimetres) to 1 %
    opt = optax.adam(optax.cosine_decay_schedule(lr, steps, alpha=0.01))
    multi = scan_steps(make_update_step(lambda th, key, *data: loss(th, *data), opt), steps)

    @jax.jit
    def run(theta, data):
        state, metrics = multi(init_state(theta, opt, jax.random.PRNGKey(0)), *data)
        return state.params, metrics["loss"]

    return run


def _refine(theta, data, cfg: PartConfig):
    return _refiner(float(cfg.clip), int(cfg.steps), float(cfg.lr))(theta, data)


def fit_part(params: dict, frame_head: dict, train_obs, val_obs, cfg: PartConfig = PartConfig()):
    """Fits the attached part to observations of the changed body (paired with the commanded
    angles) and chooses its link and number of capsules on `val_obs`. Returns a report with
    "part" (for `with_part`; None when no part lowers the validation error) and the scores."""
    if train_obs.off_points is None or val_obs.off_points is None:
        raise ValueError("fit_part needs observed free-space samples (off_points, off_sdf)")

    check_frame_head(frame_head, config_from_params(params).kin_width)
    t0 = time.perf_counter()
    k_tr, fs_tr, fo_tr = _features_and_fields(params, train_obs)
    k_va, fs_va, fo_va = _features_and_fields(params, val_obs)
    frames = _field_fns()[2]
    arrays = {k: v for k, v in frame_head.items() if k != "activation"}  # jit takes arrays only
    R_tr, o_tr = frames(arrays, k_tr)
    R_va, o_va = frames(arrays, k_va)
    L = R_tr.shape[1]
    xs, xo = jnp.asarray(train_obs.points), jnp.asarray(train_obs.off_points)
    vs, vo = jnp.asarray(val_obs.points), jnp.asarray(val_obs.off_points)
    do_tr, do_va = jnp.asarray(train_obs.off_sdf), jnp.asarray(val_obs.off_sdf)
    # Evidence of a new part: observed surface where the frozen model sees free space (F > tau).
    # Points it puts inside its body (F < -tau) are its own error, not an addition.
    unexplained = fs_tr > cfg.tau
    n_un = int(unexplained.sum())
    score = _objective(np.inf)  # the recovery metric itself (no truncation) for selection
    base_val = float(np.mean(np.abs(fs_va)) + np.mean(np.abs(fo_va - np.asarray(do_va))))
    report = {
        "unexplained_points": n_un,
        "unexplained_fraction": float(unexplained.mean()),
        "tau_m": cfg.tau,
        "base_val_error_m": base_val,
        "candidates": [],
        "part": None,
    }
    if n_un < cfg.min_points:
        report["time_s"] = time.perf_counter() - t0
        return report
    best = (base_val * (1.0 - cfg.min_rel_gain), None)
    for link in range(L):
        ps = _local(R_tr[:, link], o_tr[:, link], xs)
        po = _local(R_tr[:, link], o_tr[:, link], xo)
        pts = np.asarray(ps)[unexplained]
        data = (ps, jnp.asarray(fs_tr), po, jnp.asarray(fo_tr), do_tr)
        vps = _local(R_va[:, link], o_va[:, link], vs)
        vpo = _local(R_va[:, link], o_va[:, link], vo)
        for K in range(1, cfg.max_capsules + 1):
            a, b, r = _seed_capsules(pts, K, cfg.seed)
            theta = {"a": jnp.asarray(a), "b": jnp.asarray(b), "r": jnp.asarray(r)}
            theta, vals = _refine(theta, data, cfg)
            val = float(score(theta, vps, jnp.asarray(fs_va), vpo, jnp.asarray(fo_va), do_va))
            tr = float(score(theta, *data))
            report["candidates"].append(
                {"link": link, "capsules": K, "train_error_m": tr, "val_error_m": val}
            )
            if val < best[0]:
                part = {
                    "head": link_head(frame_head, link),
                    "a": theta["a"],
                    "b": theta["b"],
                    "r": jnp.maximum(theta["r"], 1e-3),
                }
                best = (val, part, link, K)
    if best[1] is not None:
        report.update(
            part=best[1],
            link=best[2],
            capsules=best[3],
            val_error_m=best[0],
            segments_m=np.stack([np.asarray(best[1]["a"]), np.asarray(best[1]["b"])], 1).tolist(),
            radii_m=np.asarray(best[1]["r"]).tolist(),
        )
    report["time_s"] = time.perf_counter() - t0
    return report


def recover_with_part(
    params: dict,
    frame_head: dict,
    train_obs,
    heldout,
    cfg: PartConfig = PartConfig(),
    val_poses: int = 8,
    seed: int = 0,
    detect_cfg=None,
    out_dir=None,
    config: dict | None = None,
) -> dict:
    """Recovery from a topology change by attaching a part (`fit_part`): the same validation
    split as `recover.recover` (`val_poses` of the new observations, seeded permutation), the
    held-out changed poses only logged. Returns the keys `recover.recover` returns; the curve
    holds the held-out error of the best model so far after each link's fits. `config` (the
    starting checkpoint's) is recorded beside the exported model."""

    dcfg = detect_cfg or DetectConfig()
    n = len(train_obs)
    if not 0 < val_poses < n:
        raise ValueError(f"val_poses={val_poses} must split the {n} observations in two")
    perm = np.random.default_rng(seed).permutation(n)
    val_idx, tr_idx = np.sort(perm[:val_poses]), np.sort(perm[val_poses:])
    t0 = time.perf_counter()
    rep = fit_part(params, frame_head, train_obs.take(tr_idx), train_obs.take(val_idx), cfg)
    time_s = time.perf_counter() - t0

    def err(p):
        return summary_error(observation_errors(p, heldout, dcfg))

    start = with_part(params, None)
    curve = [{"step": 0, "time_s": 0.0, "error_m": err(start)}]
    if rep["part"] is not None:
        curve.append({"step": 1, "time_s": time_s, "error_m": err(with_part(params, rep["part"]))})
    chosen = with_part(params, rep["part"])
    if out_dir is not None:
        meta = {k: v for k, v in rep.items() if k not in ("part", "candidates")}
        ckpt.export_model(chosen, Path(out_dir) / "model", {**(config or {}), "attach": meta})
    return {
        "params": chosen,
        "curve": curve,
        "time_s": time_s,
        "eval_s": 0.0,
        "steps": len(rep["candidates"]) * cfg.steps,
        "loss_kind": "attach",
        "selected_by": "validation split of the new observations",
        "selected_step": curve[-1]["step"],
        "selected_error_m": curve[-1]["error_m"],
        "final_error_m": curve[-1]["error_m"],
        "val_poses": [int(i) for i in val_idx],
        "part": {k: v for k, v in rep.items() if k != "part"},
    }
