"""Training losses: SIREN's SDF boundary-value loss (the paper's) and our metric variant.

All terms are computed in the network's normalised units (positions scaled into [-1, 1]),
where the paper's weights were set. Each term is returned separately for logging.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec as P

from vsm_jax.core.fieldgrad import XlaGemm, field_and_grad
from vsm_jax.core.model import kinematic_features, sdf_from_features
from vsm_jax.core.safemath import safe_norm as _safe_norm


@dataclasses.dataclass(frozen=True)
class LossConfig:
    kind: str = "metric"  # "paper": SIREN's loss alone; "metric": + observed free-space distances
    w_surface: float = 3e3  # on-surface |f|
    w_normal: float = 1e2  # on-surface 1 - cos(grad f, n)
    w_offsurface: float = 1e2  # off-surface exp(-100 |f|) (paper); 0 by default for "metric"
    w_eikonal: float = 5e1  # | |grad f| - 1 | on all points
    w_observed: float = 1e3  # metric: |f - d_obs| at observed off-surface samples
    offsurface_alpha: float = 100.0

    def weights(self) -> dict:
        paper = self.kind == "paper"
        if self.kind not in ("paper", "metric"):
            raise ValueError(f"loss kind must be 'paper' or 'metric'; got {self.kind!r}")
        return {
            "surface": self.w_surface,
            "normal": self.w_normal,
            "offsurface": self.w_offsurface if paper else 0.0,
            "eikonal": self.w_eikonal,
            "observed": 0.0 if paper else self.w_observed,
        }


def sdf_loss_terms(f, cfg: LossConfig, surf_x, surf_n, free_x, obs_x, obs_d, scale, surf_t=None):
    """Unweighted loss terms of one field f(x f32[3] metres) -> SDF in metres, for one pose.
    Values enter the loss in normalised units (x scale); gradients are metric, so the
    Eikonal target |grad f| = 1 holds in both (the scale is isotropic).

    surf_x, surf_n (S, 3) observed surface points (metres) and unit normals; free_x (F, 3)
    uniform points in the scene box; obs_x (O, 3), obs_d (O,) observed off-surface samples and
    their observation-derived signed distances (metres); scale: metres -> normalised units;
    surf_t (S,) optional targets at the surface points (metres; default 0: on the surface)."""

    def f_n(x):
        v, g = jax.value_and_grad(f)(x)
        return v * scale, g

    vg = jax.vmap(f_n)
    fs, gs = vg(surf_x)
    fo, go = vg(free_x if cfg.kind == "paper" else obs_x)
    return terms_from_values(cfg, fs, gs, surf_n, fo, go, obs_d, scale, surf_t)


def terms_from_values(cfg: LossConfig, fs, gs, surf_n, fo, go, obs_d, scale, surf_t=None):
    """The loss terms from the field's values (normalised units) and x-gradients at the
    surface points (fs, gs) and at the other points (fo, go: the uniform ones for the paper's
    loss, the observed off-surface samples with distances obs_d metres for the metric one)."""
    gsn = _safe_norm(gs)
    cos = jnp.sum(gs * surf_n, -1) / jnp.maximum(gsn, 1e-6)
    if surf_t is not None:
        fs = fs - surf_t * scale
    terms = {"surface": jnp.mean(jnp.abs(fs)), "normal": jnp.mean(1.0 - cos)}
    zero = jnp.zeros(())
    if cfg.kind == "paper":
        terms["offsurface"] = jnp.mean(jnp.exp(-cfg.offsurface_alpha * jnp.abs(fo)))
        terms["observed"] = zero
    else:
        terms["observed"] = jnp.mean(jnp.abs(fo - obs_d * scale))
        terms["offsurface"] = zero
    terms["eikonal"] = jnp.mean(
        jnp.concatenate([jnp.abs(gsn - 1.0), jnp.abs(_safe_norm(go) - 1.0)])
    )
    return terms


def pose_loss_terms(
    params,
    cfg: LossConfig,
    a,
    surf_x,
    surf_n,
    free_x,
    obs_x,
    obs_d,
    compute=(None, None),
    surf_t=None,
):
    """`sdf_loss_terms` of the self-model at joint angles a (J,) radians; `compute` =
    (matmul_dtype, sine) of the model's arithmetic; surf_t: targets at the surface points."""
    scale = params["norm"]["scale"]
    k = kinematic_features(params, a, *compute)  # once per pose

    def f(x):
        return sdf_from_features(params, x, k, *compute)

    return sdf_loss_terms(f, cfg, surf_x, surf_n, free_x, obs_x, obs_d, scale, surf_t)


