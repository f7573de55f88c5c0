"""A rigid part attached to a link after a topology change, as data in `params`.

params[PART_KEY] = {"head": the frame head of the link, "a", "b" (K, 3), "r" (K,)}: K capsules
in the frame of the link that carries them. `query_sdf` takes the union of the body's field
and this part's distance, so everything built on the field (planners, meshes, detection)
sees the part with the body. Fitting a part lives in `resilience.parts`; here is only how
one is evaluated.
"""

from __future__ import annotations

import jax.numpy as jnp

from vsm_jax.core.heads import apply_head

PART_KEY = "attached"
HEAD_KEYS = ("w1", "b1", "w2", "b2", "x_mean", "x_std", "y_mean", "y_std", "omega")


def frames_from_points(pts):
    """Frames (R (L, 3, 3) with columns x, y, z; o (L, 3)) from per-link points (L, 3, 3):
    origin, a point along x, a point along y (Gram-Schmidt)."""
    o = pts[:, 0]
    ex = pts[:, 1] - o
    ex = ex / jnp.linalg.norm(ex, axis=-1, keepdims=True)
    ey = pts[:, 2] - o
    ey = ey - jnp.sum(ey * ex, -1, keepdims=True) * ex
    ey = ey / jnp.linalg.norm(ey, axis=-1, keepdims=True)
    return jnp.stack([ex, ey, jnp.cross(ex, ey)], axis=-1), o


def head_frames(head: dict, k):
    """Frames (R (L, 3, 3), o (L, 3)) of the links a frame head predicts from kinematic
    features k."""
    return frames_from_points(apply_head({**head, "activation": "sin"}, k).reshape(-1, 3, 3))


def check_frame_head(head: dict, kin_width: int, where: str = "frame head") -> None:
    """A clear error for a frame head that does not fit the model's kinematic features."""
    missing = [k for k in HEAD_KEYS if k not in head]
    if missing:
        raise ValueError(f"{where} lacks {missing}")
    n_in, n_out = int(head["w1"].shape[0]), int(head["w2"].shape[1])
    if n_in != kin_width or n_out % 9:
        raise ValueError(
            f"{where} maps {n_in} features to {n_out} outputs; the model has {kin_width} "
            "kinematic features and a frame head gives 9 numbers per link"
        )


def check_part(part: dict, kin_width: int, where: str = "attached part") -> None:
    missing = [k for k in ("head", "a", "b", "r") if k not in part]
    if missing:
        raise ValueError(f"{where} lacks {missing}")
    check_frame_head(part["head"], kin_width, where + " head")
    K = int(part["r"].shape[0])
    if part["a"].shape != (K, 3) or part["b"].shape != (K, 3) or part["head"]["w2"].shape[1] != 9:
        raise ValueError(f"{where}: need a, b (K, 3), r (K,) and one link's head (9 outputs)")


def capsules_sdf(a, b, r, p):
    """Signed distance (metres) of the union of K capsules (segments a-b (K, 3), radii (K,))
    at local points p (..., 3)."""
    ab = b - a
    ap = p[..., None, :] - a
    t = jnp.clip(jnp.sum(ap * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    d = ap - t[..., None] * ab
    return jnp.min(jnp.sqrt(jnp.sum(d * d, -1) + 1e-12) - r, axis=-1)


def part_sdf(part: dict, x, k):
    """The attached part's signed distance at x (metres, base frame) for kinematic features k."""
    R, o = head_frames(part["head"], k)
    p = (x - o[0]) @ R[0]  # R^T (x - o): the point in the link's frame
    return capsules_sdf(part["a"], part["b"], part["r"], p)


def with_part(params: dict, part: dict | None) -> dict:
    """Self-model params with a fitted part attached (None: the params without any)."""
    base = {k: v for k, v in params.items() if k != PART_KEY}
    return base if part is None else {**base, PART_KEY: part}
