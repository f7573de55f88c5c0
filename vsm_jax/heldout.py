"""Held-out SDF accuracy on the links that travel, beside a wrong-pose control.

The base and shoulder barely move and fill much of every view, so whole-body medians flatter
any model; a near-zero field flatters surface-only metrics. So: true surface points of the
travelling links (exact geometry), points 1-10 cm away with their exact distance, and the
same model queried with a wrong pose as the control."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vsm_jax import robot as R
from vsm_jax.model import PAPER_SCENE_BOX, query_sdf


def travelling_probe_points(robot: R.Robot, q, n: int = 2000, seed: int = 0, box=PAPER_SCENE_BOX):
    """(surface points, off-surface points 1-10 cm away, their exact SDF) near the travelling
    links for pose q (metres)."""
    rng = np.random.default_rng(seed)
    surf, _ = R.sample_surface(robot, q, n, seed=seed, travelling_only=True)
    surf = surf[_in_box(surf, box)]
    d = rng.normal(size=surf.shape)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    cand = (surf + d * rng.uniform(0.01, 0.10, (len(surf), 1))).astype(np.float32)
    exact = R.gt_sdf_numpy(robot, cand, q)
    per_geom = np.asarray(
        jax.jit(jax.vmap(R.make_gt_sdf(robot, per_geom=True), in_axes=(0, None)))(
            jnp.asarray(cand), jnp.asarray(q, jnp.float32)
        )
    )
    near_travelling = robot.travelling[np.argmin(per_geom, axis=1)]
    keep = (exact >= 0.01) & (exact <= 0.10) & near_travelling & _in_box(cand, box)
    return surf, cand[keep], exact[keep]


def _in_box(p, box, floor: float = 1e-3):
    """Inside the scene box, above the floor: the model's domain (links a random pose puts
    under the floor are never observed)."""
    lo, hi = (
        np.asarray(box[0], np.float32) + np.float32([0, 0, floor]),
        np.asarray(box[1], np.float32),
    )
    return np.all((p >= lo) & (p <= hi), axis=1)


def travelling_report(
    params,
    robot: R.Robot,
    dataset,
    split: str = "test",
    max_poses: int = 8,
    seed: int = 0,
    n_points: int = 2000,
) -> dict:
    """Medians in mm over up to `max_poses` poses of `split`."""
    from vsm_jax.train import split_rows

    idx = split_rows(dataset, split)[:max_poses]
    if len(idx) == 0:
        raise ValueError(f"split {split!r} of {dataset.path} is empty")
    f = jax.jit(jax.vmap(query_sdf, in_axes=(None, 0, None)))
    rng = np.random.default_rng(seed + 1)
    wrong = R.sample_qpos(robot, len(idx), rng)
    s, sw, o, ow = [], [], [], []
    for k, i in enumerate(idx):
        q = dataset.qpos[i]
        surf, off, exact = travelling_probe_points(robot, q, n_points, seed + k, dataset.scene_box)
        if len(surf) == 0:  # the travelling links are entirely under the floor
            continue
        s.append(np.abs(np.asarray(f(params, jnp.asarray(surf), jnp.asarray(q)))))
        sw.append(np.abs(np.asarray(f(params, jnp.asarray(surf), jnp.asarray(wrong[k])))))
        o.append(np.abs(np.asarray(f(params, jnp.asarray(off), jnp.asarray(q))) - exact))
        ow.append(np.abs(np.asarray(f(params, jnp.asarray(off), jnp.asarray(wrong[k]))) - exact))
    mm = lambda v: float(np.median(np.concatenate(v)) * 1e3)  # noqa: E731
    return {
        "poses": int(len(idx)),
        "split": split,
        "surface_mm": mm(s),
        "surface_wrong_mm": mm(sw),
        "offsurface_mm": mm(o),
        "offsurface_wrong_mm": mm(ow),
    }