def batch_loss(
    params,
    cfg: LossConfig,
    batch: dict,
    compute=(None, None),
    grad_impl="autodiff",
    mesh=None,
    gemm=XlaGemm(),
):
    """Weighted total over a batch of poses and its terms. grad_impl "autodiff": jax.grad of
    the per-pose field (vmap over poses); "manual": `fieldgrad.field_and_grad`, the same values
    with a hand-written backward pass (the fast path for training, docs/speed.md), its GEMM
    steps done by `gemm` (`fieldgrad.XlaGemm`, or the Pallas kernels' `PallasGemm`: each GEMM
    and its elementwise neighbours in one kernel). mesh: the 1-D "data" mesh the batch's pose
    axis is sharded over; with kernels other than XLA's on several devices each device runs
    them on its own poses (XLA cannot partition a Pallas call itself)."""
    if grad_impl == "manual":
        terms = _batch_terms_manual(params, cfg, batch, compute, gemm, mesh)
    elif grad_impl == "autodiff":
        terms = jax.vmap(pose_loss_terms, in_axes=(None, None, 0, 0, 0, 0, 0, 0, None))(
            params,
            cfg,
            batch["qpos"],
            batch["surf_x"],
            batch["surf_n"],
            batch["free_x"],
            batch["obs_x"],
            batch["obs_d"],
            compute,
        )
    else:
        raise ValueError(f"grad_impl must be 'autodiff' or 'manual'; got {grad_impl!r}")
    terms = {k: jnp.mean(v) for k, v in terms.items()}
    w = cfg.weights()
    total = sum(w[k] * terms[k] for k in terms)
    return total, terms


def _batch_terms_manual(params, cfg: LossConfig, batch: dict, compute, gemm, mesh=None):
    md, sine = compute
    md = md or "float32"
    # the kinematic branch (P x ~50 kFLOP) in f32 and through autodiff; its features enter
    # field_and_grad as the first head layer's per-pose bias
    k = jax.vmap(lambda a: kinematic_features(params, a))(batch["qpos"])
    other = batch["free_x"] if cfg.kind == "paper" else batch["obs_x"]
    S = batch["surf_x"].shape[1]
    fg = functools.partial(
        field_and_grad,
        matmul_dtype=md,
        residual_dtype=md,
        sine=sine or "exact",
        gemm=gemm,
    )
    if not isinstance(gemm, XlaGemm) and mesh is not None and mesh.size > 1:
        # each device runs the kernels on its poses; params replicated, and shard_map's
        # transpose sums their gradients over the devices (check_vma off: the custom VJP's
        # per-device parameter cotangents are summed by that transpose, as the test checks)
        fg = jax.shard_map(
            fg,
            mesh=mesh,
            in_specs=(P(), P("data"), P("data")),
            out_specs=(P("data"), P("data")),
            check_vma=False,
        )
    # one call over both point sets: the GEMMs see one (P, S + O) batch
    f, g = fg(params, jnp.concatenate([batch["surf_x"], other], axis=1), k)
    return jax.vmap(terms_from_values, in_axes=(None, 0, 0, 0, 0, 0, 0, None))(
        cfg,
        f[:, :S],
        g[:, :S],
        batch["surf_n"],
        f[:, S:],
        g[:, S:],
        batch["obs_d"],
        params["norm"]["scale"],
    )
